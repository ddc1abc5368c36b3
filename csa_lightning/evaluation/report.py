"""The evaluation report: results.md (Table 1 layout, the alpha sweep, the selection) and the plots.

Pure rendering of a `results.json` report; nothing here runs an episode.
"""

from __future__ import annotations

import math
from typing import Any, Iterable, Mapping, Sequence

import numpy as np

from csa_lightning.atomic import atomic_save_figure

NONE = "none"


def new_figure(nrows: int, ncols: int, width: float = 4.2, height: float = 3.4) -> tuple[Any, np.ndarray]:
    """A matplotlib figure on the Agg canvas, without pyplot (no global backend change)."""
    from matplotlib.backends.backend_agg import FigureCanvasAgg
    from matplotlib.figure import Figure

    fig = Figure(figsize=(width * ncols, height * nrows), layout="constrained")
    FigureCanvasAgg(fig)
    axes = np.atleast_1d(fig.subplots(nrows, ncols, squeeze=False)).reshape(nrows, ncols)
    return fig, axes


def _pm(mean: float | None, std: float | None, digits: int = 2) -> str:
    if mean is None:
        return "--"
    return f"{mean:.{digits}f} ± {std or 0.0:.{digits}f}"


def _md_table(header: Sequence[str], body: Iterable[Sequence[Any]]) -> list[str]:
    lines = ["| " + " | ".join(header) + " |", "|" + "|".join("---" for _ in header) + "|"]
    lines += ["| " + " | ".join(str(c) for c in r) + " |" for r in body]
    return lines


def results_markdown(report: Mapping[str, Any]) -> str:
    rows = report["rows"]
    seeds, sel = report["evaluation_seeds"], report["selection_seeds"]
    n = report["episodes_per_seed"]
    dev = report["device"]
    lines = [
        f"# Evaluation: {report['env']} (expert: {report['expert']})",
        "",
        f"Reported on {len(seeds)} seeds {seeds} x {n} episodes each ({len(seeds) * n} episodes per row); "
        "success, crash and timeout in %, mean ± std over seeds (population std of the per-seed rate).",
        (
            f"The best alpha per (pilot, copilot) was chosen on the selection seeds {sel}, which are disjoint from the "
            "reported seeds, so the Table 1 numbers are not fitted to the seeds they are reported on."
            if report["selection_rows"]
            else "No selection seeds were given: the best alpha was chosen on the reported seeds themselves (optimistic)."
        ),
        f"Inference time: median ± std wall time of one `act` call at batch 1 on {dev['name']} ({dev['description']}, "
        f"{dev['torch_num_threads']} torch threads), after warm-up. NFE: denoiser calls per action "
        "(CSA-dagger / joint variants add one forward-model call).",
        "",
        "## Table 1 layout (each copilot at its best alpha)",
        "",
    ]
    best = report["best_alpha"]
    index = {(r["pilot"], r["copilot"], r["alpha"]): r for r in rows}
    body = []
    for pilot, eps in report["pilots"].items():
        surrogate = index.get((pilot, NONE, 0.0))
        label = f"{pilot} (eps {eps:g})"
        if surrogate is not None:
            body.append([label, "Surrogate", "--", _pm(surrogate["success_mean"], surrogate["success_std"]), _pm(surrogate["crash_mean"], surrogate["crash_std"]), "--", "--"])
            label = ""
        for copilot in report["copilots"]:
            if copilot == NONE or copilot not in best.get(pilot, {}):
                continue
            alpha = best[pilot][copilot]
            r = index[(pilot, copilot, alpha)]
            nfe = f"{r['nfe']}" + (f" (+{r['extra_calls']})" if r.get("extra_calls") else "")
            body.append([label, copilot, f"{alpha:g}", _pm(r["success_mean"], r["success_std"]), _pm(r["crash_mean"], r["crash_std"]), nfe, _pm(r["latency_ms_mean"], r["latency_ms_std"], 3)])
            label = ""
    lines += _md_table(["Pilot", "Copilot", "alpha", "Success (%)", "Crash (%)", "NFE", "Inference (ms)"], body)
    lines += ["", "## Full alpha sweep (reported seeds)", ""]
    sweep = [
        [r["pilot"], f"{r['eps']:g}", r["copilot"], f"{r['alpha']:g}", _pm(r["success_mean"], r["success_std"]), _pm(r["crash_mean"], r["crash_std"]),
         f"{r['timeout_mean']:.2f}", f"{r['return_mean']:.1f}", f"{r['action_deviation_mean']:.4f}", r["nfe"], _pm(r["latency_ms_mean"], r["latency_ms_std"], 3)]
        for r in rows
    ]
    lines += _md_table(["Pilot", "eps", "Copilot", "alpha", "Success (%)", "Crash (%)", "Timeout (%)", "Return", "Action deviation", "NFE", "Inference (ms)"], sweep)
    if report["selection_rows"]:
        lines += ["", f"## Alpha selection (selection seeds {sel})", ""]
        picked = [
            [r["pilot"], r["copilot"], f"{r['alpha']:g}", _pm(r["success_mean"], r["success_std"]), _pm(r["crash_mean"], r["crash_std"]),
             "best" if best.get(r["pilot"], {}).get(r["copilot"]) == r["alpha"] else ""]
            for r in report["selection_rows"]
        ]
        lines += _md_table(["Pilot", "Copilot", "alpha", "Success (%)", "Crash (%)", ""], picked)
    versions = ", ".join(f"{k} {v}" for k, v in report["library_versions"].items())
    lines += ["", f"Libraries: {versions}.", ""]
    return "\n".join(lines)


