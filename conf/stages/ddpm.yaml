# The DDPM partial-diffusion baseline of "To the Noise and Back" (Yoneda et al. 2023).
# Alone:  python -m csa_lightning fit --config conf/stages/ddpm.yaml
seed_everything: 0
model:
  class_path: csa_lightning.modules.DDPMBaseline
  init_args:
    num_steps: 50              # predecessor: K = 50
    beta_schedule: sigmoid     # predecessor: sigmoid(linspace(-6, 6, K)) * (beta_max - beta_min) + beta_min
    beta_min: 1.0e-4
    beta_max: 0.26             # predecessor code (its paper sweeps [0.01, 0.25])
    hidden_dim: 128            # predecessor: 3 hidden layers of 128, softplus
    num_layers: 3
    lr: 1.0e-3                 # predecessor: Adam 1e-3, constant
data:
  path: data/lander
  env: lander
  batch_size: 4096             # predecessor
  val_fraction: 0.05
trainer:
  max_steps: 30000             # predecessor: 30k steps (conf/lander_full.yaml shortens it for CPU)
  gradient_clip_val: 1.0       # predecessor
  check_val_every_n_epoch: 10
  log_every_n_steps: 25
  logger:
    class_path: lightning.pytorch.loggers.TensorBoardLogger
    init_args: {save_dir: runs/lander, name: ddpm, version: "", default_hp_metric: false}
  callbacks:
    - class_path: lightning.pytorch.callbacks.ModelCheckpoint
      init_args: {save_last: true, save_top_k: 0, enable_version_counter: false}
    - class_path: lightning.pytorch.callbacks.LearningRateMonitor
      init_args: {logging_interval: step}
