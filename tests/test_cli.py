"""The entry point end to end: the smoke chain, resume, DDP, and errors that name what to fix."""

from __future__ import annotations

import json
import os
import subprocess
import sys
from pathlib import Path

import pytest
import torch

REPO = Path(__file__).resolve().parents[1]
ENV = {**os.environ, "CSA_NUM_THREADS": "1", "PYTHONUNBUFFERED": "1"}


def cli(*args: str, timeout: int = 1500) -> subprocess.CompletedProcess:
    return subprocess.run([sys.executable, "-m", "csa_lightning", *args], cwd=REPO, env=ENV, capture_output=True, text=True, timeout=timeout)


@pytest.fixture(scope="session")
def smoke(tmp_path_factory):
    """One run of the smoke chain (collect -> teacher, forward -> student -> evaluate) for all tests here."""
    root = tmp_path_factory.mktemp("smoke")
    run_dir, data = root / "run", root / "data"
    proc = cli("fit", "--config", "conf/smoke/lander.yaml", "--run_dir", str(run_dir), "--data_path", str(data))
    assert proc.returncode == 0, proc.stdout[-4000:] + proc.stderr[-4000:]
    return {"run": run_dir, "data": data, "stdout": proc.stdout}


def test_smoke_chain_writes_checkpoints_events_and_table(smoke):
    run = smoke["run"]
    for stage in ("teacher", "forward", "student"):
        assert (run / stage / "checkpoints" / "last.ckpt").is_file(), stage
        assert list((run / stage).glob("events.out.tfevents.*")), f"no TensorBoard events for {stage}"
        torch.load(run / stage / "checkpoints" / "last.ckpt", weights_only=True)
    assert (run / "student" / "checkpoints" / "best.ckpt").is_file()
    for name in ("results.json", "results.md", "alpha_sweep.png", "fidelity.png"):
        assert (run / "eval" / name).is_file(), name
    assert "Surrogate" in smoke["stdout"] and "csa" in smoke["stdout"]
    rows = json.loads((run / "eval" / "results.json").read_text())["rows"]
    assert {r["copilot"] for r in rows} >= {"none", "csa", "csa-dagger"}
    assert all(r["nfe"] == 1 for r in rows if r["copilot"].startswith("csa"))


def test_smoke_copilot_beats_the_noisy_surrogate(smoke):
    from csa_lightning import CSACopilot
    from csa_lightning.envs import make_batched_env
    from csa_lightning.evaluation import rollout
    from csa_lightning.experts import make_expert
    from csa_lightning.pilots import make_pilot
    from csa_lightning.seeds import episode_seeds

    copilot = CSACopilot.from_checkpoint(smoke["run"] / "student" / "checkpoints" / "best.ckpt", dagger=False)
    env = make_batched_env("lander", 40)
    pilot = make_pilot("noisy", make_expert("heuristic", "lander"), 0.3, env.spec.action_low, env.spec.action_high)
    seeds = episode_seeds("report", 11, 40)
    surrogate = rollout(env, pilot, None, 0.0, seeds, pilot_seed=5).success.mean()
    assisted = max(rollout(env, pilot, copilot, a, seeds, pilot_seed=5).success.mean() for a in (0.2, 0.3, 0.4))
    assert assisted >= surrogate + 0.15, f"copilot {assisted:.2f} vs surrogate {surrogate:.2f}"


def test_resume_continues_from_the_saved_step_with_the_ema_target(smoke):
    from csa_lightning.cli import run_lightning_cli
    from csa_lightning.pipeline import Pipeline

    pipe = Pipeline("conf/smoke/lander.yaml")
    pipe.run_dir, pipe.data["path"] = str(smoke["run"]), str(smoke["data"])
    pipe.stages["student"]["args"] = [a.replace("{run_dir}", str(smoke["run"])) for a in pipe.stages["student"]["args"]]
    last = smoke["run"] / "student" / "checkpoints" / "last.ckpt"
    saved = torch.load(last, weights_only=True)
    step = saved["global_step"]
    os.chdir(REPO)
    # resuming at the saved step restores everything and trains no further: compare the EMA target
    cli_obj = run_lightning_cli(pipe.stage_args("student", ["--ckpt_path", str(last), f"--trainer.max_steps={step}", "--trainer.enable_progress_bar=false"]))
    restored = cli_obj.model.state_dict()
    for key, value in saved["state_dict"].items():
        if key.startswith("target."):
            assert torch.equal(restored[key], value), key
    cli_obj = run_lightning_cli(pipe.stage_args("student", ["--ckpt_path", "last", f"--trainer.max_steps={step + 10}", "--trainer.enable_progress_bar=false"]))
    assert cli_obj.trainer.global_step == step + 10
    assert int(cli_obj.model.target.n_averaged) == int(saved["state_dict"]["target.n_averaged"]) + 10


