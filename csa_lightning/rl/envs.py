"""Training and evaluation envs of the RL experts, for every task, on one route.

Training: the task's `BatchedEnv` behind `TorchRLBatchedEnv` (episode seeds from the ``"rl_train"``
stream of `csa_lightning.seeds`), then TorchRL transforms: the task's reward transform (the
lander's `PadShapingReward`), `StepCounter`, `RewardSum` and `CatTensors` (goal ++ observation ->
``"pilot_observation"``, what actor and critics read; order `PILOT_OBS_IN_KEYS`). Evaluation: the
project's own `rollout` over fresh `BatchedEnv`s with episodes of the ``"rl_eval"`` stream, so an
expert is judged exactly as collection will use it.

Lander reward re-targeting (`PadShapingReward`). The stock shaping potential is
``phi = -100 |(x, y)| - 100 |(vx, vy)| - 100 |angle| + 10 leg1 + 10 leg2`` and the stock reward is
``phi(s') - phi(s) - fuel``; its distance term pulls toward x = 0 (the stock pad). We replace that
term by the distance to the randomised pad: on every non-terminal step

    r = r_stock - 100 (|(x' - g, y')| - |(x - g, y)|) + 100 (|(x', y')| - |(x, y)|)

(g = the goal, the pad centre in observation units), i.e. exactly the stock reward with
``|(x - g, y)|`` in the potential; equivalently a potential-based term ``Phi(s') - Phi(s)`` with
``Phi = -100 |(x - g, y)| + 100 |(x, y)|``. The terminal reward is set from the outcome, not the
stock +-100 (which pays +100 for coming to rest anywhere, pad or not, and can overwrite a crash):
success +100, crash -100, landed off the pad `off_pad_reward` (default 0), timeout: the shaped
step reward. ``reward_shaping="stock"`` keeps the stock reward.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Any

import gymnasium as gym
import numpy as np
import torch
from tensordict import TensorDictBase
from torch import Tensor
from torchrl.envs import CatTensors, Compose, EnvBase, RewardSum, StepCounter, Transform, TransformedEnv

from csa_lightning import seeds
from csa_lightning.envs.lander import OUTCOME_KEYS as LANDER_OUTCOMES
from csa_lightning.experts.learned import PILOT_OBS_IN_KEYS, PILOT_OBS_KEY, obs_spec_for

REWARD_SHAPINGS = ("pad", "stock")
# what the training env's BatchedEnv gets unless `env_kwargs` says otherwise: RL needs a dense
# reward, and ManiSkill's default is sparse (see `csa_lightning.envs.maniskill`)
TRAINING_ENV_DEFAULTS: dict[str, dict[str, Any]] = {
    "peg": {"reward_mode": "normalized_dense"},
    "charger": {"reward_mode": "normalized_dense"},
}
TRAINING_ONLY_KWARGS = ("reward_mode", "success_tolerance")  # an expert is judged on the task's own test


# ============================================================================ lander reward
def pad_potential(observation: Tensor, goal: Tensor) -> Tensor:
    """``Phi = -100 |(x - g, y)| + 100 |(x, y)|`` (see the module docstring), shape [..., 1]."""
    x, y, g = observation[..., :1], observation[..., 1:2], goal[..., :1]
    return -100.0 * torch.hypot(x - g, y) + 100.0 * torch.hypot(x, y)


def pad_shaped_reward(
    stock: Tensor,
    observation: Tensor,
    next_observation: Tensor,
    goal: Tensor,
    outcome: dict[str, Tensor],
    off_pad_reward: float = 0.0,
    success_reward: float = 100.0,
    crash_reward: float = -100.0,
) -> Tensor:
    """The re-targeted reward of one step; `outcome` holds bool ``terminated``, ``success``, ``crash``."""
    step = stock + pad_potential(next_observation, goal) - pad_potential(observation, goal)
    end = torch.where(outcome["crash"], crash_reward, off_pad_reward)
    end = torch.where(outcome["success"], success_reward, end)
    return torch.where(outcome["terminated"], end.to(step.dtype), step)


class PadShapingReward(Transform):
    """The lander's re-targeted reward as a TorchRL transform (before `RewardSum`, which sums it).

    Stateless: the previous distances come from the step's own input observation.
    """

    def __init__(self, off_pad_reward: float = 0.0) -> None:
        super().__init__(in_keys=["reward"], out_keys=["reward"])
        self.off_pad_reward = float(off_pad_reward)

    def _step(self, tensordict: TensorDictBase, next_tensordict: TensorDictBase) -> TensorDictBase:
        outcome = {k: next_tensordict[k] for k in ("terminated", "success", "crash")}
        reward = pad_shaped_reward(
            next_tensordict["reward"], tensordict["observation"], next_tensordict["observation"],
            next_tensordict["goal"], outcome, self.off_pad_reward,
        )
        return next_tensordict.set("reward", reward)


class PadShapingGym(gym.Wrapper):
    """The same shaping on one gymnasium `GoalLunarLander`, for looking at single episodes (a
    forced pad, rendering); training uses `PadShapingReward`. Outcome flags come back as bool
    arrays of shape (1,), like the batched env's."""

    def __init__(self, env: gym.Env, mode: str = "pad", off_pad_reward: float = 0.0) -> None:
        super().__init__(env)
        if mode not in REWARD_SHAPINGS:
            raise ValueError(f"reward_shaping must be one of {REWARD_SHAPINGS}, got {mode!r}")
        self.mode, self.off_pad_reward = mode, float(off_pad_reward)
        self._prev: dict[str, np.ndarray] | None = None

    def reset(self, **kwargs: Any):
        obs, info = self.env.reset(**kwargs)
        self._prev = obs
        return obs, {k: np.array([bool(info[k])]) for k in LANDER_OUTCOMES}

    def step(self, action):
        obs, reward, terminated, truncated, info = self.env.step(action)
        flags = {k: torch.tensor([bool(info[k])]) for k in LANDER_OUTCOMES}
        if self.mode == "pad":
            outcome = {"terminated": torch.tensor([bool(terminated)]), **flags}
            f64 = lambda a: torch.as_tensor(np.asarray(a, dtype=np.float64))  # noqa: E731
            shaped = pad_shaped_reward(f64([reward]), f64(self._prev["observation"]), f64(obs["observation"]),
                                       f64(obs["goal"]), outcome, self.off_pad_reward)
            reward = float(shaped[0])
        self._prev = obs
        return obs, float(reward), terminated, truncated, {k: v.numpy() for k, v in flags.items()}


