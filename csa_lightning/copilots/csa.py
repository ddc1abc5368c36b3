"""CSA and CSA-dagger: the consistency student as a one-call copilot.

`FoldedCSA` (csa_lightning/copilots/folded.py) is the deployable form of one `act`: the normaliser, the
consistency preconditioning, the student and (CSA-dagger) the forward model as one module with every
constant folded in. The torch path traces its per-call part (`FoldedCSA.step`) into a frozen TorchScript
graph; the ONNX export (`csa_lightning.deploy.export`) exports its `forward(state, user_action, sigma)`.
"""

from __future__ import annotations

import os
import warnings

import numpy as np
import torch
from torch import Tensor

from csa_lightning.copilots import CSA, CSA_DAGGER
from csa_lightning.copilots.base import Copilot, LRUCache
from csa_lightning.copilots.folded import FoldedCSA, TracedConstants, TracedIntent, TracedStep, TracedStepGiven
from csa_lightning.diffusion import edm
from csa_lightning.modules.base import load_checkpoint, renamed_argument, substate
from csa_lightning.modules.forward_model import build_forward_predictor
from csa_lightning.modules.teacher import build_denoiser
from csa_lightning.nets import Normalizer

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
                intent = torch.jit.freeze(torch.jit.trace(TracedIntent(folded).eval(), (s, a), check_trace=False))
                given = torch.jit.freeze(torch.jit.trace(TracedStepGiven(folded).eval(), (s, a, folded.intent(s, a), *self.step_constants(0.5)), check_trace=False))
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
                self._constants_graph = torch.jit.freeze(torch.jit.trace(TracedConstants(folded).eval(), (self._sigma_tensor(0.5),), check_trace=False))
                s = torch.zeros(1, self.state_dim, device=self.device)
                a = torch.zeros(1, self.action_dim, device=self.device)
                graph = torch.jit.freeze(torch.jit.trace(TracedStep(folded).eval(), (s, a, *self.step_constants(0.5)), check_trace=False))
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
