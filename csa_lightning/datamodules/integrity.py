"""Load a collected dataset without running code, and refuse it unless it is whole and finite.

A dataset is a TensorDict memory-map plus `metadata.json` (datamodules/collection.py). Loading
never unpickles (`allow_pickle=False`): a folder holding a pickled field is an error, not code
execution. Every tensor file must hold exactly the bytes its shape needs (a truncated memmap would
otherwise read as zeros), every row count must match the metadata, and every float must be
finite (one NaN would give NaN normaliser statistics and a NaN checkpoint at rc 0).
"""

from __future__ import annotations

import json
import math
import os
from pathlib import Path
from typing import Any, Mapping

import torch
from tensordict import TensorDict

# key -> (dim it must have, from the metadata); None: 1-D
EXPECTED = {
    "observation": "state_dim",
    "action": "action_dim",
    ("next", "observation"): "state_dim",
    "goal": None,
    "episode": None,
    "reward": None,
    "episode_seed": None,
}


class DatasetError(ValueError):
    """A dataset that cannot be trusted: the message names the file and what to do."""


def _fail(path: Path, what: str) -> DatasetError:
    return DatasetError(f"the dataset at {str(path)!r} is not usable: {what}. Collect it again "
                        "(`python -m csa_lightning collect --config <config> --overwrite`)")


def load_dataset(path: str | os.PathLike, metadata: Mapping[str, Any]) -> TensorDict:
    """The dataset's tensors, checked against its metadata (keys, rows, dims, file sizes, finiteness)."""
    root = Path(path)
    tensors = root / "tensors"
    if not (tensors / "meta.json").is_file():
        raise _fail(root, f"{tensors / 'meta.json'} is missing")
    _check_file_sizes(root, tensors)  # before loading: opening a memmap re-extends a short file with zeros
    try:
        data = TensorDict.load_memmap(str(tensors), allow_pickle=False)
    except Exception as err:  # noqa: BLE001 - any failure to read is the same user-facing problem
        raise _fail(root, f"its tensors cannot be read ({type(err).__name__}: {str(err).splitlines()[0] if str(err) else ''})") from None
    keys = set(data.keys(include_nested=True, leaves_only=True))
    missing = [k for k in EXPECTED if k not in keys]
    if missing:
        raise _fail(root, f"missing field(s) {missing}")
    rows = int(metadata.get("num_transitions", -1))
    for key, dim_key in EXPECTED.items():
        _check_tensor(root, key, data[key], rows, metadata.get(dim_key) if dim_key else None)
    return data


def _check_file_sizes(root: Path, folder: Path) -> None:
    """Each `<key>.memmap` must hold the bytes its meta.json shape and dtype need; recurse into sub-dicts."""
    try:
        meta = json.loads((folder / "meta.json").read_text())
    except (OSError, ValueError) as err:  # ValueError: JSONDecodeError and UnicodeDecodeError (a truncated / garbled file)
        raise _fail(root, f"{folder / 'meta.json'} cannot be read ({err})") from None
    if not isinstance(meta, dict):
        raise _fail(root, f"{folder / 'meta.json'} does not hold a JSON object")
    for key, entry in meta.items():
        if not isinstance(entry, dict):
            continue
        if not key or key in (".", "..") or "/" in key or "\\" in key or "\0" in key:
            raise _fail(root, f"{folder / 'meta.json'} names the field {key!r}, which is not a plain name")
        if entry.get("type") == "TensorDict":
            _check_file_sizes(root, folder / key)
        elif "shape" in entry and "dtype" in entry:
            dtype = getattr(torch, str(entry["dtype"]).removeprefix("torch."), None)
            if not isinstance(dtype, torch.dtype):
                raise _fail(root, f"{folder / 'meta.json'} gives {key} the unknown dtype {entry['dtype']!r}")
            shape = entry["shape"]
            if not isinstance(shape, list) or not all(isinstance(n, int) and not isinstance(n, bool) and n >= 0 for n in shape):
                raise _fail(root, f"{folder / 'meta.json'} gives {key} the invalid shape {shape!r}")
            expected = math.prod(shape) * torch.empty((), dtype=dtype).element_size()
            file = folder / f"{key}.memmap"
            if expected == 0:  # tensordict writes no file for an empty tensor (e.g. goal_dim 0)
                continue
            size = file.stat().st_size if file.is_file() else -1
            if size < 0:
                raise _fail(root, f"{file} is missing")
            if size != expected:
                raise _fail(root, f"{file} holds {size} bytes but its shape {entry['shape']} needs {expected} (truncated file)")


def _check_tensor(root: Path, key: Any, value: torch.Tensor, rows: int, dim: int | None) -> None:
    name = "/".join(key) if isinstance(key, tuple) else key
    filename = getattr(value, "filename", None)
    if value.shape[0] != rows:
        raise _fail(root, f"{name} has {value.shape[0]} rows but metadata.json says num_transitions={rows}")
    if dim is not None and (value.ndim != 2 or value.shape[-1] != int(dim)):
        raise _fail(root, f"{name} has shape {tuple(value.shape)}, expected [{rows}, {dim}]")
    if value.is_floating_point():
        finite = torch.isfinite(torch.as_tensor(value)).reshape(value.shape[0], -1).all(dim=1)
        if not bool(finite.all()):
            row = int((~finite).nonzero()[0, 0])
            raise _fail(root, f"{name} has a non-finite value in row {row} ({filename or name})")


__all__ = ["DatasetError", "EXPECTED", "load_dataset"]
