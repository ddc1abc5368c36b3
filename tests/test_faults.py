"""Fault injection: every stage is SIGKILLed before, during and after writing its artefact, then rerun.

Each fault asserts three things: nothing finished is lost (a previous finished artefact is still
there and loads), nothing partial is reused (the rerun trains / collects again, or resumes from the
staging checkpoint: the log says so and the completion record has the full step count), and the
rerun completes. Kills come from outside (the test polls for a staging checkpoint and SIGKILLs the
process group) or from inside at the named instants of `csa_lightning.atomic.failpoint` (a temp
file written but not renamed, a folder renamed aside but its successor not in yet, a completion
record written but not swapped in), which polling cannot hit reliably. The tally of faults tried /
survived / data lost is printed at the end of the module.
"""

from __future__ import annotations

import contextlib
import hashlib
import json
import os
import shutil
import signal
import subprocess
import sys
import time
from pathlib import Path
from typing import Callable

import pytest
import yaml

from csa_lightning.artefacts import COMPLETE, completion_record, read_checkpoint
from csa_lightning.atomic import FAILPOINT_ENV, recover_directory

REPO = Path(__file__).resolve().parents[1]
ENV = {**os.environ, "CSA_NUM_THREADS": "1", "PYTHONUNBUFFERED": "1"}
ENV.pop(FAILPOINT_ENV, None)
KILLED = -signal.SIGKILL
LEDGER: list[dict] = []  # one entry per injected fault: killed, survived, data lost
QUIET = ["--trainer.enable_progress_bar=false", "--trainer.enable_model_summary=false", "--trainer.check_val_every_n_epoch=1000"]


@pytest.fixture(scope="module", autouse=True)
def _tally(pytestconfig):
    yield
    tried = len(LEDGER)
    survived = sum(f["killed"] and f["survived"] for f in LEDGER)
    lost = sum(f["lost"] for f in LEDGER)
    lines = [f"faults tried {tried} / survived {survived} / data lost {lost}"]
    lines += [f"  {'ok  ' if f['killed'] and f['survived'] and not f['lost'] else 'FAIL'} {f['fault']}" for f in LEDGER]
    capture = pytestconfig.pluginmanager.get_plugin("capturemanager")
    reporter = pytestconfig.pluginmanager.get_plugin("terminalreporter")
    with capture.global_and_fixture_disabled() if capture else contextlib.nullcontext():
        for line in lines:
            (reporter.write_line if reporter else print)(line)


class Fault:
    """One injected fault; `check` records what held (the test asserts at the end, after the tally)."""

    def __init__(self, name: str) -> None:
        self.entry = {"fault": name, "killed": False, "survived": False, "lost": False, "problems": []}
        LEDGER.append(self.entry)

    def killed(self, rc: int, output: str) -> None:
        self.entry["killed"] = rc == KILLED
        assert rc == KILLED, f"{self.entry['fault']}: the process was not killed (rc {rc}):\n{output[-3000:]}"

    def lost(self, ok: bool, what: str) -> None:
        if not ok:
            self.entry["lost"] = True
        assert ok, f"{self.entry['fault']}: finished data lost: {what}"

    def survived(self, ok: bool = True, what: str = "") -> None:
        self.entry["survived"] = bool(ok)
        assert ok, f"{self.entry['fault']}: {what}"


def run(args: list[str], log: Path, failpoint: str | None = None, kill_when: Callable[[], bool] | None = None,
        timeout: float = 300) -> tuple[int, str]:
    """`python -m csa_lightning <args>` in its own process group; SIGKILLed (the whole group) when
    `kill_when()` turns true, or by itself at `failpoint`. Returns (returncode, output)."""
    env = dict(ENV, **({FAILPOINT_ENV: failpoint} if failpoint else {}))
    with open(log, "w") as out:
        proc = subprocess.Popen([sys.executable, "-m", "csa_lightning", *args], cwd=REPO, env=env, stdout=out,
                                stderr=subprocess.STDOUT, start_new_session=True)
        deadline = time.monotonic() + timeout
        try:
            while proc.poll() is None:
                if (kill_when is not None and kill_when()) or time.monotonic() > deadline:
                    os.killpg(proc.pid, signal.SIGKILL)
                    break
                time.sleep(0.02)
            rc = proc.wait()
        finally:
            try:
                os.killpg(proc.pid, signal.SIGKILL)  # stragglers of a process that killed itself
            except ProcessLookupError:
                pass
    return rc, log.read_text()


