"""The explicit training chain of a pipeline config (e.g. conf/lander.yaml): orchestration only.

A pipeline config names its stages and their artefacts:
  data:     where the expert dataset lives and how it is collected (`collect`)
  stages:   teacher / forward / student (and any other), each a LightningCLI stage config run with
            `fit`; its artefact is <run_dir>/<stage>/checkpoints/{best,last}.ckpt, trained in
            <run_dir>/.staging/<stage> and swapped in with a completion record only when it finished
            (csa_lightning/artefacts.py), reused when that record exists and `reuse: true`; a killed
            stage resumes from its staging last.ckpt (written every `checkpoint_every` steps)
  evaluate: the final surrogate-vs-copilot table (`evaluate`)
The task (env, env kwargs, expert, pilots' eps, alphas) is resolved once into a `Task` and handed
to every stage as a plain value. Every stage gets `--seed_everything <seed>`, the dataset path and
the run directory, so one seed fixes collection, training and evaluation, and each stage receives
its upstream checkpoints (`<stage>_checkpoint` init args, e.g. the student's teacher_checkpoint)
from this pipeline unless its `args:` set them.
"""

from __future__ import annotations

import argparse
import importlib
import inspect
import json
import logging
import os
import re
import time
from pathlib import Path
from typing import Any, Sequence

import yaml

from csa_lightning.atomic import ensure_writable
from csa_lightning.arguments import config_path  # noqa: F401  (re-exported for the entry point)
from csa_lightning.artefacts import begin, completion_record, config_hash, finish, staging_root
from csa_lightning.tasks import Task

log = logging.getLogger("csa_lightning")

PLACEHOLDER = re.compile(r"\{(run_dir|seed|data_path)\}")
PIPELINE_KEYS = {"seed", "run_dir", "data", "stages", "evaluate", "calibrate", "train_expert"}
STAGE_KEYS = {"config", "reuse", "args", "checkpoint", "checkpoint_every"}
# a stage writes last.ckpt at least this often (steps), so that a killed stage resumes close to where
# it stopped; a stage's `checkpoint_every:` overrides it (0: only the stage config's own checkpoints)
CHECKPOINT_EVERY = 500


def is_pipeline_config(path: str) -> bool:
    return "stages" in load_yaml(path)


