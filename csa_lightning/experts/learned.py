"""Learned (RL) experts: the actor architecture shared by SAC / PPO, export and loading.

Training (`csa_lightning.rl.sac`, `csa_lightning.rl.ppo`) uses a TorchRL
`ProbabilisticActor` whose MLP reads ``"pilot_observation"`` (goal and observation concatenated
by a `CatTensors` env transform, in the order `PILOT_OBS_IN_KEYS`) and parameterises a
`TanhNormal` over the action box.

`export_expert` writes a self-contained expert file (plain tensors, numbers, strings and lists,
so ``torch.load(path, weights_only=True)`` reads it)::

    {
      "format": "csa_lightning.learned_expert/v1",
      "algorithm": "sac" | "ppo",
      "actor_state_dict": {...},            # the ProbabilisticActor's parameters
      "arch": {"hidden_sizes": [256, 256], "activation": "relu",
               "scale_mapping": "biased_softplus_1.0", "scale_lb": 0.1,
               "input_keys": ["goal", "observation"]},   # concatenation order
      "obs_spec": {"env_name": "lander", "observation_dim": 8, "goal_dim": 1,
                   "action_dim": 2, "action_low": [-1, -1], "action_high": [1, 1]},
      "meta": {...},                        # env steps, evaluation results, ...
    }

`load_learned_expert(path, env_name)` rebuilds the actor, checks ``obs_spec`` against
`csa_lightning.envs.env_spec(env_name)` (ValueError on mismatch) and returns a deterministic
`TensorDictModule` (in_keys ``["observation", "goal"]``, out_keys ``["action"]``): the action is
the TanhNormal's deterministic sample (tanh of the Gaussian mean, mapped to the action box).
"""

from __future__ import annotations

import os
from typing import Any, Sequence

import torch
from tensordict import TensorDict
from tensordict.nn import InteractionType, TensorDictModule
from tensordict.nn.distributions import NormalParamExtractor
from torch import Tensor, nn

from csa_lightning.artefacts import read_checkpoint
from csa_lightning.atomic import atomic_torch_save

EXPERT_FORMAT = "csa_lightning.learned_expert/v1"
PILOT_OBS_KEY = "pilot_observation"  # goal ++ observation, what the expert's actor reads
# Concatenation order of the pilot observation. It is TorchRL `CatTensors`' default (sorted
# keys), written explicitly (``sort=False``) in the training envs and recorded in expert files
# (``arch["input_keys"]``) so that training and the exported expert can never disagree.
PILOT_OBS_IN_KEYS: tuple[str, ...] = ("goal", "observation")

_ACTIVATIONS: dict[str, type[nn.Module]] = {"relu": nn.ReLU, "tanh": nn.Tanh, "elu": nn.ELU, "silu": nn.SiLU}


def mlp(in_dim: int, out_dim: int, hidden_sizes: Sequence[int], activation: str) -> nn.Module:
    """TorchRL `MLP` by config names: the one network shape of actors and critics (files store names)."""
    from torchrl.modules import MLP

    if activation not in _ACTIVATIONS:
        raise ValueError(f"unknown activation {activation!r}; known: {sorted(_ACTIVATIONS)}")
    return MLP(
        in_features=int(in_dim),
        out_features=int(out_dim),
        num_cells=[int(h) for h in hidden_sizes],
        activation_class=_ACTIVATIONS[activation],
    )


