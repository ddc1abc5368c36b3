# The peg-insertion chain (ManiSkill PegInsertionSide-v1, physx_cpu, headless) at toy size
# (~2-3 minutes on 2 CPU cores): for trying things and for tests/test_maniskill_pipeline.py.
#   python -m csa_lightning fit --config conf/smoke/peg.yaml
# Same stage configs as conf/peg.yaml; only sizes are overridden here. Nothing learned here is
# meant to be good: 1.5K transitions and a few hundred steps only exercise the whole chain.
seed: 0
run_dir: runs/smoke/peg
data:
  path: data/smoke/peg
  env: peg
  expert: scripted               # csa_lightning.experts.maniskill_scripted (privileged state)
  num_transitions: 1500          # ~30 successful episodes of ~53 steps
  num_envs: 4
  frames_per_env: 100
  env_kwargs:                    # shorter than the task's 200 steps (the expert needs ~50):
    max_episode_steps: 100       # failing smoke rollouts end sooner
stages:
  teacher:
    config: conf/stages/teacher.yaml
    reuse: true
    args: [--trainer.max_steps=300, --data.batch_size=256, --trainer.check_val_every_n_epoch=20]
  forward:
    config: conf/stages/forward.yaml
    reuse: true
    args: [--trainer.max_steps=200, --data.batch_size=256, --trainer.check_val_every_n_epoch=20]
  student:
    config: conf/stages/student.yaml
    reuse: false
    args:
      - --data.batch_size=256
      # epochs, not steps, so that the one validation (with its surrogate rollouts) is the last epoch
      - --trainer.max_steps=-1
      - --trainer.max_epochs=40
      - --trainer.check_val_every_n_epoch=40
      # the student config's RolloutCallback (4 pilots x 2 variants x 3 alphas x 20 episodes) replaced
      # by one pilot x 2 variants x 1 alpha x 2 episodes (the list is replaced as a whole)
      - >-
        --trainer.callbacks=[
        {class_path: csa_lightning.callbacks.RolloutCallback, init_args: {pilots: {noisy: 0.10}, alphas: [0.4], episodes: 2}},
        {class_path: lightning.pytorch.callbacks.ModelCheckpoint, init_args: {monitor: charts/rollout_success, mode: max, filename: best, save_last: true, save_top_k: 1, enable_version_counter: false}},
        {class_path: lightning.pytorch.callbacks.LearningRateMonitor, init_args: {logging_interval: step}}]
evaluate:
  pilots: {noisy: 0.10}
  copilots: [none, csa, csa-dagger]
  alphas: [0.4]
  seeds: 1
  episodes_per_seed: 4
  selection_seeds: 0             # one alpha: nothing to select
  out_dir: "{run_dir}/eval"
