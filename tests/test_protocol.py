"""The evaluation protocol and surrogate calibration on the lander, at tiny settings."""

from __future__ import annotations

import dataclasses
import json
import os
import sys

import pytest
import torch

from csa_lightning.copilots.base import NoCopilot
from csa_lightning.copilots.ddpm import DDPMCopilot
from csa_lightning.copilots.teacher import TeacherCopilot
from csa_lightning.evaluation.calibrate import calibrate
from csa_lightning.evaluation.plan import EvaluationPlan
from csa_lightning.evaluation.protocol import LATENCY_FIELDS, evaluate, strip_nondeterministic
from csa_lightning.modules.ddpm import DDPMBaseline
from csa_lightning.modules.teacher import EDMTeacher
from csa_lightning.tasks import Task

torch.set_num_threads(1)
ENV_KWARGS = {"max_episode_steps": 100}  # bad copilots would otherwise run lander episodes to 1000 steps
PILOTS = {"noisy": 0.3, "slow": 0.47}
ALPHAS = [0.2, 0.6]
SEEDS, SELECTION = [0, 1], [7]
ROW_KEYS = {
    "env", "pilot", "eps", "copilot", "alpha", "seeds", "episodes_per_seed", "success_mean", "success_std", "crash_mean",
    "crash_std", "timeout_mean", "return_mean", "action_deviation_mean", "nfe", "latency_ms_mean", "latency_ms_std",
}


def save_random_checkpoint(module, path):
    """A randomly initialised module saved like a trained one (weights_only-loadable)."""
    torch.save({"state_dict": module.state_dict(), "csa": module.csa_metadata()}, path)
    return path


@pytest.fixture(scope="module")
def checkpoints(tmp_path_factory):
    folder = tmp_path_factory.mktemp("ckpt")
    torch.manual_seed(0)
    return {
        "ddpm": str(save_random_checkpoint(DDPMBaseline(8, 2, hidden_dim=32, num_steps=10), folder / "ddpm.ckpt")),
        "teacher": str(save_random_checkpoint(EDMTeacher(8, 2, hidden_dim=32, num_layers=2), folder / "teacher.ckpt")),
    }


@pytest.fixture(scope="module")
def copilots(checkpoints):
    return {
        "none": NoCopilot(8, 2),
        "ddpm": DDPMCopilot.from_checkpoint(checkpoints["ddpm"], seed=0),
        "edm-teacher": TeacherCopilot.from_checkpoint(checkpoints["teacher"], steps=4),
    }


TASK = Task("lander", ENV_KWARGS, "heuristic")


def plan(out_dir, seeds=SEEDS, episodes=3, selection=SELECTION, **kwargs):
    return EvaluationPlan(
        task=TASK, out_dir=str(out_dir), pilots=PILOTS, alphas=ALPHAS, seeds=seeds, episodes_per_seed=episodes,
        selection_seeds=selection, latency_repeats=5, latency_warmup=1, **kwargs,
    )


def run(out_dir, copilots, **kwargs):
    return evaluate(plan(out_dir, full_sweep=True, **kwargs), copilots, progress=False)


def test_evaluate_writes_results_with_schema_and_is_reproducible(tmp_path, copilots):
    rows = run(tmp_path / "a", copilots)
    out = tmp_path / "a"
    for name in ("results.json", "results.md", "alpha_sweep.png", "fidelity.png"):
        assert (out / name).is_file(), name
    for name in ("alpha_sweep.png", "fidelity.png"):
        assert (out / name).read_bytes()[:8] == b"\x89PNG\r\n\x1a\n"
    assert not list(out.glob("*.tmp"))  # atomic writes leave no temp files behind

    report = json.loads((out / "results.json").read_text())
    for key in ("rows", "evaluation_seeds", "selection_seeds", "library_versions", "device", "best_alpha"):
        assert key in report, key
    assert set(report["library_versions"]) >= {"torch", "lightning", "torchrl", "gymnasium", "numpy", "python"}
    assert report["evaluation_seeds"] == SEEDS and report["selection_seeds"] == SELECTION
    # one row per (pilot, copilot, alpha); the bare surrogate once, at alpha 0
    assert len(rows) == len(report["rows"]) == len(PILOTS) * (1 + 2 * len(ALPHAS))
    for row in report["rows"]:
        assert ROW_KEYS <= set(row), ROW_KEYS - set(row)
        assert row["env"] == "lander" and row["seeds"] == SEEDS and row["episodes_per_seed"] == 3
        assert row["eps"] == PILOTS[row["pilot"]]
        for k in ("success_mean", "crash_mean", "timeout_mean"):
            assert 0.0 <= row[k] <= 100.0
        if row["copilot"] == "none":
            assert row["alpha"] == 0.0 and row["nfe"] == 0 and row["latency_ms_mean"] is None
        else:
            assert row["alpha"] in ALPHAS
            assert row["nfe"] == copilots[row["copilot"]].nfe(row["alpha"]) > 0
            assert row["latency_ms_mean"] > 0
    # the best alpha is picked on the selection seeds, per pilot and copilot
    assert set(report["best_alpha"]) == set(PILOTS)
    for pilot in PILOTS:
        assert set(report["best_alpha"][pilot]) == {"ddpm", "edm-teacher"}
    assert all(r["seeds"] == SELECTION for r in report["selection_rows"])
    md = (out / "results.md").read_text()
    assert "Table 1" in md and "Surrogate" in md and "disjoint" in md and "selection seeds" in md

    # the same arguments give the same results.json, latency apart (the copilots' generators have moved on)
    run(tmp_path / "b", copilots)
    again = json.loads((tmp_path / "b" / "results.json").read_text())
    assert set(report["nondeterministic_fields"]) == set(LATENCY_FIELDS)
    assert strip_nondeterministic(again) == strip_nondeterministic(report)


