"""Training RL experts (SAC, PPO) from TorchRL's parts: an application of the experts, not one.

`envs` builds the training and evaluation envs of every task, `loop` is the one run shell
(resume, checkpoints, evaluate-and-export, cadences, wall-clock stop), `sac` / `ppo` are the two
algorithms, `train` the entry point (``train_expert(algorithm, **kwargs)``). The exported experts
are loaded by `csa_lightning.experts.learned`. Nothing is imported here, so importing a submodule
stays cheap.
"""
