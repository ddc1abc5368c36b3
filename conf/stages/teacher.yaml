# EDM teacher on the lander expert dataset (stage 1 of conf/lander.yaml).
# Alone:  python -m csa_lightning fit --config conf/stages/teacher.yaml   (after `collect`)
seed_everything: 0
model:
  class_path: csa_lightning.modules.EDMTeacher
  init_args:
    hidden_dim: 256            # public CSA code
    num_layers: 3              # paper sec. 3.1: three-layer MLP, residual conditioning
    sigma_min: 0.002           # paper app. "EDM Details" (EDM defaults)
    sigma_max: 80.0
    sigma_data: 0.5
    rho: 7.0
    sigma_sampling: lognormal  # public code (P_mean -1.2, P_std 1.6); the paper's text: uniform grid index
    p_mean: -1.2
    p_std: 1.6
    state_only_weight: 0.5     # paper eq. 3 gamma (weight of the state-only loss); public code 0.5
    ema_decay: 0.0             # 0: the student distils the weights as trained; public code / EDM: an EMA at 0.999
    lr: 3.0e-4                 # public code: RAdam 3e-4
    cosine_schedule: true
data:
  path: data/lander
  env: lander
  batch_size: 2048             # public code: 4096; halved to fit the 30-minute 2-core demo
  val_fraction: 0.05
trainer:
  max_steps: 4000              # ~40 epochs of 200K; sized for the 30-minute 2-core demo (more steps help)
  check_val_every_n_epoch: 10
  log_every_n_steps: 25
  gradient_clip_val: 1.0
  logger:
    class_path: lightning.pytorch.loggers.TensorBoardLogger
    init_args: {save_dir: runs/lander, name: teacher, version: "", default_hp_metric: false}
  callbacks:
    - class_path: lightning.pytorch.callbacks.ModelCheckpoint
      init_args: {save_last: true, save_top_k: 0, enable_version_counter: false}
    - class_path: lightning.pytorch.callbacks.LearningRateMonitor
      init_args: {logging_interval: step}