def digest(path: Path) -> str:
    return hashlib.sha256(path.read_bytes()).hexdigest()


def dataset_loads(path: Path) -> bool:
    from csa_lightning.datamodules import TransitionDataModule

    try:
        TransitionDataModule(str(path)).data
    except (ValueError, OSError):
        return False
    return True


def stage_loads(stage_dir: Path, steps: int) -> bool:
    """A finished stage: its completion record (with the full step count) and a weights-only checkpoint."""
    record = completion_record(stage_dir)
    if record is None or record.get("global_step") != steps:
        return False
    return isinstance(read_checkpoint(stage_dir / "checkpoints" / "last.ckpt").get("state_dict"), dict)


STEPS = {"teacher": 200, "forward": 30, "ddpm": 30, "student": 40}


def pipeline_config(root: Path) -> Path:
    def stage(config: str, steps: int, *extra: str, **keys) -> dict:
        return {"config": config, "checkpoint_every": 20, **keys,
                "args": [f"--trainer.max_steps={steps}", "--data.batch_size=256", *QUIET, *extra]}

    cfg = {
        "seed": 0,
        "run_dir": str(root / "run"),
        "data": {"path": str(root / "data"), "env": "lander", "expert": "heuristic", "num_transitions": 2000,
                 "num_envs": 4, "frames_per_env": 100},
        "stages": {
            "teacher": stage("conf/stages/teacher.yaml", STEPS["teacher"], "--model.init_args.hidden_dim=32"),
            "forward": stage("conf/stages/forward.yaml", STEPS["forward"], "--model.init_args.hidden_dim=32"),
            "ddpm": stage("conf/stages/ddpm.yaml", STEPS["ddpm"], "--model.init_args.hidden_dim=32"),
            "student": stage("conf/stages/student.yaml", STEPS["student"], reuse=False),
        },
        "evaluate": {"pilots": {"noisy": 0.3}, "copilots": ["none", "csa"], "alphas": [0.3], "seeds": 1,
                     "episodes_per_seed": 4, "selection_seeds": 0, "workers": 1, "out_dir": "{run_dir}/eval"},
    }
    path = root / "pipeline.yaml"
    path.write_text(yaml.safe_dump(cfg, sort_keys=False))
    return path


