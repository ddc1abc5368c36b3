"""Experts (privileged policies that see the goal) behind a (name, env) -> factory registry.

The expert contract: a TensorDictModule with in_keys ``observation``, ``goal`` and out_key
``action``, or any callable ``expert(observation, goal) -> action`` (wrapped into one by
`as_expert_module`) on float32 torch tensors ``[B, state_dim]``, ``[B, goal_dim]`` (``goal_dim``
may be 0) returning ``[B, action_dim]`` (a tensor or an array) inside the env's action bounds. It
sees the goal the copilot never sees; collection keeps only its successful episodes and the
surrogate pilots corrupt its actions. A user's expert needs no registration: an expert name with
a ':' (``data.expert: my_pkg.experts:MyExpert``) is imported on first use, for any env; a class
is built with ``expert_kwargs``, a function or module instance *is* the expert.
"""

from __future__ import annotations

from typing import Any, Callable

import numpy as np
import torch
from tensordict.nn import TensorDictModule, TensorDictModuleBase
from torch import Tensor, nn

from csa_lightning.envs import env_spec, reference
from csa_lightning.experts.lander_heuristic import LanderHeuristic, make_lander_heuristic_expert

_EXPERTS: dict[tuple[str, str], Callable[..., TensorDictModule]] = {
    ("heuristic", "lander"): make_lander_heuristic_expert,
}


def register_expert(name: str, env_name: str, factory: Callable[..., Any]) -> None:
    """Add expert `name` for `env_name`: `factory(**expert_kwargs)` returns an expert (module docstring)."""
    _EXPERTS[(name, env_name)] = factory


def _learned_expert(env_name: str) -> Callable[..., TensorDictModule]:
    """A trained RL expert checkpoint (`train-expert`), loaded lazily: `make_expert("sac", env, path=...)`."""

    def load(path: str | None = None, **kwargs: Any) -> TensorDictModule:
        if path is None:
            raise ValueError(
                f"a learned expert for {env_name!r} needs its checkpoint: pass expert_kwargs: {{path: <out_dir>/expert.pt}} "
                "(train one with `python -m csa_lightning train-expert --config ...`)"
            )
        from csa_lightning.experts.learned import load_learned_expert

        return load_learned_expert(path, env_name, **kwargs)

    return load


register_expert("sac", "lander", _learned_expert("lander"))
register_expert("ppo", "lander", _learned_expert("lander"))


def _scripted_maniskill(task: str) -> Callable[..., TensorDictModule]:
    """ManiSkill's closed-loop scripted experts (privileged state), imported only when used."""

    def make(**kwargs: Any) -> TensorDictModule:
        from csa_lightning.experts.maniskill_scripted import make_maniskill_scripted_expert

        return make_maniskill_scripted_expert(task, **kwargs)

    return make


for _task in ("peg", "charger"):
    register_expert("scripted", _task, _scripted_maniskill(_task))
    register_expert("sac", _task, _learned_expert(_task))
    register_expert("ppo", _task, _learned_expert(_task))


def available_experts() -> list[tuple[str, str]]:
    return sorted(_EXPERTS)


class CallableExpert(nn.Module):
    """A plain ``policy(observation, goal) -> action`` as an expert module, its output checked.

    The output is cast to a float32 tensor on the observation's device; a wrong shape is an error
    naming the expert (a policy that ignores the batch, or the wrong action size)."""

    def __init__(self, policy: Callable[[Tensor, Tensor], Any], action_dim: int, name: str) -> None:
        super().__init__()
        self.policy, self.action_dim, self.name = policy, int(action_dim), name

    def forward(self, observation: Tensor, goal: Tensor) -> Tensor:
        out = self.policy(observation, goal)
        out = torch.as_tensor(np.asarray(out) if not isinstance(out, Tensor) else out, dtype=torch.float32, device=observation.device)
        expected = (*observation.shape[:-1], self.action_dim)
        if tuple(out.shape) != expected:
            raise ValueError(
                f"expert {self.name!r} returned an action of shape {tuple(out.shape)} for an observation of shape "
                f"{tuple(observation.shape)}; expected {expected} (one action per row, the env's action_dim)"
            )
        return out


def as_expert_module(expert: Any, env_name: str, name: str) -> TensorDictModule:
    """`expert` (a TensorDictModule, or a callable on observation, goal) as the registry's module type."""
    if isinstance(expert, TensorDictModuleBase):  # TensorDictModule, TensorDictSequential, actors
        return expert
    if not callable(expert):
        raise TypeError(f"expert {name!r} is a {type(expert).__name__}; it must be callable as expert(observation, goal) -> action")
    module = CallableExpert(expert, env_spec(env_name).action_dim, name)
    return TensorDictModule(module, in_keys=["observation", "goal"], out_keys=["action"])


def expert_factory(target: Any, name: str) -> Callable[..., Any]:
    """A registry factory for a user's expert: a class is built with the expert_kwargs; anything else
    (a function, a module instance) is the expert itself and takes none."""
    if isinstance(target, type):
        return target

    def itself(**kwargs: Any) -> Any:
        if kwargs:
            raise TypeError(
                f"expert {name!r} is a {type(target).__name__}, which is the expert itself and takes no "
                f"expert_kwargs (got {sorted(kwargs)}); name a class to build it with arguments"
            )
        return target

    return itself


def _referenced_expert(name: str, **kwargs: Any) -> Any:
    """The expert a ``module:attribute`` reference names, built with `kwargs` if it is a class."""
    return expert_factory(reference.resolve(name, "expert"), name)(**kwargs)


def make_expert(name: str, env_name: str, **kwargs: Any) -> TensorDictModule:
    """Build expert `name` for task `env_name` (in_keys observation, goal; out_key action).

    `name` is a registered expert for that env, or a ``module:attribute`` reference (any env)."""
    factory = _EXPERTS.get((name, env_name))
    if factory is None and reference.is_reference(name):
        return as_expert_module(_referenced_expert(name, **kwargs), env_name, name)
    if factory is None:
        options = ", ".join(f"{n!r} for {e!r}" for n, e in available_experts())
        raise ValueError(
            f"no expert {name!r} for env {env_name!r}; available: {options}, or name your own as 'package.module:Expert'"
        )
    return as_expert_module(factory(**kwargs), env_name, name)


__all__ = [
    "CallableExpert",
    "LanderHeuristic",
    "as_expert_module",
    "available_experts",
    "expert_factory",
    "make_expert",
    "make_lander_heuristic_expert",
    "register_expert",
]