def make_lander_gym_env(reward_shaping: str = "pad", off_pad_reward: float = 0.0, max_episode_steps: int = 1000) -> gym.Env:
    """One gymnasium lander with the training reward (see `PadShapingGym`)."""
    from csa_lightning.envs.lander import GoalLunarLander

    return PadShapingGym(GoalLunarLander(max_episode_steps=max_episode_steps), reward_shaping, off_pad_reward)


# ============================================================================ training env
def _reward_transforms(env: str, reward_shaping: str, off_pad_reward: float) -> list[Transform]:
    """The task's training reward: the lander's pad shaping; ManiSkill rewards come from its envs."""
    if reward_shaping not in REWARD_SHAPINGS:
        raise ValueError(f"reward_shaping must be one of {REWARD_SHAPINGS}, got {reward_shaping!r}")
    if env == "lander" and reward_shaping == "pad":
        return [PadShapingReward(off_pad_reward)]
    return []


def make_torchrl_env(
    env: str = "lander",
    seed: int | None = None,
    reward_shaping: str = "pad",
    off_pad_reward: float = 0.0,
    max_episode_steps: int | None = None,
    num_envs: int = 1,
    env_kwargs: dict[str, Any] | None = None,
) -> TransformedEnv:
    """Training env of task `env`: `num_envs` envs of its `BatchedEnv`, seeded from ``"rl_train"``.

    Keys: ``observation``, ``goal``, ``pilot_observation`` (= cat(goal, observation)), ``action``, and
    after a step ``("next", "reward" / "episode_reward" / "step_count" / "success" / "crash" / ...)``.
    `env_kwargs` go to the BatchedEnv over `TRAINING_ENV_DEFAULTS`; `reward_shaping` and
    `off_pad_reward` shape the lander only (module docstring).
    """
    from csa_lightning.envs import available_envs, make_batched_env
    from csa_lightning.envs.torchrl_env import TorchRLBatchedEnv

    if env not in available_envs():
        raise ValueError(f"unknown env {env!r}; registered: {sorted(available_envs())}")
    kwargs = {**TRAINING_ENV_DEFAULTS.get(env, {}), **dict(env_kwargs or {})}
    if max_episode_steps is not None:
        kwargs["max_episode_steps"] = int(max_episode_steps)
    base = TorchRLBatchedEnv(make_batched_env(env, int(num_envs), **kwargs), seed=seed or 0, stream="rl_train")
    return TransformedEnv(
        base,
        Compose(
            *_reward_transforms(env, reward_shaping, off_pad_reward),
            StepCounter(),  # the env itself truncates at max_episode_steps (info["timeout"])
            RewardSum(),
            CatTensors(in_keys=list(PILOT_OBS_IN_KEYS), out_key=PILOT_OBS_KEY, del_keys=False, sort=False),
        ),
    )


