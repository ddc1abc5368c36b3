# conf/charger.yaml with longer training (teacher 3x, student 2x, one rollout validation), evaluated
# at the paper's protocol with the adaptive copilots and without DDPM (issue 14, the training-budget lever).
# The full CSA chain on ManiSkill 3 PlugCharger-v1 ("charger"; physx_cpu, state obs 46, action 7).
#   python -m csa_lightning fit --config conf/charger_long.yaml
#   python -m csa_lightning evaluate --config conf/charger_long.yaml --workers 2                           (the paper's protocol)
#   python -m csa_lightning calibrate --config conf/charger_long.yaml                                    (surrogate eps sweep)
# Stages run in order; a stage whose checkpoint exists is reused when `reuse: true`
# (`--force teacher,forward` retrains). One seed fixes collection, training and evaluation.
# CPU cost (physx_cpu, one process, CSA_NUM_THREADS=1; measured on the 2-core dev VM): collection
# ~165 transitions/s with 16 envs (6K in 37 s), so 200K takes ~20 min; when the cores are shared
# with other jobs (load ~6) it fell to ~20 transitions/s (~3 h for 200K).
seed: 0
run_dir: runs/charger_long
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
    args: [--trainer.max_steps=12000]        # 3x the default
  forward:                     # artefact: {run_dir}/forward/checkpoints/last.ckpt
    config: conf/stages/forward.yaml
    reuse: true
  student:                     # artefact: {run_dir}/student/checkpoints/best.ckpt (best rollout success)
    config: conf/stages/student.yaml
    reuse: false
    args:
      - --trainer.max_steps=4000               # 2x the default
      - --trainer.check_val_every_n_epoch=40   # one validation, near the end
      # each validation rolls 4 pilots x 2 variants x 3 alphas x 20 episodes of up to 300 steps
      # (DEFAULT_EPS["charger"]): ~10-15 min on 2 idle cores; the stage config validates every 10
      # epochs, i.e. twice in its 2000 steps (~20 epochs of 200K at batch 2048)
  ddpm:                        # the predecessor's partial-diffusion baseline; artefact: {run_dir}/ddpm/checkpoints/last.ckpt
    config: conf/stages/ddpm.yaml
    reuse: true
    args: [--trainer.max_steps=6000, --data.batch_size=2048]   # predecessor: 30k x 4096; CPU budget (as conf/lander_full.yaml)
evaluate:                      # -> results.json / results.md / alpha_sweep.png / fidelity.png
  # calibrated for our scripted expert (DEFAULT_EPS["charger"] in csa_lightning/pilots/__init__.py);
  # the paper's eps (noisy 0.15, laggy 0.60, noised 0.10, slow 0.40) assume its own expert
  pilots: {noisy: 0.10, laggy: 0.67, noised: 0.05, slow: 0.78}
  copilots: [none, csa, csa-dagger, csa-adaptive, csa-dagger-adaptive]   # the adaptive ones at their rule alone (alpha 1)
  # reduced grid for CPU, low because these tasks are millimetre-precise (DEFAULT_ALPHAS in
  # csa_lightning/pilots/__init__.py): alpha 0.4 (sigma ~1) already erased the pilot's intent at 20K
  # transitions; widen with --alphas 0.1,0.2,...,1.0. For DDPM alpha is gamma: k = int(49 alpha) of 50
  alphas: [0.1, 0.2, 0.3, 0.4]  # conf/charger.yaml's grid (until 15afaa4 this config evaluated 0.1 / 0.2 on 3 x 10)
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
