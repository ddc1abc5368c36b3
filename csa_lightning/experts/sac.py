"""Soft Actor-Critic expert for the goal-randomised Lunar Lander, built from TorchRL parts.

Pieces (all TorchRL): `GymWrapper` over `GoalLunarLander` (+ the `PadShapingReward` gymnasium
wrapper below), `TransformedEnv` with `StepCounter`, `RewardSum`, `CatTensors` (goal ++ observation
-> ``"pilot_observation"``, what the actor and critics read; order `PILOT_OBS_IN_KEYS`);
`Collector`; `TensorDictReplayBuffer` on `LazyTensorStorage`; `SACLoss` (two Q-nets, automatic
entropy tuning) + `SoftUpdate`. Logging goes to TensorBoard (``out_dir/tb``), evaluation uses the project's
`csa_lightning.evaluation.rollout` with the exported deterministic expert.

Reward re-targeting (`PadShapingReward`). The stock shaping potential is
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

Checkpoints: ``out_dir/last.pt`` (atomic temp + rename) holds the loss module (actor, critics,
target critics, log-alpha), the optimisers, the step counters, the evaluation history and the
best result, but not the replay buffer: a resumed run refills the buffer with `learning_starts`
frames from the current policy before it updates again. ``out_dir/expert.pt`` is the best
(evaluation success) deterministic expert, ``out_dir/expert_last.pt`` the latest one, both in
the `csa_lightning.experts.learned` format (``torch.load(weights_only=True)``).
"""

from __future__ import annotations

import json
import math
import os
import time
from collections import deque
from typing import Any, Sequence

import gymnasium as gym
import numpy as np
import torch

from csa_lightning.experts.learned import (
    PILOT_OBS_IN_KEYS,
    PILOT_OBS_KEY,
    atomic_torch_save,
    build_actor,
    expert_module,
    export_expert,
    obs_spec_for,
)

OUTCOME_INFO_KEYS = ("success", "crash", "timeout", "landed_off_pad")
CHECKPOINT_FORMAT = "csa_lightning.sac_checkpoint/v1"


# ============================================================================ environment
class PadShapingReward(gym.Wrapper):
    """Re-target the stock Lunar Lander shaping to the randomised pad (see the module docstring).

    Also turns the outcome flags of `info` into bool arrays of shape (1,) so that TorchRL's
    info reader can store them (``("next", "success")`` etc.).
    """

    def __init__(
        self,
        env: gym.Env,
        mode: str = "pad",
        success_reward: float = 100.0,
        crash_reward: float = -100.0,
        off_pad_reward: float = 0.0,
    ):
        super().__init__(env)
        if mode not in ("pad", "stock"):
            raise ValueError(f"reward_shaping must be 'pad' or 'stock', got {mode!r}")
        self.mode = mode
        self.success_reward = float(success_reward)
        self.crash_reward = float(crash_reward)
        self.off_pad_reward = float(off_pad_reward)
        self._prev: tuple[float, float] | None = None  # (distance to pad, distance to x=0)

    @staticmethod
    def _distances(obs: dict[str, np.ndarray]) -> tuple[float, float]:
        x, y = float(obs["observation"][0]), float(obs["observation"][1])
        g = float(obs["goal"][0])
        return math.hypot(x - g, y), math.hypot(x, y)

    @staticmethod
    def _info(info: dict[str, Any]) -> dict[str, Any]:
        out = {k: np.array([bool(info.get(k, False))]) for k in OUTCOME_INFO_KEYS}
        return out

    def reset(self, **kwargs):
        obs, info = self.env.reset(**kwargs)
        self._prev = self._distances(obs)
        return obs, self._info(info)

    def step(self, action):
        obs, reward, terminated, truncated, info = self.env.step(action)
        if self.mode == "pad":
            d_pad, d_zero = self._distances(obs)
            if terminated:
                if info.get("success"):
                    reward = self.success_reward
                elif info.get("crash"):
                    reward = self.crash_reward
                else:  # at rest off the pad
                    reward = self.off_pad_reward
            else:
                prev_pad, prev_zero = self._prev
                reward = reward - 100.0 * (d_pad - prev_pad) + 100.0 * (d_zero - prev_zero)
            self._prev = (d_pad, d_zero)
        return obs, float(reward), terminated, truncated, self._info(info)


