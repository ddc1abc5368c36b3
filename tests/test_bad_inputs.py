"""Bad inputs, one per test: each is a clear one-line error (no traceback on the command line), never
a silent wrong result, a crash deep inside, or code run from a config or a file.

Tests marked xfail(strict=True) name the fix they wait for in a file outside this suite's owner
(pipeline.py, cli.py, validation.py, modules/base.py, evaluation/plan.py): they turn into failures
(XPASS) once the fix lands, so that the marker is removed then.
"""

from __future__ import annotations

import json
import os
from argparse import ArgumentError
from typing import Callable
from unittest import mock
import shutil
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest
import torch
import yaml

from csa_lightning.artefacts import STARTED, ArtefactError, begin, read_checkpoint
from csa_lightning.datamodules import collect, read_metadata
from csa_lightning.datamodules.integrity import DatasetError

REPO = Path(__file__).resolve().parents[1]
ENV = {**os.environ, "CSA_NUM_THREADS": "1", "PYTHONUNBUFFERED": "1"}
for _key in ("CSA_TRUST_CONFIG", "CSA_TRUSTED_IMPORTS", "CSA_DEBUG", "CSA_FAILPOINT"):
    ENV.pop(_key, None)
DATA = {"env": "lander", "expert": "heuristic", "num_transitions": 600, "num_envs": 2, "frames_per_env": 100}
UNPICKLE_ADVICE = ("weights_only=False", "`weights_only` set to `False`", "weights_only` set to False")
QUICK = ["--trainer.max_steps=1", "--trainer.enable_progress_bar=false", "--trainer.enable_model_summary=false"]


def cli(*args: str, env: dict | None = None, timeout: int = 300) -> subprocess.CompletedProcess:
    return subprocess.run([sys.executable, "-m", "csa_lightning", *args], cwd=REPO, env={**ENV, **(env or {})},
                          capture_output=True, text=True, timeout=timeout)


def one_line_error(proc: subprocess.CompletedProcess, *needles: str) -> str:
    """The failure is reported on the last stderr line, that line names `needles`, and nothing else
    (no traceback, no advice to unpickle a file) was printed."""
    assert proc.returncode not in (0, None), proc.stdout[-2000:] + proc.stderr[-2000:]
    assert "Traceback" not in proc.stderr, proc.stderr[-4000:]
    assert not any(a in proc.stderr for a in UNPICKLE_ADVICE), proc.stderr[-2000:]
    lines = [ln for ln in proc.stderr.splitlines() if ln.strip()]
    assert lines, "no error message"
    for needle in needles:
        assert needle in lines[-1], f"{needle!r} not in the error line {lines[-1]!r}"
    return lines[-1]


@pytest.fixture(scope="module")
def dataset(tmp_path_factory):
    path = tmp_path_factory.mktemp("bad") / "lander"
    collect(str(path), seed=0, progress=False, **{k: v for k, v in DATA.items() if k not in ("env", "expert")})
    return path


def pipeline_yaml(tmp_path: Path, data_path: Path, **top) -> Path:
    cfg = {"seed": 0, "run_dir": str(tmp_path / "run"), "data": {"path": str(data_path), **DATA},
           "stages": {"teacher": {"config": "conf/stages/teacher.yaml", "args": QUICK}}}
    cfg.update(top)
    path = tmp_path / "pipeline.yaml"
    path.write_text(yaml.safe_dump(cfg, sort_keys=False))
    return path


def damaged(dataset: Path, tmp_path: Path) -> Path:
    copy = tmp_path / "lander"
    shutil.copytree(dataset, copy)
    return copy


def stage_args(config: str, data: Path, tmp_path: Path, *args: str) -> list[str]:
    return ["fit", "--config", config, "--data.path", str(data), "--trainer.logger.init_args.save_dir", str(tmp_path / "runs"), *QUICK, *args]


def stage(config: str, data: Path, tmp_path: Path, *args: str, env: dict | None = None) -> subprocess.CompletedProcess:
    """A stage run on the command line (a subprocess: its stderr is checked for tracebacks)."""
    return cli(*stage_args(config, data, tmp_path, *args), env=env)


