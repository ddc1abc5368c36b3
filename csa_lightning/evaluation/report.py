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


def _ci(row: Mapping[str, Any], metric: str) -> str:
    ci = row.get(f"{metric}_ci")
    return f"[{ci[0]:.1f}, {ci[1]:.1f}]" if ci else "--"


def _paired(row: Mapping[str, Any], metric: str = "success") -> str:
    """Copilot minus surrogate on the same episodes, in points; * where its 95% interval excludes 0."""
    d = row.get(f"{metric}_vs_surrogate")
    if not d:
        return "--"
    return f"{d['mean']:+.1f} [{d['ci_low']:+.1f}, {d['ci_high']:+.1f}]" + ("*" if d["excludes_zero"] else "")


def sweep_rows(report: Mapping[str, Any]) -> list[Mapping[str, Any]]:
    """The rows holding every alpha: the reported ones in a full sweep, else the selection ones."""
    return report["rows"] if report.get("mode", "full_sweep") == "full_sweep" or not report["selection_rows"] else report["selection_rows"]


def _header(report: Mapping[str, Any]) -> list[str]:
    seeds, sel, n, dev = report["evaluation_seeds"], report["selection_seeds"], report["episodes_per_seed"], report["device"]
    selection = (
        f"The alpha of each (pilot, copilot) was chosen on {len(sel)} selection seeds x {n} episodes, drawn from a seed "
        "stream disjoint from the reported one (csa_lightning.seeds), so the table is not fitted to the episodes it reports."
        if report["selection_rows"] else f"Alpha selection: {report.get('alpha_selection', 'on the reported seeds (optimistic)')}."
    )
    return [
        f"# Evaluation: {report['env']} (expert: {report['expert']})",
        "",
        f"Reported on {len(seeds)} seeds x {n} episodes each ({len(seeds) * n} episodes per row); success, crash and timeout "
        "in %, mean ± std over seeds (population std of the per-seed rate), and a 95% bootstrap interval (episodes "
        "resampled within seeds). Δ vs surrogate: the copilot minus the bare surrogate on the same episodes (paired, "
        "common random numbers), in points, with its 95% interval; * where the interval excludes 0.",
        selection,
        f"Inference time: median ± std wall time of one `act` call at batch 1 on {dev['name']} ({dev['description']}, "
        f"{dev['torch_num_threads']} torch threads), after warm-up. NFE: denoiser calls per action "
        "(the -dagger variants add one forward-model call).",
        *_rules(report),
        "",
    ]


def _rules(report: Mapping[str, Any]) -> list[str]:
    """One line per adaptive copilot: the rule constants its alpha came from (results.json: copilots.<name>.rule)."""
    return [f"{name}: alpha per step by the rule " + ", ".join(f"{k} {v:g}" for k, v in entry["rule"].items())
            + (f" (this student's probe error {entry['probe_error']:.4g}: gain {entry['effective_gain']:.4g})"
               if entry["rule"].get("error_reference") and entry.get("probe_error") else "") + "."
            for name, entry in report["copilots"].items() if isinstance(entry, Mapping) and entry.get("rule")]


def _table1(report: Mapping[str, Any]) -> list[str]:
    best, rows = report["best_alpha"], report["rows"]
    index = {(r["pilot"], r["copilot"], r["alpha"]): r for r in rows}
    body = []
    for pilot, eps in report["pilots"].items():
        label = f"{pilot} (eps {eps:g})"
        surrogate = index.get((pilot, NONE, 0.0))
        if surrogate is not None:
            body.append([label, "Surrogate", "--", _pm(surrogate["success_mean"], surrogate["success_std"]), _ci(surrogate, "success"),
                         _pm(surrogate["crash_mean"], surrogate["crash_std"]), "--", "--", "--"])
            label = ""
        for copilot in report["copilots"]:
            if copilot == NONE or copilot not in best.get(pilot, {}):
                continue
            alpha = best[pilot][copilot]
            r = index[(pilot, copilot, alpha)]
            nfe = f"{r['nfe']}" + (f" (+{r['extra_calls']})" if r.get("extra_calls") else "")
            alpha_text = f"{alpha:g}" + (f" (σ {r['sigma']:.3g})" if r.get("sigma") else "")
            body.append([label, copilot, alpha_text, _pm(r["success_mean"], r["success_std"]), _ci(r, "success"),
                         _pm(r["crash_mean"], r["crash_std"]), _paired(r), nfe, _pm(r["latency_ms_mean"], r["latency_ms_std"], 3)])
            label = ""
    header = ["Pilot", "Copilot", "alpha", "Success (%)", "95% CI", "Crash (%)", "Δ success vs surrogate", "NFE", "Inference (ms)"]
    return ["## Table 1 layout (each copilot at its selected alpha)", "", *_md_table(header, body)]


def _sweep_table(title: str, rows: Sequence[Mapping[str, Any]], best: Mapping[str, Mapping[str, float]]) -> list[str]:
    body = [
        [r["pilot"], f"{r['eps']:g}", r["copilot"], f"{r['alpha']:g}", _pm(r["success_mean"], r["success_std"]), _ci(r, "success"),
         _pm(r["crash_mean"], r["crash_std"]), f"{r['timeout_mean']:.2f}", f"{r['action_deviation_mean']:.4f}", r["nfe"],
         "selected" if best.get(r["pilot"], {}).get(r["copilot"]) == r["alpha"] else ""]
        for r in rows
    ]
    header = ["Pilot", "eps", "Copilot", "alpha", "Success (%)", "95% CI", "Crash (%)", "Timeout (%)", "Action deviation", "NFE", ""]
    return ["", title, "", *_md_table(header, body)]


def results_markdown(report: Mapping[str, Any]) -> str:
    lines = _header(report) + _table1(report)
    if report.get("mode", "full_sweep") == "full_sweep":
        lines += _sweep_table("## Full alpha sweep (reported seeds)", report["rows"], report["best_alpha"])
    if report["selection_rows"]:
        lines += _sweep_table(f"## Alpha selection (selection seeds {report['selection_seeds']})", report["selection_rows"], report["best_alpha"])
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
        rows = [r for r in sweep_rows(report) if r["pilot"] == pilot]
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
            rb = next((r for r in rs if r["alpha"] == b), None)
            if rb is not None and metric == "success":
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
    source = "reported seeds" if sweep_rows(report) is report["rows"] else "selection seeds"
    note = f" on the {source} (* = alpha chosen on the selection seeds)" if report["selection_rows"] else " (* = best alpha)"
    _plot_metric(report, path, "success", "success rate (%)", f"{report['env']}: success vs assistance{note}", surrogate_line=True)


def plot_fidelity(report: Mapping[str, Any], path: str) -> None:
    _plot_metric(report, path, "action_deviation", "mean ||a_user - a_copilot||", f"{report['env']}: fidelity (action deviation) vs assistance", surrogate_line=False)
