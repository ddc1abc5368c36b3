"""Roll a pilot (+ copilot at one alpha) through a batch of seeded episodes: the one rollout loop
used by the training callback, `evaluate` and `calibrate`."""

from __future__ import annotations

import time
from dataclasses import asdict, dataclass
from typing import Sequence

import numpy as np

from csa_lightning.copilots.base import Copilot
from csa_lightning.envs.base import BatchedEnv
from csa_lightning.pilots import Pilot


@dataclass
class RolloutResult:
    """Per-episode outcomes of one batch (arrays of length num_episodes)."""

    seeds: list[int]
    success: np.ndarray
    crash: np.ndarray
    timeout: np.ndarray
    episode_return: np.ndarray
    episode_length: np.ndarray
    action_deviation: np.ndarray  # mean over steps of ||a_user - a_copilot||_2
    copilot_seconds: float  # wall time spent inside copilot.act
    copilot_calls: int
    cpu_seconds: float = 0.0  # this process's CPU time for the whole batch (what it costs on an idle core)
    wall_seconds: float = 0.0

    def summary(self) -> dict[str, float]:
        return {
            "success": float(self.success.mean()) * 100.0,
            "crash": float(self.crash.mean()) * 100.0,
            "timeout": float(self.timeout.mean()) * 100.0,
            "return": float(self.episode_return.mean()),
            "length": float(self.episode_length.mean()),
            "action_deviation": float(self.action_deviation.mean()),
        }

    def to_dict(self) -> dict:
        d = asdict(self)
        return {k: (v.tolist() if isinstance(v, np.ndarray) else v) for k, v in d.items()}


def rollout(env: BatchedEnv, pilot: Pilot, copilot: Copilot | None, alpha: float, seeds: Sequence[int], pilot_seed: int) -> RolloutResult:
    """Run len(seeds) episodes (== env.num_envs) to the end; one copilot call per step for all live episodes."""
    seeds = [int(s) for s in seeds]
    n = len(seeds)
    cpu0, wall0 = time.process_time(), time.perf_counter()
    obs = env.reset(seeds)
    pilot.reset(n, pilot_seed)
    if copilot is not None:
        copilot.reset(n)
    done = np.zeros(n, dtype=bool)
    returns = np.zeros(n)
    lengths = np.zeros(n, dtype=np.int64)
    deviation = np.zeros(n)
    copilot_seconds, calls = 0.0, 0
    info: dict[str, np.ndarray] = {}
    for _ in range(env.spec.max_episode_steps + 1):
        user = pilot.act(obs)
        action = user
        if copilot is not None and alpha > 0:
            live = ~done
            action = user.copy()
            t0 = time.perf_counter()
            action[live] = copilot.act(obs["observation"][live], user[live], alpha, rows=np.flatnonzero(live))
            copilot_seconds += time.perf_counter() - t0
            calls += 1
        if not np.isfinite(action).all():
            raise FloatingPointError("non-finite action produced during rollout")
        live = ~done
        deviation[live] += np.linalg.norm(user[live] - action[live], axis=-1)
        obs, reward, new_done, info = env.step(action)
        returns[live] += reward[live]
        lengths[live] += 1
        done = new_done.astype(bool)
        if done.all():
            break
    return RolloutResult(
        seeds=seeds,
        success=info["success"].astype(bool).copy(),
        crash=info["crash"].astype(bool).copy(),
        timeout=(info["timeout"].astype(bool) | ~done).copy(),
        episode_return=returns,
        episode_length=lengths,
        action_deviation=deviation / np.maximum(lengths, 1),
        copilot_seconds=copilot_seconds,
        copilot_calls=calls,
        cpu_seconds=time.process_time() - cpu0,
        wall_seconds=time.perf_counter() - wall0,
    )
