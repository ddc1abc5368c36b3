"""The explicit training chain of a pipeline config (e.g. conf/lander.yaml).

A pipeline config names its stages and their artefacts:
  data:     where the expert dataset lives and how it is collected (`collect`)
  stages:   teacher / forward / student (and any other), each a LightningCLI stage config run with
            `fit`; its artefact is <run_dir>/<stage>/checkpoints/{best,last}.ckpt and is reused when
            present and `reuse: true`
  evaluate: the final surrogate-vs-copilot table (`evaluate`)
Every stage gets `--seed_everything <seed>`, the dataset path and the run directory, so one seed
fixes collection, training and evaluation.
"""

from __future__ import annotations

import argparse
import inspect
import json
import logging
import os
import re
import shutil
import sys
import time
from pathlib import Path
from typing import Any, Sequence

import yaml

log = logging.getLogger("csa_lightning")

PLACEHOLDER = re.compile(r"\{(run_dir|seed|data_path)\}")
PIPELINE_KEYS = {"seed", "run_dir", "data", "stages", "evaluate", "calibrate", "train_expert"}
STAGE_KEYS = {"config", "reuse", "args", "checkpoint"}


def config_path(args: Sequence[str]) -> str | None:
    for i, a in enumerate(args):
        if a in ("--config", "-c") and i + 1 < len(args):
            return args[i + 1]
        if a.startswith("--config="):
            return a.split("=", 1)[1]
    return None


def is_pipeline_config(path: str) -> bool:
    return "stages" in load_yaml(path)


def load_yaml(path: str) -> dict[str, Any]:
    if not os.path.isfile(path):
        raise SystemExit(f"config file not found: {path!r}")
    with open(path) as f:
        content = yaml.safe_load(f) or {}
    if not isinstance(content, dict):
        raise SystemExit(f"{path}: a config must be a YAML mapping")
    return content


