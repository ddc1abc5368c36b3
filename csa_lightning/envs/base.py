"""The env-runner interface every task implements (lander, ManiSkill).

Rollouts, collection and evaluation talk to tasks only through `BatchedEnv`, so a new task is
one class plus one registry entry. A batch of episodes advances together so that the copilot is
called once per step for the whole batch (the latency that matters on a robot is per call).
"""

from __future__ import annotations

from dataclasses import asdict, dataclass
from typing import Any, Protocol, Sequence, runtime_checkable

import numpy as np


@dataclass(frozen=True)
class EnvSpec:
    """Static facts about a task, recorded in datasets and checkpoints to catch mismatches."""

    name: str
    state_dim: int  # what the copilot sees (goal excluded)
    goal_dim: int  # what only the pilot / expert sees on top of the state
    action_dim: int
    action_low: tuple[float, ...]
    action_high: tuple[float, ...]
    max_episode_steps: int

    def to_dict(self) -> dict[str, Any]:
        return asdict(self)


@runtime_checkable
class BatchedEnv(Protocol):
    """A fixed batch of independent episodes, each reset from its own seed.

    * `reset(seeds)` starts `len(seeds)` episodes (== num_envs; `reset(seeds, indices)` restarts
      only those envs, one seed each, validated by `reset_targets`) and returns the observation dict
      ``{"observation": float32[B, state_dim], "goal": float32[B, goal_dim]}``.
    * `step(actions)` takes float32[B, action_dim]. Envs whose episode already ended ignore their
      action and keep returning their final observation with done=True.
      Returns ``(obs, reward[B], done[B], info)`` where info holds bool arrays
      ``success``, ``crash``, ``timeout`` (the episode outcome, sticky once done).
    """

    spec: EnvSpec
    num_envs: int

    def reset(self, seeds: Sequence[int], indices: Sequence[int] | None = None) -> dict[str, np.ndarray]: ...

    def step(
        self, actions: np.ndarray
    ) -> tuple[dict[str, np.ndarray], np.ndarray, np.ndarray, dict[str, np.ndarray]]: ...

    def close(self) -> None: ...


def reset_targets(seeds: Sequence[int], indices: Sequence[int] | None, num_envs: int) -> tuple[list[int], list[int]]:
    """Validate a `reset(seeds, indices)` call: (seeds, env indices), one seed per index.

    Without `indices` every env is reset and one seed per env is required; with them, each index
    must be in range and appear once.
    """
    seeds = [int(s) for s in np.asarray(seeds).reshape(-1)]
    if indices is None:
        if len(seeds) != num_envs:
            raise ValueError(
                f"reset() without indices needs one seed per env: got {len(seeds)} seeds for num_envs={num_envs}"
            )
        return seeds, list(range(num_envs))
    idx = [int(i) for i in np.asarray(indices).reshape(-1)]
    if len(idx) != len(seeds):
        raise ValueError(f"got {len(seeds)} seeds for {len(idx)} indices")
    bad = [i for i in idx if not 0 <= i < num_envs]
    if bad:
        raise ValueError(f"indices {bad} out of range for num_envs={num_envs}")
    if len(set(idx)) != len(idx):
        raise ValueError(f"duplicate indices in {idx}")
    return seeds, idx
