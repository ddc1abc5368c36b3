# The lander chain at toy size (~3 minutes on 2 CPU cores): for trying things and for the tests.
#   python -m csa_lightning fit --config conf/smoke/lander.yaml
# Same stage configs as conf/lander.yaml; only sizes are overridden here.
seed: 0
run_dir: runs/smoke/lander
data:
  path: data/smoke/lander
  env: lander
  expert: heuristic
  num_transitions: 20000
  num_envs: 8
stages:
  teacher:
    config: conf/stages/teacher.yaml
    reuse: true
    args: [--trainer.max_steps=1000, --data.batch_size=1024, --trainer.check_val_every_n_epoch=20]
  forward:
    config: conf/stages/forward.yaml
    reuse: true
    # 300 steps are ~16.7 epochs of the 19K training rows at 1024: validate at epoch 16 (once, near the end)
    args: [--trainer.max_steps=300, --data.batch_size=1024, --trainer.check_val_every_n_epoch=16]
  student:
    config: conf/stages/student.yaml
    reuse: false
    args:
      - --trainer.max_steps=600
      - --data.batch_size=1024
      - --trainer.check_val_every_n_epoch=30   # one validation (with surrogate rollouts) at the end
evaluate:
  pilots: {noisy: 0.30}
  copilots: [none, csa, csa-dagger]
  alphas: [0.2, 0.3]
  seeds: 1
  episodes_per_seed: 10
  selection_seeds: 1
  out_dir: "{run_dir}/eval"
