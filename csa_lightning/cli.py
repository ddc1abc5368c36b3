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
import argparse
import contextlib
import logging
from typing import Any, Iterator, Sequence

import torch
import yaml

LIGHTNING_SUBCOMMANDS = ("fit", "validate", "test", "predict")
OWN_SUBCOMMANDS = {
    "collect": "collect the expert dataset of a pipeline config (reused when it already exists)",
    "evaluate": "run the evaluation protocol (pilots x copilots x alphas x seeds) -> results.json/.md, plots",
    "calibrate": "sweep each surrogate pilot's flaw eps and plot success vs eps",
    "train-expert": "train a TorchRL expert (SAC / PPO) for a task",
    "export": "export a student checkpoint to ONNX (torch-free deployment, csa_lightning.runtime)",
    "play": "fly the lander yourself with the copilot (pygame window), recording the session",
    "replay": "render a recorded play session to a video (and TensorBoard)",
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


# errors that are about the user's files and settings, not bugs: one line on stderr, exit status 1
USER_ERRORS = (
    ("csa_lightning.artefacts", "ArtefactError"),  # a damaged / foreign checkpoint
    ("csa_lightning.datamodules.integrity", "DatasetError"),  # a damaged dataset
    ("csa_lightning.trust", "UntrustedImportError"),  # a reference to a module outside the trusted packages
)
DEBUG_ENV = "CSA_DEBUG"


def user_error(err: BaseException) -> bool:
    """Whether `err` is a user-facing error (a file missing, present, unwritable, damaged, untrusted).
    The package's error types are looked up where already imported: one raised means its module is."""
    if isinstance(err, (FileNotFoundError, FileExistsError, PermissionError)):
        return True
    for module, name in USER_ERRORS:
        cls = getattr(sys.modules.get(module), name, None)
        if cls is not None and isinstance(err, cls):
            return True
    return False


@contextlib.contextmanager
def user_errors() -> Iterator[None]:
    """A user-facing error becomes `error: <message>` (one line, exit status 1) unless CSA_DEBUG=1."""
    try:
        yield
    except Exception as err:  # noqa: BLE001 - filtered by user_error; everything else propagates
        if not user_error(err) or os.environ.get(DEBUG_ENV) == "1":
            raise
        message = " ".join(str(err).split()) or type(err).__name__
        raise SystemExit(message if message.startswith("error: ") else f"error: {message}") from None


def main(argv: Sequence[str] | None = None) -> None:
    argv = list(sys.argv[1:] if argv is None else argv)
    if not argv or argv[0] in ("-h", "--help"):
        own = "".join(f"  {name:<10} {text}\n" for name, text in OWN_SUBCOMMANDS.items())
        print(USAGE.format(own=own))
        return
    configure_threads()
    with user_errors():
        _dispatch(argv)


def _dispatch(argv: list[str]) -> None:
    command, rest = argv[0], argv[1:]
    from csa_lightning import pipeline

    if command in OWN_SUBCOMMANDS:
        run_subcommand(command, rest)
    elif command in LIGHTNING_SUBCOMMANDS:
        config = pipeline.config_path(rest)
        if command == "fit" and config is not None and pipeline.is_pipeline_config(config):
            run_subcommand("fit", rest)
        else:
            run_lightning_cli(argv)
    else:
        sys.exit(f"unknown subcommand {command!r}; run `python -m csa_lightning --help` for the list")


def run_lightning_cli(args: Sequence[str]):
    """Run LightningCLI in-process; returns the CLI object (its .trainer, .model, .datamodule)."""
    from csa_lightning.lightning_cli import run_lightning_cli as run

    return run(args)


# --- subcommands over a pipeline config -----------------------------------------------------------
def _parser(command: str, description: str) -> argparse.ArgumentParser:
    p = argparse.ArgumentParser(prog=f"python -m csa_lightning {command}", description=description)
    p.add_argument("--config", "-c", required=True, help="a pipeline config, e.g. conf/lander.yaml")
    p.add_argument("--seed", type=int, default=None, help="override the pipeline seed")
    p.add_argument("--run_dir", default=None, help="override the run directory")
    p.add_argument("--data_path", default=None, help="override the dataset path")
    p.add_argument("--print_config", action="store_true", help="print the resolved pipeline config and exit")
    return p


def _fit(args: Sequence[str]) -> None:
    from csa_lightning.pipeline import Pipeline

    p = _parser("fit", "Run the whole chain of a pipeline config (collect, stages, evaluation).")
    p.add_argument("--force", default="", help="comma-separated stages to retrain even if their checkpoint exists")
    p.add_argument("--stages", default=None,
                   help="comma-separated stages to run (default: all); the others are neither trained nor checked")
    p.add_argument("--skip_evaluate", action="store_true", help="stop after the stages (run `evaluate` later)")
    ns, extra = p.parse_known_args(args)
    pipe = Pipeline(ns.config, ns)
    if ns.print_config:
        return _print(pipe)
    pipe.run(force=_csv(ns.force) or [], extra_args=extra, only=_csv(ns.stages), evaluate=not ns.skip_evaluate)


def _collect(args: Sequence[str]) -> None:
    from csa_lightning.pipeline import Pipeline

    p = _parser("collect", "Collect (or reuse) the expert dataset of a pipeline config.")
    p.add_argument("--overwrite", action="store_true", help="replace an existing dataset")
    ns = p.parse_args(args)
    pipe = Pipeline(ns.config, ns)
    if ns.print_config:
        return _print(pipe)
    print(pipe.collect(overwrite=ns.overwrite))


def _csv(value: str | None, cast=str) -> list | None:
    return [cast(v) for v in value.split(",") if v] if value else None


def _copilot_alphas(values: list[str] | None) -> dict[str, list[float]] | None:
    """["csa-adaptive=1.0", "csa=0.1,0.2"] -> {"csa-adaptive": [1.0], "csa": [0.1, 0.2]}."""
    if not values:
        return None
    out = {}
    for value in values:
        name, sep, alphas = value.partition("=")
        if not sep or not name or not alphas:
            raise SystemExit(f"--copilot_alphas takes COPILOT=A[,B...], e.g. csa-adaptive=1.0; got {value!r}")
        out[name] = _csv(alphas, _float)
    return out


def _adaptive_rule(value: str | None) -> dict[str, float] | None:
    """`--adaptive_rule alpha_min=0.1,gain=0.5` (`AdaptiveRule.parse_overrides`); a malformed value exits with its message."""
    from csa_lightning.copilots.adaptive_rule import AdaptiveRule

    try:
        return AdaptiveRule.parse_overrides(value)
    except ValueError as err:
        raise SystemExit(f"--{err}") from None


def _evaluate(args: Sequence[str]) -> None:
    from csa_lightning.pipeline import Pipeline

    p = _parser("evaluate", "Evaluate copilots with the surrogate pilots (the paper's protocol).")
    p.add_argument("--copilots", default=None, help="comma-separated: none,csa,csa-dagger,csa-adaptive,csa-dagger-adaptive,edm-teacher,edm-teacher-dagger,ddpm")
    p.add_argument("--pilots", default=None, help="comma-separated pilot names (eps from the config)")
    p.add_argument("--alphas", default=None, help="comma-separated alphas")
    p.add_argument("--copilot_alphas", action="append", default=None, metavar="COPILOT=A,B",
                   help="a copilot's own alphas instead of --alphas (repeatable), e.g. csa-adaptive=1.0 "
                        "(the default for the adaptive copilots: their rule alone)")
    p.add_argument("--adaptive_rule", default=None, metavar="NAME=V,...",
                   help="overrides of the adaptive copilots' constants (AdaptiveRule), e.g. alpha_min=0.1,gain=0.5; "
                        "default: the method's own, fixed once (copilots/adaptive_rule.py)")
    p.add_argument("--seeds", type=int, default=None, help="number of reported seeds (the paper: 10)")
    p.add_argument("--selection_seeds", type=int, default=None, help="number of alpha-selection seeds (default 2)")
    p.add_argument("--episodes_per_seed", type=int, default=None, help="episodes per seed (the paper: 30)")
    p.add_argument("--full_sweep", action="store_true", default=None,
                   help="also report every alpha on the reported seeds (the alpha-sweep figure); default: table mode")
    p.add_argument("--workers", type=int, default=None, help="processes for the episodes (default: the number of cores)")
    p.add_argument("--fresh", action="store_true",
                   help="rerun every work unit instead of reusing the finished ones kept in <out_dir>/units")
    p.add_argument("--student", default=None, help="student checkpoint (default: the pipeline's)")
    p.add_argument("--teacher", default=None)
    p.add_argument("--forward", default=None)
    p.add_argument("--ddpm", default=None)
    p.add_argument("--out_dir", default=None)
    ns = p.parse_args(args)
    pipe = Pipeline(ns.config, ns)
    if ns.print_config:
        return _print(pipe)
    checkpoints = {k: v for k, v in (("student", ns.student), ("teacher", ns.teacher), ("forward", ns.forward), ("ddpm", ns.ddpm)) if v}
    pipe.evaluate({
        "copilots": _csv(ns.copilots),
        "pilot_names": _csv(ns.pilots),
        "alphas": _csv(ns.alphas, _float),
        "copilot_alphas": _copilot_alphas(ns.copilot_alphas),
        "adaptive_rule": _adaptive_rule(ns.adaptive_rule),
        "seeds": ns.seeds,
        "selection_seeds": ns.selection_seeds,
        "episodes_per_seed": ns.episodes_per_seed,
        "full_sweep": ns.full_sweep,
        "workers": ns.workers,
        "resume": False if ns.fresh else None,
        "checkpoints": checkpoints or None,
        "out_dir": ns.out_dir,
    })


def _calibrate(args: Sequence[str]) -> None:
    from csa_lightning.pipeline import Pipeline

    p = _parser("calibrate", "Sweep each surrogate pilot's eps and plot success vs eps.")
    ns = p.parse_args(args)
    pipe = Pipeline(ns.config, ns)
    if ns.print_config:
        return _print(pipe)
    pipe.calibrate()


def _train_expert(args: Sequence[str]) -> None:
    from csa_lightning.pipeline import Pipeline
    from csa_lightning.rl.train import check_settings, train_expert

    p = _parser(
        "train-expert",
        "Train a TorchRL expert from the config's train_expert section. Any key of that section "
        "(a keyword of train_sac / train_ppo) can be overridden as --key value, e.g. "
        "--total_frames 20000 --max_wall_seconds 600.",
    )
    ns, extra = p.parse_known_args(args)
    pipe = Pipeline(ns.config, ns)
    settings = pipe.train_expert_settings(_parse_overrides(extra))
    try:
        check_settings(settings)
    except ValueError as err:
        raise SystemExit(f"{ns.config}: train_expert: {err}") from None
    if ns.print_config:
        return _print(pipe)
    train_expert(**settings)


def _lazy(module: str) -> Any:
    """A subcommand whose code lives in `module` (its `main(args)`), imported only when run."""

    def run(args: Sequence[str]) -> None:
        import importlib

        importlib.import_module(module).main(list(args))

    return run


SUBCOMMANDS = {
    "fit": _fit,
    "collect": _collect,
    "evaluate": _evaluate,
    "calibrate": _calibrate,
    "train-expert": _train_expert,
    "export": _lazy("csa_lightning.deploy.export"),
    "play": _lazy("csa_lightning.human.play"),
    "replay": _lazy("csa_lightning.human.replay"),
}


def run_subcommand(command: str, args: Sequence[str]) -> None:
    logging.basicConfig(level=logging.INFO, format="[%(name)s] %(message)s")
    # Lightning prints its own records through the handler of its top logger ("INFO: ..."); passed on to
    # ours as well they would show twice
    logging.getLogger("lightning").propagate = False
    if command not in SUBCOMMANDS:  # pragma: no cover
        raise SystemExit(f"unknown subcommand {command}")
    with user_errors():
        SUBCOMMANDS[command](args)


def _float(value: str) -> float:
    try:
        return float(value)
    except ValueError:
        raise SystemExit(f"not a number: {value!r}") from None


def _parse_overrides(extra: Sequence[str]) -> dict[str, Any]:
    """``--key value`` / ``--key=value`` pairs; values are YAML (numbers, lists, null)."""
    out: dict[str, Any] = {}
    items = list(extra)
    while items:
        item = items.pop(0)
        if not item.startswith("--"):
            raise SystemExit(f"unexpected argument {item!r}: overrides are --key value")
        key, eq, value = item[2:].partition("=")
        if not eq:
            if not items:
                raise SystemExit(f"--{key} needs a value")
            value = items.pop(0)
        out[key] = yaml.safe_load(value)
    return out


def _print(pipe) -> None:
    yaml.safe_dump(pipe.resolved(), sys.stdout, sort_keys=False)


if __name__ == "__main__":
    main()
