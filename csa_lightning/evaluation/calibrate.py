"""Surrogate calibration (paper appendix, "surrogate performance"): success of each bare surrogate vs eps.

The paper picks each surrogate's flaw eps where its success drops markedly; `calibrate` sweeps
eps over a grid with the same episode seeds at every eps (common random numbers, so the curve is
smooth) and reports the first eps at which success falls below `threshold` percent. Calibration
episodes come from the "calibration" seed stream (csa_lightning.seeds), disjoint from the
evaluation and data-collection streams, so choosing eps does not look at the episodes that are
later reported.
"""

from __future__ import annotations

import os
from typing import Any, Mapping, Sequence

import numpy as np

from csa_lightning.atomic import atomic_save_figure, atomic_write_json
from csa_lightning.evaluation.report import new_figure
from csa_lightning.evaluation.rollout import rollout
from csa_lightning.pilots import PAPER_EPS, make_pilot
from csa_lightning.seeds import EPISODES_PER_STREAM, derived_seed, describe, episode_seeds
from csa_lightning.tasks import Task
from csa_lightning.versions import library_versions

def first_below(eps: Sequence[float], success: Sequence[float], threshold: float) -> float | None:
    """The smallest eps (grid sorted ascending) whose success is below `threshold`; None if none is."""
    for e, s in zip(eps, success):
        if s < threshold:
            return float(e)
    return None


def calibrate(
    task: Task,
    pilots: Sequence[str],
    eps_grid: Sequence[float],
    episodes: int,
    seed: int,
    out_dir: str,
    threshold: float = 50.0,
    batch_size: int = 100,
    pilot_kwargs: Mapping[str, Mapping[str, Any]] | None = None,
    progress: bool = True,
) -> dict:
    """Sweep each surrogate's eps; write calibration.json + calibration.png into out_dir; print the eps per pilot."""
    from tqdm.auto import tqdm

    if not pilots:
        raise ValueError("calibrate() needs at least one pilot name")
    if not 1 <= episodes <= EPISODES_PER_STREAM:
        raise ValueError(f"episodes must be in 1..{EPISODES_PER_STREAM}, got {episodes}")
    grid = sorted({float(e) for e in eps_grid})
    if not grid or grid[0] < 0.0 or grid[-1] > 1.0:
        raise ValueError(f"eps_grid must be a non-empty list of values in [0, 1], got {list(eps_grid)}")
    env_name, spec, expert = task.env, task.spec, task.make_expert()
    calibration_seeds = episode_seeds("calibration", int(seed), int(episodes))
    chunks = [calibration_seeds[i : i + batch_size] for i in range(0, len(calibration_seeds), batch_size)]
    envs = {n: task.make_env(n) for n in sorted({len(c) for c in chunks})}
    curves: dict[str, dict[str, Any]] = {}
    try:
        with tqdm(total=len(pilots) * len(grid) * len(chunks), disable=not progress, unit="batch", desc=f"calibrate {env_name}") as bar:
            for name in pilots:
                curve: dict[str, list] = {"eps": grid, "success": [], "crash": [], "timeout": [], "return": []}
                for eps in grid:
                    pilot = make_pilot(name, expert, eps, spec.action_low, spec.action_high, **dict((pilot_kwargs or {}).get(name, {})))
                    results = []
                    for j, chunk in enumerate(chunks):
                        bar.set_postfix_str(f"{name} eps={eps:g}")
                        results.append(rollout(envs[len(chunk)], pilot, None, 0.0, chunk, derived_seed("pilot", "calibration", seed, name, j)))
                        bar.update(1)
                    cat = {k: np.concatenate([getattr(r, k) for r in results]) for k in ("success", "crash", "timeout", "episode_return")}
                    curve["success"].append(float(cat["success"].mean() * 100.0))
                    curve["crash"].append(float(cat["crash"].mean() * 100.0))
                    curve["timeout"].append(float(cat["timeout"].mean() * 100.0))
                    curve["return"].append(float(cat["episode_return"].mean()))
                curve["eps_below_threshold"] = first_below(grid, curve["success"], threshold)
                curves[name] = curve
    finally:
        for env in envs.values():
            env.close()

    report = {
        "env": env_name,
        "expert": task.expert,
        "env_kwargs": dict(task.env_kwargs),
        "threshold": float(threshold),
        "episodes": int(episodes),
        "seed": int(seed),
        "episode_seeds": describe("calibration", int(seed), calibration_seeds),
        "eps_grid": grid,
        "pilots": curves,
        "eps_below_threshold": {name: c["eps_below_threshold"] for name, c in curves.items()},
        "paper_eps": PAPER_EPS.get(env_name, {}),
        "library_versions": library_versions(),
    }
    os.makedirs(out_dir, exist_ok=True)
    atomic_write_json(os.path.join(out_dir, "calibration.json"), report)
    plot_calibration(report, os.path.join(out_dir, "calibration.png"))
    for name, e in report["eps_below_threshold"].items():
        paper = report["paper_eps"].get(name)
        found = f"{e:g}" if e is not None else f"never (success >= {threshold:g}% over the whole grid)"
        print(f"{env_name} {name}: success first below {threshold:g}% at eps = {found}" + (f" (paper: {paper:g})" if paper is not None else ""))
    return report


def plot_calibration(report: Mapping[str, Any], path: str) -> None:
    fig, axes = new_figure(1, 2, width=5.0, height=3.8)
    ax_s, ax_c = axes[0]
    for i, (name, c) in enumerate(report["pilots"].items()):
        color = f"C{i}"
        ax_s.plot(c["eps"], c["success"], marker="o", color=color, label=name)
        ax_c.plot(c["eps"], c["crash"], marker="o", color=color, label=name)
        if c["eps_below_threshold"] is not None:
            ax_s.axvline(c["eps_below_threshold"], color=color, linestyle=":", alpha=0.7)
        paper = report["paper_eps"].get(name)
        if paper is not None:
            ax_s.plot([paper], [report["threshold"]], marker="x", markersize=9, color=color, linestyle="none")
    ax_s.axhline(report["threshold"], color="0.4", linestyle="--", label=f"threshold {report['threshold']:g}%")
    ax_s.set(xlabel="flaw eps", ylabel="success rate (%)", title="bare surrogate success (x = paper's eps)", ylim=(-3, 103), xlim=(-0.02, 1.02))
    ax_c.set(xlabel="flaw eps", ylabel="crash rate (%)", title="bare surrogate crashes", ylim=(-3, 103), xlim=(-0.02, 1.02))
    for ax in (ax_s, ax_c):
        ax.grid(alpha=0.3)
        ax.legend(fontsize=8)
    fig.suptitle(f"{report['env']}: surrogate calibration ({report['episodes']} episodes per point)")
    atomic_save_figure(path, fig)


__all__ = ["PAPER_EPS", "calibrate", "first_below", "plot_calibration"]
