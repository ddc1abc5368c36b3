"""Copilots behind one interface: `act(state, user_action, alpha)`.

The copilot names that configs, the CLI, result tables and log keys use are defined here, once:
`COPILOT_NAMES` is the canonical list and `canonical_copilot_name` maps the deprecated 0.1 names
(`COPILOT_ALIASES`, kept for one release) onto it. "-dagger" is the paper's CSA-dagger variant: the
intent condition comes from the forward model Phi(s, a_user); "-adaptive" picks alpha per step (the
`alpha` of `act` is then an upper bound).

The classes are imported lazily, so reading the names does not import torch / Lightning models.
"""

from __future__ import annotations

import warnings
from typing import Any

NONE = "none"
CSA = "csa"
CSA_DAGGER = "csa-dagger"
EDM_TEACHER = "edm-teacher"
EDM_TEACHER_DAGGER = "edm-teacher-dagger"
DDPM = "ddpm"
CSA_ADAPTIVE = "csa-adaptive"  # CSA with alpha chosen per step from the user action (copilots/adaptive.py)
CSA_DAGGER_ADAPTIVE = "csa-dagger-adaptive"

COPILOT_NAMES: tuple[str, ...] = (NONE, CSA, CSA_DAGGER, EDM_TEACHER, EDM_TEACHER_DAGGER, DDPM, CSA_ADAPTIVE, CSA_DAGGER_ADAPTIVE)
COPILOT_ALIASES: dict[str, str] = {"csa-joint": CSA_DAGGER, "edm-teacher-joint": EDM_TEACHER_DAGGER}  # 0.1 names
# Copilots that choose alpha themselves, where the alpha of `act` only caps theirs: an evaluation gives
# them this grid rather than the task's, so the cap is not swept per task and pilot (1.0: the rule alone;
# their constants are fixed once per method, copilots/adaptive_rule.py). `evaluate.copilot_alphas` overrides it.
OWN_ALPHAS: dict[str, tuple[float, ...]] = {CSA_ADAPTIVE: (1.0,), CSA_DAGGER_ADAPTIVE: (1.0,)}


def canonical_copilot_name(name: str) -> str:
    """The canonical name of a copilot; a deprecated alias warns (DeprecationWarning), anything else raises."""
    if name in COPILOT_NAMES:
        return name
    if name in COPILOT_ALIASES:
        new = COPILOT_ALIASES[name]
        warnings.warn(f"copilot name {name!r} is deprecated and will be removed in the next release: use {new!r}", DeprecationWarning, stacklevel=2)
        return new
    raise ValueError(f"unknown copilot {name!r}; known: {list(COPILOT_NAMES)} (deprecated aliases: {COPILOT_ALIASES})")


_CLASSES = {
    "AdaptiveCSACopilot": "csa_lightning.copilots.adaptive",
    "Copilot": "csa_lightning.copilots.base",
    "NoCopilot": "csa_lightning.copilots.base",
    "CSACopilot": "csa_lightning.copilots.csa",
    "DDPMCopilot": "csa_lightning.copilots.ddpm",
    "TeacherCopilot": "csa_lightning.copilots.teacher",
}


def __getattr__(name: str) -> Any:
    if name in _CLASSES:
        import importlib

        return getattr(importlib.import_module(_CLASSES[name]), name)
    raise AttributeError(f"module {__name__!r} has no attribute {name!r}")


__all__ = [
    "AdaptiveCSACopilot",
    "COPILOT_ALIASES",
    "COPILOT_NAMES",
    "OWN_ALPHAS",
    "CSACopilot",
    "Copilot",
    "DDPMCopilot",
    "NoCopilot",
    "TeacherCopilot",
    "canonical_copilot_name",
]