def test_selection_and_report_episodes_are_disjoint_whatever_their_indices(tmp_path):
    from csa_lightning.evaluation.protocol import Unit, unit_episode_seeds

    p = plan(tmp_path, seeds=[0, 1], selection=[0, 1])
    report = {s for b in p.seeds for s in unit_episode_seeds(p, Unit("noisy", "ddpm", 0.2, "report", b))}
    selection = {s for b in p.selection_seeds for s in unit_episode_seeds(p, Unit("noisy", "ddpm", 0.2, "selection", b))}
    assert len(report) == len(selection) == 2 * 3 and not report & selection


def test_table_mode_reports_one_alpha_per_cell_the_one_selection_chose(tmp_path, copilots):
    rows = evaluate(plan(tmp_path), copilots, progress=False)
    report = json.loads((tmp_path / "results.json").read_text())
    assert report["mode"] == "table"
    for pilot in PILOTS:
        for name in ("ddpm", "edm-teacher"):
            cells = [r for r in rows if r["pilot"] == pilot and r["copilot"] == name]
            assert len(cells) == 1, cells
            chosen = [r for r in report["selection_rows"] if r["pilot"] == pilot and r["copilot"] == name]
            assert len(chosen) == len(ALPHAS)
            best = max(chosen, key=lambda r: (r["success_mean"], -r["crash_mean"], -r["alpha"]))
            assert cells[0]["alpha"] == best["alpha"] == report["best_alpha"][pilot][name]
            lo, hi = cells[0]["success_ci"]
            assert lo <= cells[0]["success_mean"] <= hi
            assert set(cells[0]["success_vs_surrogate"]) == {"mean", "ci_low", "ci_high", "excludes_zero"}
        assert sum(r["copilot"] == "none" for r in rows if r["pilot"] == pilot) == 1


def test_a_copilot_with_its_own_one_alpha_skips_selection_and_is_reported_at_it(tmp_path, copilots):
    """copilot_alphas: ddpm keeps the plan's grid (selected on the selection seeds), the teacher is
    given one alpha: it runs no selection episode and is reported at that alpha."""
    rows = evaluate(plan(tmp_path, copilot_alphas={"edm-teacher": [0.4]}), copilots, progress=False)
    report = json.loads((tmp_path / "results.json").read_text())
    assert report["copilot_alphas"] == {"ddpm": ALPHAS, "edm-teacher": [0.4]}
    assert {r["copilot"] for r in report["selection_rows"]} == {"none", "ddpm"}
    for pilot in PILOTS:
        teacher = [r for r in rows if r["pilot"] == pilot and r["copilot"] == "edm-teacher"]
        assert [r["alpha"] for r in teacher] == [0.4] and report["best_alpha"][pilot]["edm-teacher"] == 0.4
        assert report["best_alpha"][pilot]["ddpm"] in ALPHAS
    with pytest.raises(ValueError, match="csa-adaptive"):  # a copilot that is not evaluated: a clear error
        evaluate(plan(tmp_path, copilot_alphas={"csa-adaptive": [1.0]}), copilots, progress=False)


