"""Any continuous-action gymnasium env as a task: a `BatchedEnv` over N copies of it.

This is how a user's own task enters the chain without editing the package: a pipeline config
names its env factory (``data.env: my_pkg.envs:make_env``, see `csa_lightning.envs.reference`) or
a script calls `csa_lightning.tasks.register`; either way the factory is wrapped by `GymBatchedEnv`.

The contract (each breach is an error that names it):

* ``make_env(**env_kwargs)`` returns a `gymnasium.Env` (a class or a function; `gym.make` works).
* ``action_space`` is a 1-D `spaces.Box` with finite bounds: CSA denoises continuous actions, the
  copilot clips its output to these bounds and the noisy pilot draws uniform actions inside them.
* ``observation_space`` is a 1-D `spaces.Box` (no goal: ``goal_dim`` 0) or a `spaces.Dict` with
  ``"observation"`` (1-D Box: what the copilot sees) and optionally ``"goal"`` (1-D Box: what only
  the expert and the surrogate pilots see, as the pad on the lander). No other keys: flatten them
  into one of the two (`gymnasium.wrappers.FlattenObservation` for a Box).
* ``reset(seed=s)`` starts the episode that seed fixes (datasets and evaluations are replayable).
* ``step(a)`` returns ``(obs, reward, terminated, truncated, info)`` and ``info`` holds bool
  ``"success"`` and ``"crash"`` on every step. The episode ends at the first step where either is
  true, or when the env terminates or truncates it.
* The episode limit is ``max_episode_steps`` (registration argument), else
  ``env.spec.max_episode_steps`` (`gym.make` / `gym.register`), else an attribute
  ``max_episode_steps`` of the unwrapped env.

Outcomes (`BatchedEnvBase`, exclusive in this order): ``success``, ``crash``, ``ended`` (the env
terminated, or truncated before the limit, without success or crash) and ``timeout`` (the limit).
"""

from __future__ import annotations

import json
from typing import Any, Callable, Mapping

import gymnasium as gym
import numpy as np
from gymnasium import spaces

from csa_lightning.envs.base import BatchedEnvBase, EnvSpec

OUTCOME_KEYS = ("success", "crash", "ended", "timeout")
INFO_KEYS = ("success", "crash")  # what every step's info must hold
OBS_KEYS = ("observation", "goal")
CONTRACT = "the gymnasium task contract (csa_lightning/envs/gym_task.py)"

EnvFactory = Callable[..., gym.Env]


# ------------------------------------------------------------------------------ the spaces
def _box_dim(space: Any, where: str) -> int:
    if not isinstance(space, spaces.Box) or len(space.shape) != 1:
        raise TypeError(
            f"{where} must be a 1-D gymnasium.spaces.Box, got {space!r}; flatten it "
            f"(gymnasium.wrappers.FlattenObservation) to meet {CONTRACT}"
        )
    return int(space.shape[0])


def observation_dims(space: Any, where: str) -> tuple[int, int]:
    """(state_dim, goal_dim) of an observation space: a Box, or a Dict of observation [+ goal]."""
    if not isinstance(space, spaces.Dict):
        return _box_dim(space, f"{where}: observation_space"), 0
    keys = set(space.spaces)
    extra = sorted(keys - set(OBS_KEYS))
    if "observation" not in keys or extra:
        raise TypeError(
            f"{where}: a Dict observation_space holds 'observation' and optionally 'goal', got keys {sorted(keys)}; "
            f"move {extra or 'the state'} into 'observation' (the copilot sees it) or 'goal' (only the expert and "
            f"pilots see it) to meet {CONTRACT}"
        )
    state_dim = _box_dim(space["observation"], f"{where}: observation_space['observation']")
    goal_dim = _box_dim(space["goal"], f"{where}: observation_space['goal']") if "goal" in keys else 0
    return state_dim, goal_dim


