"""CSA and CSA-dagger: the consistency student as a one-call copilot.

`FoldedCSA` is the deployable form of one `act`: the normaliser, the consistency preconditioning, the
student and (CSA-dagger) the forward model as one module with every constant folded in. The torch
path traces its per-call part (`FoldedCSA.step`) into a frozen TorchScript graph; the ONNX export
(`csa_lightning.deploy.export`) exports its `forward(state, user_action, sigma)`: the same algebra.
"""

from __future__ import annotations

import copy
import os
import warnings

import numpy as np
import torch
from torch import Tensor, nn

from csa_lightning.copilots import CSA, CSA_DAGGER
from csa_lightning.copilots.base import Copilot, LRUCache
from csa_lightning.diffusion import edm
from csa_lightning.modules.base import load_checkpoint, renamed_argument, substate
from csa_lightning.modules.forward_model import ForwardPredictor, build_forward_predictor
from csa_lightning.modules.teacher import build_denoiser
from csa_lightning.nets import ConditionalDenoiserMLP, Normalizer, Preconditioned

_UNCOMPILED = object()
ALPHA_CACHE_SIZE = 32  # per-alpha constants kept (LRU): an evaluation sweep visits ~10 alphas


class CSACopilot(Copilot):
    """Flash a user action back to the nearest expert-like action in one student call.

    The user action a_u is read as a sample of the PF ODE at noise level sigma(alpha)
    (`csa_lightning.diffusion.edm.alpha_to_sigma`: alpha = t/T of the paper, 0 -> sigma_min,
    1 -> sigma_max) and denoised by f(a_u, sigma(alpha), s[, d]) with no fresh noise. With
    `dagger=True` (CSA-dagger) the intent d = direction(s, Phi(s, a_u)) comes from the forward model.

    `scripted=True` (deployment: the weights will not change) folds the weights into a `FoldedCSA`
    and traces its per-call part once into a frozen TorchScript graph. What depends on alpha alone
    (c_skip, c_out, c_in, the time embedding, folded into the first and last layers) is computed once
    per alpha and passed to the graph as inputs, so one graph serves every alpha and a call at batch 1
    runs 22 ops instead of 67 (bench/latency.py). Numpy inputs skip the tensor checks: `act` is then
    `validation.guarded_act` around one graph call. `scripted=False` (the rollout callback, whose
    weights keep training) runs `_eager` on the live modules.
    `joint=` / `frozen=` are the deprecated 0.1 names of `dagger=` / `scripted=`.
    """

    def __init__(
        self,
        student: torch.nn.Module,
        normalizer: Normalizer,
        sigma_min: float,
        sigma_max: float,
        rho: float,
        forward_model: torch.nn.Module | None = None,
        dagger: bool = False,
        device: str | torch.device = "cpu",
        scripted: bool = False,
        *,
        joint: bool | None = None,
        frozen: bool | None = None,
    ) -> None:
        dagger = renamed_argument(dagger, joint, "joint", "dagger")
        scripted = renamed_argument(scripted, frozen, "frozen", "scripted")
        if dagger and forward_model is None:
            raise ValueError("dagger=True (CSA-dagger) needs a forward model: train the student with forward_checkpoint set")
        self.device = torch.device(device)
        self.student = student.to(self.device).eval()
        self.normalizer = normalizer.to(self.device)
        self.forward_model = forward_model.to(self.device).eval() if forward_model is not None else None
        self.dagger = dagger
        self.sigma_min, self.sigma_max, self.rho = sigma_min, sigma_max, rho
        self.state_dim, self.action_dim = normalizer.state_dim, normalizer.action_dim
        self.name = CSA_DAGGER if dagger else CSA
        self.scripted = scripted
        # alpha -> FoldedCSA.constants(sigma(alpha)) (scripted) or sigma(alpha) as a [1] tensor (eager)
        self._sigmas: LRUCache[float, tuple[Tensor, ...]] = LRUCache(ALPHA_CACHE_SIZE)
        self._folded: FoldedCSA | None = None
        self._graph: object = _UNCOMPILED  # the TorchScript graph of FoldedCSA.step, None if tracing failed (eager fallback)
        self._constants_graph: torch.jit.ScriptModule | None = None  # FoldedCSA.constants traced: a new alpha costs ~1 step
        self._intent_graphs: object = _UNCOMPILED  # (FoldedCSA.intent, FoldedCSA.step_given) traced, for `act_given_intent`

    @classmethod
    def from_checkpoint(
        cls,
        path: str | os.PathLike,
        dagger: bool = False,
        device: str | torch.device = "cpu",
        scripted: bool = True,
        *,
        joint: bool | None = None,
        frozen: bool | None = None,
    ) -> "CSACopilot":
        """Load from a ConsistencyStudent checkpoint alone (weights_only; no config, no dataset).

        `scripted=True` (default) compiles one TorchScript graph on first use (fast at batch 1)."""
        dagger = renamed_argument(dagger, joint, "joint", "dagger")
        scripted = renamed_argument(scripted, frozen, "frozen", "scripted")
        checkpoint = load_checkpoint(path, "consistency_student")
        meta, state = checkpoint["csa"], checkpoint["state_dict"]
        student = build_denoiser(meta["denoiser"], boundary_condition=True)
        prefix = "target.module." if meta.get("deploy_weights", "target") == "target" else "student."
        student.load_state_dict(substate(state, prefix))
        normalizer = Normalizer(meta["state_dim"], meta["action_dim"])
        normalizer.load_state_dict(substate(state, "normalizer."))
        forward_model = None
        if meta.get("forward") is not None:
            forward_model = build_forward_predictor(meta["forward"], substate(state, "forward_model."))
        elif dagger:
            raise ValueError(f"{os.fspath(path)!r} was distilled without a forward model; dagger=True (CSA-dagger) needs one")
        d = meta["denoiser"]
        return cls(student, normalizer, d["sigma_min"], d["sigma_max"], d["rho"], forward_model, dagger, device, scripted)

    def with_dagger(self, dagger: bool) -> "CSACopilot":
        """The same weights as CSA (dagger=False) or CSA-dagger (dagger=True)."""
        return CSACopilot(self.student, self.normalizer, self.sigma_min, self.sigma_max, self.rho, self.forward_model, dagger, self.device, self.scripted)

    def sigma(self, alpha: float) -> float:
        return edm.alpha_to_sigma(alpha, self.sigma_min, self.sigma_max, self.rho)

    def _sigma_tensor(self, alpha: float) -> Tensor:
        return torch.full((1,), self.sigma(alpha), device=self.device)

    def _sigma_entry(self, alpha: float) -> tuple[Tensor]:
        return (self._sigma_tensor(alpha),)

    def folded(self) -> "FoldedCSA":
        """The weights as a `FoldedCSA` (a frozen copy: built once, later weight changes are not seen)."""
        if self._folded is None:
            self._folded = FoldedCSA(self.student, self.normalizer, self.forward_model if self.dagger else None).to(self.device).eval()
        return self._folded

    def step_constants(self, alpha: float) -> tuple[Tensor, ...]:
        """`FoldedCSA.constants` at sigma(alpha): the per-alpha inputs of the graph of `FoldedCSA.step`."""
        sigma = self._sigma_tensor(alpha)
        with torch.no_grad():
            graph = self._constants_graph
            return tuple(graph(sigma)) if graph is not None else self.folded().constants(sigma)

    def _step(self) -> torch.jit.ScriptModule | None:
        """The frozen graph of `FoldedCSA.step`, traced on first use; None: run `_eager` instead."""
        graph = self._graph
        if graph is _UNCOMPILED:
            graph = self._graph = self._compile() if FoldedCSA.supports(self.student, self.forward_model if self.dagger else None) else None
        return graph  # type: ignore[return-value]

    def _act_numpy(self, state: np.ndarray, user_action: np.ndarray, alpha: float) -> np.ndarray:
        """The lean path of `act` (numpy in and out, already validated): one graph call and nothing else.
        The graph's constants are frozen and its inputs need no grad, so no autograd guard is needed."""
        graph = self._step() if self.scripted and self.device.type == "cpu" else None
        if graph is None:
            return super()._act_numpy(state, user_action, alpha)
        return graph(torch.from_numpy(state), torch.from_numpy(user_action), *self._sigmas.get(alpha, self.step_constants)).numpy()

    def _act(self, state: Tensor, user_action: Tensor, alpha: float) -> Tensor:
        graph = self._step() if self.scripted else None
        if graph is not None:
            return graph(state, user_action, *self._sigmas.get(alpha, self.step_constants))
        return self._eager(state, user_action, self._sigmas.get(alpha, self._sigma_entry)[0])

    def intent(self, state: Tensor, user_action: Tensor) -> Tensor | None:
        """CSA-dagger's d = direction(s, Phi(s, a_u)) for validated float32 [B, S], [B, A] tensors (None
        for CSA): what `act_given_intent` takes, so that calls at several alphas on the same inputs (the
        adaptive copilot's probe and chosen level) run the forward model once."""
        if not self.dagger:
            return None
        graphs = self._given_intent_graphs()
        if graphs is not None:
            return graphs[0](state, user_action)
        return self.normalizer.direction(state, self.forward_model(state, user_action))

    def act_given_intent(self, state: Tensor, user_action: Tensor, alpha: float, intent: Tensor | None) -> Tensor:
        """`_act` with the intent from `intent(state, user_action)` (rows may be a subset, indexed alike)."""
        if intent is None:
            return self._act(state, user_action, alpha)
        graphs = self._given_intent_graphs()
        if graphs is not None:
            return graphs[1](state, user_action, intent, *self._sigmas.get(alpha, self.step_constants))
        return self._eager(state, user_action, self._sigmas.get(alpha, self._sigma_entry)[0], intent)

    def _given_intent_graphs(self) -> tuple[torch.jit.ScriptModule, torch.jit.ScriptModule] | None:
        """The traced (intent, step_given) pair, when `_act` runs a graph; None: the eager path."""
        graphs = self._intent_graphs
        if graphs is _UNCOMPILED:
            graphs = self._intent_graphs = self._compile_given_intent() if self.scripted and self._step() is not None else None
        return graphs  # type: ignore[return-value]

    def _compile_given_intent(self) -> tuple[torch.jit.ScriptModule, torch.jit.ScriptModule] | None:
        """Trace `FoldedCSA.intent` and `FoldedCSA.step_given`; kept only if together they give `_step`'s
        graph exactly (else None, and `act_given_intent` runs `_eager`)."""
        try:
            with warnings.catch_warnings(), torch.no_grad():
                warnings.simplefilter("ignore")
                folded = self.folded()
                s = torch.zeros(1, self.state_dim, device=self.device)
                a = torch.zeros(1, self.action_dim, device=self.device)
                intent = torch.jit.freeze(torch.jit.trace(_Intent(folded).eval(), (s, a), check_trace=False))
                given = torch.jit.freeze(torch.jit.trace(_StepGiven(folded).eval(), (s, a, folded.intent(s, a), *self.step_constants(0.5)), check_trace=False))
                s2, a2 = self._check_inputs()
                constants = self.step_constants(0.25)
                if not torch.equal(given(s2, a2, intent(s2, a2), *constants), self._step()(s2, a2, *constants)):  # type: ignore[operator]
                    return None
            return intent, given
        except Exception:  # pragma: no cover - depends on the torch build
            return None

    def _eager(self, state: Tensor, user_action: Tensor, sigma: Tensor, intent: Tensor | None = None) -> Tensor:
        """f(a_u, sigma, s[, d]) in raw units on the live modules; `sigma` is a [1] tensor (one noise level for the batch)."""
        n = self.normalizer
        if self.dagger and intent is None:
            intent = n.direction(state, self.forward_model(state, user_action))
        action = self.student(n.normalize_action(user_action), sigma.expand(state.shape[0]), n.normalize_state(state), intent)
        return n.clip_action(n.unnormalize_action(action))

    def _compile(self) -> torch.jit.ScriptModule | None:
        """Trace `FoldedCSA.step` with the per-alpha constants as inputs; None (eager fallback) if
        TorchScript cannot handle it or the graph disagrees with `_eager`.

        The probe checks another batch size and another alpha, so neither got baked into the graph."""
        try:
            with warnings.catch_warnings(), torch.no_grad():
                warnings.simplefilter("ignore")
                folded = self.folded()
                self._constants_graph = torch.jit.freeze(torch.jit.trace(_Constants(folded).eval(), (self._sigma_tensor(0.5),), check_trace=False))
                s = torch.zeros(1, self.state_dim, device=self.device)
                a = torch.zeros(1, self.action_dim, device=self.device)
                graph = torch.jit.freeze(torch.jit.trace(_Step(folded).eval(), (s, a, *self.step_constants(0.5)), check_trace=False))
                s2, a2 = self._check_inputs()
                if not torch.allclose(graph(s2, a2, *self.step_constants(0.25)), self._eager(s2, a2, self._sigma_tensor(0.25)), atol=1e-5):
                    self._constants_graph = None
                    return None
            return graph
        except Exception:  # pragma: no cover - depends on the torch build
            self._constants_graph = None
            return None

    def _check_inputs(self) -> tuple[Tensor, Tensor]:
        """The fixed batch (3 rows: another batch size than the trace's) a traced graph is checked on."""
        g = torch.Generator(device="cpu").manual_seed(0)
        s = torch.randn(3, self.state_dim, generator=g).to(self.device)
        return s, (torch.rand(3, self.action_dim, generator=g).to(self.device) * 2 - 1)

    def nfe(self, alpha: float) -> int:
        return 0 if alpha == 0 else 1

    def extra_calls(self, alpha: float) -> int:
        return int(self.dagger and alpha > 0)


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


