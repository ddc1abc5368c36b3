# The paper's comparison on the lander: surrogate vs DDPM vs EDM teacher vs CSA vs CSA-dagger,
# 10 seeds x 30 episodes, best alpha chosen on disjoint selection seeds (paper sec. 4, Table 1).
#   python -m csa_lightning fit --config conf/lander_full.yaml
# Shares run_dir and data with conf/lander.yaml, so the demo's checkpoints are reused and only the
# DDPM baseline is added.
seed: 0
run_dir: runs/lander
data:
  path: data/lander
  env: lander
  expert: heuristic
  num_transitions: 200000      # paper sec. 4.2
  num_envs: 16
stages:
  teacher: {config: conf/stages/teacher.yaml, reuse: true}
  forward: {config: conf/stages/forward.yaml, reuse: true}
  student:
    config: conf/stages/student.yaml
    reuse: true
  ddpm:
    config: conf/stages/ddpm.yaml
    reuse: true
    # the predecessor's budget, conf/stages/ddpm.yaml: 30k steps x batch 4096
evaluate:
  pilots: {noisy: 0.30, laggy: 0.85, noised: 0.45, slow: 0.47}   # paper app. "Surrogate Flaw Parameters"
  copilots: [none, ddpm, edm-teacher, csa, csa-dagger]   # edm-teacher: 2n - 1 NFE per step for the n of its 18 levels below sigma(alpha) (9 at 0.2, 19 at 0.5, 35 at 1)
  alphas: [0.1, 0.2, 0.3, 0.4, 0.5, 0.7]
  seeds: 10                    # the paper's protocol (sec. 4.3): 10 seeds x 30 episodes, reported
  episodes_per_seed: 30
  selection_seeds: 2           # alpha is chosen on 2 x 30 episodes of its own seed stream (csa_lightning.seeds)
  out_dir: "{run_dir}/eval_full"
calibrate:
  pilots: [noisy, laggy, noised, slow]
  eps_grid: [0.0, 0.1, 0.2, 0.3, 0.4, 0.5, 0.6, 0.7, 0.8, 0.9, 1.0]
  episodes: 100
  threshold: 50.0
  out_dir: "{run_dir}/calibration"
