# The full CSA chain on ManiSkill 3 PlugCharger-v1 ("charger"; physx_cpu, state obs 46, action 7).
#   python -m csa_lightning fit --config conf/charger.yaml
#   python -m csa_lightning evaluate --config conf/charger.yaml --seeds 10 --episodes_per_seed 30   (the paper's protocol)
#   python -m csa_lightning calibrate --config conf/charger.yaml                                    (surrogate eps sweep)
# Stages run in order; a stage whose checkpoint exists is reused when `reuse: true`
# (`--force teacher,forward` retrains). One seed fixes collection, training and evaluation.
# CPU cost (physx_cpu, one process, CSA_NUM_THREADS=1; measured on the 2-core dev VM): collection
# ~165 transitions/s with 16 envs (6K in 37 s), so 200K takes ~20 min; when the cores are shared
# with other jobs (load ~6) it fell to ~20 transitions/s (~3 h for 200K).
seed: 0
run_dir: runs/charger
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
  forward:                     # artefact: {run_dir}/forward/checkpoints/last.ckpt
    config: conf/stages/forward.yaml
    reuse: true
  student:                     # artefact: {run_dir}/student/checkpoints/best.ckpt (best rollout success)
    config: conf/stages/student.yaml
    reuse: false
    # the pipeline passes the teacher / forward checkpoints (teacher_checkpoint, forward_checkpoint)
    args: [--trainer.check_val_every_n_epoch=20]   # one rollout validation, near the end of the 2000 steps
    # (~21 epochs of 200K at batch 2048): each rolls 4 pilots x 2 variants x 4 alphas x 20 episodes of
    # up to 300 steps (DEFAULT_EPS["charger"]) in one process, so a second one would cost more than it selects
  ddpm:                        # the predecessor's partial-diffusion baseline; artefact: {run_dir}/ddpm/checkpoints/last.ckpt
    config: conf/stages/ddpm.yaml
    reuse: true
    # the predecessor's budget, conf/stages/ddpm.yaml: 30k steps x batch 4096
evaluate:                      # -> results.json / results.md / alpha_sweep.png / fidelity.png
  # calibrated for our scripted expert (DEFAULT_EPS["charger"] in csa_lightning/pilots/__init__.py);
  # the paper's eps (noisy 0.15, laggy 0.60, noised 0.10, slow 0.40) assume its own expert
  pilots: {noisy: 0.10, laggy: 0.67, noised: 0.05, slow: 0.78}
  copilots: [none, csa, csa-dagger, ddpm]
  # reduced grid for CPU, low because these tasks are millimetre-precise (DEFAULT_ALPHAS in
  # csa_lightning/pilots/__init__.py): alpha 0.4 (sigma ~1) already erased the pilot's intent at 20K
  # transitions; widen with --alphas 0.1,0.2,...,1.0. For DDPM alpha is gamma: k = int(49 alpha) of 50
  alphas: [0.1, 0.2, 0.3, 0.4]
  seeds: 10                    # the paper's protocol (sec. 4.3): 10 seeds x 30 episodes, reported
  episodes_per_seed: 30
  selection_seeds: 2           # alpha is chosen on 2 x 30 episodes of its own seed stream (csa_lightning.seeds)
  out_dir: "{run_dir}/eval"
calibrate:                     # python -m csa_lightning calibrate --config conf/charger.yaml
  pilots: [noisy, laggy, noised, slow]
  eps_grid: [0.02, 0.05, 0.1, 0.2, 0.3, 0.5, 0.7, 0.85, 0.95]
  episodes: 20
  threshold: 30.0              # report the eps where success first drops below 30 % (paper: charger 17-32 %)
  out_dir: "{run_dir}/calibration"
train_expert:                  # python -m csa_lightning train-expert --config conf/charger.yaml   (issue 5; resumable)
  algorithm: ppo               # paper sec. 4.2: PPO with curriculum learning for the charger
  env: charger
  out_dir: "{run_dir}/expert_ppo"
  total_frames: 5000000
  num_envs: 8                  # physx_cpu: a list of single envs stepped in one process
  # PlugCharger-v1 has no dense reward in ManiSkill: ours (charger_dense_reward in csa_lightning/envs/maniskill.py)
  env_kwargs: {reward_mode: normalized_dense}   # the time limit is data.env_kwargs'
  hidden_sizes: [256, 256]
  lr: 3.0e-4                   # Schulman et al. 2017 / TorchRL PPO example
  discount: 0.99               # TorchRL's gamma
  gae_lambda: 0.95
  clip_epsilon: 0.2
  ppo_epochs: 10
  frames_per_batch: 2400       # 300 steps of the 8 envs
  minibatch_size: 400
  curriculum:                  # paper sec. 4.2 (after IndustReal): success check 1.8 cm, shrunk to 5 mm
    start: 0.018
    end: 0.005
    mode: success              # shrink by shrink_factor whenever training success >= threshold
    success_threshold: 0.8
    shrink_factor: 0.8         # 18 mm -> 5 mm in 6 shrinks
  curriculum_window: 50        # training episodes in the success rate that drives it
  eval_every: 200000
  eval_episodes: 50
  eval_num_envs: 10
  checkpoint_every: 24000
  log_every: 4800
# To collect with the trained PPO expert instead of the scripted one:
#   data: {expert: ppo, expert_kwargs: {path: runs/charger/expert_ppo/expert.pt}, ...}
