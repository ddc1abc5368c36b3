# Consistency student distilled from the teacher (stage 3 of conf/lander.yaml).
# Alone:  python -m csa_lightning fit --config conf/stages/student.yaml \
#           --model.init_args.teacher_checkpoint runs/lander/teacher/checkpoints/last.ckpt \
#           --model.init_args.forward_checkpoint runs/lander/forward/checkpoints/last.ckpt
seed_everything: 0
model:
  class_path: csa_lightning.modules.ConsistencyStudent
  init_args:
    teacher_checkpoint: runs/lander/teacher/checkpoints/last.ckpt
    forward_checkpoint: runs/lander/forward/checkpoints/last.ckpt
    num_levels: 40             # Song et al. 2023 CD: N = 40 (public CSA code: 80)
    target_ema: 0.95           # Song et al. 2023 CD: mu = 0.95 (public CSA code: 0.999, far slower on a CPU budget)
    target_ema_schedule: fixed # Song et al. 2023; exp_decay: the public CSA code's mu * exp(-step / max_steps)
    loss_weighting: edm        # public code: 1/sigma^2 + 4 (EDM's lambda with sigma_data 0.5)
    state_only_weight: 0.5     # as the teacher (paper eq. 3 gamma)
    deploy_weights: target     # the copilot uses the EMA target network
    lr: 3.0e-4                 # public code: RAdam 3e-4
    cosine_schedule: true
data:
  path: data/lander
  env: lander
  batch_size: 2048             # public code: 4096; halved to fit the 30-minute 2-core demo
  val_fraction: 0.05
trainer:
  max_steps: 2000             # sized for the demo: CSA already beats the surrogates here
  check_val_every_n_epoch: 10  # each validation also rolls out the surrogates (RolloutCallback)
  log_every_n_steps: 25
  gradient_clip_val: 1.0
  logger:
    class_path: lightning.pytorch.loggers.TensorBoardLogger
    init_args: {save_dir: runs/lander, name: student, version: "", default_hp_metric: false}
  callbacks:
    - class_path: csa_lightning.callbacks.RolloutCallback
      init_args:               # env and expert: those of the dataset; pilots: DEFAULT_EPS[env] (paper's on the lander);
                               # alphas: DEFAULT_ALPHAS[env] (lander 0.2/0.3/0.4, ManiSkill 0.1/0.2/0.3)
        episodes: 20
        seed: 0
    - class_path: lightning.pytorch.callbacks.ModelCheckpoint
      init_args: {monitor: charts/rollout_success, mode: max, filename: best, save_last: true, save_top_k: 1, enable_version_counter: false}
    - class_path: lightning.pytorch.callbacks.LearningRateMonitor
      init_args: {logging_interval: step}