def test_the_adaptive_copilots_get_their_rule_alone_by_default():
    from csa_lightning.copilots import CSA, CSA_ADAPTIVE, CSA_DAGGER_ADAPTIVE, OWN_ALPHAS

    p = plan("/tmp/unused", copilots=("none", CSA, CSA_ADAPTIVE, CSA_DAGGER_ADAPTIVE))
    assert p.alphas_for(CSA) == tuple(ALPHAS) and p.alphas_for("none") == (0.0,)
    assert p.alphas_for(CSA_ADAPTIVE) == p.alphas_for(CSA_DAGGER_ADAPTIVE) == (1.0,) == OWN_ALPHAS[CSA_ADAPTIVE]
    assert plan("/tmp/unused", copilots=(CSA_ADAPTIVE,), copilot_alphas={CSA_ADAPTIVE: [0.3, 0.2]}).alphas_for(CSA_ADAPTIVE) == (0.2, 0.3)


def test_parallel_workers_give_the_serial_results(tmp_path, checkpoints):
    """Two worker processes rebuild the copilots from the plan's checkpoints: same results.json."""
    kwargs = dict(copilots=("none", "ddpm", "edm-teacher"), checkpoints=checkpoints, teacher_steps=4)
    evaluate(plan(tmp_path / "serial", workers=1, **kwargs), progress=False)
    evaluate(plan(tmp_path / "parallel", workers=2, **kwargs), progress=False)
    serial, parallel = (json.loads((tmp_path / d / "results.json").read_text()) for d in ("serial", "parallel"))
    assert strip_nondeterministic(serial)["rows"] == strip_nondeterministic(parallel)["rows"]
    assert serial["best_alpha"] == parallel["best_alpha"]


def test_calibrate_writes_curves(tmp_path, capsys):
    report = calibrate(TASK, ["noisy", "slow"], [0.0, 0.5, 1.0], 4, 0, str(tmp_path), threshold=50.0, progress=False)
    assert (tmp_path / "calibration.png").read_bytes()[:4] == b"\x89PNG"
    saved = json.loads((tmp_path / "calibration.json").read_text())
    assert saved["pilots"].keys() == {"noisy", "slow"} and saved["eps_grid"] == [0.0, 0.5, 1.0]
    for name, curve in saved["pilots"].items():
        assert len(curve["success"]) == len(curve["crash"]) == 3
        below = [e for e, s in zip(curve["eps"], curve["success"]) if s < 50.0]
        assert curve["eps_below_threshold"] == (below[0] if below else None)
        assert saved["eps_below_threshold"][name] == curve["eps_below_threshold"]
    assert report["eps_below_threshold"] == saved["eps_below_threshold"]
    assert "noisy" in capsys.readouterr().out


def test_finished_units_are_kept_and_only_new_units_run(tmp_path, checkpoints, monkeypatch):
    """A widened (or killed and restarted) evaluation reruns only the units it has not finished, with
    the results of a fresh run; a unit file that is damaged, or whose checkpoint changed, is rerun."""
    import shutil

    import csa_lightning.evaluation.protocol as protocol

    ran: list[str] = []
    pilots_ran: list[tuple[str, float]] = []
    real_rollout = protocol.rollout

    def counting_rollout(env, pilot, copilot, alpha, seeds, pilot_seed):
        ran.append(type(copilot).__name__)
        pilots_ran.append((pilot.name, pilot.eps))
        return real_rollout(env, pilot, copilot, alpha, seeds, pilot_seed)

    monkeypatch.setattr(protocol, "rollout", counting_rollout)
    ckpts = {k: str(shutil.copy(v, tmp_path / f"{k}.ckpt")) for k, v in checkpoints.items()}
    kw = dict(checkpoints=ckpts, teacher_steps=4, workers=1)
    out = tmp_path / "eval"
    evaluate(plan(out, copilots=("none", "edm-teacher"), **kw), progress=False)
    first = len(ran)
    units = sorted((out / "units").glob("*.json"))
    assert first > 0 and len(units) == first

    ran.clear()  # adding a copilot runs only its units
    evaluate(plan(out, copilots=("none", "edm-teacher", "ddpm"), **kw), progress=False)
    assert ran and set(ran) == {"DDPMCopilot"}
    widened = json.loads((out / "results.json").read_text())
    evaluate(plan(tmp_path / "fresh", copilots=("none", "edm-teacher", "ddpm"), resume=False, **kw), progress=False)
    fresh = json.loads((tmp_path / "fresh" / "results.json").read_text())
    assert strip_nondeterministic(widened) == strip_nondeterministic(fresh)
    assert widened["cost"]["units"] == fresh["cost"]["units"] > 0 and fresh["cost"]["cpu_seconds"] > 0
    parts = fresh["cost"]["by_copilot"]  # the per-copilot costs partition the whole, kept units included
    assert set(parts) == set(widened["cost"]["by_copilot"]) == {"none", "edm-teacher", "ddpm"}
    for field in ("units", "episodes", "env_steps"):
        assert sum(p[field] for p in parts.values()) == fresh["cost"][field] == widened["cost"][field]
    reported = sum(r["length_mean"] * len(r["seeds"]) * r["episodes_per_seed"] for r in fresh["rows"] + fresh["selection_rows"])
    assert fresh["cost"]["env_steps"] == round(reported)
    assert not (tmp_path / "fresh" / "units").exists()

    ran.clear()  # one pilot's new eps (in the task too, as a config gives it) reruns that pilot's units only
    pilots_ran.clear()
    recalibrated = {**PILOTS, "noisy": 0.35}
    task = Task(TASK.env, TASK.env_kwargs, TASK.expert, eps=recalibrated)
    evaluate(dataclasses.replace(plan(out, copilots=("none", "edm-teacher"), **kw), task=task, pilots=recalibrated), progress=False)
    assert pilots_ran and set(pilots_ran) == {("noisy", 0.35)}

    ran.clear()  # a damaged unit file is rerun, not trusted
    units[0].write_text(units[0].read_text()[:40])
    evaluate(plan(out, copilots=("none", "edm-teacher"), **kw), progress=False)
    assert len(ran) == 1

    ran.clear()  # new teacher weights: every teacher unit reruns, the bare surrogate's do not
    torch.manual_seed(1)
    save_random_checkpoint(EDMTeacher(8, 2, hidden_dim=32, num_layers=2), tmp_path / "teacher.ckpt")
    evaluate(plan(out, copilots=("none", "edm-teacher"), **kw), progress=False)
    assert ran and set(ran) == {"TeacherCopilot"}


