"""PPO expert trainer (TorchRL `ClipPPOLoss` + `GAE`) and a success-tolerance curriculum.

Written against any TorchRL env whose observation holds ``"observation"`` and ``"goal"`` and
whose transforms provide ``"pilot_observation"`` (their concatenation in the order
`csa_lightning.experts.learned.PILOT_OBS_IN_KEYS`, via `CatTensors(..., sort=False)`),
``("next", "episode_reward")`` (`RewardSum`) and optionally a ``("next", "success")`` flag:
``env="lander"`` builds one with `csa_lightning.experts.sac.make_torchrl_env`; any other task
passes ``env_fn`` (a zero-argument callable returning the TorchRL env; e.g. a `GymWrapper` over the
ManiSkill charger env with the same transforms). The trained actor is the same TanhNormal
architecture as the SAC expert, so the exported ``expert.pt`` loads with
`csa_lightning.experts.learned.load_learned_expert`.

`CurriculumSchedule` shrinks a success tolerance (e.g. the charger's plug-in distance, 18 mm ->
5 mm) either on a fixed schedule of env steps ("linear" / "exponential") or whenever the recent
training success rate reaches a threshold ("success"). `train_ppo` logs the tolerance in force
(``curriculum/tolerance``) and hands every new value to ``curriculum_setter(env, tolerance)``,
which the task provides (how a tolerance reaches the simulator is task specific).
"""

from __future__ import annotations

import json
import math
import os
import time
from collections import deque
from dataclasses import asdict, dataclass
from typing import Any, Callable, Sequence

import numpy as np
import torch

from csa_lightning.experts.learned import (
    PILOT_OBS_KEY,
    atomic_torch_save,
    build_actor,
    expert_module,
    export_expert,
    obs_spec_for,
)

CHECKPOINT_FORMAT = "csa_lightning.ppo_checkpoint/v1"
CURRICULUM_MODES = ("linear", "exponential", "success")


# ============================================================================ curriculum
@dataclass
class CurriculumSchedule:
    """A tolerance that shrinks from `start` to `end` (never below `end`).

    Modes:
        * ``"linear"``: hold `start` for `warmup_steps` env steps, then interpolate linearly to
          `end` over `duration_steps`.
        * ``"exponential"``: same timing, geometric interpolation (constant ratio per step).
        * ``"success"``: multiply by `shrink_factor` (clipped at `end`) each time the success rate
          passed to `update` is >= `success_threshold`, at most once per `patience_steps` env
          steps, and not before `warmup_steps`.

    `update(step, success_rate)` returns the tolerance in force after env step `step`;
    `value` is the current tolerance. `state_dict()` / `load_state_dict()` resume it.
    """

    start: float = 0.018
    end: float = 0.005
    mode: str = "success"
    warmup_steps: int = 0
    duration_steps: int = 1_000_000
    success_threshold: float = 0.8
    shrink_factor: float = 0.8
    patience_steps: int = 0

    def __post_init__(self) -> None:
        if self.mode not in CURRICULUM_MODES:
            raise ValueError(f"curriculum mode must be one of {CURRICULUM_MODES}, got {self.mode!r}")
        if not (self.start > 0 and self.end > 0):
            raise ValueError(f"curriculum start and end must be > 0, got {self.start}, {self.end}")
        if self.end > self.start:
            raise ValueError(f"curriculum end ({self.end}) must be <= start ({self.start}): it shrinks")
        if not 0.0 < self.shrink_factor < 1.0:
            raise ValueError(f"shrink_factor must be in (0, 1), got {self.shrink_factor}")
        if self.duration_steps < 1:
            raise ValueError(f"duration_steps must be >= 1, got {self.duration_steps}")
        self.value = float(self.start)
        self.num_shrinks = 0
        self.last_shrink_step: int | None = None

    @property
    def done(self) -> bool:
        return self.value <= self.end

    def value_at(self, step: int) -> float:
        """Tolerance of the time-based modes at env step `step`."""
        frac = min(max((step - self.warmup_steps) / self.duration_steps, 0.0), 1.0)
        if frac >= 1.0:
            return float(self.end)
        if self.mode == "linear":
            return self.start + (self.end - self.start) * frac
        if self.mode == "exponential":
            return self.start * (self.end / self.start) ** frac
        raise ValueError("value_at() is only defined for the time-based modes")

    def update(self, step: int, success_rate: float | None = None) -> float:
        if self.mode in ("linear", "exponential"):
            self.value = float(self.value_at(step))
            return self.value
        if (
            success_rate is not None
            and not self.done
            and step >= self.warmup_steps
            and success_rate >= self.success_threshold
            and (self.last_shrink_step is None or step - self.last_shrink_step >= self.patience_steps)
        ):
            self.value = float(max(self.end, self.value * self.shrink_factor))
            self.num_shrinks += 1
            self.last_shrink_step = int(step)
        return self.value

    def state_dict(self) -> dict[str, Any]:
        return {"config": asdict(self), "value": self.value, "num_shrinks": self.num_shrinks,
                "last_shrink_step": self.last_shrink_step}

    def load_state_dict(self, state: dict[str, Any]) -> None:
        self.value = float(state["value"])
        self.num_shrinks = int(state["num_shrinks"])
        self.last_shrink_step = None if state["last_shrink_step"] is None else int(state["last_shrink_step"])


