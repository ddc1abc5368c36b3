"""`FoldedCSA`: the deployable form of one CSA / CSA-dagger `act`, every constant folded in.

The normaliser, the consistency preconditioning, the student and (CSA-dagger) the forward model as one
module. `CSACopilot` (csa_lightning/copilots/csa.py) traces its per-call part (`FoldedCSA.step`) into a
frozen TorchScript graph; the ONNX export (`csa_lightning.deploy.export`) exports its
`forward(state, user_action, sigma)`: the same algebra.
"""

from __future__ import annotations

import copy

import torch
from torch import Tensor, nn

from csa_lightning.diffusion import edm
from csa_lightning.modules.forward_model import ForwardPredictor
from csa_lightning.nets import ConditionalDenoiserMLP, Normalizer, Preconditioned


def _affine_action(normalizer: Normalizer) -> tuple[Tensor, Tensor]:
    """(scale, shift) with normalize_action(a) = scale * a + shift (float64, as `Normalizer`'s min-max map)."""
    span = (normalizer.action_max - normalizer.action_min).clamp_min(1e-6).double()
    return 2.0 / span, -2.0 * normalizer.action_min.double() / span - 1.0


def _linear(weight: Tensor, bias: Tensor) -> nn.Linear:
    layer = nn.Linear(weight.shape[1], weight.shape[0])
    layer.weight.data.copy_(weight)
    layer.bias.data.copy_(bias)
    return layer


