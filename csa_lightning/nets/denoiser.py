"""Networks: the inner denoiser F, its EDM / consistency preconditioning wrapper, and u(sigma).

Following k-diffusion and NVlabs/edm, the network F is a plain MLP and the preconditioning
(c_skip, c_out, c_in, c_noise) is a thin wrapper, so the same F serves the teacher (EDM scalings)
and the student (boundary-condition scalings) and the student can start from the teacher's weights.
"""

from __future__ import annotations

import math

import torch
from torch import Tensor, nn

from csa_lightning.diffusion import edm


class SinusoidalEmbedding(nn.Module):
    """Positional features of a scalar (the public CSA code embeds 250 * log(sigma) this way)."""

    def __init__(self, num_features: int, max_period: float = 10_000.0) -> None:
        super().__init__()
        half = num_features // 2
        freqs = torch.exp(-math.log(max_period) * torch.arange(half, dtype=torch.float32) / half)
        self.register_buffer("freqs", freqs, persistent=False)

    def forward(self, t: Tensor) -> Tensor:
        args = t.float()[:, None] * self.freqs[None]
        return torch.cat([args.cos(), args.sin()], dim=-1)


class ConditionalDenoiserMLP(nn.Module):
    """F(c_in a, c_noise, s, d) of the paper (sec. 3.1, Fig. 3; the paper's cond1 = s and cond2 = d).

    The noisy action, the noise level, the normalised `state` s and the optional `intent`
    d = (s_n - s) / ||s_n - s|| (direction of the state change, `Normalizer.direction`) are each
    embedded to `hidden_dim`; the condition embeddings are summed and added to the input of every
    one of `num_layers` residual blocks. `intent_mask` [B] selects the rows that see the intent (the
    rest are conditioned on the state alone, as plain CSA); intent=None means no row sees it.
    """

    def __init__(
        self,
        action_dim: int,
        state_dim: int,
        hidden_dim: int = 256,  # public CSA code
        num_layers: int = 3,  # paper: three-layer MLP
        time_features: int = 64,
    ) -> None:
        super().__init__()
        self.action_dim, self.state_dim = action_dim, state_dim
        self.action_embed = nn.Linear(action_dim, hidden_dim)
        self.time_embed = nn.Sequential(SinusoidalEmbedding(time_features), nn.Linear(time_features, hidden_dim), nn.SiLU())
        self.state_embed = nn.Linear(state_dim, hidden_dim)
        self.intent_embed = nn.Linear(state_dim, hidden_dim)
        self.blocks = nn.ModuleList(
            nn.Sequential(nn.LayerNorm(hidden_dim), nn.SiLU(), nn.Linear(hidden_dim, hidden_dim)) for _ in range(num_layers)
        )
        self.out = nn.Sequential(nn.LayerNorm(hidden_dim), nn.SiLU(), nn.Linear(hidden_dim, action_dim))
        nn.init.zeros_(self.out[-1].weight)  # EDM-style: start as D = c_skip * x
        nn.init.zeros_(self.out[-1].bias)
        self.register_load_state_dict_pre_hook(_rename_legacy_keys)

    def forward(self, x: Tensor, c_noise: Tensor, state: Tensor, intent: Tensor | None = None, intent_mask: Tensor | None = None) -> Tensor:
        cond = self.time_embed(c_noise * 1000.0) + self.state_embed(state)  # 1000 c_noise = 250 log(sigma)
        if intent is not None:
            d = self.intent_embed(intent)
            cond = cond + (d if intent_mask is None else d * intent_mask.to(d.dtype).unsqueeze(-1))
        h = self.action_embed(x)
        for block in self.blocks:
            h = h + block(h + cond)
        return self.out(h)


# state-dict keys of checkpoints written before the cond1 / cond2 -> state / intent rename
LEGACY_KEYS = {"cond1_embed.": "state_embed.", "cond2_embed.": "intent_embed."}


def _rename_legacy_keys(module: nn.Module, state_dict: dict, prefix: str, *args) -> None:
    """load_state_dict pre-hook: old checkpoints (and resumed runs) load under the new names."""
    for old, new in LEGACY_KEYS.items():
        for key in [k for k in state_dict if k.startswith(prefix + old)]:
            state_dict[prefix + new + key[len(prefix + old):]] = state_dict.pop(key)


class Preconditioned(nn.Module):
    """D(x; sigma, s, d) = c_skip x + c_out F(c_in x, c_noise, s, d): EDM (teacher) or consistency (student)."""

    def __init__(self, net: ConditionalDenoiserMLP, boundary_condition: bool, sigma_min: float, sigma_data: float) -> None:
        super().__init__()
        self.net = net
        self.boundary_condition = boundary_condition
        self.sigma_min, self.sigma_data = sigma_min, sigma_data

    def forward(self, x: Tensor, sigma: Tensor, state: Tensor, intent: Tensor | None = None, intent_mask: Tensor | None = None) -> Tensor:
        s = edm.append_dims(sigma.to(x.dtype), x.ndim)
        if self.boundary_condition:
            c_skip, c_out, c_in = edm.consistency_scalings(s, self.sigma_min, self.sigma_data)
        else:
            c_skip, c_out, c_in = edm.edm_scalings(s, self.sigma_data)
        return c_skip * x + c_out * self.net(c_in * x, edm.noise_conditioning(sigma.to(x.dtype)), state, intent, intent_mask)


class LossWeightNet(nn.Module):
    """u(sigma): learned log-scale of the loss per noise level (EDM2 uncertainty weighting)."""

    def __init__(self, features: int = 64) -> None:
        super().__init__()
        self.embed = SinusoidalEmbedding(features)
        self.linear = nn.Linear(features, 1)
        nn.init.zeros_(self.linear.weight)
        nn.init.zeros_(self.linear.bias)

    def forward(self, sigma: Tensor) -> Tensor:
        return self.linear(self.embed(edm.noise_conditioning(sigma) * 1000.0)).squeeze(-1)


class ForwardDynamicsMLP(nn.Module):
    """Phi(s, a) -> normalised state change (the paper's "MLP with normalisation layers")."""

    def __init__(self, state_dim: int, action_dim: int, hidden_dim: int = 256, num_layers: int = 3) -> None:
        super().__init__()
        layers: list[nn.Module] = []
        width = state_dim + action_dim
        for _ in range(num_layers):
            layers += [nn.Linear(width, hidden_dim), nn.LayerNorm(hidden_dim), nn.SiLU()]
            width = hidden_dim
        layers.append(nn.Linear(width, state_dim))
        self.net = nn.Sequential(*layers)

    def forward(self, state_normalized: Tensor, action_normalized: Tensor) -> Tensor:
        return self.net(torch.cat([state_normalized, action_normalized], dim=-1))
