"""The networks of SAC and PPO: the actor is the exported policy (`csa_lightning.experts.learned`),
sized by the training env, and the critics are MLPs of the same shape over the same input."""

from __future__ import annotations

from typing import Any, Sequence

import torch
from tensordict.nn import TensorDictModuleBase
from torchrl.envs import EnvBase
from torchrl.envs.utils import ExplorationType, set_exploration_type
from torchrl.modules import ProbabilisticActor, ValueOperator

from csa_lightning.experts.learned import PILOT_OBS_KEY, build_actor, mlp
from csa_lightning.rl.envs import AgentSpaces


def make_actor(
    spaces: AgentSpaces,
    hidden_sizes: Sequence[int],
    activation: str,
    scale_mapping: str,
    scale_lb: float,
    return_log_prob: bool = False,
) -> tuple[ProbabilisticActor, dict[str, Any]]:
    """The TanhNormal actor and its architecture record (what an expert file needs to rebuild it)."""
    arch = {"hidden_sizes": [int(h) for h in hidden_sizes], "activation": str(activation),
            "scale_mapping": str(scale_mapping), "scale_lb": float(scale_lb)}
    return build_actor(spaces.in_dim, spaces.low, spaces.high, **arch, return_log_prob=return_log_prob), arch


def critic(in_dim: int, hidden_sizes: Sequence[int], activation: str, action_dim: int = 0) -> ValueOperator:
    """V(pilot_observation) (PPO), or Q(pilot_observation, action) when `action_dim` > 0 (SAC)."""
    in_keys = [PILOT_OBS_KEY, "action"] if action_dim else [PILOT_OBS_KEY]
    return ValueOperator(module=mlp(int(in_dim) + int(action_dim), 1, hidden_sizes, activation), in_keys=in_keys)


def check_on_env(env: EnvBase, *modules: TensorDictModuleBase) -> None:
    """Run `modules` once on a fake step of `env`: a key or size mismatch fails here, not mid-run."""
    with torch.no_grad(), set_exploration_type(ExplorationType.RANDOM):
        fake = env.fake_tensordict()
        for module in modules:
            module(fake)


__all__ = ["check_on_env", "critic", "make_actor"]