class FoldedCSA(nn.Module):
    """One CSA / CSA-dagger `act` in raw units, with the normaliser folded into the layers around it.

    forward(state [B, S], user_action [B, A], sigma [1]) -> clipped action [B, A], equal (to float32
    rounding) to `CSACopilot._eager`. The algebra, exact in real numbers:
    * the normaliser's affine maps are folded into the layers that read them (state_embed,
      action_embed, the forward model's first layer) and write them (out, the forward model's last);
    * with x = normalize_action(a), action = unnormalize(c_skip x + c_out F) = c_skip a + c_out (W_o' g)
      + b(sigma), so c_in and c_out multiply the first and last weight matrices and c_skip the raw action;
    * everything that depends on sigma alone is `constants(sigma)`: computed inside the graph by
      `forward` (ONNX, where sigma is an input), once per alpha on the torch path, which traces `step`.
    CSA-dagger: the forward model predicts the state change in the student's standardised units, and
    the intent d = unit(Phi(s, a) - s) of `Normalizer.direction` (zero where the state does not move).
    """

    def __init__(self, student: Preconditioned, normalizer: Normalizer, forward_model: ForwardPredictor | None = None) -> None:
        super().__init__()
        if not self.supports(student, forward_model):
            raise TypeError("FoldedCSA needs a boundary-condition Preconditioned(ConditionalDenoiserMLP) student and a ForwardPredictor (or None)")
        with torch.no_grad():
            net: ConditionalDenoiserMLP = student.net
            self.sigma_min, self.sigma_data = float(student.sigma_min), float(student.sigma_data)
            self.dagger = forward_model is not None
            a_scale, a_shift = _affine_action(normalizer)
            mean, std = normalizer.state_mean.double(), normalizer.state_std.double()
            w_s, b_s = net.state_embed.weight.double(), net.state_embed.bias.double()
            w_a, b_a = net.action_embed.weight.double(), net.action_embed.bias.double()
            w_o, b_o = net.out[-1].weight.double(), net.out[-1].bias.double()
            half_span = 1.0 / a_scale  # 0.5 * span
            cond_bias = b_s - w_s @ (mean / std)
            if self.dagger:
                cond_bias = cond_bias + net.intent_embed.bias.double()
                self.register_buffer("w_intent_t", net.intent_embed.weight.T.float().contiguous())
                self.register_buffer("intent_bias", net.intent_embed.bias.float().clone())  # `step_gated`'s plain student
                self.forward_net = _fold_forward(forward_model, std)
            # weights stored transposed ([in, out]): every dense layer is one addmm(bias, x, w_t)
            self.register_buffer("w_state_t", (w_s / std).T.float().contiguous())
            self.register_buffer("cond_bias", cond_bias.float())
            self.register_buffer("w_action_t", (w_a * a_scale).T.float().contiguous())  # times c_in(sigma)
            self.register_buffer("b_action_in", (w_a @ a_shift).float())  # times c_in(sigma), plus b_action
            self.register_buffer("b_action", b_a.float())
            self.register_buffer("w_out_t", (half_span[:, None] * w_o).T.float().contiguous())  # times c_out(sigma)
            self.register_buffer("b_out", (half_span * b_o).float())  # times c_out(sigma)
            self.register_buffer("action_mid", (normalizer.action_min.double() + half_span).float())  # times 1 - c_skip
            self.register_buffer("action_low", normalizer.action_low.float().clone())
            self.register_buffer("action_high", normalizer.action_high.float().clone())
            self.time_embed = copy.deepcopy(net.time_embed)
            self.blocks = _dense_copy(net.blocks)
            self.out_features = _dense_copy(net.out[:-1])
        self.requires_grad_(False)

    @staticmethod
    def supports(student: nn.Module, forward_model: nn.Module | None) -> bool:
        return (
            isinstance(student, Preconditioned) and student.boundary_condition and isinstance(student.net, ConditionalDenoiserMLP)
            and isinstance(student.net.out[-1], nn.Linear) and (forward_model is None or isinstance(forward_model, ForwardPredictor))
        )

    def constants(self, sigma: Tensor) -> tuple[Tensor, Tensor, Tensor, Tensor, Tensor, Tensor]:
        """What `step` needs that depends on sigma [1] alone: (w_action_t, b_action, cond_bias, w_out_t, b_out, c_skip)."""
        c_skip, c_out, c_in = edm.consistency_scalings(sigma, self.sigma_min, self.sigma_data)
        time = self.time_embed(edm.noise_conditioning(sigma) * 1000.0)[0]  # the net's 1000 c_noise = 250 log(sigma)
        return (
            c_in * self.w_action_t,
            c_in * self.b_action_in + self.b_action,
            self.cond_bias + time,
            c_out * self.w_out_t,
            c_out * self.b_out + (1.0 - c_skip) * self.action_mid,
            c_skip,
        )

    def step(self, state: Tensor, user_action: Tensor, w_action_t: Tensor, b_action: Tensor, cond_bias: Tensor, w_out_t: Tensor, b_out: Tensor, c_skip: Tensor) -> Tensor:
        """The per-call work: the student's MLP on raw inputs, then the clip (22 ops for CSA at 3 layers)."""
        intent = self.intent(state, user_action) if self.dagger else None
        return self.step_given(state, user_action, intent, w_action_t, b_action, cond_bias, w_out_t, b_out, c_skip)

    def step_given(self, state: Tensor, user_action: Tensor, intent: Tensor | None, w_action_t: Tensor, b_action: Tensor, cond_bias: Tensor,
                   w_out_t: Tensor, b_out: Tensor, c_skip: Tensor) -> Tensor:
        """`step` with CSA-dagger's intent computed by the caller (`intent`), so that calls at several
        alphas on the same (s, a_u) run the forward model once; the same ops in the same order."""
        cond = torch.addmm(cond_bias, state, self.w_state_t)
        if intent is not None:
            cond = torch.addmm(cond, intent, self.w_intent_t)
        h = torch.addmm(b_action, user_action, w_action_t)
        for block in self.blocks:
            h = h + block(h + cond)
        action = torch.addcmul(torch.addmm(b_out, self.out_features(h), w_out_t), c_skip, user_action)
        return torch.clamp(action, self.action_low, self.action_high)  # NaN stays NaN: `act` raises on it

    def step_gated(self, state: Tensor, user_action: Tensor, intent_gate: Tensor, w_action_t: Tensor, b_action: Tensor, cond_bias: Tensor,
                   w_out_t: Tensor, b_out: Tensor, c_skip: Tensor) -> Tensor:
        """CSA-dagger's `step` with the intent's whole term (its embedding and bias) times `intent_gate` [1]: 1 is `step` bit
        for bit, 0 the plain student (to float32 rounding of the folded bias). One exported graph then serves
        csa-dagger-adaptive's plain probe (`AdaptiveRule.probe_intent` off) and its CSA-dagger call."""
        cond_bias = cond_bias - (1.0 - intent_gate) * self.intent_bias
        intent = self.intent(state, user_action) * intent_gate
        return self.step_given(state, user_action, intent, w_action_t, b_action, cond_bias, w_out_t, b_out, c_skip)

    def intent(self, state: Tensor, user_action: Tensor) -> Tensor:
        """d = direction(s, Phi(s, a)) of `Normalizer.direction`: the predicted change in standardised units, as a unit vector."""
        delta = self.forward_net(torch.cat([state, user_action], dim=-1))
        norm = delta.norm(dim=-1, keepdim=True)
        return torch.where(norm > 1e-8, delta / norm.clamp_min(1e-8), torch.zeros_like(delta))

    def forward(self, state: Tensor, user_action: Tensor, sigma: Tensor) -> Tensor:
        return self.step(state, user_action, *self.constants(sigma))


