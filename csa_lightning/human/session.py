"""The play-session format: every step a pilot flew, as a dataset the rest of the project can read.

A session is a folder written atomically (`csa_lightning.atomic.atomic_directory`)::

    <session>/metadata.json     kind, env, dims, episodes (seed, outcome, rows), alpha schedule,
                                copilot checkpoint, config, input device, frame timing, versions
    <session>/tensors/          TensorDict memmap, one row per env step (`STEP_FIELDS`)

The tensors hold the collected dataset's fields (`observation`, `action`, `next/observation`, `goal`,
`episode`, `reward`, `episode_seed`; `csa_lightning.datamodules.integrity.EXPECTED`), so a session is
also a dataset: ``action`` is what the env executed (the copilot's output when it was on). On top
come what a human study needs: the pilot's own action, the copilot's action, alpha, sigma, copilot
on/off, timestamps, the copilot's latency, the frame time and the per-step outcome flags.

`load_session` reads it back without unpickling (``allow_pickle=False``), after checking every
memmap file's size against its shape (a truncated file would otherwise read as zeros), every row
count against the metadata and every float for finiteness.
"""

from __future__ import annotations

import json
import math
import os
from dataclasses import dataclass, fields
from pathlib import Path
from typing import Any, Mapping

import numpy as np
import torch
from tensordict import TensorDict

from csa_lightning.artefacts import file_sha256
from csa_lightning.atomic import atomic_directory, atomic_write_json
from csa_lightning.versions import library_versions

KIND = "csa_play_session"
SESSION_FORMAT = 2  # 2 added applied_alpha (the adaptive copilots' per-step alpha)
READABLE_FORMATS = (1, 2)  # format 1 is read with applied_alpha derived from the setting (`_upgrade`)
METADATA = "metadata.json"
OUTCOMES = ("success", "crash", "timeout", "landed_off_pad")  # the lander's (envs/lander.py OUTCOME_KEYS)
ABORTED = "aborted"  # the pilot restarted or quit mid-episode

# key -> (dtype, trailing dims: "state" / "goal" / "action" / none)
STEP_FIELDS: dict[str, tuple[torch.dtype, str | None]] = {
    "observation": (torch.float32, "state"),  # what the copilot saw (no goal)
    "goal": (torch.float32, "goal"),  # what only the pilot saw (the pad)
    "pilot_action": (torch.float32, "action"),
    "copilot_action": (torch.float32, "action"),  # == pilot_action while the copilot is off or alpha == 0
    "action": (torch.float32, "action"),  # executed
    "next_observation": (torch.float32, "state"),  # stored as ("next", "observation")
    "alpha": (torch.float32, None),  # the assistance setting (also while the copilot is off); an adaptive copilot's cap
    "applied_alpha": (torch.float32, None),  # the alpha the copilot applied: the setting, an adaptive copilot's choice; 0 unassisted
    "sigma": (torch.float32, None),  # copilot.sigma(alpha); 0 without a copilot
    "copilot_on": (torch.bool, None),
    "copilot_ms": (torch.float32, None),  # wall time of copilot.act; 0 when not called
    "frame_ms": (torch.float32, None),  # time since the previous frame started
    "time": (torch.float64, None),  # seconds since the session started
    "frame": (torch.int64, None),  # frame index of the frontend (pauses between episodes have frames, no rows)
    "episode": (torch.int64, None),
    "step": (torch.int64, None),  # step within the episode
    "episode_seed": (torch.int64, None),
    "reward": (torch.float32, None),
    "done": (torch.bool, None),
    **{k: (torch.bool, None) for k in OUTCOMES},  # True on an episode's last row only
}


def checkpoint_record(path: str | os.PathLike, name: str, dagger: bool) -> dict[str, Any]:
    """What a session records about its copilot: the file, its sha256 (which weights flew) and the variant."""
    return {"checkpoint": os.fspath(path), "sha256": file_sha256(path), "name": name, "dagger": bool(dagger)}


class SessionError(ValueError):
    """A session that cannot be used: the message names the folder and what to do."""


@dataclass
class StepRecord:
    """One env step as the frontend saw it (numpy arrays of the env's dims, python scalars)."""

    observation: np.ndarray
    goal: np.ndarray
    pilot_action: np.ndarray
    copilot_action: np.ndarray
    action: np.ndarray
    next_observation: np.ndarray
    alpha: float
    applied_alpha: float
    sigma: float
    copilot_on: bool
    copilot_ms: float
    frame_ms: float
    time: float
    frame: int
    episode: int
    step: int
    episode_seed: int
    reward: float
    done: bool
    success: bool = False
    crash: bool = False
    timeout: bool = False
    landed_off_pad: bool = False