# ============================================================================ training
def build_value(in_dim: int, hidden_sizes: Sequence[int], activation: str):
    """State-value critic V(pilot_observation) (`ValueOperator` over a TorchRL `MLP`)."""
    from torchrl.modules import MLP, ValueOperator

    from csa_lightning.experts.learned import _activation

    net = MLP(in_features=int(in_dim), out_features=1, num_cells=[int(h) for h in hidden_sizes],
              activation_class=_activation(activation))
    return ValueOperator(module=net, in_keys=[PILOT_OBS_KEY])


def train_ppo(
    env: str = "lander",
    out_dir: str = "runs/lander/expert_ppo",
    total_frames: int = 5_000_000,
    seed: int = 0,
    env_fn: Callable[[], Any] | None = None,
    num_envs: int = 1,
    env_kwargs: dict[str, Any] | None = None,
    # --- network (Schulman et al. 2017 MuJoCo: 2x64 tanh; larger widths are common for robots)
    hidden_sizes: Sequence[int] = (256, 256),
    activation: str = "tanh",
    scale_mapping: str = "biased_softplus_1.0",
    scale_lb: float = 1e-4,
    # --- PPO (Schulman et al. 2017 / TorchRL PPO MuJoCo example: lr 3e-4, gamma 0.99, lambda 0.95,
    #     clip 0.2, 10 epochs, 64-sample minibatches of 2048-step rollouts)
    lr: float = 3e-4,
    gamma: float = 0.99,
    gae_lambda: float = 0.95,
    clip_epsilon: float = 0.2,
    ppo_epochs: int = 10,
    frames_per_batch: int = 2048,
    minibatch_size: int = 64,
    entropy_coeff: float = 0.0,
    critic_coeff: float = 0.5,
    loss_critic_type: str = "l2",
    max_grad_norm: float = 0.5,
    normalize_advantage: bool = True,
    anneal_lr: bool = False,
    # --- curriculum on a success tolerance (None: no curriculum)
    curriculum: CurriculumSchedule | dict[str, Any] | None = None,
    curriculum_setter: Callable[[Any, float], None] | None = None,
    curriculum_window: int = 100,
    # --- bookkeeping
    eval_every: int = 100_000,
    eval_episodes: int = 300,
    eval_num_envs: int = 300,  # envs per evaluation batch (ManiSkill on CPU: keep it small, e.g. 10)
    checkpoint_every: int = 50_000,
    log_every: int = 10_000,
    resume: bool = True,
    num_threads: int = 1,
    max_wall_seconds: float | None = None,
) -> dict[str, Any]:
    """Train a PPO expert; writes ``last.pt``, ``expert.pt`` (best), ``expert_last.pt``, ``tb/``.

    Args:
        env: task name (evaluation uses ``csa_lightning.envs.make_batched_env(env, n)``; the
            training env is `make_torchrl_env(env)` unless `env_fn` is given).
        out_dir: run folder.
        total_frames: env steps to train for (counted across resumes).
        seed: torch / env seed.
        env_fn: zero-argument factory of the TorchRL training env (see the module docstring);
            default `make_torchrl_env(env, num_envs=num_envs, env_kwargs=env_kwargs)`.
        num_envs: envs stepped together when `env_fn` is not given (lander: 1).
        env_kwargs: keyword arguments of the task's BatchedEnv when `env_fn` is not given.
        hidden_sizes: hidden widths of the actor and critic MLPs.
        activation: MLP activation.
        scale_mapping: `NormalParamExtractor` scale mapping of the actor.
        scale_lb: lower bound of the actor's Gaussian scale.
        lr: Adam learning rate.
        gamma: discount.
        gae_lambda: GAE lambda.
        clip_epsilon: PPO ratio clip.
        ppo_epochs: passes over each rollout batch.
        frames_per_batch: env steps per rollout batch.
        minibatch_size: minibatch size of the PPO epochs.
        entropy_coeff: entropy bonus weight (0 disables the bonus).
        critic_coeff: value-loss weight.
        loss_critic_type: "l2", "smooth_l1" or "l1".
        max_grad_norm: gradient-norm clip.
        normalize_advantage: normalise advantages per minibatch.
        anneal_lr: linearly anneal the learning rate to 0 over `total_frames`.
        curriculum: success-tolerance schedule (`CurriculumSchedule`, or its fields as a dict
            from a config), or None.
        curriculum_setter: ``f(train_env, tolerance)`` applying a new tolerance to the env;
            default: the `set_success_tolerance` of the BatchedEnv under a `make_torchrl_env` env
            (the charger has one); a curriculum without either is an error.
        curriculum_window: training episodes in the success rate fed to the curriculum.
        eval_every: env steps between evaluations (also one at the end); 0 disables them.
        eval_episodes: seeded episodes per evaluation (deterministic actor).
        eval_num_envs: envs per evaluation batch.
        checkpoint_every: env steps between ``last.pt`` checkpoints.
        log_every: env steps between TensorBoard writes.
        resume: continue from ``out_dir/last.pt`` when it exists.
        num_threads: torch intra-op threads.
        max_wall_seconds: stop (checkpoint, evaluate, export) after this much wall time.
    """
    from torch.utils.tensorboard import SummaryWriter
    from torchrl.collectors import Collector
    from torchrl.data import LazyTensorStorage, TensorDictReplayBuffer
    from torchrl.data.replay_buffers.samplers import SamplerWithoutReplacement
    from torchrl.envs.utils import ExplorationType, set_exploration_type
    from torchrl.objectives import ClipPPOLoss
    from torchrl.objectives.value import GAE

    from csa_lightning.envs import available_envs
    from csa_lightning.experts.sac import _evaluate, find_batched_env, make_torchrl_env, seed_training_env

    t_start = time.perf_counter()
    torch.set_num_threads(int(num_threads))
    os.makedirs(out_dir, exist_ok=True)
    last_path = os.path.join(out_dir, "last.pt")
    hidden_sizes = [int(h) for h in hidden_sizes]
    if frames_per_batch % minibatch_size:
        raise ValueError(f"frames_per_batch ({frames_per_batch}) must be a multiple of minibatch_size ({minibatch_size})")

    ckpt = None
    if resume and os.path.isfile(last_path):
        ckpt = torch.load(last_path, map_location="cpu", weights_only=True)
        if ckpt.get("format") != CHECKPOINT_FORMAT:
            raise ValueError(f"{last_path!r} is not a PPO training checkpoint")
    start_steps = 0 if ckpt is None else int(ckpt["env_steps"])
    torch.manual_seed(seed + start_steps)

    if isinstance(curriculum, dict):
        curriculum = CurriculumSchedule(**curriculum)
    train_env = env_fn() if env_fn is not None else make_torchrl_env(env, num_envs=num_envs, env_kwargs=env_kwargs)
    seed_training_env(train_env, seed, start_steps, 0 if ckpt is None else int(ckpt["episodes"]))
    if curriculum is not None and curriculum_setter is None:
        batched = find_batched_env(train_env)
        if batched is None or not hasattr(batched, "set_success_tolerance"):
            raise ValueError(
                f"a curriculum needs a success tolerance to shrink, and the {env!r} training env has no "
                "set_success_tolerance(): pass curriculum_setter=f(train_env, tolerance), or drop the curriculum"
            )

        def curriculum_setter(_env: Any, tolerance: float) -> None:
            batched.set_success_tolerance(tolerance)

    action_spec = train_env.action_spec_unbatched
    low, high = action_spec.space.low.clone(), action_spec.space.high.clone()
    obs_dim = int(train_env.observation_spec["observation"].shape[-1])
    goal_dim = int(train_env.observation_spec["goal"].shape[-1]) if "goal" in train_env.observation_spec.keys() else 0
    obs_spec = obs_spec_for(env, obs_dim, goal_dim, low, high)
    arch = {"hidden_sizes": hidden_sizes, "activation": activation, "scale_mapping": scale_mapping, "scale_lb": float(scale_lb)}

    actor = build_actor(obs_dim + goal_dim, low, high, hidden_sizes, activation, scale_mapping, scale_lb, return_log_prob=True)
    critic = build_value(obs_dim + goal_dim, hidden_sizes, activation)
    with torch.no_grad(), set_exploration_type(ExplorationType.RANDOM):
        fake = train_env.fake_tensordict()
        actor(fake)
        critic(fake)
    advantage = GAE(gamma=gamma, lmbda=gae_lambda, value_network=critic, average_gae=False)
    loss_module = ClipPPOLoss(
        actor_network=actor,
        critic_network=critic,
        clip_epsilon=clip_epsilon,
        entropy_bonus=entropy_coeff > 0,
        entropy_coeff=entropy_coeff if entropy_coeff > 0 else None,
        critic_coeff=critic_coeff,
        loss_critic_type=loss_critic_type,
        normalize_advantage=normalize_advantage,
    )
    optim = torch.optim.Adam(loss_module.parameters(), lr=lr, eps=1e-5)

    env_steps = updates = episodes = start_updates = 0
    history: list[dict[str, Any]] = []
    best: dict[str, Any] = {"success": -1.0}
    if ckpt is not None:
        loss_module.load_state_dict(ckpt["loss_module"])
        optim.load_state_dict(ckpt["optim"])
        env_steps, updates, episodes = int(ckpt["env_steps"]), int(ckpt["updates"]), int(ckpt["episodes"])
        history = [dict(h) for h in ckpt["history"]]
        best = dict(ckpt["best"])
        if curriculum is not None and ckpt.get("curriculum") is not None:
            curriculum.load_state_dict(ckpt["curriculum"])
        print(f"[ppo] resumed from {last_path} at env step {env_steps}", flush=True)
    start_updates = updates
    if curriculum is not None and curriculum_setter is not None:
        curriculum_setter(train_env, curriculum.value)

    writer = SummaryWriter(os.path.join(out_dir, "tb"))
    can_evaluate = env in available_envs()

    def save_checkpoint() -> None:
        atomic_torch_save(
            {
                "format": CHECKPOINT_FORMAT,
                "loss_module": loss_module.state_dict(),
                "optim": optim.state_dict(),
                "env_steps": env_steps,
                "updates": updates,
                "episodes": episodes,
                "history": history,
                "best": best,
                "curriculum": None if curriculum is None else curriculum.state_dict(),
                "arch": arch,
                "obs_spec": obs_spec,
            },
            last_path,
        )

    def evaluate_and_export() -> dict[str, Any] | None:
        nonlocal best
        meta: dict[str, Any] = {"env_steps": env_steps, "updates": updates}
        if curriculum is not None:
            meta["tolerance"] = curriculum.value
        res = None
        if can_evaluate and eval_episodes > 0:
            t0 = time.perf_counter()
            res = _evaluate(expert_module(actor, obs_spec), env, eval_episodes, seed, batch=eval_num_envs,
                            env_kwargs=None if env_fn is not None else env_kwargs)
            res.update(env_steps=env_steps, updates=updates, eval_seconds=time.perf_counter() - t0)
            history.append(res)
            meta["eval"] = dict(res)
            for key in ("success", "crash", "timeout", "return"):
                writer.add_scalar(f"eval/{key}", res[key], env_steps)
            print(f"[ppo] eval @ {env_steps}: success {res['success']:.1f}% crash {res['crash']:.1f}%", flush=True)
        export_expert(os.path.join(out_dir, "expert_last.pt"), actor, arch, obs_spec, "ppo", meta)
        if res is None or res["success"] > best["success"]:
            if res is not None:
                best = dict(res)
            export_expert(os.path.join(out_dir, "expert.pt"), actor, arch, obs_spec, "ppo", meta)
        return res

    summary: dict[str, Any] = {"out_dir": out_dir, "resumed_from": None if ckpt is None else start_steps}
    remaining = int(total_frames) - env_steps
    collect_time = train_time = 0.0
    if remaining > 0:
        collector = Collector(
            train_env,
            actor,
            frames_per_batch=int(frames_per_batch),
            total_frames=int(math.ceil(remaining / frames_per_batch) * frames_per_batch),
            exploration_type=ExplorationType.RANDOM,
            auto_register_policy_transforms=False,
        )
        buffer = TensorDictReplayBuffer(
            storage=LazyTensorStorage(int(frames_per_batch)),
            sampler=SamplerWithoutReplacement(),
            batch_size=int(minibatch_size),
        )
        total_updates = max(1, (int(total_frames) // frames_per_batch) * ppo_epochs * (frames_per_batch // minibatch_size))
        recent_success: deque[float] = deque(maxlen=int(curriculum_window))
        recent_return: deque[float] = deque(maxlen=100)
        last_log = last_eval = last_ckpt = env_steps
        stopped_early = False
        t_batch = time.perf_counter()
        for batch in collector:
            collect_time += time.perf_counter() - t_batch
            env_steps += batch.numel()
            done = batch["next", "done"].reshape(-1)
            if done.any():
                episodes += int(done.sum())
                recent_return.extend(batch["next", "episode_reward"].reshape(-1)[done].tolist())
                if ("next", "success") in batch.keys(include_nested=True):
                    recent_success.extend(batch["next", "success"].reshape(-1)[done].float().tolist())

            t_train = time.perf_counter()
            stats = {"loss_objective": 0.0, "loss_critic": 0.0, "loss_entropy": 0.0}
            n_mb = 0
            for _ in range(ppo_epochs):
                with torch.no_grad():
                    advantage(batch)
                buffer.empty()
                buffer.extend(batch.reshape(-1))
                for mb in buffer:
                    if anneal_lr:
                        for group in optim.param_groups:
                            group["lr"] = lr * max(0.0, 1.0 - updates / total_updates)
                    loss_td = loss_module(mb)
                    loss = loss_td["loss_objective"] + loss_td["loss_critic"]
                    if "loss_entropy" in loss_td.keys():
                        loss = loss + loss_td["loss_entropy"]
                    optim.zero_grad(set_to_none=True)
                    loss.backward()
                    torch.nn.utils.clip_grad_norm_(loss_module.parameters(), max_grad_norm)
                    optim.step()
                    updates += 1
                    n_mb += 1
                    for key in stats:
                        if key in loss_td.keys():
                            stats[key] += float(loss_td[key].detach())
            train_time += time.perf_counter() - t_train

            if curriculum is not None:
                old = curriculum.value
                rate = float(np.mean(recent_success)) if len(recent_success) >= recent_success.maxlen else None
                new = curriculum.update(env_steps, rate)
                if new != old:
                    if curriculum_setter is not None:
                        curriculum_setter(train_env, new)
                    recent_success.clear()  # judge the new tolerance on its own episodes
                    print(f"[ppo] curriculum tolerance {old:.5g} -> {new:.5g} at env step {env_steps}", flush=True)
                writer.add_scalar("curriculum/tolerance", curriculum.value, env_steps)

            if env_steps - last_log >= log_every:
                last_log = env_steps
                if recent_return:
                    writer.add_scalar("charts/episode_return", float(np.mean(recent_return)), env_steps)
                if recent_success:
                    writer.add_scalar("charts/success_rate", float(np.mean(recent_success)), env_steps)
                steps_per_s = (env_steps - start_steps) / max(collect_time, 1e-9)  # this process's steps only
                updates_per_s = (updates - start_updates) / max(train_time, 1e-9)
                writer.add_scalar("charts/env_steps_per_s", steps_per_s, env_steps)
                writer.add_scalar("charts/updates_per_s", updates_per_s, env_steps)
                for key, val in stats.items():
                    writer.add_scalar(f"losses/{key.removeprefix('loss_')}", val / max(n_mb, 1), env_steps)
                print(f"[ppo] step {env_steps} upd {updates} ep {episodes} "
                      f"ret {np.mean(recent_return) if recent_return else float('nan'):.2f} "
                      f"succ {np.mean(recent_success) if recent_success else float('nan'):.2f} "
                      + (f"tol {curriculum.value:.4g} " if curriculum is not None else "")
                      + f"env/s {steps_per_s:.0f} upd/s {updates_per_s:.0f}", flush=True)
                writer.flush()
            out_of_time = max_wall_seconds is not None and time.perf_counter() - t_start >= max_wall_seconds
            if eval_every and env_steps - last_eval >= eval_every and env_steps < total_frames and not out_of_time:
                last_eval = env_steps
                evaluate_and_export()
            if env_steps - last_ckpt >= checkpoint_every:
                last_ckpt = env_steps
                save_checkpoint()
            if out_of_time:
                stopped_early = True
                break
            t_batch = time.perf_counter()
        collector.shutdown()
        summary.update(stopped_early=stopped_early)
        save_checkpoint()
    evaluate_and_export()
    save_checkpoint()
    train_env.close()
    writer.close()
    summary.update(
        env_steps=env_steps,
        updates=updates,
        episodes=episodes,
        env_steps_per_s=(env_steps - start_steps) / max(collect_time, 1e-9),
        updates_per_s=(updates - start_updates) / max(train_time, 1e-9) if train_time else 0.0,
        final_eval=history[-1] if history else None,
        best_eval=best if history else None,
        history=history,
        tolerance=None if curriculum is None else curriculum.value,
        expert_path=os.path.join(out_dir, "expert.pt"),
        checkpoint_path=last_path,
        wall_seconds=time.perf_counter() - t_start,
    )
    with open(os.path.join(out_dir, "summary.json"), "w") as f:
        json.dump(summary, f, indent=2)
    return summary


__all__ = ["CURRICULUM_MODES", "CurriculumSchedule", "build_value", "train_ppo"]
