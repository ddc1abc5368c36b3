"""Every knob of a play session, with where its default comes from (command-line flags override them)."""

from __future__ import annotations

from dataclasses import asdict, dataclass
from typing import Any, Sequence

import numpy as np


@dataclass(frozen=True)
class PlaySettings:
    """Assistance, pacing and input settings of `play` (and of the scripted human's sessions)."""

    # the lander's own rate: gymnasium's lunar_lander.FPS = 50, the physics step 1/FPS, metadata["render_fps"]
    fps: int = 50
    # None: the median of the task's alpha grid (the config's evaluate.alphas, conf/lander.yaml 0.2-0.5 -> 0.35;
    # else pilots.DEFAULT_ALPHAS["lander"] 0.2/0.3/0.4 -> 0.3): where CSA is best on the lander (README)
    initial_alpha: float | None = None
    # half the spacing of the task's alpha grid (0.1): every grid point is two key presses away
    alpha_step: float = 0.05
    copilot_on: bool = True
    # the outcome banner between episodes: long enough to read, short enough not to bore
    pause_s: float = 1.5
    episodes: int = 0  # 0: until the pilot quits
    first_episode: int = 0  # k of the first episode in the "play" seed stream (csa_lightning.seeds)
    # gamepad stick dead zone, XInput's documented XINPUT_GAMEPAD_LEFT_THUMB_DEADZONE (7849 / 32767)
    deadzone: float = 7849 / 32767

    def __post_init__(self) -> None:
        if self.fps < 1:
            raise ValueError(f"fps must be >= 1, got {self.fps}")
        if self.initial_alpha is not None and not 0.0 <= self.initial_alpha <= 1.0:
            raise ValueError(f"--alpha must be in [0, 1], got {self.initial_alpha}")
        if not 0.0 < self.alpha_step <= 1.0:
            raise ValueError(f"--alpha_step must be in (0, 1], got {self.alpha_step}")
        if self.pause_s < 0 or self.episodes < 0 or self.first_episode < 0:
            raise ValueError("--pause_s, --episodes and --first_episode must be >= 0")
        if not 0.0 <= self.deadzone < 1.0:
            raise ValueError(f"--deadzone must be in [0, 1), got {self.deadzone}")

    def alpha(self, task_alphas: Sequence[float]) -> float:
        """The starting alpha: the given one, else the median of the task's grid."""
        if self.initial_alpha is not None:
            return float(self.initial_alpha)
        return float(np.median(list(task_alphas))) if task_alphas else 0.3

    def to_dict(self) -> dict[str, Any]:
        return asdict(self)


@dataclass(frozen=True)
class ScriptedHumanSettings:
    """How the scripted stand-in for a person flies (csa_lightning.human.scripted_human)."""

    # ~0.2 s, the classic simple visual reaction time (Welford, "Reaction Times", 1980), at 50 FPS
    reaction_steps: int = 10
    # a key is pressed when the expert asks for more than this: rounding to the nearest of {-1, 0, 1},
    # and the lander's side-engine dead band (|action[1]| <= 0.5 fires nothing, gymnasium docs)
    key_threshold: float = 0.5

    def __post_init__(self) -> None:
        if self.reaction_steps < 0:
            raise ValueError(f"reaction_steps must be >= 0, got {self.reaction_steps}")
        if not 0.0 <= self.key_threshold < 1.0:
            raise ValueError(f"key_threshold must be in [0, 1), got {self.key_threshold}")

    def to_dict(self) -> dict[str, Any]:
        return asdict(self)


__all__ = ["PlaySettings", "ScriptedHumanSettings"]
