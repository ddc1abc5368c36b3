# conf/charger.yaml with slowed training states (issue 14, the slow pilot): the teacher and the student
# train on batches where half of the states have their joint velocities scaled by c ~ U(0, 1) and their
# open fingers held at the slowed open command c's target
# (data.slowed_state_fraction, csa_lightning/datamodules/slowed_states.py); the forward model and the
# DDPM baseline are those of conf/charger.yaml (train that first). Measured (docs/issue14.md, "Slowed training states"):
# it does not rescue the charger's slow pilot (CSA 0.0 %, CSA-dagger 5.0 %, against 23.7 % for the bare pilot).
#   python -m csa_lightning fit --config conf/charger.yaml --stages forward,ddpm --skip_evaluate
#   python -m csa_lightning fit --config conf/charger_slowed.yaml
seed: 0
run_dir: runs/charger_slowed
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
    args: [--data.slowed_state_fraction=0.5]   # half of each batch: the slow pilot's states without overwhelming the expert's
  forward:                     # real dynamics: conf/charger.yaml's, trained on the data as collected
    checkpoint: runs/charger/forward/checkpoints/last.ckpt
  student:                     # artefact: {run_dir}/student/checkpoints/best.ckpt (best rollout success)
    config: conf/stages/student.yaml
    reuse: false
    # the pipeline passes the teacher / forward checkpoints (teacher_checkpoint, forward_checkpoint)
    args: [--trainer.check_val_every_n_epoch=20, --data.slowed_state_fraction=0.5]   # one rollout validation, near the end
    # (~21 epochs of 200K at batch 2048): each rolls 4 pilots x 2 variants x 4 alphas x 20 episodes of
    # up to 300 steps (DEFAULT_EPS["charger"]) in one process, so a second one would cost more than it selects
  ddpm:                        # the baseline as it is (it never sees slowed states): conf/charger.yaml's
    checkpoint: runs/charger/ddpm/checkpoints/last.ckpt
evaluate:                      # -> results.json / results.md / alpha_sweep.png / fidelity.png
  # calibrated for our scripted expert (DEFAULT_EPS["charger"] in csa_lightning/pilots/__init__.py);
  # the paper's eps (noisy 0.15, laggy 0.60, noised 0.10, slow 0.40) assume its own expert
  pilots: {noisy: 0.10, laggy: 0.67, noised: 0.05, slow: 0.78}
  copilots: [none, csa, csa-dagger, csa-adaptive, csa-dagger-adaptive]
  # reduced grid for CPU, low because these tasks are millimetre-precise (DEFAULT_ALPHAS in
  # csa_lightning/pilots/__init__.py): alpha 0.4 (sigma ~1) already erased the pilot's intent at 20K
  # transitions; widen with --alphas 0.1,0.2,...,1.0. For DDPM alpha is gamma: k = int(49 alpha) of 50
  alphas: [0.1, 0.2, 0.3, 0.4, 0.5, 0.6]   # conf/charger.yaml's grid and two levels above it: a copilot that reads
  # slowed states as the expert's can restore more of the slow pilot's magnitude (docs/issue14.md, "Slowed training states")
  seeds: 10                    # the paper's protocol (sec. 4.3): 10 seeds x 30 episodes, reported
  episodes_per_seed: 30
  selection_seeds: 2           # alpha is chosen on 2 x 30 episodes of its own seed stream (csa_lightning.seeds)
  out_dir: "{run_dir}/eval"
