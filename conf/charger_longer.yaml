# conf/charger_long.yaml with twice its training again (teacher 6x the default, 24000 steps; student 4x, 8000),
# issue 14's training-length lever taken one step further: the only lever that has moved the fixed copilots' cells
# so far (conf/charger_long.yaml against conf/charger.yaml: laggy CSA 26.7 -> 65.3, noised CSA-dagger 45.3 -> 76.3),
# while the public CSA code trains ~150k steps. Same dataset, forward model and seed as conf/charger_long.yaml (its
# forward model is read from its run_dir, so run that config's fit first).
#   python -m csa_lightning fit --config conf/charger_long.yaml --skip_evaluate
#   python -m csa_lightning fit --config conf/charger_longer.yaml --stages teacher,student --skip_evaluate
#   python -m csa_lightning evaluate --config conf/charger_longer.yaml --workers 2     (the paper's protocol)
# One seed fixes collection, training and evaluation (seed 0, as conf/charger_long.yaml).
seed: 0
run_dir: runs/charger_longer
data:                          # -> csa_lightning.datamodules.collect(...)
  path: data/charger
  env: charger
  expert: scripted             # closed-loop scripted expert on privileged state (~100 % success, ~49 steps)
  num_transitions: 200000      # paper sec. 4.2: 200K transitions per simulated task
  num_envs: 16
  env_kwargs:
    max_episode_steps: 300     # the paper's charger time limit (csa_lightning/envs/maniskill.py; ManiSkill registers 200)
stages:
  teacher:                     # artefact: {run_dir}/teacher/checkpoints/last.ckpt
    config: conf/stages/teacher.yaml
    reuse: true
    args:
      - --trainer.max_steps=24000              # 2x conf/charger_long.yaml's (6x the default)
  forward:                     # not trained here: conf/charger_long.yaml's
    config: conf/stages/forward.yaml
    checkpoint: runs/charger_long/forward/checkpoints/last.ckpt
  student:                     # artefact: {run_dir}/student/checkpoints/best.ckpt (best rollout success)
    config: conf/stages/student.yaml
    reuse: false
    args:
      - --trainer.max_steps=8000               # 2x conf/charger_long.yaml's (4x the default)
      - --trainer.check_val_every_n_epoch=80   # one validation, near the end (~87 epochs in 8000 steps)
      # each validation rolls 4 pilots x 2 variants x 3 alphas x 20 episodes of up to 300 steps
      # (DEFAULT_EPS["charger"]): ~10-15 min on 2 idle cores; the stage config validates every 10
      # epochs, i.e. twice in its 2000 steps (~20 epochs of 200K at batch 2048)
evaluate:                      # -> results.json / results.md / alpha_sweep.png / fidelity.png
  # calibrated for our scripted expert (DEFAULT_EPS["charger"] in csa_lightning/pilots/__init__.py);
  # the paper's eps (noisy 0.15, laggy 0.60, noised 0.10, slow 0.40) assume its own expert
  pilots: {noisy: 0.10, laggy: 0.67, noised: 0.05, slow: 0.78}
  copilots: [none, csa, csa-dagger]   # the lever's comparison with conf/charger_long.yaml's CSA / CSA-dagger
  # reduced grid for CPU, low because these tasks are millimetre-precise (DEFAULT_ALPHAS in
  # csa_lightning/pilots/__init__.py): alpha 0.4 (sigma ~1) already erased the pilot's intent at 20K
  # transitions; widen with --alphas 0.1,0.2,...,1.0. For DDPM alpha is gamma: k = int(49 alpha) of 50
  alphas: [0.1, 0.2, 0.3, 0.4]  # conf/charger.yaml's and conf/charger_long.yaml's grid
  seeds: 10                    # the paper's protocol (sec. 4.3): 10 seeds x 30 episodes, reported
  episodes_per_seed: 30
  selection_seeds: 2           # alpha is chosen on 2 x 30 episodes of its own seed stream (csa_lightning.seeds)
  out_dir: "{run_dir}/eval"