def load_yaml(path: str) -> dict[str, Any]:
    if not os.path.isfile(path):
        raise SystemExit(f"config file not found: {path!r}")
    with open(path) as f:
        try:
            content = yaml.safe_load(f) or {}
        except yaml.YAMLError as err:
            raise SystemExit(f"{path}: not a valid YAML config: {str(err).splitlines()[0]}") from None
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
        self.seed = _integer(cfg.get("seed", 0), f"{path}: seed")
        self.run_dir = PLACEHOLDER.sub(lambda m: str(self.seed) if m.group(1) == "seed" else m.group(0), str(cfg.get("run_dir", "runs/default")))
        self.cfg = cfg
        self.data = dict(cfg.get("data") or {})
        _check_keys(f"{path}: data", self.data, _signature_keys("collect"))
        if "path" not in self.data:
            raise SystemExit(f"{path}: data.path is required (where the dataset is written / read)")
        if overrides is not None and getattr(overrides, "data_path", None):
            self.data["path"] = overrides.data_path
        self.data["path"] = self.format(self.data["path"])
        _check_collect_args(self.data, self.seed, f"{path}: data")
        self.stages: dict[str, dict[str, Any]] = {}
        for name, stage in (cfg.get("stages") or {}).items():
            stage = dict(stage or {})
            _check_keys(f"{path}: stages.{name}", stage, STAGE_KEYS)
            if "config" not in stage:
                raise SystemExit(f"{path}: stages.{name}.config is required (the stage's LightningCLI config)")
            self.stages[name] = stage

    # --- facts --------------------------------------------------------------------------------
    @property
    def task(self) -> Task:
        """The task record, from `data:` (env, env_kwargs, expert) and `evaluate:` (pilots' eps, alphas)."""
        settings = self.cfg.get("evaluate") or {}
        return Task(
            env=self.data.get("env", "lander"),
            env_kwargs=self.data.get("env_kwargs") or {},
            expert=self.data.get("expert", "heuristic"),
            expert_kwargs=self.format(self.data.get("expert_kwargs") or {}),
            eps=settings.get("pilots"),
            alphas=settings.get("alphas"),
        )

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
        _check_collect_args(kwargs, self.seed, f"{self.path}: data")
        kwargs["expert_kwargs"] = self.task.expert_kwargs
        return collect(**kwargs, overwrite=overwrite)

    def reusable(self, name: str) -> bool:
        """A finished artefact: a checkpoint and its completion record (a killed run has none)."""
        if self.stages[name].get("checkpoint"):
            return self.artefact(name).is_file()
        # first: a stage that finished but was not swapped in yet (killed during the swap) is swapped in now
        record = completion_record(self.stage_dir(name))
        if self.artefact(name).is_file() and record is None:
            print(f"[csa] stage {name}: {self.artefact(name)} has no completion record (killed, or made by an older "
                  "version): training it again", flush=True)
            return False
        return self.artefact(name).is_file()

    def upstream_args(self, name: str, given: Sequence[str]) -> list[str]:
        """`--model.init_args.<stage>_checkpoint=<artefact>` for every other stage the model takes."""
        params = _model_init_params(self.stages[name]["config"])
        out = []
        for other in self.stages:
            key = f"--model.init_args.{other}_checkpoint"
            if other != name and f"{other}_checkpoint" in params and not any(a.startswith(key) for a in given):
                out.append(f"{key}={self.artefact(other)}")
        return out

    def stage_args(self, name: str, extra_args: Sequence[str] = ()) -> list[str]:
        """The LightningCLI arguments this pipeline runs stage `name` with (printed in the log)."""
        stage, task = self.stages[name], self.task
        own = [str(a) for a in self.format(list(stage.get("args", [])))] + list(extra_args)
        return [
            "fit",
            "--config", stage["config"],
            "--seed_everything", str(self.seed),
            "--data.path", self.data["path"],
            "--data.env", task.env,
            "--data.env_kwargs", json.dumps(dict(task.env_kwargs)),
            "--data.expert", task.expert,
            "--data.expert_kwargs", json.dumps(dict(task.expert_kwargs)),
            "--data.pilot_eps", json.dumps(dict(task.eps)),
            "--trainer.logger.init_args.save_dir", str(staging_root(self.run_dir)),
            *self.upstream_args(name, own),
            *self.periodic_checkpoint_args(name),
            *own,
        ]

    def periodic_checkpoint_args(self, name: str) -> list[str]:
        every = _integer(self.stages[name].get("checkpoint_every", CHECKPOINT_EVERY), f"{self.path}: stages.{name}.checkpoint_every")
        if every <= 0:
            return []
        callback = {"class_path": "lightning.pytorch.callbacks.ModelCheckpoint",
                    "init_args": {"every_n_train_steps": every, "save_last": True, "save_top_k": 0, "enable_version_counter": False}}
        return [f"--trainer.callbacks+={json.dumps(callback)}"]

    def fit_stage(self, name: str, extra_args: Sequence[str] = ()) -> Path:
        """Train stage `name` in its staging folder, resuming a killed run of the same config, and
        swap the finished folder onto <run_dir>/<stage> with its completion record."""
        from csa_lightning.lightning_cli import run_lightning_cli

        args = self.stage_args(name, extra_args)
        upstream = [str((completion_record(self.stage_dir(o)) or {}).get("config_hash")) for o in self.stages if o != name]
        digest = config_hash([*args, *upstream], self.stages[name]["config"])
        staging = staging_root(self.run_dir) / name
        resume = begin(staging, digest)
        if resume is not None:
            print(f"[csa] stage {name}: resuming the killed run from {resume}", flush=True)
            args = [*args, "--ckpt_path", str(resume)]
        log.info("stage %s: python -m csa_lightning %s", name, " ".join(args))
        t0 = time.perf_counter()
        cli = run_lightning_cli(args)
        # the final weights: a ModelCheckpoint writes last.ckpt only at its own cadence (validation
        # epochs, every N steps), so the last steps before max_steps would otherwise be lost.
        # weights_only=False saves the full training state (optimiser, loops) so that the stage can
        # resume; said explicitly, Lightning no longer logs "`weights_only` was not set", which reads
        # as if a checkpoint were loaded with pickle (loading is always weights_only=True: artefacts)
        cli.trainer.save_checkpoint(staging / "checkpoints" / "last.ckpt", weights_only=False)
        finish(staging, self.stage_dir(name), digest, args, time.perf_counter() - t0)
        artefact = self.artefact(name)
        if not artefact.is_file():
            raise RuntimeError(f"stage {name!r} finished but wrote no checkpoint at {artefact}")
        return artefact

    def check_outputs(self) -> None:
        """Every folder this pipeline writes is writable, checked before any work starts."""
        try:
            ensure_writable(self.run_dir, "run directory")
            ensure_writable(Path(self.data["path"]).parent, "dataset folder")
            if self.cfg.get("evaluate"):
                ensure_writable(self.evaluation_plan().out_dir, "evaluation folder")
        except PermissionError as err:
            raise SystemExit(f"{self.path}: {err}") from None

    def run(self, force: Sequence[str] = (), extra_args: Sequence[str] = (), only: Sequence[str] | None = None,
            evaluate: bool = True) -> None:
        """Collect, train the stages in order (`only`: just these, e.g. to train a baseline while the
        evaluation of the others runs), then evaluate (unless `evaluate` is False)."""
        self.check_outputs()
        for flag, names in (("--force", force), ("--stages", only or ())):
            unknown = [name for name in names if name not in self.stages]
            if unknown:
                raise SystemExit(f"{flag} {','.join(unknown)}: no such stage; stages: {list(self.stages)}")
        t_start = time.perf_counter()
        timings: dict[str, float] = {}
        t0 = time.perf_counter()
        self.collect()
        timings["collect"] = time.perf_counter() - t0
        for name, stage in self.stages.items():
            if only is not None and name not in only:
                continue
            reuse = _boolean(stage.get("reuse", True), f"{self.path}: stages.{name}.reuse")
            if reuse and name not in force and self.reusable(name):
                print(f"[csa] stage {name}: reusing {self.artefact(name)}", flush=True)
                continue
            print(f"[csa] stage {name}: training ({stage['config']})", flush=True)
            t0 = time.perf_counter()
            self.fit_stage(name, extra_args)
            timings[name] = time.perf_counter() - t0
        if evaluate and self.cfg.get("evaluate"):
            t0 = time.perf_counter()
            self.evaluate()
            timings["evaluate"] = time.perf_counter() - t0
        timings["total"] = time.perf_counter() - t_start
        print("[csa] stage wall times (s): " + json.dumps({k: round(v, 1) for k, v in timings.items()}), flush=True)

    def evaluation_plan(self, overrides: dict[str, Any] | None = None):
        """The evaluate: section (plus command-line overrides) as a plain `EvaluationPlan`."""
        from csa_lightning.evaluation.plan import plan_from_settings

        settings = self.format(dict(self.cfg.get("evaluate") or {}))
        settings.update({k: v for k, v in (overrides or {}).items() if v is not None})
        checkpoints = {name: str(self.artefact(name)) for name in self.stages}
        checkpoints.update(settings.pop("checkpoints", None) or {})
        settings.setdefault("out_dir", str(Path(self.run_dir) / "eval"))
        settings.setdefault("workers", os.cpu_count() or 1)
        return plan_from_settings(self.task, self.seed, checkpoints, settings, where=f"{self.path}: evaluate")

    def evaluate(self, overrides: dict[str, Any] | None = None) -> list[dict[str, Any]]:
        from csa_lightning.evaluation.run import run_evaluation

        return run_evaluation(self.evaluation_plan(overrides))

    def calibrate(self) -> dict[str, Any]:
        from csa_lightning.evaluation.run import run_calibration

        settings = self.format(dict(self.cfg.get("calibrate") or {}))
        settings.setdefault("out_dir", str(Path(self.run_dir) / "calibration"))
        return run_calibration(self.task, self.seed, settings)

    def train_expert_settings(self, overrides: dict[str, Any]) -> dict[str, Any]:
        settings = self.format(dict(self.cfg.get("train_expert") or {}))
        if not settings:
            raise SystemExit(f"{self.path} has no train_expert: section")
        settings.update(overrides)
        settings.setdefault("env", self.task.env)
        settings.setdefault("seed", self.seed)
        if settings["env"] == self.task.env:  # the task's kwargs (time limit ...) under the RL-only ones (reward_mode ...)
            settings["env_kwargs"] = {**self.task.env_kwargs, **(settings.get("env_kwargs") or {})}
        return settings

    def resolved(self) -> dict[str, Any]:
        """The config as the pipeline runs it (what `--print_config` shows)."""
        return dict(self.format(dict(self.cfg)), seed=self.seed, run_dir=self.run_dir, data=self.data, task=self.task.to_dict())


