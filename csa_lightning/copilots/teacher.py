"""The EDM teacher itself as a copilot: a partial PF-ODE solve from the user action (many NFE).

This is what the consistency student distils: CSA replaces this multi-step Heun solve by one call,
so comparing the two at the same alpha separates distillation error from the method itself.
"""

from __future__ import annotations

import os

import torch
from torch import Tensor

from csa_lightning.copilots import EDM_TEACHER, EDM_TEACHER_DAGGER
from csa_lightning.copilots.base import Copilot, LRUCache
from csa_lightning.diffusion import edm
from csa_lightning.modules.base import renamed_argument
from csa_lightning.modules.forward_model import ForwardModel, ForwardPredictor
from csa_lightning.modules.teacher import EDMTeacher
from csa_lightning.nets import Normalizer, Preconditioned

DEFAULT_STEPS = 18  # EDM's default Heun grid (Karras et al. 2022); also the teacher's val_sample_steps


class TeacherCopilot(Copilot):
    """Heun from sigma(alpha) down to 0 over the Karras levels below sigma(alpha).

    The user action a_u is read as a sample at sigma(alpha) (`edm.alpha_to_sigma`, the same reading
    as CSA), and the ODE is integrated through the levels of a `steps`-level Karras grid over the full
    [sigma_min, sigma_max] range that lie below sigma(alpha), then to 0 (EDM Algorithm 1: the last
    step is Euler). With n the number of ODE steps taken, NFE = 2 n - 1 (`edm.heun_nfe`); alpha = 1
    takes all `steps` levels, NFE = 2 * steps - 1. `dagger=True` conditions on the intent
    direction(s, Phi(s, a_u)) from a forward model, as CSA-dagger (`joint=` is its deprecated 0.1 name).
    """

    def __init__(
        self,
        denoiser: Preconditioned,
        normalizer: Normalizer,
        sigma_min: float,
        sigma_max: float,
        rho: float,
        steps: int = DEFAULT_STEPS,
        forward_model: ForwardPredictor | torch.nn.Module | None = None,
        dagger: bool = False,
        device: str | torch.device = "cpu",
        *,
        joint: bool | None = None,
    ) -> None:
        dagger = renamed_argument(dagger, joint, "joint", "dagger")
        if dagger and forward_model is None:
            raise ValueError("dagger=True needs a forward model: pass forward_path (a ForwardModel checkpoint)")
        if steps < 2:
            raise ValueError(f"steps must be >= 2 Karras levels, got {steps}")
        self.device = torch.device(device)
        self.denoiser = denoiser.to(self.device).eval()
        self.normalizer = normalizer.to(self.device)
        self.forward_model = forward_model.to(self.device).eval() if forward_model is not None else None
        self.dagger = dagger
        self.sigma_min, self.sigma_max, self.rho = sigma_min, sigma_max, rho
        self.steps = int(steps)
        self.state_dim, self.action_dim = normalizer.state_dim, normalizer.action_dim
        self.name = EDM_TEACHER_DAGGER if dagger else EDM_TEACHER
        self._grid = edm.karras_sigmas(self.steps, sigma_min, sigma_max, rho, dtype=torch.float64).tolist()
        self._sigmas: LRUCache[float, list[float]] = LRUCache(32)

    @classmethod
    def from_checkpoint(
        cls,
        teacher_path: str | os.PathLike,
        forward_path: str | os.PathLike | None = None,
        dagger: bool = False,
        steps: int = DEFAULT_STEPS,
        device: str | torch.device = "cpu",
        *,
        joint: bool | None = None,
    ) -> "TeacherCopilot":
        """Load from an EDMTeacher checkpoint (+ a ForwardModel checkpoint for dagger=True), weights_only."""
        dagger = renamed_argument(dagger, joint, "joint", "dagger")
        denoiser, normalizer, meta = EDMTeacher.denoiser_from_checkpoint(os.fspath(teacher_path))
        forward_model = None
        if forward_path is not None:
            forward_model, config = ForwardModel.predictor_from_checkpoint(os.fspath(forward_path))
            if config["state_dim"] != meta["state_dim"] or config["action_dim"] != meta["action_dim"]:
                raise ValueError(
                    f"forward model {os.fspath(forward_path)!r} has dims {config} but the teacher has "
                    f"state_dim={meta['state_dim']}, action_dim={meta['action_dim']}: train both on the same dataset"
                )
        elif dagger:
            raise ValueError("dagger=True needs forward_path (a ForwardModel checkpoint)")
        d = meta["denoiser"]
        return cls(denoiser, normalizer, d["sigma_min"], d["sigma_max"], d["rho"], steps, forward_model, dagger, device)

    def with_dagger(self, dagger: bool) -> "TeacherCopilot":
        return TeacherCopilot(self.denoiser, self.normalizer, self.sigma_min, self.sigma_max, self.rho, self.steps, self.forward_model, dagger, self.device)

    def sigmas(self, alpha: float) -> list[float]:
        """[sigma(alpha), grid levels below it..., 0]: the Heun integration grid at this alpha."""
        return self._sigmas.get(alpha, self._heun_grid)

    def _heun_grid(self, alpha: float) -> list[float]:
        start = edm.alpha_to_sigma(alpha, self.sigma_min, self.sigma_max, self.rho)
        below = [s for s in self._grid if s < start * (1.0 - 1e-6)]  # a level equal to the start is the start
        return [start] + below + [0.0]

    def _act(self, state: Tensor, user_action: Tensor, alpha: float) -> Tensor:
        n = self.normalizer
        intent = n.direction(state, self.forward_model(state, user_action)) if self.dagger else None
        sigmas = torch.tensor(self.sigmas(alpha), dtype=torch.float32)
        normalized_state = n.normalize_state(state)
        x = edm.heun_sample(lambda x, s: self.denoiser(x, s, normalized_state, intent), n.normalize_action(user_action), sigmas)
        return n.clip_action(n.unnormalize_action(x))

    def nfe(self, alpha: float) -> int:
        return 0 if alpha == 0 else edm.heun_nfe(len(self.sigmas(alpha)))

    def extra_calls(self, alpha: float) -> int:
        return int(self.dagger and alpha > 0)


__all__ = ["DEFAULT_STEPS", "TeacherCopilot"]