def make_lander_gym_env(
    reward_shaping: str = "pad",
    off_pad_reward: float = 0.0,
    max_episode_steps: int = 1000,
) -> gym.Env:
    from csa_lightning.envs.lander import GoalLunarLander

    return PadShapingReward(
        GoalLunarLander(max_episode_steps=max_episode_steps), mode=reward_shaping, off_pad_reward=off_pad_reward
    )


def make_torchrl_env(
    env: str = "lander",
    seed: int | None = None,
    reward_shaping: str = "pad",
    off_pad_reward: float = 0.0,
    max_episode_steps: int | None = None,
    num_envs: int = 1,
    env_kwargs: dict[str, Any] | None = None,
):
    """TorchRL env for task `env` with StepCounter, RewardSum and the pilot-observation concat.

    Keys: ``observation``, ``goal``, ``pilot_observation`` (= cat(goal, observation)), ``action``, and after a step
    ``("next", "reward" / "episode_reward" / "step_count" / "success" / "crash" / ...)``.
    ``"lander"`` is one gymnasium env (`GymWrapper`, shaped by `reward_shaping`; `num_envs` must be 1).
    Every other registered task is its `BatchedEnv` of `num_envs` envs behind `TorchRLBatchedEnv`,
    built with ``reward_mode="normalized_dense"`` unless `env_kwargs` says otherwise (RL needs a
    dense reward; see `csa_lightning.envs.maniskill`).
    """
    from torchrl.data import Categorical, Composite
    from torchrl.envs import CatTensors, Compose, GymWrapper, RewardSum, StepCounter, TransformedEnv
    from torchrl.envs.libs.gym import default_info_dict_reader

    from csa_lightning.envs import available_envs, make_batched_env
    from csa_lightning.envs.torchrl_env import TorchRLBatchedEnv

    def transforms() -> Compose:
        return Compose(
            StepCounter(),  # the env itself truncates at max_episode_steps (info["timeout"])
            RewardSum(),
            CatTensors(in_keys=list(PILOT_OBS_IN_KEYS), out_key=PILOT_OBS_KEY, del_keys=False, sort=False),
        )

    if env != "lander":
        if env not in available_envs():
            raise ValueError(f"unknown env {env!r}; registered: {sorted(available_envs())}")
        kwargs = {"reward_mode": "normalized_dense", **dict(env_kwargs or {})}
        if max_episode_steps is not None:
            kwargs["max_episode_steps"] = int(max_episode_steps)
        base = TorchRLBatchedEnv(make_batched_env(env, int(num_envs), **kwargs), seed=0 if seed is None else int(seed))
        return TransformedEnv(base, transforms())
    if int(num_envs) != 1 or env_kwargs:
        raise ValueError("the lander's RL env is a single gymnasium env: use num_envs=1 and no env_kwargs")
    base = GymWrapper(
        make_lander_gym_env(reward_shaping, off_pad_reward, 1000 if max_episode_steps is None else max_episode_steps)
    )
    info_spec = Composite({k: Categorical(2, shape=(1,), dtype=torch.bool) for k in OUTCOME_INFO_KEYS}, shape=())
    base.set_info_dict_reader(default_info_dict_reader(list(OUTCOME_INFO_KEYS), spec=info_spec))
    tenv = TransformedEnv(base, transforms())
    if seed is not None:
        tenv.set_seed(int(seed))
    return tenv


def seed_training_env(train_env: Any, seed: int, env_steps: int, episodes: int) -> None:
    """Seed a fresh or resumed training env so that a resume does not replay the first episodes.

    The lander's gymnasium env is reseeded with ``seed + env_steps``; a `TorchRLBatchedEnv`
    continues its episode-seed stream after the seeds already drawn (one per finished episode
    plus one per env for the episodes in flight).
    """
    base = getattr(train_env, "base_env", train_env)
    if hasattr(base, "seed_episodes"):
        in_flight = int(train_env.batch_size.numel())
        base.seed_episodes(seed, first_episode=0 if env_steps == 0 else episodes + in_flight)
    else:
        train_env.set_seed(seed + env_steps)


