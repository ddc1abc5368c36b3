"""CSA and CSA-dagger: the consistency student as a one-call copilot."""

from __future__ import annotations

import os
import warnings

import torch
from torch import Tensor

from csa_lightning.copilots import CSA, CSA_DAGGER
from csa_lightning.copilots.base import Copilot, LRUCache
from csa_lightning.diffusion import edm
from csa_lightning.modules.base import load_checkpoint, renamed_argument, substate
from csa_lightning.modules.forward_model import build_forward_predictor
from csa_lightning.modules.teacher import build_denoiser
from csa_lightning.nets import Normalizer

_UNCOMPILED = object()


class CSACopilot(Copilot):
    """Flash a user action back to the nearest expert-like action in one student call.

    The user action a_u is read as a sample of the PF ODE at noise level sigma(alpha)
    (`csa_lightning.diffusion.edm.alpha_to_sigma`: alpha = t/T of the paper, 0 -> sigma_min,
    1 -> sigma_max) and denoised by f(a_u, sigma(alpha), s[, d]) with no fresh noise. With
    `dagger=True` (CSA-dagger) the intent d = direction(s, Phi(s, a_u)) comes from the forward model.

    `scripted=True` (deployment: the weights will not change) traces `_eager` once into a frozen
    TorchScript graph with sigma as a graph input, so one graph serves every alpha (as fast at batch 1
    as a graph per alpha with sigma folded in, measured with bench/latency.py).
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
        self._sigmas: LRUCache[float, Tensor] = LRUCache(32)  # alpha -> sigma(alpha) as a [1] tensor on the device
        self._graph: object = _UNCOMPILED  # the TorchScript graph, None if tracing failed (eager fallback)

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

    def _act(self, state: Tensor, user_action: Tensor, alpha: float) -> Tensor:
        sigma = self._sigmas.get(alpha, self._sigma_tensor)
        if self.scripted:
            graph = self._graph
            if graph is _UNCOMPILED:
                graph = self._graph = self._compile(state, user_action, sigma)
            if graph is not None:
                return graph(state, user_action, sigma)
        return self._eager(state, user_action, sigma)

    def _eager(self, state: Tensor, user_action: Tensor, sigma: Tensor) -> Tensor:
        """f(a_u, sigma, s[, d]) in raw units; `sigma` is a [1] tensor (one noise level for the batch)."""
        n = self.normalizer
        intent = n.direction(state, self.forward_model(state, user_action)) if self.dagger else None
        action = self.student(n.normalize_action(user_action), sigma.expand(state.shape[0]), n.normalize_state(state), intent)
        return n.clip_action(n.unnormalize_action(action))

    def _compile(self, state: Tensor, user_action: Tensor, sigma: Tensor) -> torch.jit.ScriptModule | None:
        """Trace `_eager` with sigma as an input; None (eager fallback) if TorchScript cannot handle it.

        The probe checks another batch size and another sigma, so neither got baked into the graph."""
        try:
            with warnings.catch_warnings():
                warnings.simplefilter("ignore")
                module = _EagerAct(self).eval()
                graph = torch.jit.freeze(torch.jit.trace(module, (state, user_action, sigma), check_trace=False))
                probe = (torch.cat([state, state]), torch.cat([user_action, user_action]), sigma * 0.5)
                if not torch.allclose(graph(*probe), module(*probe), atol=1e-5):
                    return None
            return graph
        except Exception:  # pragma: no cover - depends on the torch build
            return None

    def nfe(self, alpha: float) -> int:
        return 0 if alpha == 0 else 1

    def extra_calls(self, alpha: float) -> int:
        return int(self.dagger and alpha > 0)


class _EagerAct(torch.nn.Module):
    """`CSACopilot._eager` as a module (state, user_action, sigma[1]) -> action: what gets traced and frozen."""

    def __init__(self, copilot: CSACopilot) -> None:
        super().__init__()
        self.student, self.normalizer, self.forward_model = copilot.student, copilot.normalizer, copilot.forward_model
        self.copilot = copilot

    def forward(self, state: Tensor, user_action: Tensor, sigma: Tensor) -> Tensor:
        return self.copilot._eager(state, user_action, sigma)