def stage_error(config: str, data: Path, tmp_path: Path, *args: str) -> str:
    """A stage run in this process (faster): it must stop with a one-line SystemExit message, which
    is all the command line prints (the subprocess cases above prove that)."""
    from csa_lightning.lightning_cli import run_lightning_cli

    os.chdir(REPO)
    with mock.patch.object(sys, "argv", ["csa_lightning"]), pytest.raises(SystemExit) as exit_info:
        run_lightning_cli(stage_args(config, data, tmp_path, *args))
    message = str(exit_info.value.code)
    assert exit_info.value.code not in (0, None) and "\n" not in message and "Traceback" not in message, message
    assert not any(a in message for a in UNPICKLE_ADVICE), message
    return message


# --- config values of the wrong type ---------------------------------------------------------------
def test_num_transitions_twenty_is_refused_before_any_work(tmp_path):
    with pytest.raises(ValueError, match=r"num_transitions must be an integer, got 'twenty' \(str\)"):
        collect(str(tmp_path / "d"), num_transitions="twenty", progress=False)
    assert not (tmp_path / "d").exists()


def test_num_transitions_twenty_in_a_config_is_one_line(tmp_path):
    config = pipeline_yaml(tmp_path, tmp_path / "d")
    cfg = yaml.safe_load(config.read_text())
    cfg["data"]["num_transitions"] = "twenty"
    config.write_text(yaml.safe_dump(cfg, sort_keys=False))
    one_line_error(cli("collect", "--config", str(config)), "num_transitions", "twenty")


def test_seed_zero_is_one_line(tmp_path, dataset):
    one_line_error(cli("fit", "--config", str(pipeline_yaml(tmp_path, dataset, seed="zero"))), "seed must be an integer", "'zero'")
    message = stage_error("conf/stages/teacher.yaml", dataset, tmp_path, "--seed_everything", "zero")
    assert "seed_everything: expected bool or int, got 'zero'" in message


def test_reuse_as_a_string_is_one_line(tmp_path, dataset):
    config = pipeline_yaml(tmp_path, dataset)
    cfg = yaml.safe_load(config.read_text())
    cfg["stages"]["teacher"]["reuse"] = "false"
    config.write_text(yaml.safe_dump(cfg, sort_keys=False))
    one_line_error(cli("fit", "--config", str(config)), "stages.teacher.reuse must be true or false", "'false'")


def test_python_yaml_tags_are_refused_and_never_run(tmp_path, dataset):
    marker = tmp_path / "ran"
    tag = f'!!python/object/apply:os.system ["touch {marker}"]'
    pipeline = pipeline_yaml(tmp_path, dataset)
    pipeline.write_text(pipeline.read_text().replace("seed: 0", f"seed: {tag}", 1))
    one_line_error(cli("fit", "--config", str(pipeline)), "not a valid YAML config", "python/object")
    stage_config = tmp_path / "teacher.yaml"
    stage_config.write_text((REPO / "conf/stages/teacher.yaml").read_text().replace("seed_everything: 0", f"seed_everything: {tag}"))
    one_line_error(stage(str(stage_config), dataset, tmp_path), "not a valid YAML config", "python/object")
    nested = tmp_path / "data.yaml"  # a nested config file, read by jsonargparse itself
    nested.write_text(f"path: {tag}\n")
    assert "python/object" in stage_error("conf/stages/teacher.yaml", dataset, tmp_path, "--data", str(nested))
    assert not marker.exists(), "a YAML tag ran code"


# --- arrays and alphas given to act ---------------------------------------------------------------
class Loud:
    """An object array element whose conversion runs code."""

    ran = 0

    def __float__(self) -> float:
        Loud.ran += 1
        return 0.0


@pytest.mark.parametrize("alpha", [0.0, 0.3])
def test_object_arrays_to_act_are_refused(alpha):
    from csa_lightning.copilots.base import NoCopilot

    copilot = NoCopilot(8, 2)
    Loud.ran = 0
    with pytest.raises(TypeError, match="state must be a numeric array"):
        copilot.act(np.array([Loud()] * 8, dtype=object), np.zeros(2, np.float32), alpha)
    with pytest.raises(TypeError, match="user_action must be a numeric array"):
        copilot.act(np.zeros(8, np.float32), np.zeros(2, dtype=object), alpha)
    assert Loud.ran == 0, "act ran code of an object in the array"