def find_batched_env(train_env: Any) -> Any:
    """The csa_lightning `BatchedEnv` under a TorchRL env built by `make_torchrl_env` (None for the lander)."""
    base = getattr(train_env, "base_env", train_env)
    return getattr(base, "env", None)


# ============================================================================ agent
def build_qvalue(in_dim: int, action_dim: int, hidden_sizes: Sequence[int], activation: str):
    """Q(pilot_observation, action) critic (`ValueOperator` over a TorchRL `MLP`)."""
    from torchrl.modules import MLP, ValueOperator

    from csa_lightning.experts.learned import _activation

    net = MLP(
        in_features=int(in_dim) + int(action_dim),
        out_features=1,
        num_cells=[int(h) for h in hidden_sizes],
        activation_class=_activation(activation),
    )
    return ValueOperator(module=net, in_keys=[PILOT_OBS_KEY, "action"])


def _evaluate(
    expert,
    env_name: str,
    episodes: int,
    seed: int,
    batch: int = 300,
    env_kwargs: dict[str, Any] | None = None,
) -> dict[str, float]:
    """Deterministic expert over `episodes` seeded episodes (the project's evaluation seeds).

    `env_kwargs` are the training env's, less what only shapes training (reward mode, the
    curriculum's success tolerance): an expert is judged on the task's own success test.
    """
    from csa_lightning.envs import env_spec, make_batched_env
    from csa_lightning.evaluation import evaluation_seeds, rollout
    from csa_lightning.pilots import make_pilot

    spec = env_spec(env_name)
    seeds = evaluation_seeds(seed, episodes)
    results = {"success": [], "crash": [], "timeout": [], "return": [], "length": []}
    pilot = make_pilot("expert", expert, 0.0, spec.action_low, spec.action_high)
    for start in range(0, episodes, batch):
        chunk = seeds[start : start + batch]
        eval_kwargs = {k: v for k, v in (env_kwargs or {}).items() if k not in ("reward_mode", "success_tolerance")}
        benv = make_batched_env(env_name, len(chunk), **eval_kwargs)
        try:
            res = rollout(benv, pilot, None, 0.0, chunk, pilot_seed=seed)
        finally:
            benv.close()
        results["success"].append(res.success)
        results["crash"].append(res.crash)
        results["timeout"].append(res.timeout)
        results["return"].append(res.episode_return)
        results["length"].append(res.episode_length)
    cat = {k: np.concatenate(v) for k, v in results.items()}
    return {
        "success": float(cat["success"].mean() * 100.0),
        "crash": float(cat["crash"].mean() * 100.0),
        "timeout": float(cat["timeout"].mean() * 100.0),
        "return": float(cat["return"].mean()),
        "length": float(cat["length"].mean()),
        "episodes": int(len(cat["success"])),
    }