def _grid(count: int, max_cols: int = 4) -> tuple[int, int]:
    cols = min(max(count, 1), max_cols)
    return int(math.ceil(max(count, 1) / cols)), cols


def _plot_metric(report: Mapping[str, Any], path: str, metric: str, ylabel: str, title: str, surrogate_line: bool) -> None:
    pilots = list(report["pilots"])
    nrows, ncols = _grid(len(pilots))
    fig, axes = new_figure(nrows, ncols)
    copilot_names = [c for c in report["copilots"] if c != NONE]
    colors = {c: f"C{i}" for i, c in enumerate(copilot_names)}
    best = report["best_alpha"]
    for i, ax in enumerate(axes.flat):
        if i >= len(pilots):
            ax.set_visible(False)
            continue
        pilot = pilots[i]
        rows = [r for r in report["rows"] if r["pilot"] == pilot]
        for c in copilot_names:
            rs = sorted((r for r in rows if r["copilot"] == c), key=lambda r: r["alpha"])
            if not rs:
                continue
            x = np.array([r["alpha"] for r in rs])
            y = np.array([r[f"{metric}_mean"] for r in rs], dtype=float)
            ax.plot(x, y, marker="o", color=colors[c], label=c)
            std_key = f"{metric}_std"
            if all(std_key in r and r[std_key] is not None for r in rs):
                s = np.array([r[std_key] for r in rs], dtype=float)
                ax.fill_between(x, y - s, y + s, color=colors[c], alpha=0.15, linewidth=0)
            b = best.get(pilot, {}).get(c)
            if b is not None and metric == "success":
                rb = next(r for r in rs if r["alpha"] == b)
                ax.plot([b], [rb["success_mean"]], marker="*", markersize=13, color=colors[c], markeredgecolor="k", linestyle="none")
        if surrogate_line:
            sur = next((r for r in rows if r["copilot"] == NONE), None)
            if sur is not None:
                ax.axhline(sur[f"{metric}_mean"], color="0.4", linestyle="--", label="surrogate (no copilot)")
        ax.set_title(f"{pilot} (eps = {report['pilots'][pilot]:g})")
        ax.set_xlabel("assistance alpha")
        ax.set_ylabel(ylabel)
        ax.set_xlim(-0.02, 1.02)
        if metric == "success":
            ax.set_ylim(-3, 103)
        ax.grid(alpha=0.3)
        ax.legend(fontsize=8, loc="best")
    fig.suptitle(title)
    atomic_save_figure(path, fig)


def plot_alpha_sweep(report: Mapping[str, Any], path: str) -> None:
    note = " (* = alpha chosen on the selection seeds)" if report["selection_rows"] else " (* = best alpha)"
    _plot_metric(report, path, "success", "success rate (%)", f"{report['env']}: success vs assistance{note}", surrogate_line=True)


def plot_fidelity(report: Mapping[str, Any], path: str) -> None:
    _plot_metric(report, path, "action_deviation", "mean ||a_user - a_copilot||", f"{report['env']}: fidelity (action deviation) vs assistance", surrogate_line=False)
