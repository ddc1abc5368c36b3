"""The DDPM baseline as a copilot: the predecessor's partial diffusion (k reverse steps, fresh noise)."""

from __future__ import annotations

import os

import torch
from torch import Tensor

from csa_lightning.copilots.base import Copilot
from csa_lightning.diffusion import ddpm
from csa_lightning.modules.ddpm import DDPMBaseline, EpsilonMLP, schedule_from_config
from csa_lightning.nets import Normalizer


class DDPMCopilot(Copilot):
    """Partial diffusion of [s, a_u] with forward ratio = alpha (the predecessor's gamma).

    k = int((K - 1) * alpha) (`ddpm.forward_steps`; the paper's lander setting k = 24 of K = 50 is
    alpha = 0.49 or 0.5); NFE = k. The state part is reset to the true state after every step.
    Fresh noise comes from a seeded generator: `reseed(seed)` restarts it so that an evaluation
    batch is reproducible whatever ran before it.
    """

    name = "ddpm"

    def __init__(
        self,
        net: EpsilonMLP,
        normalizer: Normalizer,
        schedule: ddpm.DDPMSchedule,
        device: str | torch.device = "cpu",
        seed: int = 0,
        noise_last_step: bool = True,  # predecessor: p_sample adds noise at every step, the last included
    ) -> None:
        self.device = torch.device(device)
        self.net = net.to(self.device).eval()
        self.normalizer = normalizer.to(self.device)
        self.schedule = schedule
        self.noise_last_step = noise_last_step
        self.state_dim, self.action_dim = normalizer.state_dim, normalizer.action_dim
        if net.input_dim != self.state_dim + self.action_dim:
            raise ValueError(f"the epsilon net takes {net.input_dim} columns but state_dim + action_dim = {self.state_dim + self.action_dim}")
        self._state_slice = slice(0, self.state_dim)
        self.generator = torch.Generator(device=self.device)
        self.reseed(seed)

    @classmethod
    def from_checkpoint(cls, path: str | os.PathLike, device: str | torch.device = "cpu", seed: int = 0) -> "DDPMCopilot":
        """Load from a DDPMBaseline checkpoint alone (weights_only; no config, no dataset)."""
        net, normalizer, config = DDPMBaseline.eps_model_from_checkpoint(os.fspath(path))
        return cls(net, normalizer, schedule_from_config(config), device, seed)

    @property
    def num_steps(self) -> int:
        return self.schedule.num_steps

    def reseed(self, seed: int) -> None:
        self.seed = int(seed)
        self.generator.manual_seed(self.seed)

    def forward_steps(self, alpha: float) -> int:
        return ddpm.forward_steps(alpha, self.num_steps)

    def _act(self, state: Tensor, user_action: Tensor, alpha: float) -> Tensor:
        k = self.forward_steps(alpha)
        if k == 0:  # alpha < 1 / (K - 1): no step to take
            return user_action
        n = self.normalizer
        x0 = torch.cat([n.normalize_state(state), n.normalize_action(user_action)], dim=-1)
        action = ddpm.partial_diffusion(
            self.net, x0, self._state_slice, k, self.schedule, self.generator, self.noise_last_step
        )
        return n.clip_action(n.unnormalize_action(action))

    def nfe(self, alpha: float) -> int:
        return self.forward_steps(alpha)


__all__ = ["DDPMCopilot"]
