# Forward model Phi(s, a) -> s_n (stage 2 of conf/lander.yaml): CSA-dagger's intent at inference.
# Alone:  python -m csa_lightning fit --config conf/stages/forward.yaml
seed_everything: 0
model:
  class_path: csa_lightning.modules.ForwardModel
  init_args:
    hidden_dim: 256            # same width as the denoiser (public CSA code)
    num_layers: 3              # paper sec. 3.1: "MLP with normalisation layers"
    lr: 1.0e-3
    cosine_schedule: true
data:
  path: data/lander
  env: lander
  batch_size: 2048
  val_fraction: 0.05
trainer:
  max_steps: 1500
  check_val_every_n_epoch: 10
  log_every_n_steps: 25
  logger:
    class_path: lightning.pytorch.loggers.TensorBoardLogger
    init_args: {save_dir: runs/lander, name: forward, version: "", default_hp_metric: false}
  callbacks:
    - class_path: lightning.pytorch.callbacks.ModelCheckpoint
      init_args: {save_last: true, save_top_k: 0, enable_version_counter: false}
    - class_path: lightning.pytorch.callbacks.LearningRateMonitor
      init_args: {logging_interval: step}
