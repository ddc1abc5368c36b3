"""Copilots of an evaluation, built by name from the plan's checkpoints (in any process)."""

from __future__ import annotations

from typing import Mapping

from csa_lightning.copilots.base import Copilot, NoCopilot
from csa_lightning.envs import EnvSpec

KNOWN_COPILOTS = ("none", "csa", "csa-joint", "edm-teacher", "edm-teacher-joint", "ddpm")


def check_names(names: list[str] | tuple[str, ...]) -> None:
    unknown = [n for n in names if n not in KNOWN_COPILOTS]
    if unknown:
        raise SystemExit(f"unknown copilot(s) {unknown}; known: {list(KNOWN_COPILOTS)}")


def build_copilots(names: tuple[str, ...], checkpoints: Mapping[str, str], spec: EnvSpec, device: str = "cpu",
                   teacher_steps: int = 18, seed: int = 0) -> dict[str, Copilot]:
    """name -> Copilot; a copilot whose checkpoint is missing or of other dims is a clear error."""
    check_names(names)

    def ckpt(stage: str) -> str:
        if stage not in checkpoints:
            raise SystemExit(f"no {stage} checkpoint for the evaluation: pass --{stage} <path> or add a {stage} stage")
        return str(checkpoints[stage])

    copilots: dict[str, Copilot] = {}
    for name in names:
        if name == "none":
            copilots[name] = NoCopilot(spec.state_dim, spec.action_dim)
        elif name in ("csa", "csa-joint"):
            from csa_lightning.copilots.csa import CSACopilot

            copilots[name] = CSACopilot.from_checkpoint(ckpt("student"), joint=name == "csa-joint", device=device)
        elif name.startswith("edm-teacher"):
            from csa_lightning.copilots.teacher import TeacherCopilot

            joint = name.endswith("joint")
            copilots[name] = TeacherCopilot.from_checkpoint(ckpt("teacher"), ckpt("forward") if joint else None, joint=joint, steps=teacher_steps, device=device)
        elif name == "ddpm":
            from csa_lightning.copilots.ddpm import DDPMCopilot

            copilots[name] = DDPMCopilot.from_checkpoint(ckpt("ddpm"), device=device, seed=seed)
    check_dims(copilots, spec)
    return copilots


def check_dims(copilots: Mapping[str, Copilot], spec: EnvSpec) -> None:
    for name, copilot in copilots.items():
        if not isinstance(copilot, Copilot):
            raise TypeError(f"copilot {name!r} is a {type(copilot).__name__}, not a Copilot")
        if (copilot.state_dim, copilot.action_dim) != (spec.state_dim, spec.action_dim):
            raise ValueError(
                f"copilot {name!r} was trained for state_dim={copilot.state_dim}, action_dim={copilot.action_dim} "
                f"but env {spec.name!r} has {spec.state_dim}, {spec.action_dim}"
            )