def _fold_forward(forward_model: ForwardPredictor, student_std: Tensor) -> nn.Sequential:
    """Phi's MLP on raw cat([s, a]) giving (s_n - s) / student_std: its normaliser folded into the first and last layer."""
    m = forward_model.normalizer
    layers = copy.deepcopy(forward_model.net.net)
    first = layers[0]
    if not isinstance(first, nn.Linear) or not isinstance(layers[-1], nn.Linear):
        raise TypeError("the forward model's MLP must start and end with nn.Linear")
    s_dim = m.state_dim
    mean, std = m.state_mean.double(), m.state_std.double()
    a_scale, a_shift = _affine_action(m)
    w, b = first.weight.double(), first.bias.double()
    w_s, w_a = w[:, :s_dim], w[:, s_dim:]
    layers[0] = _linear(torch.cat([w_s / std, w_a * a_scale], 1).float(), (b - w_s @ (mean / std) + w_a @ a_shift).float())
    last = layers[-1]  # the folded first layer itself for a one-layer MLP
    scale = m.delta_std.double() / student_std  # delta = net * delta_std + delta_mean, then / the student's state_std
    w, b = last.weight.double(), last.bias.double()
    layers[-1] = _linear((w * scale[:, None]).float(), ((b * m.delta_std.double() + m.delta_mean.double()) / student_std).float())
    return _dense_copy(layers)


class _Dense(nn.Module):
    """nn.Linear as one addmm(bias, x, weight_t) with the weight stored transposed: one op per layer in
    the frozen graph (F.linear dispatches a transpose and an addmm; `optimize_for_inference` makes it
    matmul + add), a Gemm in ONNX."""

    def __init__(self, linear: nn.Linear) -> None:
        super().__init__()
        self.register_buffer("weight_t", linear.weight.detach().T.float().contiguous())
        self.register_buffer("bias", linear.bias.detach().float().clone())

    def forward(self, x: Tensor) -> Tensor:
        return torch.addmm(self.bias, x, self.weight_t)


def _dense_copy(layers: nn.Sequential | nn.ModuleList) -> nn.Module:
    """A copy of `layers` (nested Sequential / ModuleList) with every nn.Linear as a `_Dense`."""
    out = copy.deepcopy(layers)
    for name, child in list(out.named_children()):
        setattr(out, name, _Dense(child) if isinstance(child, nn.Linear) else _dense_copy(child) if len(list(child.children())) else child)
    return out


class TracedConstants(nn.Module):
    """`FoldedCSA.constants` as a module's forward (sigma [1] -> the per-alpha inputs of `step`)."""

    def __init__(self, folded: FoldedCSA) -> None:
        super().__init__()
        self.folded = folded

    def forward(self, sigma: Tensor) -> tuple[Tensor, Tensor, Tensor, Tensor, Tensor, Tensor]:
        return self.folded.constants(sigma)


class TracedIntent(nn.Module):
    """`FoldedCSA.intent` as a module's forward (traced for `CSACopilot.intent`)."""

    def __init__(self, folded: FoldedCSA) -> None:
        super().__init__()
        self.folded = folded

    def forward(self, state: Tensor, user_action: Tensor) -> Tensor:
        return self.folded.intent(state, user_action)


class TracedStepGiven(nn.Module):
    """`FoldedCSA.step_given` as a module's forward (traced for `CSACopilot.act_given_intent`)."""

    def __init__(self, folded: FoldedCSA) -> None:
        super().__init__()
        self.folded = folded

    def forward(self, state: Tensor, user_action: Tensor, intent: Tensor, w_action_t: Tensor, b_action: Tensor, cond_bias: Tensor,
                w_out_t: Tensor, b_out: Tensor, c_skip: Tensor) -> Tensor:
        return self.folded.step_given(state, user_action, intent, w_action_t, b_action, cond_bias, w_out_t, b_out, c_skip)


class TracedStep(nn.Module):
    """`FoldedCSA.step` as a module's forward: what the torch path traces and freezes."""

    def __init__(self, folded: FoldedCSA) -> None:
        super().__init__()
        self.folded = folded

    def forward(self, state: Tensor, user_action: Tensor, w_action_t: Tensor, b_action: Tensor, cond_bias: Tensor, w_out_t: Tensor, b_out: Tensor, c_skip: Tensor) -> Tensor:
        return self.folded.step(state, user_action, w_action_t, b_action, cond_bias, w_out_t, b_out, c_skip)