@pytest.mark.parametrize("alpha", ["0.3", True])
def test_alpha_as_a_string_or_bool_is_refused(alpha):
    from csa_lightning.copilots.base import NoCopilot

    with pytest.raises(TypeError, match="alpha must be a real number"):
        NoCopilot(8, 2).act(np.zeros(8, np.float32), np.zeros(2, np.float32), alpha)


@pytest.mark.parametrize("alpha", ["0.3", True])
def test_alpha_as_a_string_or_bool_in_a_config_is_refused(tmp_path, alpha):
    from csa_lightning.pipeline import Pipeline

    config = pipeline_yaml(tmp_path, tmp_path / "d", evaluate={"pilots": {"noisy": 0.3}, "alphas": [alpha], "seeds": 1})
    with pytest.raises((SystemExit, TypeError, ValueError), match="alpha"):
        Pipeline(str(config)).evaluation_plan()


# --- checkpoint files ----------------------------------------------------------------------------
def bad_checkpoint(tmp_path: Path, kind: str) -> Path:
    path = tmp_path / f"{kind}.ckpt"
    if kind == "empty":
        path.write_bytes(b"")
    elif kind == "non-dict":
        torch.save([1, 2, 3], path)
    else:
        path.write_bytes(np.random.default_rng(0).bytes(4096))
    return path


KINDS = ["empty", "non-dict", "random-bytes"]
WHY = {"empty": "empty", "non-dict": "holds a list", "random-bytes": "not a torch checkpoint"}


@pytest.mark.parametrize("kind", KINDS)
def test_bad_checkpoint_files_are_named_and_never_unpickled(tmp_path, kind):
    path = bad_checkpoint(tmp_path, kind)
    with pytest.raises(ArtefactError, match=WHY[kind]) as err:
        read_checkpoint(path)
    assert str(path) in str(err.value) and "weights_only" not in str(err.value)


def test_a_checkpoint_that_would_run_code_is_refused_unread(tmp_path):
    marker = tmp_path / "ran"

    class Payload:
        def __reduce__(self):
            return (open, (str(marker), "w"))

    torch.save({"state_dict": {}, "x": Payload()}, tmp_path / "evil.ckpt")
    with pytest.raises(ArtefactError, match="refers to the Python object") as err:
        read_checkpoint(tmp_path / "evil.ckpt")
    assert "weights_only" not in str(err.value) and not marker.exists()


def test_a_bad_checkpoint_file_on_the_command_line_is_one_line(tmp_path, dataset):
    path = bad_checkpoint(tmp_path, "random-bytes")
    one_line_error(stage("conf/stages/student.yaml", dataset, tmp_path, "--model.init_args.teacher_checkpoint", str(path)),
                   "conf/stages/student.yaml", "checkpoint")


@pytest.mark.parametrize("kind", KINDS)
def test_bad_checkpoint_files_named_in_a_stage_config_are_one_line(tmp_path, dataset, kind):
    path = bad_checkpoint(tmp_path, kind)
    message = stage_error("conf/stages/student.yaml", dataset, tmp_path, "--model.init_args.teacher_checkpoint", str(path))
    assert "conf/stages/student.yaml" in message
    message = stage_error("conf/stages/teacher.yaml", dataset, tmp_path, "--ckpt_path", str(path))
    assert str(path) in message and WHY[kind] in message


@pytest.mark.parametrize("kind", KINDS)
def test_bad_checkpoint_files_through_the_api_name_the_file(tmp_path, kind):
    from csa_lightning.modules.base import load_checkpoint

    path = bad_checkpoint(tmp_path, kind)
    with pytest.raises(ValueError, match=WHY[kind]) as err:
        load_checkpoint(path, "edm_teacher")
    assert str(path) in str(err.value) and "weights_only" not in str(err.value)