def test_config_copilot_alphas_follow_the_evaluated_copilots():
    from csa_lightning.evaluation.plan import plan_from_settings

    settings = {"out_dir": "/tmp/unused", "copilots": ["none", "csa-joint"], "alphas": [0.2, 0.3],
                "copilot_alphas": {"csa-joint": [0.1], "csa-adaptive": [1.0]}}  # an alias, and a copilot left out
    p = plan_from_settings(TASK, 0, {}, settings)
    assert p.copilot_alphas == {"csa-dagger": (0.1,)} and p.alphas_for("csa-dagger") == (0.1,)
    with pytest.raises(SystemExit, match="csa-adaptve"):
        plan_from_settings(TASK, 0, {}, {**settings, "copilot_alphas": {"csa-adaptve": [1.0]}})
    with pytest.raises(SystemExit, match="copilot_alphas"):
        plan_from_settings(TASK, 0, {}, {**settings, "copilot_alphas": {"csa-joint": 0.1}})


def _running(pid: int) -> bool:
    """Whether `pid` is a live process (a zombie, exited but not reaped by its new parent, is not)."""
    try:
        with open(f"/proc/{pid}/stat") as f:
            return f.read().rsplit(")", 1)[1].split()[0] != "Z"
    except FileNotFoundError:
        return False


@pytest.mark.skipif(not sys.platform.startswith("linux"), reason="reads /proc")
def test_a_killed_evaluations_workers_stop_with_it(tmp_path):
    """`--workers N`: when the evaluation is killed (SIGKILL: no cleanup runs), its spawn workers stop too, even one in
    the middle of a unit, instead of running out their queue as orphans that hold the cores a rerun needs."""
    import subprocess
    import textwrap
    import time

    script = tmp_path / "parent.py"
    script.write_text(textwrap.dedent("""
        import os, time
        from csa_lightning.evaluation.protocol import _process_pool
        if __name__ == "__main__":
            pool = _process_pool(1)
            print(pool.submit(os.getpid).result(), flush=True)
            pool.submit(time.sleep, 120)  # a long unit, in flight when the parent dies
            time.sleep(120)
    """))
    parent = subprocess.Popen([sys.executable, str(script)], stdout=subprocess.PIPE, text=True)
    try:
        worker = int(parent.stdout.readline())
        assert _running(worker)
        time.sleep(0.5)  # the sleeping unit has reached the worker
    finally:
        parent.kill()
        parent.wait()
    deadline = time.monotonic() + 60  # it polls every PARENT_POLL_S (1 s); 60 s allows for loaded CI machines
    while _running(worker) and time.monotonic() < deadline:
        time.sleep(0.2)
    alive = _running(worker)
    if alive:
        os.kill(worker, 9)
    assert not alive, "the worker outlived its killed evaluation"