def seed_training_env(train_env: EnvBase, seed: int, env_steps: int, episodes: int) -> None:
    """Seed a fresh or resumed training env so that a resume does not replay the first episodes.

    A `TorchRLBatchedEnv` continues its episode stream after the episodes already drawn (one per
    finished episode plus one per env for the episodes in flight); any other TorchRL env (a custom
    `env_fn`) is seeded with that episode's seed of the ``"rl_train"`` stream.
    """
    first = 0 if env_steps == 0 else int(episodes) + int(train_env.batch_size.numel())
    base = getattr(train_env, "base_env", train_env)
    if hasattr(base, "seed_episodes"):
        base.seed_episodes(seed, first_episode=first)
    else:
        train_env.set_seed(seeds.episode_seeds("rl_train", seed, 1, first=first)[0])


def find_batched_env(train_env: EnvBase) -> Any:
    """The csa_lightning `BatchedEnv` under a TorchRL env built by `make_torchrl_env` (else None)."""
    base = getattr(train_env, "base_env", train_env)
    return getattr(base, "env", None)


@dataclass(frozen=True)
class AgentSpaces:
    """What the networks are sized by, read off the training env (recorded in expert files)."""

    in_dim: int  # goal ++ observation
    action_spec: Any  # unbatched, for SACLoss
    obs_spec: dict[str, Any]  # `obs_spec_for` record, checked when an expert file is loaded

    @property
    def action_dim(self) -> int:
        return int(self.action_spec.shape[-1])

    @property
    def low(self) -> Tensor:
        return self.action_spec.space.low.clone()

    @property
    def high(self) -> Tensor:
        return self.action_spec.space.high.clone()


def agent_spaces(train_env: EnvBase, env_name: str) -> AgentSpaces:
    """The sizes a `make_torchrl_env` env (or a custom one with the same keys) gives the networks."""
    spec = train_env.action_spec_unbatched
    dims = {k: int(train_env.observation_spec[k].shape[-1]) if k in train_env.observation_spec.keys() else 0
            for k in ("observation", "goal")}
    obs_spec = obs_spec_for(env_name, dims["observation"], dims["goal"], spec.space.low, spec.space.high)
    return AgentSpaces(dims["observation"] + dims["goal"], spec, obs_spec)


# ============================================================================ evaluation
def evaluate_expert(
    expert: Any,
    env_name: str,
    episodes: int,
    seed: int,
    batch: int = 300,
    env_kwargs: dict[str, Any] | None = None,
) -> dict[str, float]:
    """Deterministic `expert` over the first `episodes` episodes of the ``"rl_eval"`` stream.

    `env_kwargs` are the training env's, less `TRAINING_ONLY_KWARGS` (reward mode, the curriculum's
    success tolerance): an expert is judged on the task's own success test. Rates are percentages.
    """
    from csa_lightning.envs import env_spec, make_batched_env
    from csa_lightning.evaluation import rollout
    from csa_lightning.pilots import make_pilot

    spec = env_spec(env_name)
    pilot = make_pilot("expert", expert, 0.0, spec.action_low, spec.action_high)
    eval_kwargs = {k: v for k, v in (env_kwargs or {}).items() if k not in TRAINING_ONLY_KWARGS}
    episode_seeds = seeds.episode_seeds("rl_eval", seed, episodes)
    parts: dict[str, list[np.ndarray]] = {"success": [], "crash": [], "timeout": [], "return": [], "length": []}
    for start in range(0, episodes, batch):
        chunk = episode_seeds[start : start + batch]
        benv = make_batched_env(env_name, len(chunk), **eval_kwargs)
        try:
            res = rollout(benv, pilot, None, 0.0, chunk, pilot_seed=seeds.derived_seed("rl_eval", seed))
        finally:
            benv.close()
        for key, value in zip(parts, (res.success, res.crash, res.timeout, res.episode_return, res.episode_length)):
            parts[key].append(value)
    cat = {k: np.concatenate(v) for k, v in parts.items()}
    out = {k: float(cat[k].mean() * 100.0) for k in ("success", "crash", "timeout")}
    out.update({k: float(cat[k].mean()) for k in ("return", "length")}, episodes=int(len(cat["success"])))
    return out


__all__ = [
    "AgentSpaces",
    "PadShapingGym",
    "PadShapingReward",
    "agent_spaces",
    "evaluate_expert",
    "find_batched_env",
    "make_lander_gym_env",
    "make_torchrl_env",
    "pad_shaped_reward",
    "seed_training_env",
]
