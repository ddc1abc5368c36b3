"""`evaluate` and `calibrate` from plain values: what the pipeline (or a user's script) calls."""

from __future__ import annotations

from pathlib import Path
from typing import Any, Mapping

from csa_lightning.evaluation.plan import EvaluationPlan
from csa_lightning.tasks import Task

CALIBRATE_KEYS = {"pilots", "eps_grid", "episodes", "threshold", "env_kwargs", "out_dir", "pilot_kwargs"}


def run_evaluation(plan: EvaluationPlan, progress: bool = True) -> list[dict[str, Any]]:
    """Run the protocol of `plan` and print its results.md."""
    from csa_lightning.evaluation.protocol import evaluate

    rows = evaluate(plan, progress=progress)
    md = Path(plan.out_dir) / "results.md"
    if md.is_file():
        print(md.read_text(), flush=True)
    return rows


def run_calibration(task: Task, seed: int, settings: Mapping[str, Any]) -> dict[str, Any]:
    """The eps sweep of each surrogate on `task` (its env kwargs unless `settings` override them)."""
    from csa_lightning.evaluation.calibrate import calibrate

    unknown = set(settings) - CALIBRATE_KEYS
    if unknown:
        raise SystemExit(f"calibrate: unknown key(s) {sorted(unknown)}; allowed: {sorted(CALIBRATE_KEYS)}")
    if settings.get("env_kwargs"):
        task = Task(**{**task.to_dict(), "env_kwargs": settings["env_kwargs"]})
    return calibrate(
        task,
        pilots=list(settings.get("pilots", ["noisy", "laggy", "noised", "slow"])),
        eps_grid=[float(e) for e in settings.get("eps_grid", [i / 10 for i in range(11)])],
        episodes=int(settings.get("episodes", 50)),
        seed=seed,
        out_dir=str(settings["out_dir"]),
        threshold=float(settings.get("threshold", 50.0)),
        pilot_kwargs=settings.get("pilot_kwargs"),
    )