def build_actor(
    in_dim: int,
    action_low: Sequence[float] | Tensor,
    action_high: Sequence[float] | Tensor,
    hidden_sizes: Sequence[int] = (256, 256),
    activation: str = "relu",
    scale_mapping: str = "biased_softplus_1.0",
    scale_lb: float = 0.1,
    in_key: str = PILOT_OBS_KEY,
    return_log_prob: bool = False,
):
    """TanhNormal `ProbabilisticActor`: MLP(in_key) -> (loc, scale) -> action in [low, high].

    Same structure as TorchRL's SAC example (MLP + `NormalParamExtractor`, ``tanh_loc=False``).
    ``return_log_prob=True`` (PPO) also writes the sampled action's log-probability.
    """
    from torchrl.data import Bounded
    from torchrl.modules import ProbabilisticActor, TanhNormal

    low = torch.as_tensor(action_low, dtype=torch.float32).reshape(-1)
    high = torch.as_tensor(action_high, dtype=torch.float32).reshape(-1)
    action_dim = int(low.numel())
    net = nn.Sequential(
        mlp(in_dim, 2 * action_dim, hidden_sizes, activation),
        NormalParamExtractor(scale_mapping=scale_mapping, scale_lb=float(scale_lb)),
    )
    module = TensorDictModule(net, in_keys=[in_key], out_keys=["loc", "scale"])
    return ProbabilisticActor(
        module=module,
        spec=Bounded(low=low, high=high, shape=(action_dim,)),
        in_keys=["loc", "scale"],
        out_keys=["action"],
        distribution_class=TanhNormal,
        distribution_kwargs={"low": low, "high": high, "tanh_loc": False},
        default_interaction_type=InteractionType.RANDOM,
        return_log_prob=return_log_prob,
    )


class LearnedExpertPolicy(nn.Module):
    """``forward(observation[B, n], goal[B, g]) -> action[B, a]``: the actor's deterministic action."""

    def __init__(self, actor: nn.Module, obs_spec: dict[str, Any], input_keys: Sequence[str] = PILOT_OBS_IN_KEYS):
        super().__init__()
        self.actor = actor
        self.obs_spec = dict(obs_spec)
        self.observation_dim = int(obs_spec["observation_dim"])
        self.goal_dim = int(obs_spec["goal_dim"])
        self.input_keys = tuple(input_keys)
        if sorted(self.input_keys) != ["goal", "observation"]:
            raise ValueError(f"input_keys must order 'observation' and 'goal', got {self.input_keys}")

    def extra_repr(self) -> str:
        return f"env={self.obs_spec.get('env_name')!r}, observation_dim={self.observation_dim}, goal_dim={self.goal_dim}"

    def forward(self, observation: Tensor, goal: Tensor) -> Tensor:
        from torchrl.envs.utils import ExplorationType, set_exploration_type

        if observation.shape[-1] != self.observation_dim or goal.shape[-1] != self.goal_dim:
            raise ValueError(
                f"expected observation [..., {self.observation_dim}] and goal [..., {self.goal_dim}], "
                f"got {tuple(observation.shape)} and {tuple(goal.shape)}"
            )
        parts = {"observation": observation.float(), "goal": goal.float()}
        x = torch.cat([parts[k] for k in self.input_keys], dim=-1)
        td = TensorDict({PILOT_OBS_KEY: x}, batch_size=x.shape[:-1])
        with set_exploration_type(ExplorationType.DETERMINISTIC):
            return self.actor(td)["action"]


def expert_module(
    actor: nn.Module, obs_spec: dict[str, Any], input_keys: Sequence[str] = PILOT_OBS_IN_KEYS
) -> TensorDictModule:
    """Wrap a trained actor as an expert: (observation, goal) -> action, deterministic."""
    return TensorDictModule(
        LearnedExpertPolicy(actor, obs_spec, input_keys), in_keys=["observation", "goal"], out_keys=["action"]
    )


def obs_spec_for(env_name: str, observation_dim: int, goal_dim: int, action_low, action_high) -> dict[str, Any]:
    low = [float(v) for v in torch.as_tensor(action_low).reshape(-1).tolist()]
    high = [float(v) for v in torch.as_tensor(action_high).reshape(-1).tolist()]
    return {
        "env_name": str(env_name),
        "observation_dim": int(observation_dim),
        "goal_dim": int(goal_dim),
        "action_dim": len(low),
        "action_low": low,
        "action_high": high,
    }


