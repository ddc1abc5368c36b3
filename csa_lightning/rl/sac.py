"""Soft Actor-Critic expert (Haarnoja et al. 2018), after TorchRL's sota-implementations/sac.

TorchRL parts: `SACLoss` (two Q-nets, automatic tuning of the entropy temperature, TorchRL's
``alpha``) + `SoftUpdate` target critics, a `TensorDictReplayBuffer` on `LazyTensorStorage`, one
optimiser over actor, critics and temperature (`group_optimizers`). Envs, the run shell (resume,
checkpoints, evaluation, export) and the networks are shared with PPO: `csa_lightning.rl.envs`,
`csa_lightning.rl.loop`, `csa_lightning.rl.nets`.

``out_dir/last.pt`` holds the loss module (actor, critics, target critics, log temperature), the
optimiser and the run's counters, not the replay buffer: a resumed run refills `learning_starts`
transitions from the current policy before it updates again.
"""

from __future__ import annotations

from typing import Any, Sequence

import torch
from tensordict import TensorDictBase
from torchrl.data import LazyTensorStorage, TensorDictReplayBuffer, TensorSpec
from torchrl.modules import ProbabilisticActor, ValueOperator
from torchrl.objectives import SACLoss, SoftUpdate, group_optimizers

from csa_lightning.rl.envs import agent_spaces, make_torchrl_env
from csa_lightning.rl.loop import Run, RunSettings, total_loss, trainer_config
from csa_lightning.rl.nets import check_on_env, critic, make_actor

CHECKPOINT_FORMAT = "csa_lightning.sac_checkpoint/v2"  # v2: one grouped optimiser (v1 had three)
CADENCE = {"eval_every": 50_000, "checkpoint_every": 25_000, "log_every": 5_000}  # env steps
LOGGED = ("loss_actor", "loss_qvalue", "loss_alpha", "alpha", "entropy")  # alpha: the temperature


def make_loss_module(
    actor: ProbabilisticActor,
    qvalue: ValueOperator,
    action_spec: TensorSpec,
    loss_function: str,
    temperature_init: float,
    target_entropy: float | str,
    discount: float,
) -> SACLoss:
    """TorchRL's `SACLoss` as its SAC example builds it: two Q-nets with target copies, the actor
    undelayed, the temperature tuned toward `target_entropy`."""
    loss_module = SACLoss(
        actor_network=actor,
        qvalue_network=qvalue,
        num_qvalue_nets=2,
        loss_function=loss_function,
        delay_actor=False,
        delay_qvalue=True,
        alpha_init=temperature_init,
        target_entropy=target_entropy,
        action_spec=action_spec,
    )
    loss_module.make_value_estimator(gamma=discount)
    return loss_module


def make_optimizer(loss_module: SACLoss, lr: float) -> torch.optim.Optimizer:
    """Adam for actor, critics and log-temperature, grouped into one step (as TorchRL's example)."""
    return group_optimizers(
        torch.optim.Adam(loss_module.actor_network_params.flatten_keys().values(), lr=lr),
        torch.optim.Adam(loss_module.qvalue_network_params.flatten_keys().values(), lr=lr),
        torch.optim.Adam([loss_module.log_alpha], lr=lr),
    )