class SessionRecorder:
    """Collects steps, episodes and assistance changes in memory; `write` stores them atomically.

    Rows stay in memory (a 10-minute session at 50 FPS is 30K rows, ~5 MB): nothing touches the
    disk mid-flight, so recording never stalls the frame loop.
    """

    def __init__(self, dims: Mapping[str, int], metadata: Mapping[str, Any]) -> None:
        self.dims = {k: int(dims[k]) for k in ("state", "goal", "action")}
        self.metadata = dict(metadata)
        self.rows: list[StepRecord] = []
        self.episodes: list[dict[str, Any]] = []
        self.changes: list[dict[str, Any]] = []

    @property
    def episode_open(self) -> bool:
        return bool(self.episodes) and self.episodes[-1]["outcome"] is None

    def start_episode(self, seed: int, goal: np.ndarray, pad_chunk: int | None, t: float) -> int:
        if self.episode_open:
            raise RuntimeError("start_episode called while an episode is open: end it first")
        index = len(self.episodes)
        self.episodes.append({"episode": index, "seed": int(seed), "pad_chunk": pad_chunk, "goal": [float(g) for g in goal],
                              "first_row": len(self.rows), "num_steps": 0, "outcome": None, "return": 0.0,
                              "start_time": float(t), "end_time": None})
        return index

    def add(self, row: StepRecord) -> None:
        episode = self.episodes[-1]
        episode["num_steps"] += 1
        episode["return"] += float(row.reward)
        self.rows.append(row)

    def end_episode(self, outcome: str, t: float) -> None:
        if outcome not in (*OUTCOMES, ABORTED):
            raise ValueError(f"unknown outcome {outcome!r}; one of {(*OUTCOMES, ABORTED)}")
        if not self.episode_open:
            raise RuntimeError("end_episode called without an open episode")
        self.episodes[-1].update(outcome=outcome, end_time=float(t))

    def control(self, alpha: float, copilot_on: bool, t: float, reason: str) -> None:
        """An assistance change, effective from the next recorded row (`row`)."""
        episode = self.episodes[-1]["episode"] if self.episodes else None
        step = self.episodes[-1]["num_steps"] if self.episode_open else None
        self.changes.append({"row": len(self.rows), "episode": episode, "step": step, "time": float(t),
                             "alpha": float(alpha), "copilot_on": bool(copilot_on), "reason": reason})

    def counts(self) -> dict[str, int]:
        done = [e["outcome"] for e in self.episodes if e["outcome"] is not None]
        return {k: done.count(k) for k in (*OUTCOMES, ABORTED)}

    def tensors(self) -> TensorDict:
        n = len(self.rows)
        columns: dict[str, torch.Tensor] = {}
        for f in fields(StepRecord):
            dtype, dim = STEP_FIELDS[f.name]
            values = np.asarray([getattr(r, f.name) for r in self.rows])
            shape = (n, self.dims[dim]) if dim else (n,)
            columns[f.name] = torch.as_tensor(values.reshape(shape)).to(dtype)
        nxt = columns.pop("next_observation")
        return TensorDict({**columns, "next": TensorDict({"observation": nxt}, batch_size=[n])}, batch_size=[n])

    def write(self, path: str | os.PathLike, extra: Mapping[str, Any] | None = None) -> Path:
        """The session folder at `path`, replaced atomically; an open episode must be ended first."""
        if self.episode_open:
            raise RuntimeError("an episode is still open: end it (outcome 'aborted') before writing the session")
        if not self.rows:
            raise SessionError(f"nothing to write to {os.fspath(path)!r}: the session has no steps")
        metadata = {**self.metadata, **(extra or {}), **self._summary()}
        target = Path(path)
        with atomic_directory(target) as tmp:
            self.tensors().memmap(str(tmp / "tensors"))
            atomic_write_json(tmp / METADATA, metadata)
        return target

    def _summary(self) -> dict[str, Any]:
        return {
            "kind": KIND,
            "format": SESSION_FORMAT,
            "state_dim": self.dims["state"],
            "goal_dim": self.dims["goal"],
            "action_dim": self.dims["action"],
            "num_transitions": len(self.rows),
            "num_episodes": len(self.episodes),
            "outcome_counts": self.counts(),
            "episodes": self.episodes,
            "alpha_changes": self.changes,
            "step_fields": sorted(STEP_FIELDS),
            "library_versions": library_versions(),
        }


# --- reading ----------------------------------------------------------------------------------
@dataclass
class Session:
    """A loaded session: its folder, its step tensors and its metadata."""

    path: Path
    data: TensorDict
    metadata: dict[str, Any]

    def __len__(self) -> int:
        return int(self.data.batch_size[0])

    def episode_rows(self, episode: int) -> slice:
        e = self.metadata["episodes"][episode]
        return slice(e["first_row"], e["first_row"] + e["num_steps"])


def _fail(path: Path, what: str) -> SessionError:
    return SessionError(f"the play session at {str(path)!r} is not usable: {what}. Record it again "
                        "(`python -m csa_lightning play --config conf/lander.yaml --out <session>`, or "
                        "`python -m csa_lightning.human.scripted_human --out <session>`)")


