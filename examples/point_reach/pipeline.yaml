# Your own task through the whole chain, without editing the package (examples/point_reach/README.md).
#   CSA_TRUSTED_IMPORTS=examples python -m csa_lightning fit --config examples/point_reach/pipeline.yaml
#   (run from the repo root)
# The env and the expert are `module:attribute` references into examples/point_reach/task.py,
# imported on first use by every stage (and by evaluation's worker processes) -- only because
# CSA_TRUSTED_IMPORTS=examples trusts that package (csa_lightning/trust.py; without it the
# reference is refused before its import). The stage configs
# are the package's own (conf/stages/*.yaml); only sizes are overridden here, toy-sized for a
# 2-core CPU machine (a few minutes).
seed: 0
run_dir: runs/examples/point_reach
data:
  path: data/examples/point_reach
  env: examples.point_reach.task:PointReach            # a gymnasium.Env class (gym_task contract)
  expert: examples.point_reach.task:PointReachExpert   # a class: built with expert_kwargs
  expert_kwargs: {kp: 2.0, kd: 1.5}                    # critically damped PD (task.py)
  env_kwargs: {max_episode_steps: 60}                  # passed to PointReach(...)
  num_transitions: 20000       # ~1000 successful episodes of ~20 steps
  num_envs: 8
stages:
  teacher:
    config: conf/stages/teacher.yaml
    args: [--trainer.max_steps=1500, --data.batch_size=1024, --trainer.check_val_every_n_epoch=25]
  forward:
    config: conf/stages/forward.yaml
    # 400 steps ~ 22 epochs of the 19K training rows at 1024: validate at epoch 20
    args: [--trainer.max_steps=400, --data.batch_size=1024, --trainer.check_val_every_n_epoch=20]
  student:
    config: conf/stages/student.yaml
    reuse: false
    checkpoint_every: 0        # the callback list below replaces the pipeline's periodic checkpoint too (900 steps: none needed)
    args:
      - --trainer.max_steps=900
      - --data.batch_size=1024
      - --trainer.check_val_every_n_epoch=25   # validations (with surrogate rollouts) at epochs 25 and 50
      # A task outside pilots.DEFAULT_EPS names the rollout callback's pilots itself (the same as
      # evaluate.pilots below); this replaces the stage config's callback list.
      - >-
        --trainer.callbacks=[
        {class_path: csa_lightning.callbacks.RolloutCallback,
         init_args: {pilots: {noisy: 0.7, laggy: 0.85}, alphas: [0.2, 0.3, 0.4], episodes: 20, seed: 0}},
        {class_path: lightning.pytorch.callbacks.ModelCheckpoint,
         init_args: {monitor: charts/rollout_success, mode: max, filename: best, save_last: true, save_top_k: 1, enable_version_counter: false}},
        {class_path: lightning.pytorch.callbacks.LearningRateMonitor, init_args: {logging_interval: step}}]
evaluate:
  pilots: {noisy: 0.70, laggy: 0.85}   # calibrated here: bare success ~40 % and ~60 % (README)
  copilots: [none, csa, csa-dagger]
  alphas: [0.2, 0.3, 0.4]
  seeds: 3
  episodes_per_seed: 30
  selection_seeds: 1
  out_dir: "{run_dir}/eval"