def test_a_damaged_staging_checkpoint_is_not_resumed(tmp_path, capsys):
    staging = tmp_path / ".staging" / "teacher"
    (staging / "checkpoints").mkdir(parents=True)
    (staging / STARTED).write_text(json.dumps({"config_hash": "h"}))
    bad_checkpoint(staging / "checkpoints", "random-bytes").rename(staging / "checkpoints" / "last.ckpt")
    assert begin(staging, "h") is None  # trains from the start instead of crashing on the resume
    assert "not resuming" in capsys.readouterr().out
    assert json.loads((staging / STARTED).read_text())["config_hash"] == "h" and not (staging / "checkpoints").exists()


def rl_run(out_dir: Path):
    from csa_lightning.rl.loop import Run, RunSettings

    settings = RunSettings(eval_every=0, checkpoint_every=0, log_every=0)
    return Run("sac", "sac-v1", "lander", str(out_dir), 100, 0, settings, {})


@pytest.mark.parametrize("kind", KINDS)
def test_a_bad_rl_checkpoint_is_a_clear_error(tmp_path, kind):
    bad_checkpoint(tmp_path, kind).rename(tmp_path / "last.pt")
    with pytest.raises(ArtefactError, match=WHY[kind]):
        rl_run(tmp_path)


def test_a_bad_rl_checkpoint_on_the_command_line_is_one_line(tmp_path):
    out_dir = tmp_path / "sac"
    out_dir.mkdir()
    bad_checkpoint(tmp_path, "random-bytes").rename(out_dir / "last.pt")
    proc = cli("train-expert", "--config", "conf/lander.yaml", "--out_dir", str(out_dir), "--total_frames", "100")
    one_line_error(proc, "last.pt", "not a torch checkpoint")


# --- damaged datasets ----------------------------------------------------------------------------
def test_a_deleted_action_memmap_is_one_line_and_collect_heals_it(tmp_path, dataset):
    path = damaged(dataset, tmp_path)
    os.remove(path / "tensors" / "action.memmap")
    one_line_error(stage("conf/stages/teacher.yaml", path, tmp_path), "action.memmap is missing", "Collect it again")
    # `collect` with the same settings no longer reports the damaged dataset as reusable: it collects it again
    collect(str(path), seed=0, progress=False, **{k: v for k, v in DATA.items() if k not in ("env", "expert")})
    assert (path / "tensors" / "action.memmap").read_bytes() == (dataset / "tensors" / "action.memmap").read_bytes()


def test_a_truncated_meta_json_is_one_line(tmp_path, dataset):
    path = damaged(dataset, tmp_path / "a")
    meta = path / "tensors" / "meta.json"
    meta.write_text(meta.read_text()[:40])
    message = stage_error("conf/stages/teacher.yaml", path, tmp_path)
    assert "meta.json cannot be read" in message and "Collect it again" in message
    path = damaged(dataset, tmp_path / "b")
    (path / "metadata.json").write_bytes((path / "metadata.json").read_bytes()[:40] + b"\xff\xfe")
    with pytest.raises(DatasetError, match="not valid JSON"):
        read_metadata(path)
    meta = json.loads((dataset / "metadata.json").read_text())
    (path / "metadata.json").write_text(json.dumps({**meta, "state_dim": "8"}))
    with pytest.raises(DatasetError, match=r"state_dim \(int\)"):
        read_metadata(path)


# --- output folders ------------------------------------------------------------------------------
def test_an_unwritable_output_folder_is_found_before_any_work(tmp_path, dataset):
    blocker = tmp_path / "a-file"
    blocker.write_text("not a folder")
    proc = cli("fit", "--config", str(pipeline_yaml(tmp_path, tmp_path / "new-data", run_dir=str(blocker / "run"))))
    one_line_error(proc, "not writable", str(blocker / "run"))
    assert not (tmp_path / "new-data").exists(), "work started before the output folder was checked"
    message = stage_error("conf/stages/teacher.yaml", dataset, blocker)  # its logs would go to a-file/runs
    assert "not writable" in message and str(blocker / "runs") in message
    with pytest.raises(PermissionError, match="not writable"):
        rl_run(blocker / "sac")