def test_every_pipeline_stage_survives_kills(tmp_path):
    config = pipeline_config(tmp_path)
    run_dir, data = tmp_path / "run", tmp_path / "data"
    staging = run_dir / ".staging"
    fit = ["fit", "--config", str(config)]

    # collect: the dataset is written to a temp folder; killed before it is swapped in
    f = Fault("collect: killed with the dataset written to its temp folder, not swapped in")
    rc, out = run(fit, tmp_path / "1.log", failpoint=f"dir.before_swap@{data}")
    f.killed(rc, out)
    assert not data.exists() and list(tmp_path.glob("data.tmp-*")), "the kill should leave only the temp folder"

    # teacher: killed mid-training, once its first periodic staging checkpoint exists
    f_collect_rerun = f
    f = Fault("teacher: killed mid-training (a staging last.ckpt exists)")
    rc, out = run(fit, tmp_path / "2.log", kill_when=lambda: (staging / "teacher" / "checkpoints" / "last.ckpt").is_file())
    f.killed(rc, out)
    f_collect_rerun.survived(dataset_loads(data) and not list(tmp_path.glob("data.tmp-*")),
                             "the rerun did not collect a whole dataset (or left its temp folder)")
    assert not (run_dir / "teacher").exists(), "a killed stage must not be published"

    # forward: killed before it wrote anything (its started.json not yet renamed in)
    f_teacher = f
    f = Fault("forward: killed before writing (started.json not renamed in)")
    rc, out = run(fit, tmp_path / "3.log", failpoint="write.before_rename@forward/started.json")
    f.killed(rc, out)
    resumed = "stage teacher: resuming the killed run" in out and "Restoring states from the checkpoint path" in out
    f_teacher.survived(resumed and stage_loads(run_dir / "teacher", STEPS["teacher"]),
                       "the teacher did not resume from its staging checkpoint to the full step count")
    teacher_ckpt = digest(run_dir / "teacher" / "checkpoints" / "last.ckpt")
    assert not (run_dir / "forward").exists()

    # ddpm: killed after its completion record, before the swap (finished, not published)
    f_forward = f
    f = Fault("ddpm: killed after writing its completion record, before the swap")
    rc, out = run(fit, tmp_path / "4.log", failpoint="stage.recorded@ddpm")
    f.killed(rc, out)
    f_forward.survived("stage forward: resuming" not in out and stage_loads(run_dir / "forward", STEPS["forward"]),
                       "the forward stage should have trained from the start and finished")
    f.lost(digest(run_dir / "teacher" / "checkpoints" / "last.ckpt") == teacher_ckpt, "the finished teacher changed")
    assert not (run_dir / "ddpm").exists() and (staging / "ddpm" / COMPLETE).is_file()

    # the chain completes: the finished ddpm is taken up (swapped in and reused, not trained again)
    rc, out = run(fit, tmp_path / "5.log")
    assert rc == 0, out[-3000:]
    f.survived("stage ddpm: reusing" in out and "stage ddpm: training" not in out and stage_loads(run_dir / "ddpm", STEPS["ddpm"]),
               "the finished ddpm staging folder was not taken up")
    assert "stage teacher: reusing" in out and "stage forward: reusing" in out
    assert all(stage_loads(run_dir / s, n) for s, n in STEPS.items())
    results = (run_dir / "eval" / "results.json").read_text()
    student_old = digest(run_dir / "student" / "checkpoints" / "last.ckpt")

    # student (reuse: false, retrained): killed between its two renames (old one aside, new not in)
    f = Fault("student: killed mid-swap (the finished old student renamed aside, the new one not in)")
    rc, out = run(fit, tmp_path / "6.log", failpoint="swap.old_aside@student")
    f.killed(rc, out)
    assert not (run_dir / "student").exists() and list(run_dir.glob("student.old-*"))
    recover_directory(run_dir / "student")  # what every reader does first: the old student is back
    f.lost(digest(run_dir / "student" / "checkpoints" / "last.ckpt") == student_old, "the old student was not recovered")
    # ... then the new finished one (its staging folder holds its record) is swapped in, not lost
    f.survived(stage_loads(run_dir / "student", STEPS["student"]) and not (staging / "student").exists(),
               "the finished new student was not taken up")

    # evaluation: killed with the new results.json written to its temp file, not renamed over the old
    f = Fault("evaluate: killed with results.json written to its temp file, not renamed in")
    rc, out = run(fit, tmp_path / "7.log", failpoint="write.before_rename@results.json")
    f.killed(rc, out)
    f.lost((run_dir / "eval" / "results.json").read_text() == results, "results.json changed or was damaged")
    assert all(p.name.startswith(".") for p in (run_dir / "eval").glob("*results.json*.tmp")), "a temp file must stay hidden"

    rc, out = run(fit, tmp_path / "8.log")
    f.survived(rc == 0 and json.loads((run_dir / "eval" / "results.json").read_text())["rows"], out[-3000:])
    assert all(stage_loads(run_dir / s, n) for s, n in STEPS.items())
    assert not list(run_dir.glob("*.old-*")) and not list(run_dir.glob("*.tmp-*"))
    assert not list((run_dir / "eval").glob(".results.json.*.tmp")), "the killed writer's temp file should be removed by the next write"


