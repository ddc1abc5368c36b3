"""Datasets load without running code and are refused unless whole and finite; swaps survive kills."""

from __future__ import annotations

import json
import os
import shutil

import numpy as np
import pytest
from tensordict import TensorDict

from csa_lightning.atomic import atomic_directory, recover_directory
from csa_lightning.datamodules import TransitionDataModule, collect, read_metadata
from csa_lightning.datamodules.integrity import DatasetError


@pytest.fixture(scope="module")
def dataset(tmp_path_factory):
    path = tmp_path_factory.mktemp("data") / "lander"
    collect(str(path), num_transitions=600, num_envs=2, seed=0, frames_per_env=100, progress=False)
    return path


def damaged(dataset, tmp_path):
    copy = tmp_path / "lander"
    shutil.copytree(dataset, copy)
    return copy


def test_a_pickled_field_is_refused_and_never_run(dataset, tmp_path):
    path = damaged(dataset, tmp_path)
    marker = tmp_path / "ran"

    class Payload:
        def __reduce__(self):
            return (open, (str(marker), "w"))

    data = TensorDict.load_memmap(str(dataset / "tensors")).clone()
    data.set_non_tensor("evil", Payload())  # tensordict pickles what JSON cannot hold
    shutil.rmtree(path / "tensors")
    data.memmap(str(path / "tensors"))
    assert list((path / "tensors").rglob("*.pickle")), "the attack needs a pickled field on disk"
    with pytest.raises(DatasetError):
        TransitionDataModule(str(path)).data
    assert not marker.exists(), "loading the dataset executed code"


def test_truncated_memmap_nan_and_missing_files_are_clear_errors(dataset, tmp_path):
    path = damaged(dataset, tmp_path / "a")
    with open(path / "tensors" / "observation.memmap", "r+b") as f:
        f.truncate(64)
    with pytest.raises(DatasetError, match="truncated"):
        TransitionDataModule(str(path)).data

    path = damaged(dataset, tmp_path / "b")
    obs = np.memmap(path / "tensors" / "observation.memmap", dtype=np.float32, mode="r+")
    obs[8 * 17 + 3] = np.nan
    obs.flush()
    with pytest.raises(DatasetError, match="non-finite value in row 17"):
        TransitionDataModule(str(path)).data

    path = damaged(dataset, tmp_path / "c")
    os.remove(path / "tensors" / "action.memmap")
    with pytest.raises(DatasetError, match="not usable"):
        TransitionDataModule(str(path)).data

    path = damaged(dataset, tmp_path / "d")
    (path / "metadata.json").write_text('{"env": "lander", "num_tr')
    with pytest.raises(ValueError, match="not valid JSON"):
        read_metadata(path)


def test_a_swap_killed_midway_keeps_the_old_artefact(tmp_path):
    target = tmp_path / "artefact"
    target.mkdir()
    (target / "v").write_text("old")
    with pytest.raises(RuntimeError):
        with atomic_directory(target) as tmp:
            (tmp / "v").write_text("new, partial")
            raise RuntimeError("killed")
    assert (target / "v").read_text() == "old" and not list(tmp_path.glob("artefact.tmp-*"))
    # a kill between "old renamed aside" and "new renamed in": the next writer restores the old one
    aside = tmp_path / "artefact.old-x"
    aside.mkdir()
    os.replace(target, aside / "artefact")
    recover_directory(target)
    assert (target / "v").read_text() == "old" and not aside.exists()
    with atomic_directory(target) as tmp:
        (tmp / "v").write_text("new")
    assert (target / "v").read_text() == "new" and not list(tmp_path.glob("artefact.*-*"))
