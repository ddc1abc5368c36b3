"""PPO expert (Schulman et al. 2017), after TorchRL's sota-implementations/ppo (MuJoCo), with a
success-tolerance curriculum (the charger, paper sec. 4.2).

TorchRL parts: `GAE` advantages, `ClipPPOLoss`, minibatches drawn without replacement from a
`TensorDictReplayBuffer` holding one rollout batch. The training env is `make_torchrl_env(env)`
unless `env_fn` gives one (any TorchRL env with ``"observation"``, ``"goal"``,
``"pilot_observation"`` and ``("next", "episode_reward")``, e.g. other transforms over a task).
The actor is the SAC expert's TanhNormal architecture, so ``expert.pt`` loads with
`csa_lightning.experts.learned.load_learned_expert`. The curriculum (`csa_lightning.rl.curriculum`)
is checkpointed with the run and its tolerance logged as ``curriculum/tolerance``.
"""

from __future__ import annotations

from typing import Any, Callable, Sequence

import torch
from tensordict import TensorDictBase
from torchrl.data import LazyTensorStorage, TensorDictReplayBuffer
from torchrl.data.replay_buffers.samplers import SamplerWithoutReplacement
from torchrl.envs import EnvBase
from torchrl.modules import ProbabilisticActor, ValueOperator
from torchrl.objectives import ClipPPOLoss
from torchrl.objectives.value import GAE

from csa_lightning.rl.curriculum import CURRICULUM_MODES, Curriculum, CurriculumSchedule
from csa_lightning.rl.envs import agent_spaces, make_torchrl_env
from csa_lightning.rl.loop import Run, RunSettings, total_loss, trainer_config
from csa_lightning.rl.nets import check_on_env, critic, make_actor

CHECKPOINT_FORMAT = "csa_lightning.ppo_checkpoint/v1"
CADENCE = {"eval_every": 100_000, "checkpoint_every": 50_000, "log_every": 10_000}  # env steps


def make_loss_module(
    actor: ProbabilisticActor,
    value: ValueOperator,
    clip_epsilon: float,
    entropy_coeff: float,
    critic_coeff: float,
    loss_critic_type: str,
    normalize_advantage: bool,
) -> ClipPPOLoss:
    """TorchRL's `ClipPPOLoss`; an entropy bonus only when its weight is positive."""
    return ClipPPOLoss(
        actor_network=actor,
        critic_network=value,
        clip_epsilon=clip_epsilon,
        entropy_bonus=entropy_coeff > 0,
        entropy_coeff=entropy_coeff if entropy_coeff > 0 else None,
        critic_coeff=critic_coeff,
        loss_critic_type=loss_critic_type,
        normalize_advantage=normalize_advantage,
    )