def action_bounds(space: Any, where: str) -> tuple[tuple[float, ...], tuple[float, ...]]:
    """(low, high) of a 1-D Box action space with finite bounds."""
    if not isinstance(space, spaces.Box) or len(space.shape) != 1:
        raise TypeError(
            f"{where}: action_space must be a 1-D gymnasium.spaces.Box (CSA denoises continuous actions), got {space!r}; "
            f"a discrete task does not fit {CONTRACT}"
        )
    low, high = np.asarray(space.low, dtype=np.float64), np.asarray(space.high, dtype=np.float64)
    if not (np.isfinite(low).all() and np.isfinite(high).all()):
        raise ValueError(
            f"{where}: action_space {space!r} has infinite bounds; give it the actuator limits (the copilot clips to "
            "them and the noisy pilot samples inside them)"
        )
    return tuple(low.tolist()), tuple(high.tolist())


def episode_limit(env: gym.Env, given: int | None, where: str) -> int:
    """The episode limit: `given`, else the gymnasium registration's, else the env's attribute."""
    limit = given
    if limit is None and env.spec is not None:
        limit = env.spec.max_episode_steps
    if limit is None:
        limit = getattr(env.unwrapped, "max_episode_steps", None)
    if limit is None:
        raise ValueError(
            f"{where}: no episode limit; pass max_episode_steps when registering, register the env with "
            "gym.register(..., max_episode_steps=N), or give it an attribute max_episode_steps"
        )
    if isinstance(limit, bool) or int(limit) != limit or int(limit) < 1:
        raise ValueError(f"{where}: max_episode_steps must be a positive integer, got {limit!r}")
    return int(limit)


def spec_of(env: gym.Env, name: str, max_episode_steps: int | None = None) -> EnvSpec:
    """The `EnvSpec` of a built env (its spaces checked against the contract)."""
    where = f"env {name!r}"
    state_dim, goal_dim = observation_dims(env.observation_space, where)
    low, high = action_bounds(env.action_space, where)
    return EnvSpec(
        name=name,
        state_dim=state_dim,
        goal_dim=goal_dim,
        action_dim=len(low),
        action_low=low,
        action_high=high,
        max_episode_steps=episode_limit(env, max_episode_steps, where),
    )


def build_env(make_env: EnvFactory, name: str, env_kwargs: Mapping[str, Any]) -> gym.Env:
    env = make_env(**env_kwargs)
    if not isinstance(env, gym.Env):
        raise TypeError(f"env {name!r}: its factory returned {type(env).__name__}, expected a gymnasium.Env ({CONTRACT})")
    return env


