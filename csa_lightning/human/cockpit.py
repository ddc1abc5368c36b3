"""The core of a play session, free of pygame: the lander, the copilot at the live alpha, the recorder.

Both frontends drive it: `play` (a person, pygame window) and `scripted_human` (a script, no window).
Per step the copilot sees only ``obs["observation"]`` (as in training: the pad is the pilot's secret)
and the pilot's action; what it returns is executed while it is on and alpha > 0, else the pilot's
action is. Episode seeds come from the "play" stream of `csa_lightning.seeds`.

An adaptive copilot (`csa-adaptive`, `csa-dagger-adaptive`) reads the live alpha as its cap and picks
each step's own alpha (`AdaptiveCSACopilot.last_choice`); every row records the alpha that was
applied to it (`applied_alpha`) beside the setting (`alpha`). `session_copilot` builds the copilot
of a session from a student checkpoint, for both frontends.
"""

from __future__ import annotations

import os
import time
from dataclasses import dataclass
from typing import Any, Mapping

import numpy as np

from csa_lightning.copilots.base import Copilot
from csa_lightning.envs.lander import OUTCOME_KEYS, GoalLunarLander
from csa_lightning.human.session import ABORTED, SessionRecorder, StepRecord, checkpoint_record
from csa_lightning.seeds import describe, episode_seeds


@dataclass
class StepResult:
    pilot_action: np.ndarray
    copilot_action: np.ndarray
    action: np.ndarray
    reward: float
    done: bool
    outcome: str | None  # one of OUTCOME_KEYS once done
    copilot_ms: float
    applied_alpha: float = 0.0  # the alpha the copilot applied (the setting, or an adaptive copilot's choice); 0 unassisted


class Cockpit:
    """One pilot's session: `start_episode`, then `step(pilot_action, ...)` until `done`, repeat."""

    def __init__(self, env: GoalLunarLander, copilot: Copilot | None, alpha: float, alpha_step: float,
                 pipeline_seed: int, recorder: SessionRecorder, copilot_on: bool = True, first_episode: int = 0) -> None:
        self.env, self.copilot, self.recorder = env, copilot, recorder
        self.alpha, self.alpha_step = _clip_alpha(alpha), float(alpha_step)
        self.copilot_on = bool(copilot_on and copilot is not None)
        self.pipeline_seed, self.next_k = int(pipeline_seed), int(first_episode)
        self.seeds: list[int] = []
        self.obs: dict[str, np.ndarray] | None = None
        self.step_index = 0
        self.last_outcome: str | None = None
        self.last_result: StepResult | None = None
        self.latencies_ms: list[float] = []
        self._started = False

    # --- assistance -------------------------------------------------------------------------
    @property
    def sigma(self) -> float:
        """The noise level the copilot denoises from at the current alpha (0 without a copilot)."""
        fn = getattr(self.copilot, "sigma", None)
        return float(fn(self.alpha)) if callable(fn) else 0.0

    @property
    def adaptive(self) -> bool:
        """An adaptive copilot (it keeps the `last_choice` of its rule): the live alpha is its cap."""
        return hasattr(self.copilot, "last_choice")

    @property
    def assisting(self) -> bool:
        return self.copilot_on and self.alpha > 0.0

    def change_alpha(self, direction: int, t: float) -> None:
        self.set_alpha(self.alpha + direction * self.alpha_step, t, "raise" if direction > 0 else "lower")

    def set_alpha(self, alpha: float, t: float, reason: str = "set") -> None:
        alpha = _clip_alpha(alpha)
        if alpha != self.alpha:
            self.alpha = alpha
            self.recorder.control(self.alpha, self.copilot_on, t, reason)

    def toggle_copilot(self, t: float) -> None:
        if self.copilot is None:
            return  # nothing to switch on; the HUD says so
        self.copilot_on = not self.copilot_on
        self.recorder.control(self.alpha, self.copilot_on, t, "copilot on" if self.copilot_on else "copilot off")

    # --- episodes ---------------------------------------------------------------------------
    @property
    def in_episode(self) -> bool:
        return self.recorder.episode_open

    def start_episode(self, t: float) -> dict[str, np.ndarray]:
        seed = episode_seeds("play", self.pipeline_seed, 1, first=self.next_k)[0]
        self.next_k += 1
        self.seeds.append(seed)
        self.obs, info = self.env.reset(seed=seed)
        if self.copilot is not None:  # a copilot that remembers within an episode (the adaptive error memory) forgets
            self.copilot.reset(1)
        self.recorder.start_episode(seed, self.obs["goal"], info.get("pad_chunk"), t)
        if not self._started:  # the schedule's first entry: what the session started with
            self.recorder.control(self.alpha, self.copilot_on, t, "start")
            self._started = True
        self.step_index = 0
        return self.obs

    def abort(self, t: float) -> None:
        """End the open episode without an outcome (restart / quit)."""
        if self.in_episode:
            self.recorder.end_episode(ABORTED, t)
            self.last_outcome = ABORTED

    def step(self, pilot_action: np.ndarray, frame: int, frame_ms: float, t: float) -> StepResult:
        if not self.in_episode or self.obs is None:
            raise RuntimeError("step() outside an episode: call start_episode() first")
        pilot = np.clip(np.asarray(pilot_action, dtype=np.float32).reshape(-1), -1.0, 1.0)
        state = self.obs["observation"]
        copilot_action, ms, applied = pilot.copy(), 0.0, 0.0
        if self.assisting:
            t0 = time.perf_counter()
            copilot_action = np.asarray(self.copilot.act(state, pilot, self.alpha), dtype=np.float32).reshape(-1)
            ms = (time.perf_counter() - t0) * 1e3
            self.latencies_ms.append(ms)
            applied = self._applied_alpha()
        obs, reward, terminated, truncated, info = self.env.step(copilot_action)
        done = bool(terminated or truncated)
        outcome = next((k for k in OUTCOME_KEYS if info.get(k)), None) if done else None
        self.recorder.add(StepRecord(
            observation=state, goal=self.obs["goal"], pilot_action=pilot, copilot_action=copilot_action, action=copilot_action,
            next_observation=obs["observation"], alpha=self.alpha, applied_alpha=applied, sigma=self.sigma, copilot_on=self.copilot_on,
            copilot_ms=ms, frame_ms=frame_ms, time=t, frame=frame, episode=len(self.recorder.episodes) - 1,
            step=self.step_index, episode_seed=self.seeds[-1], reward=reward, done=done,
            **{k: bool(done and info.get(k)) for k in OUTCOME_KEYS}))
        self.obs, self.step_index = obs, self.step_index + 1
        if done:
            self.recorder.end_episode(outcome or "timeout", t)
            self.last_outcome = outcome or "timeout"
        self.last_result = StepResult(pilot, copilot_action, copilot_action, float(reward), done, outcome, ms, applied)
        return self.last_result

    def _applied_alpha(self) -> float:
        """The alpha of the call just made: an adaptive copilot's own choice (at most the setting), else the setting."""
        return float(self.copilot.last_choice.alpha[0]) if self.adaptive else self.alpha

    def metadata(self) -> dict[str, Any]:
        """What the session records about its episodes' seeds and its copilot's latency."""
        lat = np.asarray(self.latencies_ms[1:] or self.latencies_ms or [0.0])  # the first call may compile
        return {
            "episode_seeds": describe("play", self.pipeline_seed, self.seeds),
            "copilot_latency_ms": {"p50": float(np.percentile(lat, 50)), "p99": float(np.percentile(lat, 99)),
                                   "max": float(lat.max()), "calls": len(self.latencies_ms)},
        }