def _model_init_params(stage_config: str) -> set[str]:
    """The init arguments of a stage config's model class (imported from its `class_path`)."""
    model = (load_yaml(stage_config).get("model") or {})
    class_path = model.get("class_path") if isinstance(model, dict) else None
    if not class_path or "." not in class_path:
        return set()
    from csa_lightning.trust import check_import_path

    check_import_path(class_path, f"{stage_config}: model.class_path")  # before importing it (it runs its code)
    module, _, name = class_path.rpartition(".")
    cls = getattr(importlib.import_module(module), name)
    return set(inspect.signature(cls.__init__).parameters)


def _check_collect_args(data: dict[str, Any], seed: int, where: str) -> None:
    """SystemExit naming the key unless every `data:` collection argument has its type and range."""
    from csa_lightning.datamodules.collection import check_collect_args

    args = {k: v for k, v in data.items() if k != "path"}
    args.setdefault("seed", seed)
    try:
        check_collect_args(**args, where=where)
    except ValueError as err:
        raise SystemExit(str(err)) from None


def _integer(value: Any, where: str) -> int:
    if isinstance(value, bool) or not isinstance(value, int):
        raise SystemExit(f"{where} must be an integer, got {value!r}")
    return value


def _boolean(value: Any, where: str) -> bool:
    if not isinstance(value, bool):
        raise SystemExit(f"{where} must be true or false, got {value!r}")
    return value


def _signature_keys(function: str) -> set[str]:
    from csa_lightning.datamodules import collection as collect_module

    params = inspect.signature(getattr(collect_module, function)).parameters
    return {p for p in params if p not in ("overwrite", "progress")}


def _check_keys(where: str, given: dict[str, Any], allowed: set[str]) -> None:
    unknown = set(given) - allowed
    if unknown:
        raise SystemExit(f"{where}: unknown key(s) {sorted(unknown)}; allowed: {sorted(allowed)}")