class Pipeline:
    def __init__(self, path: str, overrides: argparse.Namespace | None = None) -> None:
        self.path = path
        cfg = load_yaml(path)
        unknown = set(cfg) - PIPELINE_KEYS
        if unknown:
            raise SystemExit(f"{path}: unknown key(s) {sorted(unknown)}; a pipeline config has {sorted(PIPELINE_KEYS)}")
        if overrides is not None:
            if getattr(overrides, "seed", None) is not None:
                cfg["seed"] = overrides.seed
            if getattr(overrides, "run_dir", None):
                cfg["run_dir"] = overrides.run_dir
        self.seed = int(cfg.get("seed", 0))
        self.run_dir = PLACEHOLDER.sub(lambda m: str(self.seed) if m.group(1) == "seed" else m.group(0), str(cfg.get("run_dir", "runs/default")))
        self.cfg = cfg
        self.data = dict(cfg.get("data") or {})
        _check_keys(f"{path}: data", self.data, _signature_keys("collect"))
        if "path" not in self.data:
            raise SystemExit(f"{path}: data.path is required (where the dataset is written / read)")
        if overrides is not None and getattr(overrides, "data_path", None):
            self.data["path"] = overrides.data_path
        self.data["path"] = self.format(self.data["path"])
        self.stages: dict[str, dict[str, Any]] = {}
        for name, stage in (cfg.get("stages") or {}).items():
            stage = dict(stage or {})
            _check_keys(f"{path}: stages.{name}", stage, STAGE_KEYS)
            if "config" not in stage:
                raise SystemExit(f"{path}: stages.{name}.config is required (the stage's LightningCLI config)")
            self.stages[name] = stage

    def format(self, value: Any) -> Any:
        """Substitute {run_dir}, {seed} and {data_path}; other braces (YAML / JSON values) pass through."""
        if isinstance(value, str):
            fields = {"run_dir": self.run_dir, "seed": str(self.seed), "data_path": str(self.data.get("path", ""))}
            return PLACEHOLDER.sub(lambda m: fields[m.group(1)], value)
        if isinstance(value, list):
            return [self.format(v) for v in value]
        if isinstance(value, dict):
            return {k: self.format(v) for k, v in value.items()}
        return value

    def stage_dir(self, name: str) -> Path:
        return Path(self.run_dir) / name

    def artefact(self, name: str) -> Path:
        """The checkpoint a stage hands on: best.ckpt (chosen by rollout success) if any, else last.ckpt."""
        stage = self.stages.get(name, {})
        if stage.get("checkpoint"):
            return Path(self.format(stage["checkpoint"]))
        ckpt = self.stage_dir(name) / "checkpoints"
        return ckpt / "best.ckpt" if (ckpt / "best.ckpt").is_file() else ckpt / "last.ckpt"

    # --- stages -------------------------------------------------------------------------------
    def collect(self, overwrite: bool = False) -> Path:
        from csa_lightning.datamodules.collection import collect

        kwargs = {k: v for k, v in self.data.items()}
        kwargs.setdefault("seed", self.seed)
        return collect(**kwargs, overwrite=overwrite)

    def stage_args(self, name: str, extra_args: Sequence[str] = ()) -> list[str]:
        """The LightningCLI arguments this pipeline runs stage `name` with (printed in the log)."""
        stage = self.stages[name]
        return [
            "fit",
            "--config", stage["config"],
            "--seed_everything", str(self.seed),
            "--data.path", self.data["path"],
            "--data.env", self.data.get("env", "lander"),
            "--trainer.logger.init_args.save_dir", self.run_dir,
            *[str(a) for a in self.format(list(stage.get("args", [])))],
            *extra_args,
        ]

    def fit_stage(self, name: str, extra_args: Sequence[str] = ()) -> Path:
        args = self.stage_args(name, extra_args)
        log.info("stage %s: python -m csa_lightning %s", name, " ".join(args))
        from csa_lightning.cli import run_lightning_cli

        run_lightning_cli(args)
        artefact = self.artefact(name)
        if not artefact.is_file():
            raise RuntimeError(f"stage {name!r} finished but wrote no checkpoint at {artefact}")
        return artefact

    def run(self, force: Sequence[str] = (), extra_args: Sequence[str] = ()) -> None:
        t_start = time.perf_counter()
        timings: dict[str, float] = {}
        t0 = time.perf_counter()
        self.collect()
        timings["collect"] = time.perf_counter() - t0
        for name, stage in self.stages.items():
            artefact = self.artefact(name)
            if stage.get("reuse", True) and name not in force and artefact.is_file():
                print(f"[csa] stage {name}: reusing {artefact}", flush=True)
                continue
            if self.stage_dir(name).exists() and not stage.get("reuse", True) or name in force:
                shutil.rmtree(self.stage_dir(name) / "checkpoints", ignore_errors=True)
            print(f"[csa] stage {name}: training ({stage['config']})", flush=True)
            t0 = time.perf_counter()
            self.fit_stage(name, extra_args)
            timings[name] = time.perf_counter() - t0
        if self.cfg.get("evaluate"):
            t0 = time.perf_counter()
            self.evaluate()
            timings["evaluate"] = time.perf_counter() - t0
        timings["total"] = time.perf_counter() - t_start
        print("[csa] stage wall times (s): " + json.dumps({k: round(v, 1) for k, v in timings.items()}), flush=True)

    def evaluate(self, overrides: dict[str, Any] | None = None) -> list[dict[str, Any]]:
        from csa_lightning.evaluation.run import run_evaluation

        settings = self.format(dict(self.cfg.get("evaluate") or {}))
        settings.update({k: v for k, v in (overrides or {}).items() if v is not None})
        return run_evaluation(self, settings)


def _signature_keys(function: str) -> set[str]:
    from csa_lightning.datamodules import collection as collect_module

    params = inspect.signature(getattr(collect_module, function)).parameters
    return {p for p in params if p not in ("overwrite", "progress")}


def _check_keys(where: str, given: dict[str, Any], allowed: set[str]) -> None:
    unknown = set(given) - allowed
    if unknown:
        raise SystemExit(f"{where}: unknown key(s) {sorted(unknown)}; allowed: {sorted(allowed)}")


# --- subcommands ----------------------------------------------------------------------------------
def _parser(command: str, description: str) -> argparse.ArgumentParser:
    p = argparse.ArgumentParser(prog=f"python -m csa_lightning {command}", description=description)
    p.add_argument("--config", "-c", required=True, help="a pipeline config, e.g. conf/lander.yaml")
    p.add_argument("--seed", type=int, default=None, help="override the pipeline seed")
    p.add_argument("--run_dir", default=None, help="override the run directory")
    p.add_argument("--data_path", default=None, help="override the dataset path")
    p.add_argument("--print_config", action="store_true", help="print the resolved pipeline config and exit")
    return p