def train_ppo(
    env: str = "lander",
    out_dir: str = "runs/lander/expert_ppo",
    total_frames: int = 5_000_000,
    seed: int = 0,
    env_fn: Callable[[], EnvBase] | None = None,
    num_envs: int = 1,
    env_kwargs: dict[str, Any] | None = None,
    # network (Schulman et al. 2017 MuJoCo: 2x64 tanh; larger widths are common for robots)
    hidden_sizes: Sequence[int] = (256, 256),
    activation: str = "tanh",
    scale_mapping: str = "biased_softplus_1.0",
    scale_lb: float = 1e-4,
    # PPO (Schulman et al. 2017 / TorchRL PPO MuJoCo example: lr 3e-4, discount 0.99, lambda 0.95,
    # clip 0.2, 10 epochs, 64-sample minibatches of 2048-step rollouts)
    lr: float = 3e-4,
    discount: float = 0.99,
    gae_lambda: float = 0.95,
    clip_epsilon: float = 0.2,
    ppo_epochs: int = 10,
    normalize_advantage: bool = True,
    frames_per_batch: int = 2048,
    minibatch_size: int = 64,
    loss_critic_type: str = "l2",
    entropy_coeff: float = 0.0,
    critic_coeff: float = 0.5,
    max_grad_norm: float = 0.5,
    anneal_lr: bool = False,
    # curriculum on a success tolerance (None: no curriculum)
    curriculum: CurriculumSchedule | dict[str, Any] | None = None,
    curriculum_setter: Callable[[EnvBase, float], None] | None = None,
    curriculum_window: int = 100,
    **settings: Any,
) -> dict[str, Any]:
    """Train a PPO expert in `out_dir`; returns the run's summary (plus ``tolerance``).

    Args:
        env: task name (evaluation uses its BatchedEnv; training `make_torchrl_env(env)`).
        out_dir, total_frames, seed: as `csa_lightning.rl.sac.train_sac`.
        env_fn: zero-argument factory of the TorchRL training env (see the module docstring).
        num_envs, env_kwargs: the training envs when `env_fn` is not given.
        hidden_sizes, activation, scale_mapping, scale_lb: actor and critic, as SAC's.
        lr: Adam learning rate. discount: reward discount (TorchRL's ``gamma``).
        gae_lambda: GAE lambda. clip_epsilon: PPO ratio clip.
        ppo_epochs: passes over each rollout batch. normalize_advantage: per minibatch.
        frames_per_batch, minibatch_size: env steps per rollout batch, and per minibatch.
        loss_critic_type: "l2", "smooth_l1" or "l1".
        entropy_coeff: entropy bonus weight (0 disables the bonus). critic_coeff: value-loss weight.
        max_grad_norm: gradient-norm clip. anneal_lr: linear decay to 0 over `total_frames`.
        curriculum: a `CurriculumSchedule` (or its fields as a dict from a config), or None.
        curriculum_setter: ``f(train_env, tolerance)``; default the env's `set_success_tolerance`
            (the charger has one); a curriculum without either is an error.
        curriculum_window: training episodes in the success rate fed to the curriculum.
        **settings: the run shell's `RunSettings`, as SAC's.
    """
    config = trainer_config(locals())  # first: only the arguments are local yet
    if frames_per_batch % minibatch_size:
        raise ValueError(f"frames_per_batch ({frames_per_batch}) must be a multiple of minibatch_size ({minibatch_size})")
    schedule = CurriculumSchedule(**curriculum) if isinstance(curriculum, dict) else curriculum
    run = Run("ppo", CHECKPOINT_FORMAT, env, out_dir, total_frames, seed, RunSettings.parse(CADENCE, settings), config,
              eval_env_kwargs=None if env_fn is not None else env_kwargs)
    train_env = env_fn() if env_fn is not None else make_torchrl_env(env, num_envs=num_envs, env_kwargs=env_kwargs)
    run.seed_env(train_env)
    cur = None if schedule is None else Curriculum(schedule, train_env, curriculum_setter, curriculum_window)
    spaces = agent_spaces(train_env, env)
    actor, arch = make_actor(spaces, hidden_sizes, activation, scale_mapping, scale_lb, return_log_prob=True)
    value = critic(spaces.in_dim, hidden_sizes, activation)
    check_on_env(train_env, actor, value)

    advantage = GAE(gamma=discount, lmbda=gae_lambda, value_network=value, average_gae=False)
    loss_module = make_loss_module(actor, value, clip_epsilon, entropy_coeff, critic_coeff, loss_critic_type,
                                   normalize_advantage)
    optim = torch.optim.Adam(loss_module.parameters(), lr=lr, eps=1e-5)  # eps: TorchRL PPO example
    run.track(loss_module=loss_module, optim=optim)
    run.policy(actor, arch, spaces.obs_spec)
    run.note(tolerance=None)
    after_batch = None if cur is None else cur.attach(run)
    buffer = TensorDictReplayBuffer(storage=LazyTensorStorage(int(frames_per_batch)),
                                    sampler=SamplerWithoutReplacement(), batch_size=int(minibatch_size))
    total_updates = max(1, (int(total_frames) // frames_per_batch) * ppo_epochs * (frames_per_batch // minibatch_size))

    def update(batch: TensorDictBase) -> TensorDictBase:
        """`ppo_epochs` passes of minibatches over the batch, advantages recomputed each pass."""
        losses = []
        for _ in range(ppo_epochs):
            with torch.no_grad():
                advantage(batch)
            buffer.empty()
            buffer.extend(batch.reshape(-1))
            for minibatch in buffer:
                if anneal_lr:
                    for group in optim.param_groups:
                        group["lr"] = lr * max(0.0, 1.0 - (run.updates + len(losses)) / total_updates)
                loss_td = loss_module(minibatch)
                optim.zero_grad(set_to_none=True)
                total_loss(loss_td).backward()
                torch.nn.utils.clip_grad_norm_(loss_module.parameters(), max_grad_norm)
                optim.step()
                losses.append(loss_td.select(*(k for k in loss_td.keys() if k.startswith("loss_"))).detach())
        return torch.stack(losses)

    run.train(train_env, update, frames_per_batch, after_batch=after_batch)
    return run.finish(train_env)


__all__ = ["CADENCE", "CHECKPOINT_FORMAT", "CURRICULUM_MODES", "CurriculumSchedule", "make_loss_module", "train_ppo"]