def read_session_metadata(path: str | os.PathLike) -> dict[str, Any]:
    root = Path(path)
    meta = root / METADATA
    if not meta.is_file():
        raise _fail(root, f"{meta} is missing (is this a session folder?)")
    try:
        content = json.loads(meta.read_text())
    except (OSError, UnicodeDecodeError, json.JSONDecodeError) as err:
        raise _fail(root, f"{meta} is not valid JSON ({err})") from None
    if not isinstance(content, dict) or content.get("kind") != KIND:
        raise _fail(root, f"{meta} does not describe a play session (kind {content.get('kind') if isinstance(content, dict) else None!r}, expected {KIND!r})")
    if content.get("format") not in READABLE_FORMATS:
        raise _fail(root, f"it has format {content.get('format')!r}; this version reads formats {list(READABLE_FORMATS)}")
    return content


def load_session(path: str | os.PathLike) -> Session:
    """A session's tensors and metadata, checked (file sizes, fields, dims, rows, episodes, finiteness)."""
    root = Path(path)
    metadata = read_session_metadata(root)
    tensors = root / "tensors"
    if not (tensors / "meta.json").is_file():
        raise _fail(root, f"{tensors / 'meta.json'} is missing")
    _check_file_sizes(root, tensors)  # before opening: a memmap re-extends a short file with zeros
    try:
        data = TensorDict.load_memmap(str(tensors), allow_pickle=False)
    except Exception as err:  # noqa: BLE001 - any failure to read is the same user-facing problem
        raise _fail(root, f"its tensors cannot be read ({type(err).__name__})") from None
    if metadata["format"] == 1:
        data = _upgrade(data)
    _check_fields(root, data, metadata)
    _check_episodes(root, metadata)
    return Session(root, data, metadata)


def _upgrade(data: TensorDict) -> TensorDict:
    """A format-1 session (before the adaptive copilots flew) in memory as format 2: only fixed-alpha copilots
    recorded format 1, so the applied alpha is the setting wherever the copilot was on, else 0."""
    if "applied_alpha" in data.keys():
        return data
    alpha, on = data["alpha"], data["copilot_on"]
    return data.set("applied_alpha", torch.where(on, alpha, torch.zeros_like(alpha)).to(torch.float32))


def _check_file_sizes(root: Path, folder: Path) -> None:
    try:
        meta = json.loads((folder / "meta.json").read_text())
    except (OSError, json.JSONDecodeError) as err:
        raise _fail(root, f"{folder / 'meta.json'} cannot be read ({err})") from None
    for key, entry in meta.items():
        if not isinstance(entry, dict):
            continue
        if entry.get("type") == "TensorDict":
            _check_file_sizes(root, folder / key)
            continue
        dtype = getattr(torch, str(entry.get("dtype", "")).removeprefix("torch."), None)
        if not isinstance(dtype, torch.dtype):
            raise _fail(root, f"{folder / 'meta.json'} gives {key} the unknown dtype {entry.get('dtype')!r}")
        expected = math.prod(int(n) for n in entry.get("shape", [])) * torch.empty((), dtype=dtype).element_size()
        file = folder / f"{key}.memmap"
        size = file.stat().st_size if file.is_file() else -1
        if expected and size != expected:
            raise _fail(root, f"{file} holds {size} bytes but its shape {entry.get('shape')} needs {expected} (missing or truncated)")


def _check_fields(root: Path, data: TensorDict, metadata: Mapping[str, Any]) -> None:
    rows = int(metadata.get("num_transitions", -1))
    dims = {"state": metadata.get("state_dim"), "goal": metadata.get("goal_dim"), "action": metadata.get("action_dim")}
    for name, (dtype, dim) in STEP_FIELDS.items():
        key = ("next", "observation") if name == "next_observation" else name
        if key not in data.keys(include_nested=True, leaves_only=True):
            raise _fail(root, f"the field {name!r} is missing")
        value = data[key]
        shape = (rows, dims[dim]) if dim else (rows,)
        if tuple(value.shape) != tuple(shape) or value.dtype != dtype:
            raise _fail(root, f"{name} is {value.dtype} {tuple(value.shape)}, expected {dtype} {shape} (num_transitions={rows})")
        if value.is_floating_point() and not bool(torch.isfinite(torch.as_tensor(value)).all()):
            raise _fail(root, f"{name} holds a non-finite value")


def _check_episodes(root: Path, metadata: Mapping[str, Any]) -> None:
    row = 0
    for e in metadata.get("episodes", []):
        if e.get("first_row") != row or e.get("outcome") not in (*OUTCOMES, ABORTED):
            raise _fail(root, f"episode {e.get('episode')} does not follow the previous one (first_row {e.get('first_row')}, expected {row}) or has no outcome")
        row += int(e["num_steps"])
    if row != int(metadata.get("num_transitions", -1)):
        raise _fail(root, f"its episodes cover {row} rows but num_transitions is {metadata.get('num_transitions')}")


__all__ = ["ABORTED", "KIND", "READABLE_FORMATS", "SESSION_FORMAT", "checkpoint_record", "OUTCOMES", "STEP_FIELDS", "Session", "SessionError", "SessionRecorder", "StepRecord",
           "load_session", "read_session_metadata"]