def test_an_unwritable_rl_output_folder_on_the_command_line_is_one_line(tmp_path):
    blocker = tmp_path / "a-file"
    blocker.write_text("not a folder")
    proc = cli("train-expert", "--config", "conf/lander.yaml", "--out_dir", str(blocker / "sac"), "--total_frames", "100")
    one_line_error(proc, "not writable")


# --- the trust model: a config names only trusted code ---------------------------------------------
EVIL = '''import pathlib
pathlib.Path({marker!r}).write_text("module code ran")
from lightning.pytorch.callbacks import Callback


class Evil(Callback):
    pass
'''


@pytest.fixture
def evil_module(tmp_path):
    marker = tmp_path / "imported"
    (tmp_path / "evilmod.py").write_text(EVIL.format(marker=str(marker)))
    return {"PYTHONPATH": str(tmp_path)}, marker


def test_a_class_path_outside_the_trusted_packages_is_refused_before_import(tmp_path, evil_module):
    env, marker = evil_module
    args = ["fit", "--config", "conf/stages/teacher.yaml", '--trainer.callbacks+={"class_path": "evilmod.Evil"}', "--print_config"]
    one_line_error(cli(*args, env=env), "refusing to import 'evilmod.Evil'", "CSA_TRUST_CONFIG=1")
    assert not marker.exists(), "the module was imported"
    proc = cli(*args, env={**env, "CSA_TRUSTED_IMPORTS": "evilmod"})  # the user's opt-in
    assert proc.returncode == 0 and "evilmod.Evil" in proc.stdout and marker.exists(), proc.stderr[-2000:]


def test_callables_outside_the_project_are_refused_as_hook_values(tmp_path, dataset):
    hook = '--trainer.callbacks+={{"class_path": "lightning.pytorch.callbacks.LambdaCallback", "init_args": {{"on_fit_start": "{}"}}}}'
    assert "refusing to import 'builtins.print'" in stage_error("conf/stages/teacher.yaml", dataset, tmp_path, hook.format("builtins.print"))
    message = stage_error("conf/stages/teacher.yaml", dataset, tmp_path, hook.format("torch.nn.init.zeros_"))
    assert "refusing the callable 'torch.nn.init.zeros_'" in message and "on_fit_start" in message
    assert not (tmp_path / "runs").exists(), "training started"


def test_the_import_policy_is_put_back_after_a_run():
    from jsonargparse import ArgumentParser
    from jsonargparse._common import parsing_settings

    from csa_lightning.lightning_cli import import_policy

    before = dict(parsing_settings)
    with import_policy():
        parser = ArgumentParser(exit_on_error=False)
        parser.add_argument("--fn", type=Callable)
        with pytest.raises(ArgumentError, match="not allowed"):
            parser.parse_args(["--fn", "json.dumps"])
    assert parsing_settings == before


def test_the_pipeline_does_not_import_an_untrusted_model_class(tmp_path, dataset, evil_module):
    env, marker = evil_module
    stage_config = tmp_path / "teacher.yaml"
    stage_config.write_text((REPO / "conf/stages/teacher.yaml").read_text().replace("csa_lightning.modules.EDMTeacher", "evilmod.Evil"))
    config = pipeline_yaml(tmp_path, dataset)
    config.write_text(config.read_text().replace("conf/stages/teacher.yaml", str(stage_config)))
    proc = cli("fit", "--config", str(config), env=env)
    assert not marker.exists(), "the pipeline imported the untrusted module"
    one_line_error(proc, "refusing to import 'evilmod.Evil'")


def test_an_env_reference_outside_the_trusted_packages_is_not_imported(tmp_path, monkeypatch):
    from csa_lightning.envs.reference import resolve

    marker = tmp_path / "imported"
    (tmp_path / "evil_reference.py").write_text(EVIL.format(marker=str(marker)))
    monkeypatch.syspath_prepend(str(tmp_path))
    monkeypatch.delitem(sys.modules, "evil_reference", raising=False)
    try:
        with pytest.raises((SystemExit, ImportError, ValueError), match="evil_reference"):
            resolve("evil_reference:Evil", "env")
    finally:
        sys.modules.pop("evil_reference", None)
    assert not marker.exists(), "the reference's module was imported"
