# The full CSA chain on the goal-randomised Lunar Lander (the embedded default task).
#   python -m csa_lightning fit --config conf/lander.yaml        (what `make demo` runs)
# Stages run in order; a stage whose checkpoint exists is reused when `reuse: true`
# (`--force teacher,forward` retrains). One seed fixes collection, training and evaluation.
seed: 0
run_dir: runs/lander
data:                          # -> csa_lightning.datamodules.collect(...)
  path: data/lander
  env: lander
  expert: heuristic            # the re-targeted gymnasium heuristic (300/300 landings)
  num_transitions: 200000      # paper sec. 4.2: 200K transitions per simulated task
  num_envs: 16
stages:
  teacher:                     # artefact: {run_dir}/teacher/checkpoints/last.ckpt
    config: conf/stages/teacher.yaml
    reuse: true
  forward:                     # artefact: {run_dir}/forward/checkpoints/last.ckpt
    config: conf/stages/forward.yaml
    reuse: true
  student:                     # artefact: {run_dir}/student/checkpoints/best.ckpt (best rollout success)
    config: conf/stages/student.yaml
    reuse: false
evaluate:                      # -> results.json / results.md / alpha_sweep.png / fidelity.png
  pilots: {noisy: 0.30, laggy: 0.85, noised: 0.45, slow: 0.47}   # paper app. "Surrogate Flaw Parameters"
  copilots: [none, csa, csa-dagger]   # + csa-adaptive / csa-dagger-adaptive (alpha per step; run at 1.0, their rule alone: copilots.OWN_ALPHAS)
  alphas: [0.2, 0.3, 0.4, 0.5]   # the lander's sweet spot is ~0.2-0.35 (sigma 0.1-0.6); widen with --alphas
  seeds: 10                    # the paper's protocol (sec. 4.3): 10 seeds x 30 episodes, reported
  episodes_per_seed: 30
  selection_seeds: 2           # alpha is chosen on 2 x 30 episodes of its own seed stream (csa_lightning.seeds)
  out_dir: "{run_dir}/eval"
calibrate:                     # python -m csa_lightning calibrate --config conf/lander.yaml
  pilots: [noisy, laggy, noised, slow]
  eps_grid: [0.0, 0.1, 0.2, 0.3, 0.4, 0.5, 0.6, 0.7, 0.8, 0.9, 1.0]
  episodes: 100
  threshold: 50.0              # report the eps where success first drops below 50 %
  out_dir: "{run_dir}/calibration"
train_expert:                  # python -m csa_lightning train-expert --config conf/lander.yaml
  algorithm: sac               # paper sec. 4.2: SAC for the lander
  env: lander
  out_dir: "{run_dir}/expert_sac"
  total_frames: 2000000        # predecessor: 2-3M env steps; 92 % success was reached at 320K here
  hidden_sizes: [128, 128]     # predecessor: 2x128 MLPs (2x256 also used)
  batch_size: 512
  utd_ratio: 0.5
  lr: 5.0e-4
  tau: 0.01
  eval_episodes: 300
# To collect with the trained SAC expert instead of the heuristic:
#   data: {expert: sac, expert_kwargs: {path: runs/lander/expert_sac/expert.pt}, ...}