def test_collect_overwrite_killed_mid_swap_keeps_the_old_dataset(tmp_path):
    config = pipeline_config(tmp_path)
    data = tmp_path / "data"
    collect = ["collect", "--config", str(config)]
    rc, out = run(collect, tmp_path / "1.log")
    assert rc == 0 and dataset_loads(data), out[-3000:]
    old = digest(data / "tensors" / "action.memmap")

    f = Fault("collect --overwrite: killed mid-swap (old dataset renamed aside, new one not in)")
    rc, out = run([*collect, "--overwrite"], tmp_path / "2.log", failpoint=f"swap.old_aside@{data}")
    f.killed(rc, out)
    assert not data.exists() and list(tmp_path.glob("data.old-*"))
    rc, out = run(collect, tmp_path / "3.log")  # recovers the old dataset and reuses it (after its integrity check)
    f.lost(dataset_loads(data) and digest(data / "tensors" / "action.memmap") == old, "the old dataset was not recovered")
    f.survived(rc == 0 and "reusing the dataset" in out and not list(tmp_path.glob("data.*-*")), out[-3000:])


RL = ["--total_frames", "2000", "--frames_per_batch", "200", "--init_random_frames", "200", "--learning_starts", "200",
      "--utd_ratio", "0.25", "--batch_size", "64", "--hidden_sizes", "[32, 32]", "--checkpoint_every", "200",
      "--eval_every", "1000", "--eval_episodes", "8", "--eval_num_envs", "8", "--log_every", "1000"]


def test_rl_expert_survives_kills(tmp_path):
    out_dir = tmp_path / "sac"
    train = ["train-expert", "--config", "conf/lander.yaml", "--out_dir", str(out_dir), *RL]
    last = out_dir / "last.pt"

    f1 = Fault("train-expert: killed mid-training (a last.pt exists)")
    rc, out = run(train, tmp_path / "1.log", kill_when=last.is_file)
    f1.killed(rc, out)
    first = read_checkpoint(last)["env_steps"]

    f2 = Fault("train-expert: killed with a new last.pt written to its temp file, not renamed in")
    rc, out = run(train, tmp_path / "2.log", failpoint="write.before_rename@last.pt")
    f2.killed(rc, out)
    f1.survived(f"resumed from {last} at env step {first}" in out, "the rerun did not resume from last.pt")
    f2.lost(read_checkpoint(last)["env_steps"] == first, "the previous last.pt was damaged or replaced")

    rc, out = run(train, tmp_path / "3.log")
    summary = json.loads((out_dir / "summary.json").read_text()) if rc == 0 else {}
    f2.survived(rc == 0 and summary.get("resumed_from") == first and summary.get("env_steps") == 2000, out[-3000:])
    assert read_checkpoint(out_dir / "expert.pt")["format"] and read_checkpoint(last)["env_steps"] == 2000


def test_a_resumed_rl_run_keeps_a_better_expert_exported_after_its_last_checkpoint(tmp_path):
    """The state a kill between an export of expert.pt and the next last.pt leaves: the checkpoint's best
    is older than expert.pt's. The resumed run takes expert.pt's result as its best, so that a worse
    later evaluation never overwrites the better exported actor."""
    import torch

    from csa_lightning.rl.loop import Run, RunSettings

    torch.save({"format": "f", "env_steps": 100, "best": {"success": 10.0}, "history": []}, tmp_path / "last.pt")
    torch.save({"format": "expert", "meta": {"eval": {"success": 50.0, "env_steps": 150}}}, tmp_path / "expert.pt")
    run = Run("sac", "f", "lander", str(tmp_path), 200, 0, RunSettings(eval_every=0, checkpoint_every=0, log_every=0), {})
    assert run.env_steps == 100 and run.best["success"] == 50.0


def test_a_write_removes_the_temp_files_of_killed_writers_only(tmp_path):
    from csa_lightning.atomic import atomic_write_text

    dead = subprocess.Popen([sys.executable, "-c", "pass"])
    dead.wait()
    target = tmp_path / "results.json"
    stale = tmp_path / f".results.json.{dead.pid}-abc.tmp"  # what a writer killed before its rename leaves
    live = tmp_path / f".results.json.{os.getppid()}-def.tmp"  # a writer still running
    other = tmp_path / f".other.json.{dead.pid}-ghi.tmp"  # another file's
    for p in (stale, live, other):
        p.write_text("partial")
    atomic_write_text(target, "done")
    assert target.read_text() == "done"
    assert not stale.exists() and live.exists() and other.exists()