# ============================================================================ training
def train_sac(
    env: str = "lander",
    out_dir: str = "runs/lander/expert_sac",
    total_frames: int = 2_000_000,  # predecessor's SAC experts: 2-3M env steps
    seed: int = 0,
    # --- network (predecessor: 2x256 MLPs; TorchRL SAC example: relu, biased softplus scale, lb 0.1)
    hidden_sizes: Sequence[int] = (256, 256),
    activation: str = "relu",
    scale_mapping: str = "biased_softplus_1.0",
    scale_lb: float = 0.1,
    # --- SAC (Haarnoja et al. 2018 defaults: lr 3e-4, gamma 0.99, tau 0.005, batch 256, 1M buffer,
    #     MSE critic loss, target entropy -|A|, one gradient step per env step)
    lr: float = 3e-4,
    gamma: float = 0.99,
    tau: float = 0.005,
    batch_size: int = 256,
    buffer_size: int = 1_000_000,
    loss_function: str = "l2",
    alpha_init: float = 1.0,  # TorchRL SACLoss default
    target_entropy: float | str = "auto",  # "auto" = -action_dim (SAC v2 paper)
    utd_ratio: float = 1.0,  # gradient updates per env step
    # --- collection (SAC paper / SB3 zoo: 10k random steps before learning)
    init_random_frames: int = 10_000,
    learning_starts: int = 10_000,  # replay size before updates start (also after a resume)
    frames_per_batch: int = 1000,
    # --- env: the lander is one gymnasium env; other tasks run `num_envs` BatchedEnv envs
    num_envs: int = 1,
    env_kwargs: dict[str, Any] | None = None,
    # --- reward (see PadShapingReward; lander only)
    reward_shaping: str = "pad",
    off_pad_reward: float = 0.0,
    # --- bookkeeping
    eval_every: int = 50_000,
    eval_episodes: int = 300,
    eval_num_envs: int = 300,  # envs per evaluation batch (ManiSkill on CPU: keep it small, e.g. 10)
    checkpoint_every: int = 25_000,
    log_every: int = 5_000,
    resume: bool = True,
    num_threads: int = 1,
    max_wall_seconds: float | None = None,
) -> dict[str, Any]:
    """Train a SAC expert; returns a summary dict (see the module docstring for the files).

    Args:
        env: task name ("lander", or any registered BatchedEnv task such as "peg", see `make_torchrl_env`).
        out_dir: run folder: ``last.pt``, ``expert.pt`` (best), ``expert_last.pt``, ``tb/``,
            ``eval_history.jsonl``, ``summary.json``.
        total_frames: env steps to train for (counted across resumes).
        seed: torch / env seed; evaluation uses `csa_lightning.evaluation.evaluation_seeds(seed, n)`.
        hidden_sizes: hidden widths of the actor and critic MLPs.
        activation: MLP activation ("relu", "tanh", "elu", "silu").
        scale_mapping: `NormalParamExtractor` scale mapping of the actor.
        scale_lb: lower bound of the actor's (pre-tanh) Gaussian scale.
        lr: Adam learning rate (actor, critics, entropy temperature).
        gamma: discount.
        tau: target-critic soft-update rate (`SoftUpdate(tau=...)`).
        batch_size: replay minibatch size.
        buffer_size: replay capacity (transitions).
        loss_function: critic regression loss ("l2", "smooth_l1", "l1").
        alpha_init: initial entropy temperature.
        target_entropy: entropy target; "auto" = -action_dim.
        utd_ratio: gradient updates per collected env step.
        init_random_frames: uniformly random actions for the first frames of a fresh run.
        learning_starts: no updates until the replay buffer holds this many transitions.
        frames_per_batch: env steps per collector batch (updates run between batches).
        num_envs: envs stepped together (lander: 1).
        env_kwargs: keyword arguments of the task's BatchedEnv (e.g. ``max_episode_steps``,
            ``reward_mode``; default reward ``normalized_dense`` for non-lander tasks).
        reward_shaping: "pad" (re-targeted, see `PadShapingReward`) or "stock".
        off_pad_reward: terminal reward for coming to rest off the pad ("pad" shaping).
        eval_every: env steps between evaluations (also one at the end); 0 disables periodic ones.
        eval_episodes: seeded episodes per evaluation (deterministic actor).
        eval_num_envs: envs per evaluation batch.
        checkpoint_every: env steps between ``last.pt`` checkpoints (also one at the end).
        log_every: env steps between TensorBoard scalar writes.
        resume: continue from ``out_dir/last.pt`` when it exists.
        num_threads: torch intra-op threads.
        max_wall_seconds: stop (checkpoint, evaluate, export) after this much wall time.
    """
    from torch.utils.tensorboard import SummaryWriter
    from torchrl.collectors import Collector
    from torchrl.data import LazyTensorStorage, TensorDictReplayBuffer
    from torchrl.envs.utils import ExplorationType, set_exploration_type
    from torchrl.objectives import SACLoss, SoftUpdate

    import csa_lightning.envs  # noqa: F401  (registers the env)

    t_start = time.perf_counter()
    torch.set_num_threads(int(num_threads))
    os.makedirs(out_dir, exist_ok=True)
    last_path = os.path.join(out_dir, "last.pt")
    hidden_sizes = [int(h) for h in hidden_sizes]
    config = {k: v for k, v in locals().items() if k in _TRAIN_SAC_CONFIG_KEYS}

    ckpt = None
    if resume and os.path.isfile(last_path):
        ckpt = torch.load(last_path, map_location="cpu", weights_only=True)
        if ckpt.get("format") != CHECKPOINT_FORMAT:
            raise ValueError(f"{last_path!r} is not a SAC training checkpoint")
    torch.manual_seed(seed + (0 if ckpt is None else int(ckpt["env_steps"])))
    np.random.seed(seed)

    train_env = make_torchrl_env(env, reward_shaping=reward_shaping, off_pad_reward=off_pad_reward,
                                 num_envs=num_envs, env_kwargs=env_kwargs)
    seed_training_env(train_env, seed, 0 if ckpt is None else int(ckpt["env_steps"]),
                      0 if ckpt is None else int(ckpt["episodes"]))
    action_spec = train_env.action_spec_unbatched
    low, high = action_spec.space.low.clone(), action_spec.space.high.clone()
    obs_dim = int(train_env.observation_spec["observation"].shape[-1])
    goal_dim = int(train_env.observation_spec["goal"].shape[-1])
    action_dim = int(low.numel())
    obs_spec = obs_spec_for(env, obs_dim, goal_dim, low, high)
    arch = {"hidden_sizes": hidden_sizes, "activation": activation, "scale_mapping": scale_mapping, "scale_lb": float(scale_lb)}

    actor = build_actor(obs_dim + goal_dim, low, high, hidden_sizes, activation, scale_mapping, scale_lb)
    qvalue = build_qvalue(obs_dim + goal_dim, action_dim, hidden_sizes, activation)
    with torch.no_grad(), set_exploration_type(ExplorationType.RANDOM):
        fake = train_env.fake_tensordict()
        actor(fake)
        qvalue(fake)

    loss_module = SACLoss(
        actor_network=actor,
        qvalue_network=qvalue,
        num_qvalue_nets=2,
        loss_function=loss_function,
        delay_actor=False,
        delay_qvalue=True,
        alpha_init=alpha_init,
        target_entropy=target_entropy,
        action_spec=action_spec,
    )
    loss_module.make_value_estimator(gamma=gamma)
    target_updater = SoftUpdate(loss_module, tau=tau)
    opt_actor = torch.optim.Adam(loss_module.actor_network_params.flatten_keys().values(), lr=lr)
    opt_critic = torch.optim.Adam(loss_module.qvalue_network_params.flatten_keys().values(), lr=lr)
    opt_alpha = torch.optim.Adam([loss_module.log_alpha], lr=lr)

    env_steps = updates = episodes = 0
    history: list[dict[str, Any]] = []
    best: dict[str, Any] = {"success": -1.0}
    if ckpt is not None:
        loss_module.load_state_dict(ckpt["loss_module"])
        opt_actor.load_state_dict(ckpt["opt_actor"])
        opt_critic.load_state_dict(ckpt["opt_critic"])
        opt_alpha.load_state_dict(ckpt["opt_alpha"])
        env_steps, updates, episodes = int(ckpt["env_steps"]), int(ckpt["updates"]), int(ckpt["episodes"])
        history = [dict(h) for h in ckpt["history"]]
        best = dict(ckpt["best"])
        print(f"[sac] resumed from {last_path} at env step {env_steps} ({updates} updates)", flush=True)

    remaining = int(total_frames) - env_steps
    summary: dict[str, Any] = {"out_dir": out_dir, "resumed_from": None if ckpt is None else env_steps}
    writer = SummaryWriter(os.path.join(out_dir, "tb"))

    def save_checkpoint() -> None:
        atomic_torch_save(
            {
                "format": CHECKPOINT_FORMAT,
                "loss_module": loss_module.state_dict(),
                "opt_actor": opt_actor.state_dict(),
                "opt_critic": opt_critic.state_dict(),
                "opt_alpha": opt_alpha.state_dict(),
                "env_steps": env_steps,
                "updates": updates,
                "episodes": episodes,
                "history": history,
                "best": best,
                "config": config,
                "arch": arch,
                "obs_spec": obs_spec,
            },
            last_path,
        )

    def evaluate_and_export() -> dict[str, Any]:
        nonlocal best
        t0 = time.perf_counter()
        expert = expert_module(actor, obs_spec)
        res = _evaluate(expert, env, eval_episodes, seed, batch=eval_num_envs, env_kwargs=env_kwargs)
        res.update(env_steps=env_steps, updates=updates, eval_seconds=time.perf_counter() - t0,
                   wall_seconds=time.perf_counter() - t_start)
        history.append(res)
        meta = {"env_steps": env_steps, "updates": updates, "eval": dict(res), "config": config}
        export_expert(os.path.join(out_dir, "expert_last.pt"), actor, arch, obs_spec, "sac", meta)
        if res["success"] > best["success"]:
            best = dict(res)
            export_expert(os.path.join(out_dir, "expert.pt"), actor, arch, obs_spec, "sac", meta)
        for key in ("success", "crash", "timeout", "return"):
            writer.add_scalar(f"eval/{key}", res[key], env_steps)
        writer.add_scalar("eval/success_rate", res["success"] / 100.0, env_steps)
        with open(os.path.join(out_dir, "eval_history.jsonl"), "a") as f:
            f.write(json.dumps(res) + "\n")
        print(f"[sac] eval @ {env_steps}: success {res['success']:.1f}% crash {res['crash']:.1f}% "
              f"timeout {res['timeout']:.1f}% return {res['return']:.1f} ({res['eval_seconds']:.1f}s)", flush=True)
        return res

    if remaining <= 0:
        print(f"[sac] {last_path} already at {env_steps} >= total_frames={total_frames}", flush=True)
    else:
        replay = TensorDictReplayBuffer(storage=LazyTensorStorage(int(buffer_size)), batch_size=int(batch_size))
        fresh_random = max(0, int(init_random_frames) - env_steps) if ckpt is None else 0
        collector = Collector(
            train_env,
            actor,
            frames_per_batch=int(frames_per_batch),
            total_frames=remaining,
            init_random_frames=fresh_random or None,
            exploration_type=ExplorationType.RANDOM,
            auto_register_policy_transforms=False,
        )
        recent_success: deque[float] = deque(maxlen=100)
        recent_return: deque[float] = deque(maxlen=100)
        collect_time = train_time = 0.0
        win_frames = win_updates = 0
        win_collect = win_train = 0.0
        last_log = last_eval = last_ckpt = env_steps
        losses_acc: dict[str, float] = {}
        loss_count = 0
        t_batch = time.perf_counter()
        stopped_early = False
        for batch in collector:
            collect_dt = time.perf_counter() - t_batch
            n = batch.numel()
            env_steps += n
            collect_time += collect_dt
            win_collect += collect_dt
            win_frames += n
            flat = batch.reshape(-1)
            replay.extend(flat)
            ended = flat["next", "done"].reshape(-1)
            if ended.any():
                episodes += int(ended.sum())
                recent_return.extend(flat["next", "episode_reward"].reshape(-1)[ended].tolist())
                recent_success.extend(flat["next", "success"].reshape(-1)[ended].float().tolist())

            t_train = time.perf_counter()
            if len(replay) >= learning_starts:
                n_updates = max(1, int(round(n * utd_ratio)))
                for _ in range(n_updates):
                    sample = replay.sample()
                    loss_td = loss_module(sample)
                    loss = loss_td["loss_actor"] + loss_td["loss_qvalue"] + loss_td["loss_alpha"]
                    opt_actor.zero_grad(set_to_none=True)
                    opt_critic.zero_grad(set_to_none=True)
                    opt_alpha.zero_grad(set_to_none=True)
                    loss.backward()
                    opt_actor.step()
                    opt_critic.step()
                    opt_alpha.step()
                    target_updater.step()
                    updates += 1
                    win_updates += 1
                    for key in ("loss_actor", "loss_qvalue", "loss_alpha", "alpha", "entropy"):
                        losses_acc[key] = losses_acc.get(key, 0.0) + float(loss_td[key].detach())
                    loss_count += 1
            train_dt = time.perf_counter() - t_train
            train_time += train_dt
            win_train += train_dt

            if env_steps - last_log >= log_every:
                last_log = env_steps
                if recent_return:
                    writer.add_scalar("charts/episode_return", float(np.mean(recent_return)), env_steps)
                    writer.add_scalar("charts/success_rate", float(np.mean(recent_success)), env_steps)
                writer.add_scalar("charts/env_steps_per_s", win_frames / max(win_collect, 1e-9), env_steps)
                if win_updates:
                    writer.add_scalar("charts/updates_per_s", win_updates / max(win_train, 1e-9), env_steps)
                writer.add_scalar("charts/episodes", episodes, env_steps)
                if loss_count:
                    writer.add_scalar("losses/actor", losses_acc["loss_actor"] / loss_count, env_steps)
                    writer.add_scalar("losses/qvalue", losses_acc["loss_qvalue"] / loss_count, env_steps)
                    writer.add_scalar("losses/alpha", losses_acc["loss_alpha"] / loss_count, env_steps)
                    writer.add_scalar("losses/alpha_value", losses_acc["alpha"] / loss_count, env_steps)
                    writer.add_scalar("losses/entropy", losses_acc["entropy"] / loss_count, env_steps)
                print(
                    f"[sac] step {env_steps} upd {updates} ep {episodes} "
                    f"ret {np.mean(recent_return) if recent_return else float('nan'):.1f} "
                    f"succ {np.mean(recent_success) if recent_success else float('nan'):.2f} "
                    f"env/s {win_frames / max(win_collect, 1e-9):.0f} upd/s {win_updates / max(win_train, 1e-9):.0f} "
                    + (f"q {losses_acc['loss_qvalue'] / loss_count:.3f} alpha {losses_acc['alpha'] / loss_count:.4f}" if loss_count else ""),
                    flush=True,
                )
                writer.flush()
                losses_acc, loss_count = {}, 0
                win_frames = win_updates = 0
                win_collect = win_train = 0.0

            out_of_time = max_wall_seconds is not None and time.perf_counter() - t_start >= max_wall_seconds
            if eval_every and env_steps - last_eval >= eval_every and env_steps < total_frames and not out_of_time:
                last_eval = env_steps
                evaluate_and_export()
            if env_steps - last_ckpt >= checkpoint_every:
                last_ckpt = env_steps
                save_checkpoint()
            if out_of_time:
                stopped_early = True
                print(f"[sac] max_wall_seconds={max_wall_seconds} reached at env step {env_steps}", flush=True)
                break
            t_batch = time.perf_counter()
        collector.shutdown()
        summary.update(
            stopped_early=stopped_early,
            env_steps_per_s=(env_steps - (0 if ckpt is None else int(ckpt["env_steps"]))) / max(collect_time, 1e-9),
            updates_per_s=(updates - (0 if ckpt is None else int(ckpt["updates"]))) / max(train_time, 1e-9),
        )
        save_checkpoint()
    if not history or history[-1]["env_steps"] != env_steps:
        evaluate_and_export()
        save_checkpoint()
    train_env.close()
    writer.close()
    summary.update(
        env_steps=env_steps,
        updates=updates,
        episodes=episodes,
        final_eval=history[-1],
        best_eval=best,
        history=history,
        expert_path=os.path.join(out_dir, "expert.pt"),
        checkpoint_path=last_path,
        wall_seconds=time.perf_counter() - t_start,
    )
    with open(os.path.join(out_dir, "summary.json"), "w") as f:
        json.dump(summary, f, indent=2)
    return summary


_TRAIN_SAC_CONFIG_KEYS = frozenset(
    "env out_dir total_frames seed hidden_sizes activation scale_mapping scale_lb lr gamma tau batch_size "
    "buffer_size loss_function alpha_init target_entropy utd_ratio init_random_frames learning_starts "
    "frames_per_batch num_envs env_kwargs reward_shaping off_pad_reward eval_every eval_episodes eval_num_envs "
    "checkpoint_every log_every".split()
)

__all__ = ["PadShapingReward", "build_qvalue", "make_lander_gym_env", "make_torchrl_env", "train_sac"]
