"""CSA and CSA-dagger: the consistency student as a one-call copilot."""

from __future__ import annotations

import os

import torch
from torch import Tensor

from csa_lightning.copilots.base import Copilot
from csa_lightning.diffusion import edm
from csa_lightning.modules.base import load_checkpoint, substate
from csa_lightning.modules.forward_model import build_forward_predictor
from csa_lightning.modules.teacher import build_denoiser
from csa_lightning.nets import Normalizer


class CSACopilot(Copilot):
    """Flash a user action back to the nearest expert-like action in one student call.

    The user action a_u is read as a sample of the PF ODE at noise level sigma(alpha)
    (`csa_lightning.diffusion.edm.alpha_to_sigma`: alpha = t/T of the paper, 0 -> sigma_min,
    1 -> sigma_max) and denoised by f(a_u, sigma(alpha), s[, d]) with no fresh noise. With
    `joint=True` (CSA-dagger) the intent d = direction(s, Phi(s, a_u)) comes from the forward model.
    """

    def __init__(
        self,
        student: torch.nn.Module,
        normalizer: Normalizer,
        sigma_min: float,
        sigma_max: float,
        rho: float,
        forward_model: torch.nn.Module | None = None,
        joint: bool = False,
        device: str | torch.device = "cpu",
        frozen: bool = False,
    ) -> None:
        if joint and forward_model is None:
            raise ValueError("joint=True (CSA-dagger) needs a forward model: train the student with forward_checkpoint set")
        self.device = torch.device(device)
        self.student = student.to(self.device).eval()
        self.normalizer = normalizer.to(self.device)
        self.forward_model = forward_model.to(self.device).eval() if forward_model is not None else None
        self.joint = joint
        self.sigma_min, self.sigma_max, self.rho = sigma_min, sigma_max, rho
        self.state_dim, self.action_dim = normalizer.state_dim, normalizer.action_dim
        self.name = "csa-joint" if joint else "csa"
        self._sigma_cache: dict[float, float] = {}
        # frozen=True: the weights will not change (deployment), so each alpha gets a traced, frozen
        # TorchScript graph with sigma, the scalings and the time embedding folded into constants.
        self.frozen = frozen
        self._graphs: dict[float, torch.jit.ScriptModule | None] = {}

    @classmethod
    def from_checkpoint(
        cls, path: str | os.PathLike, joint: bool = False, device: str | torch.device = "cpu", frozen: bool = True
    ) -> "CSACopilot":
        """Load from a ConsistencyStudent checkpoint alone (weights_only; no config, no dataset).

        `frozen=True` (default) compiles one TorchScript graph per alpha on first use (fast at batch 1)."""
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
        elif joint:
            raise ValueError(f"{os.fspath(path)!r} was distilled without a forward model; joint=True (CSA-dagger) needs one")
        d = meta["denoiser"]
        return cls(student, normalizer, d["sigma_min"], d["sigma_max"], d["rho"], forward_model, joint, device, frozen)

    def with_joint(self, joint: bool) -> "CSACopilot":
        """The same weights as CSA (joint=False) or CSA-dagger (joint=True)."""
        return CSACopilot(self.student, self.normalizer, self.sigma_min, self.sigma_max, self.rho, self.forward_model, joint, self.device, self.frozen)

    def sigma(self, alpha: float) -> float:
        if alpha not in self._sigma_cache:
            self._sigma_cache[alpha] = edm.alpha_to_sigma(alpha, self.sigma_min, self.sigma_max, self.rho)
        return self._sigma_cache[alpha]

    def _act(self, state: Tensor, user_action: Tensor, alpha: float) -> Tensor:
        if self.frozen:
            graph = self._graphs.get(alpha, False)
            if graph is False:
                graph = self._graphs[alpha] = self._compile(alpha, state, user_action)
            if graph is not None:
                return graph(state, user_action)
        return self._eager(state, user_action, self.sigma(alpha))

    def _eager(self, state: Tensor, user_action: Tensor, sigma: float) -> Tensor:
        n = self.normalizer
        cond1 = n.normalize_state(state)
        cond2 = n.direction(state, self.forward_model(state, user_action)) if self.joint else None
        sigmas = torch.full((state.shape[0],), sigma, device=self.device)
        action = self.student(n.normalize_action(user_action), sigmas, cond1, cond2)
        return n.clip_action(n.unnormalize_action(action))

    def _compile(self, alpha: float, state: Tensor, user_action: Tensor) -> torch.jit.ScriptModule | None:
        """Trace `_eager` at this alpha; None (eager fallback) if TorchScript cannot handle it."""
        try:
            import warnings

            with warnings.catch_warnings():
                warnings.simplefilter("ignore")
                module = _BoundAlpha(self, self.sigma(alpha)).eval()
                graph = torch.jit.freeze(torch.jit.trace(module, (state, user_action), check_trace=False))
                probe_s, probe_a = torch.cat([state, state]), torch.cat([user_action, user_action])
                if not torch.allclose(graph(probe_s, probe_a), module(probe_s, probe_a), atol=1e-5):
                    return None
            return graph
        except Exception:  # pragma: no cover - depends on the torch build
            return None

    def nfe(self, alpha: float) -> int:
        return 0 if alpha == 0 else 1

    def extra_calls(self, alpha: float) -> int:
        return int(self.joint and alpha > 0)


class _BoundAlpha(torch.nn.Module):
    """`CSACopilot._eager` with sigma fixed: what gets traced and frozen."""

    def __init__(self, copilot: CSACopilot, sigma: float) -> None:
        super().__init__()
        self.student, self.normalizer, self.forward_model = copilot.student, copilot.normalizer, copilot.forward_model
        self.copilot, self.sigma = copilot, sigma

    def forward(self, state: Tensor, user_action: Tensor) -> Tensor:
        return self.copilot._eager(state, user_action, self.sigma)