def starting_alpha(given: float | None, adaptive: bool, fixed_default: float) -> float:
    """The session's first alpha: the given one, else an adaptive copilot's own cap (`copilots.OWN_ALPHAS`:
    1.0, the rule alone, as in evaluation), else the frontend's default for a fixed-alpha copilot."""
    from csa_lightning.copilots import CSA_ADAPTIVE, OWN_ALPHAS

    if given is not None:
        return float(given)
    return float(max(OWN_ALPHAS[CSA_ADAPTIVE])) if adaptive else float(fixed_default)


def session_copilot(checkpoint: str | os.PathLike, dagger: bool = False, adaptive: bool = False,
                    adaptive_rule: Mapping[str, Any] | None = None) -> tuple[Copilot, dict[str, Any]]:
    """The copilot a session flies (CSA, CSA-dagger or their adaptive forms, `adaptive_rule`: overrides of
    `AdaptiveRule`'s constants) from a student checkpoint, and what the session records of it (file, sha256,
    name, schedule, an adaptive copilot's rule). ValueError / FileNotFoundError name the problem."""
    from csa_lightning.copilots.csa import CSACopilot

    if adaptive_rule and not adaptive:
        raise ValueError("an adaptive rule was given for a fixed-alpha copilot: add --adaptive, or drop --adaptive_rule")
    csa = CSACopilot.from_checkpoint(checkpoint, dagger=dagger)
    copilot: Copilot = csa
    record = {**checkpoint_record(checkpoint, csa.name, dagger), "sigma_min": csa.sigma_min, "sigma_max": csa.sigma_max, "rho": csa.rho}
    if adaptive:
        from csa_lightning.copilots.adaptive import AdaptiveCSACopilot
        from csa_lightning.copilots.adaptive_rule import AdaptiveRule, recorded_probe_error

        rule = AdaptiveRule.from_settings(adaptive_rule)
        copilot = AdaptiveCSACopilot(csa, rule, recorded_probe_error(checkpoint, rule.probe_alpha))
        record.update(name=copilot.name, adaptive_rule=copilot.rule.to_dict(), effective_gain=copilot.effective_gain)
    return copilot, record


def _clip_alpha(alpha: float) -> float:
    """alpha in [0, 1], rounded so that repeated steps of 0.05 land on 0.3, not 0.30000000000000004."""
    return float(min(1.0, max(0.0, round(float(alpha), 6))))


__all__ = ["Cockpit", "StepResult", "session_copilot", "starting_alpha"]