def train_sac(
    env: str = "lander",
    out_dir: str = "runs/lander/expert_sac",
    total_frames: int = 2_000_000,  # predecessor's SAC experts: 2-3M env steps
    seed: int = 0,
    # network (predecessor: 2x256 MLPs; TorchRL SAC example: relu, biased softplus scale, lb 0.1)
    hidden_sizes: Sequence[int] = (256, 256),
    activation: str = "relu",
    scale_mapping: str = "biased_softplus_1.0",
    scale_lb: float = 0.1,
    # SAC (Haarnoja et al. 2018: lr 3e-4, discount 0.99, tau 0.005, batch 256, 1M buffer, MSE
    # critic loss, target entropy -|A|, one gradient step per env step)
    lr: float = 3e-4,
    discount: float = 0.99,
    tau: float = 0.005,
    batch_size: int = 256,
    buffer_size: int = 1_000_000,
    loss_function: str = "l2",
    target_entropy: float | str = "auto",  # "auto" = -action_dim (SAC v2 paper)
    temperature_init: float = 1.0,  # TorchRL SACLoss default (its alpha_init)
    utd_ratio: float = 1.0,
    # collection (SAC paper / SB3 zoo: 10k random steps before learning)
    init_random_frames: int = 10_000,
    learning_starts: int = 10_000,  # replay size before updates start (also after a resume)
    frames_per_batch: int = 1000,
    env_kwargs: dict[str, Any] | None = None,
    num_envs: int = 1,
    # the lander's reward (see `csa_lightning.rl.envs.PadShapingReward`)
    reward_shaping: str = "pad",
    off_pad_reward: float = 0.0,
    **settings: Any,
) -> dict[str, Any]:
    """Train a SAC expert in `out_dir`; returns the run's summary (see `csa_lightning.rl.loop`).

    Args:
        env: task name ("lander", "peg", or any registered BatchedEnv task).
        out_dir: run folder: ``last.pt``, ``expert.pt`` (best), ``expert_last.pt``, ``tb/``,
            ``eval_history.jsonl``, ``summary.json``.
        total_frames: env steps to train for (counted across resumes).
        seed: pipeline seed: torch seed, and the ``rl_train`` / ``rl_eval`` episode streams.
        hidden_sizes, activation: actor and critic MLPs.
        scale_mapping, scale_lb: the actor's `NormalParamExtractor` (lower bound of the pre-tanh scale).
        lr: Adam learning rate of actor, critics and temperature.
        discount: reward discount (TorchRL's ``gamma``).
        tau: target-critic soft-update rate (`SoftUpdate(tau=...)`).
        batch_size, buffer_size: replay minibatch and capacity (transitions).
        loss_function: critic regression loss ("l2", "smooth_l1", "l1").
        target_entropy: entropy target of the temperature tuning; "auto" = -action_dim.
        temperature_init: initial entropy temperature.
        utd_ratio: gradient updates per collected env step.
        init_random_frames: uniformly random actions for the first frames of a fresh run.
        learning_starts: no updates until the replay buffer holds this many transitions.
        frames_per_batch: env steps per collector batch (updates run between batches).
        env_kwargs: the task's BatchedEnv keywords (``max_episode_steps``, ``reward_mode``, ...).
        num_envs: envs stepped together.
        reward_shaping: lander only: "pad" (re-targeted) or "stock".
        off_pad_reward: lander only: terminal reward for coming to rest off the pad.
        **settings: the run shell's `RunSettings` (eval_every, eval_episodes, eval_num_envs,
            checkpoint_every, log_every, resume, num_threads, max_wall_seconds).
    """
    config = trainer_config(locals())  # first: only the arguments are local yet
    run = Run("sac", CHECKPOINT_FORMAT, env, out_dir, total_frames, seed, RunSettings.parse(CADENCE, settings), config)
    train_env = make_torchrl_env(env, reward_shaping=reward_shaping, off_pad_reward=off_pad_reward,
                                 num_envs=num_envs, env_kwargs=env_kwargs)
    run.seed_env(train_env)
    spaces = agent_spaces(train_env, env)
    actor, arch = make_actor(spaces, hidden_sizes, activation, scale_mapping, scale_lb)
    qvalue = critic(spaces.in_dim, hidden_sizes, activation, action_dim=spaces.action_dim)
    check_on_env(train_env, actor, qvalue)

    loss_module = make_loss_module(actor, qvalue, spaces.action_spec, loss_function, temperature_init,
                                   target_entropy, discount)
    target_updater = SoftUpdate(loss_module, tau=tau)
    optim = make_optimizer(loss_module, lr)
    run.track(loss_module=loss_module, optim=optim)
    run.policy(actor, arch, spaces.obs_spec)
    replay = TensorDictReplayBuffer(storage=LazyTensorStorage(int(buffer_size)), batch_size=int(batch_size))

    def update(batch: TensorDictBase) -> TensorDictBase | None:
        """Store the batch, then `utd_ratio` gradient steps per new transition once warm."""
        replay.extend(batch.reshape(-1))
        if len(replay) < learning_starts:
            return None
        losses = []
        for _ in range(max(1, round(batch.numel() * utd_ratio))):
            loss_td = loss_module(replay.sample())
            optim.zero_grad(set_to_none=True)
            total_loss(loss_td).backward()
            optim.step()
            target_updater.step()
            losses.append(loss_td.select(*LOGGED).detach())
        return torch.stack(losses)

    run.train(train_env, update, frames_per_batch, init_random_frames)
    return run.finish(train_env)


__all__ = ["CADENCE", "CHECKPOINT_FORMAT", "make_loss_module", "make_optimizer", "train_sac"]