def export_expert(
    path: str | os.PathLike,
    actor: nn.Module,
    arch: dict[str, Any],
    obs_spec: dict[str, Any],
    algorithm: str,
    meta: dict[str, Any] | None = None,
) -> None:
    """Write the self-contained expert file (see the module docstring), atomically: collection
    may load ``expert.pt`` while training overwrites it."""
    state = {k: v.detach().cpu().clone() for k, v in actor.state_dict().items()}
    atomic_torch_save(
        path,
        {
            "format": EXPERT_FORMAT,
            "algorithm": str(algorithm),
            "actor_state_dict": state,
            "arch": {"input_keys": list(PILOT_OBS_IN_KEYS), **dict(arch)},
            "obs_spec": dict(obs_spec),
            "meta": dict(meta or {}),
        },
    )


def check_obs_spec(obs_spec: dict[str, Any], env_name: str, source: str = "checkpoint") -> None:
    """Raise ValueError when `obs_spec` (from a checkpoint) does not match `env_spec(env_name)`."""
    from csa_lightning.envs import env_spec

    spec = env_spec(env_name)
    expected = obs_spec_for(spec.name, spec.state_dim, spec.goal_dim, spec.action_low, spec.action_high)
    problems = []
    for key in ("env_name", "observation_dim", "goal_dim", "action_dim"):
        if obs_spec.get(key) != expected[key]:
            problems.append(f"{key}: {source} has {obs_spec.get(key)!r}, env {env_name!r} has {expected[key]!r}")
    for key in ("action_low", "action_high"):
        got = obs_spec.get(key)
        if got is None or len(got) != len(expected[key]) or any(abs(float(a) - b) > 1e-6 for a, b in zip(got, expected[key])):
            problems.append(f"{key}: {source} has {got!r}, env {env_name!r} has {expected[key]!r}")
    if problems:
        raise ValueError(
            f"learned expert {source} does not match env {env_name!r}: " + "; ".join(problems)
        )


def load_learned_expert(path: str, env_name: str) -> TensorDictModule:
    """Load an expert file written by `export_expert` for task `env_name` (deterministic).

    Raises:
        FileNotFoundError: no file at `path`.
        ValueError: not an expert file, or its observation spec does not match `env_name`.
    """
    if not os.path.isfile(path):
        raise FileNotFoundError(f"no learned expert file at {path!r}")
    ckpt = read_checkpoint(path, "learned expert file")  # ArtefactError (a ValueError) naming the file if it is damaged
    if ckpt.get("format") != EXPERT_FORMAT:
        hint = " (a training checkpoint such as last.pt? load expert.pt instead)" if "loss_module" in ckpt else ""
        raise ValueError(f"{path!r} is not a learned expert file (format {EXPERT_FORMAT!r}){hint}")
    obs_spec = ckpt["obs_spec"]
    check_obs_spec(obs_spec, env_name, source=f"file {path!r}")
    arch = ckpt["arch"]
    actor = build_actor(
        obs_spec["observation_dim"] + obs_spec["goal_dim"],
        obs_spec["action_low"],
        obs_spec["action_high"],
        hidden_sizes=arch["hidden_sizes"],
        activation=arch["activation"],
        scale_mapping=arch["scale_mapping"],
        scale_lb=arch["scale_lb"],
    )
    actor.load_state_dict(ckpt["actor_state_dict"])
    actor.eval()
    for p in actor.parameters():
        p.requires_grad_(False)
    return expert_module(actor, obs_spec, arch.get("input_keys", PILOT_OBS_IN_KEYS))


__all__ = [
    "EXPERT_FORMAT",
    "LearnedExpertPolicy",
    "PILOT_OBS_IN_KEYS",
    "PILOT_OBS_KEY",
    "build_actor",
    "check_obs_spec",
    "expert_module",
    "export_expert",
    "load_learned_expert",
    "mlp",
    "obs_spec_for",
]
