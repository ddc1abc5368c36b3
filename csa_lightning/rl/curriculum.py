"""A success-tolerance curriculum for PPO (the charger: plug-in distance 18 mm -> 5 mm).

`CurriculumSchedule` shrinks a success tolerance either on a fixed schedule of env steps
("linear" / "exponential") or whenever the recent training success rate reaches a threshold
("success"). `Curriculum` drives one during training: it feeds it the success of the episodes
that ended, hands every new tolerance to ``setter(env, tolerance)`` (how a tolerance reaches the
simulator is task specific; default: the training env's `set_success_tolerance`), and is
checkpointed with the run. Evaluations always use the task's strict test.
"""

from __future__ import annotations

from collections import deque
from dataclasses import asdict, dataclass
from typing import Any, Callable

from tensordict import TensorDictBase
from torchrl.envs import EnvBase

from csa_lightning.rl.loop import Run, episode_ends

CURRICULUM_MODES = ("linear", "exponential", "success")


@dataclass
class CurriculumSchedule:
    """A tolerance that shrinks from `start` to `end` (never below `end`).

    Modes:
        * ``"linear"``: hold `start` for `warmup_steps` env steps, then interpolate linearly to
          `end` over `duration_steps`.
        * ``"exponential"``: same timing, geometric interpolation (constant ratio per step).
        * ``"success"``: multiply by `shrink_factor` (clipped at `end`) each time the success rate
          passed to `update` is >= `success_threshold`, at most once per `patience_steps` env
          steps, and not before `warmup_steps`.

    `update(step, success_rate)` returns the tolerance in force after env step `step`;
    `value` is the current tolerance. `state_dict()` / `load_state_dict()` resume it.
    """

    start: float = 0.018  # paper sec. 4.2 (after IndustReal): the charger's check starts at 1.8 cm
    end: float = 0.005  # ... and ends at ManiSkill PlugCharger-v1's own 5 mm success test
    mode: str = "success"  # paper sec. 4.2: shrink as the policy succeeds
    warmup_steps: int = 0
    duration_steps: int = 1_000_000  # time-based modes only
    success_threshold: float = 0.8  # conf/charger.yaml: shrink at 80 % training success
    shrink_factor: float = 0.8  # 18 mm -> 5 mm in 6 shrinks
    patience_steps: int = 0

    def __post_init__(self) -> None:
        if self.mode not in CURRICULUM_MODES:
            raise ValueError(f"curriculum mode must be one of {CURRICULUM_MODES}, got {self.mode!r}")
        if not (self.start > 0 and self.end > 0):
            raise ValueError(f"curriculum start and end must be > 0, got {self.start}, {self.end}")
        if self.end > self.start:
            raise ValueError(f"curriculum end ({self.end}) must be <= start ({self.start}): it shrinks")
        if not 0.0 < self.shrink_factor < 1.0:
            raise ValueError(f"shrink_factor must be in (0, 1), got {self.shrink_factor}")
        if self.duration_steps < 1:
            raise ValueError(f"duration_steps must be >= 1, got {self.duration_steps}")
        self.value = float(self.start)
        self.num_shrinks = 0
        self.last_shrink_step: int | None = None

    @property
    def done(self) -> bool:
        return self.value <= self.end

    def value_at(self, step: int) -> float:
        """Tolerance of the time-based modes at env step `step`."""
        frac = min(max((step - self.warmup_steps) / self.duration_steps, 0.0), 1.0)
        if frac >= 1.0:
            return float(self.end)
        if self.mode == "linear":
            return self.start + (self.end - self.start) * frac
        if self.mode == "exponential":
            return self.start * (self.end / self.start) ** frac
        raise ValueError("value_at() is only defined for the time-based modes")

    def update(self, step: int, success_rate: float | None = None) -> float:
        if self.mode in ("linear", "exponential"):
            self.value = float(self.value_at(step))
            return self.value
        if (
            success_rate is not None
            and not self.done
            and step >= self.warmup_steps
            and success_rate >= self.success_threshold
            and (self.last_shrink_step is None or step - self.last_shrink_step >= self.patience_steps)
        ):
            self.value = float(max(self.end, self.value * self.shrink_factor))
            self.num_shrinks += 1
            self.last_shrink_step = int(step)
        return self.value

    def state_dict(self) -> dict[str, Any]:
        return {"config": asdict(self), "value": self.value, "num_shrinks": self.num_shrinks,
                "last_shrink_step": self.last_shrink_step}

    def load_state_dict(self, state: dict[str, Any]) -> None:
        self.value = float(state["value"])
        self.num_shrinks = int(state["num_shrinks"])
        self.last_shrink_step = None if state["last_shrink_step"] is None else int(state["last_shrink_step"])


class Curriculum:
    """A `CurriculumSchedule` at work on a training env (see the module docstring)."""

    def __init__(
        self,
        schedule: CurriculumSchedule,
        train_env: EnvBase,
        setter: Callable[[EnvBase, float], None] | None = None,
        window: int = 100,
    ) -> None:
        self.schedule, self.env = schedule, train_env
        self.setter = setter or success_tolerance_setter(train_env)
        self.recent: deque[float] = deque(maxlen=int(window))

    @property
    def value(self) -> float:
        return self.schedule.value

    def apply(self) -> None:
        """Hand the tolerance in force to the env (at the start of a run or after a resume)."""
        self.setter(self.env, self.schedule.value)

    def observe(self, env_steps: int, successes: list[float]) -> float | None:
        """Feed the ended episodes' success; returns the new tolerance when it changed."""
        self.recent.extend(successes)
        full = len(self.recent) >= (self.recent.maxlen or 0)
        old = self.schedule.value
        new = self.schedule.update(env_steps, sum(self.recent) / len(self.recent) if full else None)
        if new == old:
            return None
        self.setter(self.env, new)
        self.recent.clear()  # judge the new tolerance on its own episodes
        return new

    def attach(self, run: Run) -> Callable[[TensorDictBase], None]:
        """Checkpoint with `run` (restoring a resumed schedule), apply the tolerance in force, and
        return the run's after-batch hook that feeds the schedule and logs ``curriculum/tolerance``."""
        run.track(curriculum=self)
        self.apply()
        run.note(tolerance=self.value)

        def after_batch(batch: TensorDictBase) -> None:
            old = self.value
            if self.observe(run.env_steps, episode_ends(batch)[1]) is not None:
                run.print(f"curriculum tolerance {old:.5g} -> {self.value:.5g} at env step {run.env_steps}")
            run.note(tolerance=self.value)
            run.writer.add_scalar("curriculum/tolerance", self.value, run.env_steps)

        return after_batch

    def state_dict(self) -> dict[str, Any]:
        return self.schedule.state_dict()

    def load_state_dict(self, state: dict[str, Any]) -> None:
        self.schedule.load_state_dict(state)


def success_tolerance_setter(train_env: EnvBase) -> Callable[[EnvBase, float], None]:
    """The default setter: `set_success_tolerance` of the BatchedEnv under a `make_torchrl_env` env."""
    from csa_lightning.rl.envs import find_batched_env

    batched = find_batched_env(train_env)
    if batched is None or not hasattr(batched, "set_success_tolerance"):
        raise ValueError(
            "a curriculum needs a success tolerance to shrink, and this training env has no "
            "set_success_tolerance(): pass curriculum_setter=f(train_env, tolerance), or drop the curriculum"
        )
    return lambda _env, tolerance: batched.set_success_tolerance(tolerance)


__all__ = ["CURRICULUM_MODES", "Curriculum", "CurriculumSchedule", "success_tolerance_setter"]
