"""Stage artefacts that a kill cannot lose or fake: staging, completion records, swap-in, resume.

A pipeline stage trains in `<run_dir>/.staging/<stage>/` (its logger's save_dir is the staging
root), checkpointing there as it goes. Only when `fit` returns is a completion record written
(steps done, the stage's config hash, library versions, wall time) and the folder swapped onto
`<run_dir>/<stage>/`; the previous artefact survives until that moment. Reuse requires the record,
so a checkpoint left by a killed run is never taken for a finished one, and a killed stage resumes
from its staging `last.ckpt` when its config hash is unchanged.
"""

from __future__ import annotations

import hashlib
import json
import shutil
import time
from pathlib import Path
from typing import Any, Sequence

from csa_lightning.atomic import atomic_write_json, recover_directory, swap_directory
from csa_lightning.versions import library_versions

COMPLETE = "complete.json"  # the completion record of a finished stage
STARTED = "started.json"  # what a staging folder is training (its config hash), for resume


def staging_root(run_dir: str | Path) -> Path:
    return Path(run_dir) / ".staging"


def config_hash(args: Sequence[str], config_file: str | Path) -> str:
    """sha256 of the stage's resolved arguments and its stage config file's text."""
    text = Path(config_file).read_text() if Path(config_file).is_file() else ""
    payload = json.dumps({"args": [str(a) for a in args], "config": text}, sort_keys=True)
    return hashlib.sha256(payload.encode()).hexdigest()


def _read(path: Path) -> dict[str, Any] | None:
    try:
        record = json.loads(path.read_text())
    except (OSError, json.JSONDecodeError):
        return None
    return record if isinstance(record, dict) else None


def completion_record(stage_dir: str | Path) -> dict[str, Any] | None:
    """The record of a finished stage, None if the folder holds no finished artefact."""
    recover_directory(stage_dir)
    record = _read(Path(stage_dir) / COMPLETE)
    return record if record and record.get("complete") is True else None


def begin(staging: Path, digest: str) -> Path | None:
    """Prepare `staging` for a run with config hash `digest`; returns the checkpoint to resume from
    (a killed run of the same config), else None after clearing whatever an other config left."""
    started = _read(staging / STARTED)
    last = staging / "checkpoints" / "last.ckpt"
    if started and started.get("config_hash") == digest and last.is_file():
        return last
    shutil.rmtree(staging, ignore_errors=True)
    staging.mkdir(parents=True)
    atomic_write_json(staging / STARTED, {"config_hash": digest, "started": time.time()})
    return None


def finish(staging: Path, stage_dir: Path, digest: str, args: Sequence[str], seconds: float) -> dict[str, Any]:
    """Write the completion record into `staging`, then swap it onto `stage_dir`."""
    import torch

    last = staging / "checkpoints" / "last.ckpt"
    steps = int(torch.load(last, map_location="cpu", weights_only=True).get("global_step", -1)) if last.is_file() else None
    record = {"complete": True, "config_hash": digest, "global_step": steps, "args": [str(a) for a in args],
              "wall_seconds": round(seconds, 1), "library_versions": library_versions()}
    atomic_write_json(staging / COMPLETE, record)
    (staging / STARTED).unlink(missing_ok=True)
    swap_directory(staging, stage_dir)
    return record


__all__ = ["COMPLETE", "begin", "completion_record", "config_hash", "finish", "staging_root"]