class _Constants(nn.Module):
    """`FoldedCSA.constants` as a module's forward (sigma [1] -> the per-alpha inputs of `step`)."""

    def __init__(self, folded: FoldedCSA) -> None:
        super().__init__()
        self.folded = folded

    def forward(self, sigma: Tensor) -> tuple[Tensor, Tensor, Tensor, Tensor, Tensor, Tensor]:
        return self.folded.constants(sigma)


class _Intent(nn.Module):
    """`FoldedCSA.intent` as a module's forward (traced for `CSACopilot.intent`)."""

    def __init__(self, folded: FoldedCSA) -> None:
        super().__init__()
        self.folded = folded

    def forward(self, state: Tensor, user_action: Tensor) -> Tensor:
        return self.folded.intent(state, user_action)


class _StepGiven(nn.Module):
    """`FoldedCSA.step_given` as a module's forward (traced for `CSACopilot.act_given_intent`)."""

    def __init__(self, folded: FoldedCSA) -> None:
        super().__init__()
        self.folded = folded

    def forward(self, state: Tensor, user_action: Tensor, intent: Tensor, w_action_t: Tensor, b_action: Tensor, cond_bias: Tensor,
                w_out_t: Tensor, b_out: Tensor, c_skip: Tensor) -> Tensor:
        return self.folded.step_given(state, user_action, intent, w_action_t, b_action, cond_bias, w_out_t, b_out, c_skip)


class _Step(nn.Module):
    """`FoldedCSA.step` as a module's forward: what the torch path traces and freezes."""

    def __init__(self, folded: FoldedCSA) -> None:
        super().__init__()
        self.folded = folded

    def forward(self, state: Tensor, user_action: Tensor, w_action_t: Tensor, b_action: Tensor, cond_bias: Tensor, w_out_t: Tensor, b_out: Tensor, c_skip: Tensor) -> Tensor:
        return self.folded.step(state, user_action, w_action_t, b_action, cond_bias, w_out_t, b_out, c_skip)
