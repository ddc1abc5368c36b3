"""Copilots of an evaluation, built by name from the plan's checkpoints (in any process)."""

from __future__ import annotations

from typing import Any, Mapping

from csa_lightning.copilots import CSA, CSA_ADAPTIVE, CSA_DAGGER, CSA_DAGGER_ADAPTIVE, DDPM, EDM_TEACHER, EDM_TEACHER_DAGGER, NONE, canonical_copilot_name
from csa_lightning.copilots.base import Copilot, NoCopilot
from csa_lightning.envs import EnvSpec


def canonical_names(names: list[str] | tuple[str, ...]) -> tuple[str, ...]:
    """The canonical names (deprecated aliases such as csa-joint map to csa-dagger); unknown is an error."""
    try:
        return tuple(canonical_copilot_name(n) for n in names)
    except ValueError as err:
        raise SystemExit(str(err)) from None


# the checkpoints (pipeline stages) each copilot is built from: `build_copilots` can read no other,
# and the unit store keys a copilot's kept results on exactly these files
CHECKPOINTS_READ: dict[str, tuple[str, ...]] = {
    NONE: (), CSA: ("student",), CSA_DAGGER: ("student",), CSA_ADAPTIVE: ("student",), CSA_DAGGER_ADAPTIVE: ("student",),
    EDM_TEACHER: ("teacher",), EDM_TEACHER_DAGGER: ("teacher", "forward"), DDPM: ("ddpm",),
}


def build_copilots(names: tuple[str, ...], checkpoints: Mapping[str, str], spec: EnvSpec, device: str = "cpu",
                   teacher_steps: int = 18, seed: int = 0, adaptive_rule: Mapping[str, Any] | None = None) -> dict[str, Copilot]:
    """name -> Copilot; a copilot whose checkpoint is missing or of other dims is a clear error.
    `adaptive_rule`: overrides of the adaptive copilots' constants (`AdaptiveRule.from_settings`; none: the method's)."""
    copilots: dict[str, Copilot] = {}
    for name in canonical_names(names):
        paths = [_checkpoint(checkpoints, stage) for stage in CHECKPOINTS_READ[name]]
        if name == NONE:
            copilots[name] = NoCopilot(spec.state_dim, spec.action_dim)
        elif name in (CSA, CSA_DAGGER):
            from csa_lightning.copilots.csa import CSACopilot

            copilots[name] = CSACopilot.from_checkpoint(paths[0], dagger=name == CSA_DAGGER, device=device)
        elif name in (CSA_ADAPTIVE, CSA_DAGGER_ADAPTIVE):  # alpha per step; the swept alpha is its upper bound
            from csa_lightning.copilots.adaptive import AdaptiveCSACopilot
            from csa_lightning.copilots.adaptive_rule import AdaptiveRule

            copilots[name] = AdaptiveCSACopilot.from_checkpoint(paths[0], dagger=name == CSA_DAGGER_ADAPTIVE, device=device,
                                                                rule=AdaptiveRule.from_settings(adaptive_rule))
        elif name in (EDM_TEACHER, EDM_TEACHER_DAGGER):
            from csa_lightning.copilots.teacher import TeacherCopilot

            forward = paths[1] if name == EDM_TEACHER_DAGGER else None
            copilots[name] = TeacherCopilot.from_checkpoint(paths[0], forward, dagger=forward is not None, steps=teacher_steps, device=device)
        elif name == DDPM:
            from csa_lightning.copilots.ddpm import DDPMCopilot

            copilots[name] = DDPMCopilot.from_checkpoint(paths[0], device=device, seed=seed)
    check_dims(copilots, spec)
    return copilots


def _checkpoint(checkpoints: Mapping[str, str], stage: str) -> str:
    if stage not in checkpoints:
        raise SystemExit(f"no {stage} checkpoint for the evaluation: pass --{stage} <path> or add a {stage} stage")
    return str(checkpoints[stage])


def check_dims(copilots: Mapping[str, Copilot], spec: EnvSpec) -> None:
    for name, copilot in copilots.items():
        if not isinstance(copilot, Copilot):
            raise TypeError(f"copilot {name!r} is a {type(copilot).__name__}, not a Copilot")
        if (copilot.state_dim, copilot.action_dim) != (spec.state_dim, spec.action_dim):
            raise ValueError(
                f"copilot {name!r} was trained for state_dim={copilot.state_dim}, action_dim={copilot.action_dim} "
                f"but env {spec.name!r} has {spec.state_dim}, {spec.action_dim}"
            )
