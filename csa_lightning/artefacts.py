"""Stage artefacts that a kill cannot lose or fake: staging, completion records, swap-in, resume.

A pipeline stage trains in `<run_dir>/.staging/<stage>/` (its logger's save_dir is the staging
root), checkpointing there as it goes. Only when `fit` returns is a completion record written
(steps done, the stage's config hash, library versions, wall time) and the folder swapped onto
`<run_dir>/<stage>/`; the previous artefact survives until that moment. Reuse requires the record,
so a checkpoint left by a killed run is never taken for a finished one, and a killed stage resumes
from its staging `last.ckpt` when its config hash is unchanged.

A kill leaves one of four states, each taken up by the next run: nothing staged (train); a staging
folder without a readable `last.ckpt` (train from the start); a staging `last.ckpt` (resume from it
when the config hash matches); a staging folder with its completion record but not yet swapped in
(finished work: swapped in, never trained again). `read_checkpoint` is the one reader of checkpoint
files: weights only, with errors that name the file and never suggest unpickling it.
"""

from __future__ import annotations

import hashlib
import json
import os
import pickle
import re
import shutil
import time
from functools import lru_cache
from pathlib import Path
from typing import Any, Sequence

from csa_lightning.atomic import atomic_write_json, failpoint, recover_directory, swap_directory
from csa_lightning.versions import library_versions

COMPLETE = "complete.json"  # the completion record of a finished stage
STARTED = "started.json"  # what a staging folder is training (its config hash), for resume


class ArtefactError(ValueError):
    """A checkpoint or artefact file that cannot be used: the message names it and what to do."""


def read_checkpoint(path: str | os.PathLike, what: str = "checkpoint") -> dict[str, Any]:
    """`torch.load(path, weights_only=True)` as a dict, or an ArtefactError / FileNotFoundError that
    says what is wrong with the file. Nothing in the file is ever executed: a file that needs more
    than tensors and plain values is refused, and no message suggests loading it otherwise."""
    import torch

    path = Path(path)
    name = repr(str(path))
    if path.is_dir():
        raise ArtefactError(f"the {what} {name} is a folder, not a checkpoint file")
    if not path.is_file():
        raise FileNotFoundError(f"{what} not found: {name}")
    if path.stat().st_size == 0:
        raise ArtefactError(f"the {what} {name} is empty (0 bytes; an interrupted write?): produce it again")
    try:
        content = torch.load(path, map_location="cpu", weights_only=True)
    except pickle.UnpicklingError as err:
        found = re.search(r"GLOBAL (\S+)", str(err))
        if found:
            raise ArtefactError(f"the {what} {name} refers to the Python object {found.group(1)}, which no checkpoint of "
                                "this package holds: refused unread (loading it could run code from the file)") from None
        raise ArtefactError(f"the {what} {name} is not a torch checkpoint (corrupt, or another format): produce it again") from None
    except Exception as err:  # noqa: BLE001 - a zip / stream error of any type: the file is damaged
        raise ArtefactError(f"the {what} {name} is damaged or truncated ({_first_sentence(err)}): produce it again") from None
    if not isinstance(content, dict):
        raise ArtefactError(f"the {what} {name} holds a {type(content).__name__}, not a checkpoint (a dict of weights and settings)")
    return content


@lru_cache(maxsize=None)
def _sha256(path: str, size: int, mtime_ns: int) -> str:
    digest = hashlib.sha256()
    with open(path, "rb") as f:
        for chunk in iter(lambda: f.read(1 << 20), b""):
            digest.update(chunk)
    return digest.hexdigest()


def file_sha256(path: str | os.PathLike) -> str:
    """sha256 of a file's bytes: which weights a result, export or session came from.

    Memoised per (resolved path, size, mtime): an evaluation keys hundreds of units on the same
    checkpoints and hashes each file once; a rewritten file has a new mtime and is hashed again."""
    st = Path(path).stat()
    return _sha256(str(Path(path).resolve()), st.st_size, st.st_mtime_ns)


def _first_sentence(err: BaseException) -> str:
    text = str(err).strip().split(". ")[0].splitlines()[0] if str(err).strip() else ""
    text = "" if "weights_only" in text else text  # never relay torch's advice to unpickle the file
    return f"{type(err).__name__}: {text}" if text else type(err).__name__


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


def _complete(record: dict[str, Any] | None) -> bool:
    return bool(record) and record.get("complete") is True


def completion_record(stage_dir: str | Path) -> dict[str, Any] | None:
    """The record of a finished stage, None if the folder holds no finished artefact. A kill during
    the swap is undone first, and a finished staging folder that was not swapped in yet is swapped in."""
    stage_dir = Path(stage_dir)
    recover_directory(stage_dir)
    staging = staging_root(stage_dir.parent) / stage_dir.name
    if _complete(_read(staging / COMPLETE)):
        publish(staging, stage_dir)
    record = _read(stage_dir / COMPLETE)
    return record if _complete(record) else None


def publish(staging: Path, stage_dir: Path) -> None:
    """Swap the finished `staging` folder onto `stage_dir` (the previous artefact survives until then)."""
    failpoint("stage.recorded", stage_dir)
    swap_directory(staging, stage_dir)
    (stage_dir / STARTED).unlink(missing_ok=True)


def resumable(last: Path) -> str | None:
    """None if `last` is a checkpoint a killed run can resume from, else what is wrong with it."""
    try:
        checkpoint = read_checkpoint(last, "staging checkpoint")
    except (ArtefactError, OSError) as err:
        return str(err)
    if not isinstance(checkpoint.get("state_dict"), dict) or not isinstance(checkpoint.get("global_step"), int):
        return f"{last} has no state_dict / global_step"
    return None


def begin(staging: Path, digest: str) -> Path | None:
    """Prepare `staging` for a run with config hash `digest`; returns the checkpoint to resume from
    (a killed run of the same config, checked readable first), else None after clearing whatever an
    other config left. A staging folder that already finished (killed before its swap) resumes at
    its last step, which trains no further and swaps it in; one of another config is swapped in
    first, so that the newest finished artefact survives the new run."""
    last = staging / "checkpoints" / "last.ckpt"
    finished = _read(staging / COMPLETE)
    started = finished if _complete(finished) else _read(staging / STARTED)
    if started and started.get("config_hash") == digest and last.is_file():
        problem = resumable(last)
        if problem is None:
            return last
        print(f"[csa] stage {staging.name}: not resuming ({problem}): training from the start", flush=True)
    elif _complete(finished):
        publish(staging, staging.parent.parent / staging.name)
    shutil.rmtree(staging, ignore_errors=True)
    staging.mkdir(parents=True)
    atomic_write_json(staging / STARTED, {"config_hash": digest, "started": time.time()})
    return None


def finish(staging: Path, stage_dir: Path, digest: str, args: Sequence[str], seconds: float) -> dict[str, Any]:
    """Write the completion record into `staging`, then swap it onto `stage_dir`."""
    last = staging / "checkpoints" / "last.ckpt"
    steps = int(read_checkpoint(last, "stage checkpoint").get("global_step", -1)) if last.is_file() else None
    record = {"complete": True, "config_hash": digest, "global_step": steps, "args": [str(a) for a in args],
              "wall_seconds": round(seconds, 1), "library_versions": library_versions()}
    atomic_write_json(staging / COMPLETE, record)
    publish(staging, stage_dir)
    return record


__all__ = ["COMPLETE", "ArtefactError", "begin", "completion_record", "config_hash", "finish", "publish", "read_checkpoint",
           "resumable", "staging_root"]
