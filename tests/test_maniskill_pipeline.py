"""The ManiSkill smoke chains (conf/smoke/peg.yaml, conf/smoke/charger.yaml) end to end from the CLI.

collect -> teacher, forward -> student (with surrogate rollouts) -> evaluate, on physx_cpu,
headless. Skipped when mani-skill is not installed. Both chains run at once (one process each,
CSA_NUM_THREADS=1), ~3-4 minutes on 2 cores.
"""

from __future__ import annotations

import json
import os
import subprocess
import sys
from pathlib import Path

import pytest

pytest.importorskip("mani_skill")

import torch  # noqa: E402

from csa_lightning.datamodules.transitions import TransitionDataModule  # noqa: E402

pytestmark = pytest.mark.slow

REPO = Path(__file__).resolve().parents[1]
ENV = {**os.environ, "CSA_NUM_THREADS": "1", "PYTHONUNBUFFERED": "1"}
TASKS = ("peg", "charger")
DIMS = {"peg": (43, 7), "charger": (46, 7)}
TIMEOUT_S = 900


@pytest.fixture(scope="module")
def chains(tmp_path_factory):
    """Both smoke chains, started together (each is single-threaded) and awaited."""
    root = tmp_path_factory.mktemp("maniskill_smoke")
    procs, out = {}, {}
    for task in TASKS:
        run_dir, data = root / task / "run", root / task / "data"
        log = open(root / f"{task}.log", "w")
        cmd = [sys.executable, "-m", "csa_lightning", "fit", "--config", f"conf/smoke/{task}.yaml",
               "--run_dir", str(run_dir), "--data_path", str(data)]
        procs[task] = (subprocess.Popen(cmd, cwd=REPO, env=ENV, stdout=log, stderr=subprocess.STDOUT, text=True), log)
        out[task] = {"run": run_dir, "data": data, "log": root / f"{task}.log"}
    try:
        for task, (proc, log) in procs.items():
            try:
                out[task]["returncode"] = proc.wait(timeout=TIMEOUT_S)
            except subprocess.TimeoutExpired:
                proc.kill()
                out[task]["returncode"] = "timeout"
            log.close()
    finally:
        for proc, log in procs.values():
            if proc.poll() is None:
                proc.kill()
                proc.wait()
            log.close()
    return out


@pytest.mark.parametrize("task", TASKS)
def test_smoke_chain_runs_to_the_end(chains, task):
    c = chains[task]
    text = c["log"].read_text()
    assert c["returncode"] == 0, f"{task} smoke chain failed ({c['returncode']}):\n{text[-6000:]}"
    assert "[csa] stage wall times (s):" in text
    run = c["run"]
    for stage in ("teacher", "forward", "student"):
        ckpt = run / stage / "checkpoints" / "last.ckpt"
        assert ckpt.is_file(), f"{task}: no {ckpt}"
        assert list((run / stage).glob("events.out.tfevents.*")), f"{task}: no TensorBoard events for {stage}"
        torch.load(ckpt, weights_only=True, map_location="cpu")
    assert (run / "student" / "checkpoints" / "best.ckpt").is_file(), "the rollout callback picked no best checkpoint"
    for name in ("results.json", "results.md", "alpha_sweep.png", "fidelity.png"):
        assert (run / "eval" / name).is_file(), f"{task}: no eval/{name}"
    results = json.loads((run / "eval" / "results.json").read_text())
    assert results, "empty results.json"
    md = (run / "eval" / "results.md").read_text()
    for copilot in ("none", "csa", "csa-dagger"):
        assert f"| {copilot} |" in md


@pytest.mark.parametrize("task", TASKS)
def test_dataset_dims_match_the_env(chains, task):
    c = chains[task]
    assert c["returncode"] == 0, f"{task} smoke chain failed; see test_smoke_chain_runs_to_the_end"
    meta = json.loads((c["data"] / "metadata.json").read_text())
    assert meta["env"] == task and meta["expert"] == "scripted"
    assert (meta["state_dim"], meta["action_dim"]) == DIMS[task]
    assert meta["expert_success_rate"] > 0.8
    dm = TransitionDataModule(str(c["data"]), env=task, batch_size=64)
    assert (dm.state_dim, dm.action_dim) == DIMS[task]
    batch = next(iter(dm.train_dataloader()))
    assert batch["observation"].shape[-1] == DIMS[task][0] and batch["action"].shape[-1] == DIMS[task][1]
    assert float(batch["action"].abs().max()) <= 1.0
    # every stage was trained with the env's dims
    for stage in ("teacher", "forward", "student"):
        ckpt = torch.load(c["run"] / stage / "checkpoints" / "last.ckpt", weights_only=False, map_location="cpu")
        hp = ckpt["hyper_parameters"]
        assert (hp["state_dim"], hp["action_dim"]) == DIMS[task], stage


def test_dataset_env_mismatch_is_a_clear_error(chains):
    assert chains["peg"]["returncode"] == 0, "peg smoke chain failed; see test_smoke_chain_runs_to_the_end"
    with pytest.raises(ValueError, match=r"state_dim=43 \(env 'peg'\) but env 'charger' has state_dim=46"):
        TransitionDataModule(str(chains["peg"]["data"]), env="charger")
    with pytest.raises(ValueError, match="state_dim"):
        TransitionDataModule(str(chains["charger"]["data"]), env="peg")
    with pytest.raises(ValueError, match="state_dim"):
        TransitionDataModule(str(chains["peg"]["data"]), env="lander")