def test_teacher_trains_with_ddp_on_two_cpu_processes(smoke, tmp_path):
    proc = cli(
        "fit", "--config", "conf/stages/teacher.yaml", "--data.path", str(smoke["data"]),
        "--trainer.strategy", "ddp", "--trainer.devices", "2", "--trainer.accelerator", "cpu",
        "--trainer.max_steps", "8", "--data.batch_size", "256", "--trainer.logger.init_args.save_dir", str(tmp_path),
        "--trainer.enable_progress_bar", "false",
        timeout=600,
    )
    assert proc.returncode == 0, proc.stdout[-3000:] + proc.stderr[-3000:]
    ckpt = torch.load(tmp_path / "teacher" / "checkpoints" / "last.ckpt", weights_only=True)
    assert ckpt["global_step"] == 8
    assert "world_size=2" in proc.stderr or "distributed_backend=gloo" in proc.stderr


def test_unknown_config_keys_are_errors(tmp_path):
    proc = cli("fit", "--config", "conf/stages/teacher.yaml", "--model.init_args.hiden_dim", "64", "--print_config")
    assert proc.returncode != 0 and "hiden_dim" in proc.stderr
    bad = tmp_path / "bad.yaml"
    bad.write_text("seed: 0\nstagse: {}\nstages: {}\ndata: {path: x}\n")
    proc = cli("fit", "--config", str(bad))
    assert proc.returncode != 0 and "stagse" in proc.stderr
    bad.write_text("seed: 0\nstages: {}\ndata: {path: x, num_transition: 3}\n")
    proc = cli("collect", "--config", str(bad))
    assert proc.returncode != 0 and "num_transition" in proc.stderr
    # train-expert: a mistyped override (or config key) names the trainer's valid keys
    proc = cli("train-expert", "--config", "conf/peg.yaml", "--total_frame", "10", "--print_config")
    assert proc.returncode != 0 and "total_frame" in proc.stderr and "total_frames" in proc.stderr
    proc = cli("train-expert", "--config", "conf/charger.yaml", "--total_frames", "10", "--print_config")
    assert proc.returncode == 0 and "curriculum" in proc.stdout


def test_help_lists_subcommands_and_print_config_works():
    proc = cli("--help")
    for sub in ("fit", "validate", "test", "collect", "evaluate", "calibrate", "train-expert"):
        assert sub in proc.stdout
    proc = cli("fit", "--config", "conf/stages/teacher.yaml", "--print_config")
    assert proc.returncode == 0 and "csa_lightning.modules.EDMTeacher" in proc.stdout
    proc = cli("fit", "--config", "conf/lander.yaml", "--print_config")
    assert proc.returncode == 0 and "stages" in proc.stdout


def test_missing_dataset_is_a_clear_error(tmp_path):
    proc = cli("fit", "--config", "conf/stages/teacher.yaml", "--data.path", str(tmp_path / "none"))
    assert proc.returncode != 0 and "Collect it first" in proc.stderr


def test_fit_stages_runs_only_the_named_stages(smoke, tmp_path):
    """`fit --stages forward --skip_evaluate` retrains the forward model alone (e.g. a baseline trained
    while the evaluation of the others runs): the other stages and the results are left as they are."""
    import shutil

    run_dir = tmp_path / "run"
    shutil.copytree(smoke["run"], run_dir)
    before = {p: p.stat().st_mtime_ns for p in (run_dir / "teacher", run_dir / "student", run_dir / "eval" / "results.json")}
    forward = run_dir / "forward" / "checkpoints" / "last.ckpt"
    old = forward.stat().st_mtime_ns
    proc = cli("fit", "--config", "conf/smoke/lander.yaml", "--run_dir", str(run_dir), "--data_path", str(smoke["data"]),
               "--stages", "forward", "--force", "forward", "--skip_evaluate")
    assert proc.returncode == 0, proc.stdout[-3000:] + proc.stderr[-3000:]
    assert "stage forward: training" in proc.stdout and "stage teacher" not in proc.stdout and "stage student" not in proc.stdout
    assert (proc.stdout + proc.stderr).count("Seed set to") == 1, "each Lightning log line should show once"
    assert forward.stat().st_mtime_ns != old
    assert {p: p.stat().st_mtime_ns for p in before} == before
    proc = cli("fit", "--config", "conf/smoke/lander.yaml", "--run_dir", str(run_dir), "--stages", "forwrd")
    assert proc.returncode != 0 and "forwrd" in proc.stderr and "no such stage" in proc.stderr
