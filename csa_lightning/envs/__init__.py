"""Task environments behind one interface (`BatchedEnv`) plus a name -> factory registry.

`make_batched_env("lander", num_envs)` builds a runner; `env_spec("lander")` gives its static
`EnvSpec` without building any env. A new task either subclasses `BatchedEnvBase` (it writes its
reset and step; the bookkeeping is shared) and calls `register_env`, or is a gymnasium env that
meets the contract of `csa_lightning.envs.gym_task` and is named by a ``module.path:factory``
reference (``data.env: my_pkg.envs:make_env``, imported on first use: nothing to register, and
spawned evaluation workers resolve it too) or registered with `register_gym_env`. Importing this
package registers ``csa/GoalLunarLander-v0`` with gymnasium.
"""

from __future__ import annotations

from typing import Any, Callable

from csa_lightning.envs import gym_task, reference
from csa_lightning.envs.base import BatchedEnv, BatchedEnvBase, EnvSpec
from csa_lightning.envs.lander import (
    ENV_ID as GOAL_LUNAR_LANDER_ID,
    GoalLunarLander,
    LanderBatchedEnv,
    lander_spec,
    register_goal_lunar_lander,
)

register_goal_lunar_lander()

# name -> (factory(num_envs, **kwargs) -> BatchedEnv, spec(**kwargs) -> EnvSpec)
_ENVS: dict[str, tuple[Callable[..., BatchedEnv], Callable[..., EnvSpec]]] = {
    "lander": (LanderBatchedEnv, lambda max_episode_steps=1000, **_: lander_spec(max_episode_steps)),
}


def register_env(name: str, factory: Callable[..., BatchedEnv], spec: Callable[..., EnvSpec]) -> None:
    """Add a task: `factory(num_envs, **kwargs)` builds its runner, `spec(**kwargs)` its EnvSpec."""
    _ENVS[name] = (factory, spec)


def register_gym_env(name: str, make_env: Callable[..., Any], max_episode_steps: int | None = None) -> None:
    """Add a gymnasium task: `make_env(**env_kwargs)` returns a `gymnasium.Env` meeting the contract of
    `csa_lightning.envs.gym_task` (Box actions, info success / crash); `max_episode_steps` overrides
    the env's own limit."""
    register_env(name, *gym_task.registration(name, make_env, max_episode_steps))


def _maniskill(task: str) -> tuple[Callable[..., BatchedEnv], Callable[..., EnvSpec]]:
    """Lazy ManiSkill entries: importing this package must not import mani_skill / sapien."""

    def factory(num_envs: int, **kwargs: Any) -> BatchedEnv:
        from csa_lightning.envs.maniskill import ManiSkillBatchedEnv

        return ManiSkillBatchedEnv(task, num_envs, **kwargs)

    def spec(max_episode_steps: int | None = None, **_: Any) -> EnvSpec:
        from csa_lightning.envs.maniskill import maniskill_spec

        return maniskill_spec(task, max_episode_steps)

    return factory, spec


for _task in ("peg", "charger"):  # PegInsertionSide-v1, PlugCharger-v1 (see envs/maniskill.py)
    register_env(_task, *_maniskill(_task))


def available_envs() -> list[str]:
    return sorted(_ENVS)


def _lookup(name: str):
    if name not in _ENVS and reference.is_reference(name):
        make_env = reference.resolve(name, "env")
        if not callable(make_env):
            raise TypeError(f"env reference {name!r} names a {type(make_env).__name__}; it must name a gymnasium env class or factory")
        register_gym_env(name, make_env)
    try:
        return _ENVS[name]
    except KeyError:
        raise ValueError(
            f"unknown env {name!r}; known: {available_envs()}, or name your own gymnasium env as 'package.module:factory'"
        ) from None


def make_batched_env(name: str, num_envs: int, **kwargs: Any) -> BatchedEnv:
    """Build the batched runner for task `name` (kwargs go to its constructor)."""
    factory, _ = _lookup(name)
    return factory(num_envs, **kwargs)


def env_spec(name: str, **kwargs: Any) -> EnvSpec:
    """The task's `EnvSpec` (same kwargs as `make_batched_env`), without building envs."""
    _, spec = _lookup(name)
    return spec(**kwargs)


__all__ = [
    "BatchedEnv",
    "BatchedEnvBase",
    "EnvSpec",
    "GOAL_LUNAR_LANDER_ID",
    "GoalLunarLander",
    "LanderBatchedEnv",
    "available_envs",
    "env_spec",
    "make_batched_env",
    "register_env",
    "register_gym_env",
]
