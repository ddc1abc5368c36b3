# The full CSA chain on ManiSkill 3 PegInsertionSide-v1 ("peg"; physx_cpu, state obs 43, action 7).
#   python -m csa_lightning fit --config conf/peg.yaml
#   python -m csa_lightning evaluate --config conf/peg.yaml --seeds 10 --episodes_per_seed 30   (the paper's protocol)
#   python -m csa_lightning calibrate --config conf/peg.yaml                                    (surrogate eps sweep)
# Stages run in order; a stage whose checkpoint exists is reused when `reuse: true`
# (`--force teacher,forward` retrains). One seed fixes collection, training and evaluation.
# CPU cost (physx_cpu, one process, CSA_NUM_THREADS=1; measured on the 2-core dev VM): collection
# ~120 transitions/s with 16 envs (20K in 166 s), so 200K takes ~30 min; when the cores are
# shared with other jobs (load ~6) it fell to 10-20 transitions/s (3-5 h for 200K).
seed: 0
run_dir: runs/peg
data:                          # -> csa_lightning.datamodules.collect(...)
  path: data/peg
  env: peg
  expert: scripted             # closed-loop scripted expert on privileged state (~99 % success, ~53 steps)
  num_transitions: 200000      # paper sec. 4.2: 200K transitions per simulated task
  num_envs: 16
  env_kwargs:
    max_episode_steps: 200     # the paper's peg time limit (csa_lightning/envs/maniskill.py; ManiSkill registers 100)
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
    # the pipeline passes the teacher / forward checkpoints (teacher_checkpoint, forward_checkpoint)
    args: [--trainer.check_val_every_n_epoch=20]   # one rollout validation, near the end of the 2000 steps
    # (~21 epochs of 200K at batch 2048): each rolls 4 pilots x 2 variants x 4 alphas x 20 episodes of
    # up to 200 steps (DEFAULT_EPS["peg"]) in one process, so a second one would cost more than it selects
  ddpm:                        # the predecessor's partial-diffusion baseline; artefact: {run_dir}/ddpm/checkpoints/last.ckpt
    config: conf/stages/ddpm.yaml
    reuse: true
    # the predecessor's budget, conf/stages/ddpm.yaml: 30k steps x batch 4096
evaluate:                      # -> results.json / results.md / alpha_sweep.png / fidelity.png
  # calibrated for our scripted expert (DEFAULT_EPS["peg"] in csa_lightning/pilots/__init__.py);
  # the paper's eps (noisy 0.15, laggy 0.80, noised 0.20, slow 0.65) assume its own expert
  pilots: {noisy: 0.125, laggy: 0.60, noised: 0.08, slow: 0.72}
  copilots: [none, csa, csa-dagger, ddpm]
  # reduced grid for CPU, low because these tasks are millimetre-precise (DEFAULT_ALPHAS in
  # csa_lightning/pilots/__init__.py): alpha 0.4 (sigma ~1) already erased the pilot's intent at 20K
  # transitions; widen with --alphas 0.1,0.2,...,1.0. For DDPM alpha is gamma: k = int(49 alpha) of 50
  alphas: [0.1, 0.2, 0.3, 0.4]
  seeds: 10                    # the paper's protocol (sec. 4.3): 10 seeds x 30 episodes, reported
  episodes_per_seed: 30
  selection_seeds: 2           # alpha is chosen on 2 x 30 episodes of its own seed stream (csa_lightning.seeds)
  out_dir: "{run_dir}/eval"
calibrate:                     # python -m csa_lightning calibrate --config conf/peg.yaml
  pilots: [noisy, laggy, noised, slow]
  eps_grid: [0.02, 0.05, 0.1, 0.2, 0.3, 0.5, 0.7, 0.85, 0.95]
  episodes: 20
  threshold: 30.0              # report the eps where success first drops below 30 % (paper: peg 20-40 %)
  out_dir: "{run_dir}/calibration"
train_expert:                  # python -m csa_lightning train-expert --config conf/peg.yaml   (issue 5; resumable)
  algorithm: sac               # paper sec. 4.2: SAC for peg insertion
  env: peg
  out_dir: "{run_dir}/expert_sac"
  total_frames: 3000000        # ManiSkill's state SAC baselines train peg for millions of steps (GPU-parallel)
  num_envs: 8                  # physx_cpu: a list of single envs stepped in one process
  env_kwargs: {reward_mode: normalized_dense}   # ManiSkill's own dense reward; the time limit is data.env_kwargs'
  hidden_sizes: [256, 256]     # ManiSkill / maniskill2-learn SAC: 2x256
  batch_size: 256              # Haarnoja et al. 2018
  lr: 3.0e-4
  discount: 0.99               # TorchRL's gamma
  tau: 0.005
  utd_ratio: 0.5               # CPU budget: half an update per env step
  frames_per_batch: 400        # 50 steps of the 8 envs between update rounds
  init_random_frames: 4800     # a multiple of frames_per_batch
  learning_starts: 4800
  eval_every: 100000
  eval_episodes: 50
  eval_num_envs: 10
  checkpoint_every: 20000
  log_every: 2000
# To collect with the trained SAC expert instead of the scripted one:
#   data: {expert: sac, expert_kwargs: {path: runs/peg/expert_sac/expert.pt}, ...}
