"""`python -m csa_lightning <subcommand>`.

* `fit`, `validate`, `test`: LightningCLI over one stage config (e.g. conf/stages/teacher.yaml).
  Given a *pipeline* config (a file with a top-level `stages:` key, e.g. conf/lander.yaml), `fit`
  runs the whole chain instead: collect -> teacher + forward model -> student -> evaluation table.
* `collect`: build (or reuse) the expert dataset of a pipeline config.
* `evaluate`, `calibrate`: the paper's evaluation protocol and the surrogate eps sweep.
* `train-expert`: train an RL expert (SAC / PPO) from a pipeline config's `train_expert:` section.
"""

from __future__ import annotations

import os
import sys
from typing import Sequence

import torch

LIGHTNING_SUBCOMMANDS = ("fit", "validate", "test", "predict")
OWN_SUBCOMMANDS = {
    "collect": "collect the expert dataset of a pipeline config (reused when it already exists)",
    "evaluate": "run the evaluation protocol (pilots x copilots x alphas x seeds) -> results.json/.md, plots",
    "calibrate": "sweep each surrogate pilot's flaw eps and plot success vs eps",
    "train-expert": "train a TorchRL expert (SAC / PPO) for a task",
}

USAGE = """usage: python -m csa_lightning <subcommand> [--config FILE] [options]

subcommands:
  fit        train: a stage config (LightningCLI) or a pipeline config (the whole chain)
  validate   LightningCLI validate on a stage config
  test       LightningCLI test on a stage config
{own}
Each subcommand takes --help and --print_config. Examples:
  python -m csa_lightning fit --config conf/lander.yaml                 # whole chain
  python -m csa_lightning fit --config conf/stages/teacher.yaml         # one stage
  python -m csa_lightning fit --config conf/stages/teacher.yaml --print_config
  python -m csa_lightning collect --config conf/lander.yaml
  python -m csa_lightning evaluate --config conf/lander.yaml
"""


def configure_threads() -> None:
    """Half the cores for torch's intra-op pool (1 on a 2-core machine): these MLPs gain little from
    more threads, and spinning threads on a busy machine (env stepping, a second job) slow every op
    several-fold. CSA_NUM_THREADS or OMP_NUM_THREADS override."""
    requested = os.environ.get("CSA_NUM_THREADS") or os.environ.get("OMP_NUM_THREADS")
    threads = int(requested) if requested else max(1, min(4, (os.cpu_count() or 2) // 2))
    torch.set_num_threads(threads)


def main(argv: Sequence[str] | None = None) -> None:
    argv = list(sys.argv[1:] if argv is None else argv)
    if not argv or argv[0] in ("-h", "--help"):
        own = "".join(f"  {name:<10} {text}\n" for name, text in OWN_SUBCOMMANDS.items())
        print(USAGE.format(own=own))
        return
    configure_threads()
    command, rest = argv[0], argv[1:]
    from csa_lightning import pipeline

    if command in OWN_SUBCOMMANDS:
        pipeline.run_subcommand(command, rest)
    elif command in LIGHTNING_SUBCOMMANDS:
        config = pipeline.config_path(rest)
        if command == "fit" and config is not None and pipeline.is_pipeline_config(config):
            pipeline.run_subcommand("fit", rest)
        else:
            run_lightning_cli(argv)
    else:
        sys.exit(f"unknown subcommand {command!r}; run `python -m csa_lightning --help` for the list")


def run_lightning_cli(args: Sequence[str]):
    """Run LightningCLI in-process; returns the CLI object (its .trainer, .model, .datamodule)."""
    from csa_lightning.lightning_cli import CSALightningCLI

    return CSALightningCLI(args=list(args))


if __name__ == "__main__":
    main()