# ------------------------------------------------------------------------------ the runner
class GymBatchedEnv(BatchedEnvBase):
    """`BatchedEnv` over `num_envs` envs from ``make_env(**env_kwargs)``, stepped in a loop;
    `max_episode_steps` overrides the env's own limit (`episode_limit`).

    Each env's observation is split into ``observation`` (the copilot's state) and ``goal``
    (float32[B, 0] without a goal space); its step info is checked for ``success`` / ``crash``.
    """

    outcome_keys = OUTCOME_KEYS

    def __init__(
        self,
        num_envs: int,
        make_env: EnvFactory,
        name: str = "gym",
        max_episode_steps: int | None = None,
        env_kwargs: Mapping[str, Any] | None = None,  # a dict, not **kwargs: the env's own may be called anything
    ) -> None:
        self.name = name
        env_kwargs = dict(env_kwargs or {})
        first = build_env(make_env, name, env_kwargs)
        super().__init__(num_envs, spec_of(first, name, max_episode_steps))
        self.envs = [first] + [build_env(make_env, name, env_kwargs) for _ in range(self.num_envs - 1)]
        self._dict_obs = isinstance(first.observation_space, spaces.Dict)

    def _write_obs(self, index: int, obs: Any) -> None:
        """Split one env's observation into the buffers, checking it matches the declared space."""
        where = f"env {self.name!r}"
        if self._dict_obs != isinstance(obs, Mapping):
            raise TypeError(
                f"{where} returned a {type(obs).__name__} observation but its observation_space is "
                f"{type(self.envs[index].observation_space).__name__}: make them agree ({CONTRACT})"
            )
        parts = dict(obs) if self._dict_obs else {"observation": obs}
        if "goal" in parts and self.spec.goal_dim == 0:
            raise TypeError(f"{where} returned a 'goal' key but its observation_space has no 'goal' space: declare it ({CONTRACT})")
        dims = {"observation": self.spec.state_dim, "goal": self.spec.goal_dim}
        for key in OBS_KEYS:
            if dims[key] == 0:
                continue
            if key not in parts:
                raise KeyError(f"{where} returned an observation without {key!r} (keys: {sorted(parts)}) ({CONTRACT})")
            value = np.asarray(parts[key], dtype=np.float32)
            if value.shape != (dims[key],):
                raise ValueError(f"{where}: observation[{key!r}] has shape {value.shape}, its space says ({dims[key]},)")
            self._set_obs(index, **{key: value})

    def _reset_envs(self, env_ids: list[int], seeds: list[int]) -> None:
        for i, seed in zip(env_ids, seeds):
            obs, _ = self.envs[i].reset(seed=int(seed))
            self._write_obs(i, obs)

    def _step_envs(self, actions: np.ndarray, active: np.ndarray) -> tuple[np.ndarray, dict[str, np.ndarray]]:
        reward = np.zeros(active.size, dtype=np.float32)
        terminal = {k: np.zeros(active.size, dtype=bool) for k in self._terminal_keys}
        for j, i in enumerate(active):
            env = self.envs[i]
            obs, reward[j], terminated, truncated, info = env.step(actions[i].astype(env.action_space.dtype))
            self._write_obs(i, obs)
            success, crash = self._outcome_of(info)
            early = truncated and self._elapsed[i] + 1 < self.spec.max_episode_steps
            terminal["success"][j], terminal["crash"][j] = success, crash
            terminal["ended"][j] = bool(terminated or early) and not (success or crash)
        return reward, terminal

    def _outcome_of(self, info: Mapping[str, Any]) -> tuple[bool, bool]:
        missing = [k for k in INFO_KEYS if k not in info]
        if missing:
            raise KeyError(
                f"env {self.name!r}: step() info has no {missing} (its keys: {sorted(info)}); {CONTRACT} needs bool "
                "info['success'] and info['crash'] on every step"
            )
        return bool(info["success"]), bool(info["crash"])

    def render(self, index: int = 0) -> Any:
        return self.envs[index].render()

    def close(self) -> None:
        for env in self.envs:
            env.close()


def registration(name: str, make_env: EnvFactory, max_episode_steps: int | None = None) -> tuple[Callable[..., GymBatchedEnv], Callable[..., EnvSpec]]:
    """The (factory, spec) pair `csa_lightning.envs.register_env` takes for a gymnasium env factory.

    The spec builds one env to read its spaces (cached per env kwargs: stages ask for it often)."""
    cache: dict[str, EnvSpec] = {}

    def factory(num_envs: int, **env_kwargs: Any) -> GymBatchedEnv:
        return GymBatchedEnv(num_envs, make_env, name, max_episode_steps, env_kwargs)

    def spec(**env_kwargs: Any) -> EnvSpec:
        key = json.dumps(env_kwargs, sort_keys=True, default=repr)
        if key not in cache:
            env = build_env(make_env, name, env_kwargs)
            try:
                cache[key] = spec_of(env, name, max_episode_steps)
            finally:
                env.close()
        return cache[key]

    return factory, spec


__all__ = ["GymBatchedEnv", "OUTCOME_KEYS", "action_bounds", "episode_limit", "observation_dims", "registration", "spec_of"]
