"""The env-runner interface every task implements (lander, ManiSkill) and its shared bookkeeping.

Rollouts, collection and evaluation talk to tasks only through `BatchedEnv`, so a new task is
one class plus one registry entry. A batch of episodes advances together so that the copilot is
called once per step for the whole batch (the latency that matters on a robot is per call).

`BatchedEnvBase` implements the protocol's bookkeeping once (reset validation, action
validation, the step guard for ended episodes, sticky outcomes, observation / info packing); a
task subclasses it and writes only how its envs start (`_reset_envs`) and advance (`_step_envs`).
"""

from __future__ import annotations

from dataclasses import asdict, dataclass
from typing import Any, Mapping, Protocol, Sequence, runtime_checkable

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


class BatchedEnvBase:
    """The `BatchedEnv` bookkeeping; a task implements `_reset_envs` and `_step_envs`.

    State per env: the observation buffers (``"observation"``, ``"goal"`` and any `extra_obs`,
    float32[B, dim]), whether it was ever reset, whether its episode ended, its episode length
    so far and its outcome flags (`outcome_keys`, bool[B]). `reset()` validates the call with
    `reset_targets`, lets the task start those envs and clears their bookkeeping. `step()` converts
    and validates the actions (float32[B, action_dim]; torch tensors are accepted), refuses envs
    that were never reset, and passes only the live envs to the task; ended envs keep their final
    observation, get reward 0 and stay done. The task reports each live env's reward and its
    terminal outcomes (every key of `outcome_keys` but ``"timeout"``); they are made exclusive in
    `outcome_keys` order (the first that holds wins), ``"timeout"`` is set after
    ``spec.max_episode_steps`` steps without any of them, and an env whose episode ended keeps its
    outcome (sticky) until it is reset. ``info`` holds a copy of every outcome array and the int
    array ``elapsed_steps``.
    """

    outcome_keys: tuple[str, ...] = ("success", "crash", "timeout")

    def __init__(self, num_envs: int, spec: EnvSpec, extra_obs: Mapping[str, int] | None = None):
        if num_envs < 1:
            raise ValueError(f"num_envs must be >= 1, got {num_envs}")
        if "timeout" not in self.outcome_keys:
            raise TypeError(f"{type(self).__name__}.outcome_keys must include 'timeout', got {self.outcome_keys}")
        self._terminal_keys = tuple(k for k in self.outcome_keys if k != "timeout")
        self.num_envs = n = int(num_envs)
        self.spec = spec
        dims = {"observation": spec.state_dim, "goal": spec.goal_dim, **dict(extra_obs or {})}
        self._obs_buffers = {k: np.zeros((n, d), dtype=np.float32) for k, d in dims.items()}
        self._started = np.zeros(n, dtype=bool)
        self._done = np.ones(n, dtype=bool)
        self._elapsed = np.zeros(n, dtype=np.int64)
        self._outcome = {k: np.zeros(n, dtype=bool) for k in self.outcome_keys}

    # ------------------------------------------------------------------ what a task writes
    def _reset_envs(self, env_ids: list[int], seeds: list[int]) -> None:
        """Start env ``env_ids[j]`` from seed ``seeds[j]`` and write its observation buffers."""
        raise NotImplementedError

    def _step_envs(self, actions: np.ndarray, active: np.ndarray) -> tuple[np.ndarray, dict[str, np.ndarray]]:
        """Advance the live envs `active` (int indices; `actions` holds every env's row) and write
        their observation buffers. Returns float32 rewards and bool terminal-outcome flags, one
        entry per live env, for every key of `outcome_keys` except ``"timeout"``."""
        raise NotImplementedError

    # ------------------------------------------------------------------ shared bookkeeping
    def _set_obs(self, index: Any, **arrays: Any) -> None:
        """Write observation buffer rows, e.g. ``self._set_obs(i, observation=..., goal=...)``."""
        for key, value in arrays.items():
            self._obs_buffers[key][index] = value

    def _obs(self) -> dict[str, np.ndarray]:
        return {k: v.copy() for k, v in self._obs_buffers.items()}

    def _info(self) -> dict[str, np.ndarray]:
        info = {k: v.copy() for k, v in self._outcome.items()}
        info["elapsed_steps"] = self._elapsed.copy()
        return info

    @property
    def done(self) -> np.ndarray:
        return self._done.copy()

    def reset(self, seeds: Sequence[int], indices: Sequence[int] | None = None) -> dict[str, np.ndarray]:
        seeds, idx = reset_targets(seeds, indices, self.num_envs)
        if not idx:
            return self._obs()
        self._reset_envs(idx, seeds)
        self._started[idx] = True
        self._done[idx] = False
        self._elapsed[idx] = 0
        for flags in self._outcome.values():
            flags[idx] = False
        return self._obs()

    def _validated_actions(self, actions: Any) -> np.ndarray:
        if hasattr(actions, "detach"):  # a torch tensor
            actions = actions.detach().cpu().numpy()
        actions = np.asarray(actions, dtype=np.float32)
        expected = (self.num_envs, self.spec.action_dim)
        if actions.shape != expected:
            raise ValueError(f"actions must have shape {expected}, got {actions.shape}")
        if not self._started.all():
            missing = np.flatnonzero(~self._started).tolist()
            raise RuntimeError(f"envs {missing} were never reset; call reset() first")
        return actions

    def step(self, actions: Any) -> tuple[dict[str, np.ndarray], np.ndarray, np.ndarray, dict[str, np.ndarray]]:
        actions = self._validated_actions(actions)
        reward = np.zeros(self.num_envs, dtype=np.float32)
        active = np.flatnonzero(~self._done)
        if active.size:
            reward[active], terminal = self._step_envs(actions, active)
            self._elapsed[active] += 1
            ended = np.zeros(active.size, dtype=bool)
            for key in self._terminal_keys:
                flag = np.asarray(terminal[key], dtype=bool) & ~ended
                self._outcome[key][active] = flag
                ended |= flag
            timeout = (self._elapsed[active] >= self.spec.max_episode_steps) & ~ended
            self._outcome["timeout"][active] = timeout
            self._done[active] = ended | timeout
        return self._obs(), reward, self._done.copy(), self._info()

    def close(self) -> None:
        pass