def run_subcommand(command: str, args: Sequence[str]) -> None:
    logging.basicConfig(level=logging.INFO, format="[%(name)s] %(message)s")
    if command == "fit":
        p = _parser("fit", "Run the whole chain of a pipeline config (collect, stages, evaluation).")
        p.add_argument("--force", default="", help="comma-separated stages to retrain even if their checkpoint exists")
        ns, extra = p.parse_known_args(args)
        pipe = Pipeline(ns.config, ns)
        if ns.print_config:
            return _print(pipe)
        pipe.run(force=[s for s in ns.force.split(",") if s], extra_args=extra)
    elif command == "collect":
        p = _parser("collect", "Collect (or reuse) the expert dataset of a pipeline config.")
        p.add_argument("--overwrite", action="store_true", help="replace an existing dataset")
        ns = p.parse_args(args)
        pipe = Pipeline(ns.config, ns)
        if ns.print_config:
            return _print(pipe)
        print(pipe.collect(overwrite=ns.overwrite))
    elif command == "evaluate":
        p = _parser("evaluate", "Evaluate copilots with the surrogate pilots (the paper's protocol).")
        p.add_argument("--copilots", default=None, help="comma-separated: none,csa,csa-joint,edm-teacher,ddpm")
        p.add_argument("--pilots", default=None, help="comma-separated pilot names (eps from the config)")
        p.add_argument("--alphas", default=None, help="comma-separated alphas")
        p.add_argument("--seeds", type=int, default=None, help="number of evaluation seeds")
        p.add_argument("--episodes_per_seed", type=int, default=None)
        p.add_argument("--student", default=None, help="student checkpoint (default: the pipeline's)")
        p.add_argument("--teacher", default=None)
        p.add_argument("--forward", default=None)
        p.add_argument("--ddpm", default=None)
        p.add_argument("--out_dir", default=None)
        ns = p.parse_args(args)
        pipe = Pipeline(ns.config, ns)
        if ns.print_config:
            return _print(pipe)
        overrides = {
            "copilots": ns.copilots.split(",") if ns.copilots else None,
            "pilot_names": ns.pilots.split(",") if ns.pilots else None,
            "alphas": [float(a) for a in ns.alphas.split(",")] if ns.alphas else None,
            "seeds": ns.seeds,
            "episodes_per_seed": ns.episodes_per_seed,
            "checkpoints": {k: v for k, v in (("student", ns.student), ("teacher", ns.teacher), ("forward", ns.forward), ("ddpm", ns.ddpm)) if v},
            "out_dir": ns.out_dir,
        }
        pipe.evaluate(overrides)
    elif command == "calibrate":
        p = _parser("calibrate", "Sweep each surrogate pilot's eps and plot success vs eps.")
        ns = p.parse_args(args)
        pipe = Pipeline(ns.config, ns)
        if ns.print_config:
            return _print(pipe)
        from csa_lightning.evaluation.run import run_calibration

        run_calibration(pipe, pipe.format(dict(pipe.cfg.get("calibrate") or {})))
    elif command == "train-expert":
        p = _parser(
            "train-expert",
            "Train a TorchRL expert from the config's train_expert section. Any key of that section "
            "(a keyword of train_sac / train_ppo) can be overridden as --key value, e.g. "
            "--total_frames 20000 --max_wall_seconds 600.",
        )
        ns, extra = p.parse_known_args(args)
        pipe = Pipeline(ns.config, ns)
        settings = pipe.format(dict(pipe.cfg.get("train_expert") or {}))
        if not settings:
            raise SystemExit(f"{ns.config} has no train_expert: section")
        from csa_lightning.experts.train import check_settings, train_expert

        settings.update(_parse_overrides(extra))
        settings.setdefault("seed", pipe.seed)
        try:
            check_settings(settings)
        except ValueError as err:
            raise SystemExit(f"{ns.config}: train_expert: {err}") from None
        if ns.print_config:
            return _print(pipe)
        train_expert(**settings)
    else:  # pragma: no cover
        raise SystemExit(f"unknown subcommand {command}")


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


def _print(pipe: Pipeline) -> None:
    resolved = dict(pipe.format(dict(pipe.cfg)), seed=pipe.seed, run_dir=pipe.run_dir, data=pipe.data)
    yaml.safe_dump(resolved, sys.stdout, sort_keys=False)
