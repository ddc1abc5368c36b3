"""The paper's evaluation protocol (sec. 4.3, Table 1): pilots x copilots x alpha, seeds x episodes.

For every pilot (surrogate kind -> flaw eps), every copilot and every alpha, `len(seeds)` seeds are
run, each as ONE batch of `episodes_per_seed` episodes (one copilot call per env step for the whole
batch). The bare surrogate ("none") runs once, at alpha 0. The best alpha per (pilot, copilot) is
chosen on `selection_seeds`, which must be disjoint from the reported `seeds`, and Table 1 reports
that alpha's numbers on `seeds`.

Reproducibility: episode seeds are `evaluation_seeds(seed, episodes_per_seed)` (disjoint across
seeds and from data collection), the pilot's generator is seeded from (seed, pilot) and a copilot
with a `reseed(seed)` method (DDPMCopilot) is reseeded from (seed, copilot, alpha) before every
batch, so a batch's outcome does not depend on what ran before it. Same arguments -> identical
results.json apart from the fields listed in its ``nondeterministic_fields`` (latency).
"""

from __future__ import annotations

import io
import json
import math
import os
import platform
import tempfile
import zlib
from typing import Any, Iterable, Mapping, Sequence

import numpy as np
import torch

from csa_lightning.copilots.base import Copilot, NoCopilot
from csa_lightning.envs import env_spec, make_batched_env
from csa_lightning.evaluation.rollout import RolloutResult, evaluation_seeds, rollout
from csa_lightning.experts import make_expert
from csa_lightning.pilots import make_pilot
from csa_lightning.versions import library_versions

NONE = "none"
LATENCY_FIELDS = ("latency_ms_mean", "latency_ms_std")
RESULT_FILES = ("results.json", "results.md", "alpha_sweep.png", "fidelity.png")
_METRICS = ("success", "crash", "timeout", "return", "length", "action_deviation")


# --- seeds ------------------------------------------------------------------------------------
def derived_seed(*parts: Any) -> int:
    """A 32-bit seed from ints / strings / floats, stable across processes and Python versions."""
    entropy = []
    for p in parts:
        if isinstance(p, str):
            entropy.append(zlib.crc32(p.encode()))
        elif isinstance(p, float):
            entropy.append(int(round(p * 1_000_000)))
        else:
            entropy.append(int(p))
    return int(np.random.SeedSequence(entropy).generate_state(1)[0])


def pilot_seed(seed: int, pilot: str) -> int:
    """The pilot's generator seed for one evaluation seed: the same for every copilot and alpha
    (common random numbers, so copilots are compared on the same pilot noise stream)."""
    return derived_seed(seed, pilot, "pilot")


def copilot_seed(seed: int, copilot: str, alpha: float) -> int:
    return derived_seed(seed, copilot, float(alpha), "copilot")


# --- environment facts ------------------------------------------------------------------------
def device_info(device_name: str) -> dict[str, Any]:
    info: dict[str, Any] = {"name": device_name, "torch_num_threads": torch.get_num_threads()}
    if device_name.startswith("cuda") and torch.cuda.is_available():
        info["description"] = torch.cuda.get_device_name(torch.device(device_name))
    else:
        info["description"] = f"{platform.machine()} CPU ({os.cpu_count()} cores, {platform.processor() or platform.system()})"
    return info


# --- atomic output ----------------------------------------------------------------------------
def atomic_write_bytes(path: str, data: bytes) -> None:
    """Write to a temp file in the same folder, then rename over `path` (readers never see a partial file)."""
    folder = os.path.dirname(os.path.abspath(path))
    os.makedirs(folder, exist_ok=True)
    fd, tmp = tempfile.mkstemp(dir=folder, prefix="." + os.path.basename(path) + ".", suffix=".tmp")
    try:
        with os.fdopen(fd, "wb") as f:
            f.write(data)
            f.flush()
            os.fsync(f.fileno())
        umask = os.umask(0)
        os.umask(umask)
        os.chmod(tmp, 0o666 & ~umask)  # mkstemp creates 0600; give the result ordinary permissions
        os.replace(tmp, path)
    except BaseException:
        if os.path.exists(tmp):
            os.unlink(tmp)
        raise


def atomic_write_text(path: str, text: str) -> None:
    atomic_write_bytes(path, text.encode("utf-8"))


def atomic_write_json(path: str, obj: Any) -> None:
    atomic_write_text(path, json.dumps(obj, indent=2, allow_nan=False) + "\n")


def atomic_save_figure(path: str, fig: Any) -> None:
    buf = io.BytesIO()
    fig.savefig(buf, format="png", dpi=120, bbox_inches="tight")
    atomic_write_bytes(path, buf.getvalue())


def new_figure(nrows: int, ncols: int, width: float = 4.2, height: float = 3.4) -> tuple[Any, np.ndarray]:
    """A matplotlib figure on the Agg canvas, without pyplot (no global backend change)."""
    from matplotlib.backends.backend_agg import FigureCanvasAgg
    from matplotlib.figure import Figure

    fig = Figure(figsize=(width * ncols, height * nrows), layout="constrained")
    FigureCanvasAgg(fig)
    axes = np.atleast_1d(fig.subplots(nrows, ncols, squeeze=False)).reshape(nrows, ncols)
    return fig, axes


# --- aggregation ------------------------------------------------------------------------------
def _finite(x: float) -> float | None:
    return float(x) if math.isfinite(x) else None


def aggregate(results: Sequence[RolloutResult]) -> dict[str, Any]:
    """Per-seed rates (percent) -> mean and std over seeds (population std, ddof 0)."""
    per_seed = [r.summary() for r in results]
    out: dict[str, Any] = {}
    for m in _METRICS:
        values = np.array([s[m] for s in per_seed], dtype=np.float64)
        out[f"{m}_mean"] = _finite(values.mean())
        out[f"{m}_std"] = _finite(values.std())
        out[f"{m}_per_seed"] = [_finite(v) for v in values]
    return out


def _validate(pilots, copilots, alphas, seeds, episodes_per_seed, selection_seeds, state_dim, action_dim):
    if not pilots:
        raise ValueError("evaluate() needs at least one pilot (name -> eps)")
    if not seeds:
        raise ValueError("evaluate() needs at least one reported seed")
    for what, values in (("seeds", seeds), ("selection_seeds", selection_seeds)):
        if len(set(values)) != len(values):
            raise ValueError(f"{what} has duplicates: {list(values)}")
        if any(int(v) < 0 for v in values):
            raise ValueError(f"{what} must be non-negative, got {list(values)}")
    overlap = sorted(set(seeds) & set(selection_seeds))
    if overlap:
        raise ValueError(f"selection_seeds must be disjoint from the reported seeds; both contain {overlap}")
    if episodes_per_seed < 1 or episodes_per_seed >= 100_000:
        raise ValueError(f"episodes_per_seed must be in 1..99999 (episode seeds are seed * 100000 + i), got {episodes_per_seed}")
    for a in alphas:
        if not 0.0 <= float(a) <= 1.0:
            raise ValueError(f"alphas must lie in [0, 1], got {a}")
    if any(c != NONE for c in copilots) and not alphas:
        raise ValueError("evaluate() needs at least one alpha for the copilots")
    for name, copilot in copilots.items():
        if not isinstance(copilot, Copilot):
            raise TypeError(f"copilot {name!r} is a {type(copilot).__name__}, not a Copilot")
        if (copilot.state_dim, copilot.action_dim) != (state_dim, action_dim):
            raise ValueError(
                f"copilot {name!r} was built for state_dim={copilot.state_dim}, action_dim={copilot.action_dim} "
                f"but the env has {state_dim}, {action_dim}"
            )


def select_best_alpha(rows: Iterable[Mapping[str, Any]]) -> dict[str, dict[str, float]]:
    """pilot -> copilot -> alpha with the highest success (ties: lower crash, then smaller alpha)."""
    best: dict[str, dict[str, tuple]] = {}
    for r in rows:
        if r["copilot"] == NONE:
            continue
        key = (-(r["success_mean"] or 0.0), r["crash_mean"] or 0.0, r["alpha"])
        current = best.setdefault(r["pilot"], {}).get(r["copilot"])
        if current is None or key < current:
            best[r["pilot"]][r["copilot"]] = key
    return {p: {c: k[2] for c, k in d.items()} for p, d in best.items()}


# --- the protocol -----------------------------------------------------------------------------
def evaluate(
    env_name: str,
    expert_name: str,
    pilots: Mapping[str, float],
    copilots: Mapping[str, Copilot],
    alphas: Sequence[float],
    seeds: Sequence[int],
    episodes_per_seed: int,
    selection_seeds: Sequence[int],
    out_dir: str,
    env_kwargs: Mapping[str, Any] | None = None,
    device_name: str = "cpu",
    progress: bool = True,
    latency_repeats: int = 200,
    latency_warmup: int = 20,
) -> list[dict]:
    """Run the protocol and write results.json, results.md, alpha_sweep.png, fidelity.png into out_dir.

    `pilots` maps a surrogate kind (noisy, laggy, noised, slow, expert) to its flaw eps. `copilots`
    maps a name to a Copilot; "none" (the bare surrogate) is added if missing and runs at alpha 0
    only. Returns the reported rows (one per pilot, copilot, alpha on `seeds`).
    """
    from tqdm.auto import tqdm

    env_kwargs = dict(env_kwargs or {})
    seeds = [int(s) for s in seeds]
    selection_seeds = [int(s) for s in selection_seeds]
    alphas = sorted({float(a) for a in alphas})
    spec = env_spec(env_name, **env_kwargs)
    copilots = dict(copilots)
    if NONE not in copilots:
        copilots = {NONE: NoCopilot(spec.state_dim, spec.action_dim), **copilots}
    _validate(pilots, copilots, alphas, seeds, episodes_per_seed, selection_seeds, spec.state_dim, spec.action_dim)
    plan = [(name, a) for name in copilots for a in ([0.0] if name == NONE else alphas)]
    splits = [("selection", selection_seeds), ("report", seeds)] if selection_seeds else [("report", seeds)]

    expert = make_expert(expert_name, env_name)
    env = make_batched_env(env_name, episodes_per_seed, **env_kwargs)
    latency: dict[tuple[str, float], tuple[float | None, float | None]] = {}
    rows: list[dict] = []
    selection_rows: list[dict] = []
    total = len(pilots) * len(plan) * sum(len(s) for _, s in splits)
    try:
        with tqdm(total=total, disable=not progress, unit="batch", desc=f"evaluate {env_name}", dynamic_ncols=True) as bar:
            for pilot_name, eps in pilots.items():
                pilot = make_pilot(pilot_name, expert, float(eps), spec.action_low, spec.action_high)
                for copilot_name, alpha in plan:
                    copilot = copilots[copilot_name]
                    for split, split_seeds in splits:
                        bar.set_postfix_str(f"{pilot_name} | {copilot_name} | alpha={alpha:g} | {split}")
                        results = []
                        for seed in split_seeds:
                            if hasattr(copilot, "reseed"):
                                copilot.reseed(copilot_seed(seed, copilot_name, alpha))
                            results.append(
                                rollout(env, pilot, copilot, alpha, evaluation_seeds(seed, episodes_per_seed), pilot_seed(seed, pilot_name))
                            )
                            bar.update(1)
                        row = _row(env_name, pilot_name, float(eps), copilot_name, copilot, alpha, split_seeds, episodes_per_seed, results)
                        if split == "report":
                            key = (copilot_name, alpha)
                            if key not in latency:
                                latency[key] = _latency(copilot, copilot_name, alpha, latency_repeats, latency_warmup)
                            row["latency_ms_mean"], row["latency_ms_std"] = latency[key]
                            rows.append(row)
                        else:
                            selection_rows.append(row)
    finally:
        env.close()

    best = select_best_alpha(selection_rows if selection_rows else rows)
    report = {
        "env": env_name,
        "expert": expert_name,
        "env_kwargs": env_kwargs,
        "pilots": {k: float(v) for k, v in pilots.items()},
        "copilots": {name: {"class": type(c).__name__, "extra_calls_per_act": c.extra_calls(max(alphas, default=0.0))} for name, c in copilots.items()},
        "alphas": alphas,
        "episodes_per_seed": int(episodes_per_seed),
        "evaluation_seeds": seeds,
        "selection_seeds": selection_seeds,
        "episode_seeds": "evaluation_seeds(seed, episodes_per_seed) = 1_000_000 + seed * 100_000 + i, i < episodes_per_seed",
        "alpha_selection": "selection_seeds (disjoint from evaluation_seeds)" if selection_rows else "evaluation_seeds (no selection_seeds given: optimistic)",
        "best_alpha": best,
        "std": "population std (ddof 0) over seeds of the per-seed rate",
        "nondeterministic_fields": list(LATENCY_FIELDS),
        "rows": rows,
        "selection_rows": selection_rows,
        "library_versions": library_versions(),
        "device": device_info(device_name),
    }
    os.makedirs(out_dir, exist_ok=True)
    atomic_write_json(os.path.join(out_dir, "results.json"), report)
    atomic_write_text(os.path.join(out_dir, "results.md"), results_markdown(report))
    plot_alpha_sweep(report, os.path.join(out_dir, "alpha_sweep.png"))
    plot_fidelity(report, os.path.join(out_dir, "fidelity.png"))
    return rows


def _row(env_name, pilot_name, eps, copilot_name, copilot, alpha, split_seeds, episodes_per_seed, results) -> dict:
    agg = aggregate(results)
    row = {
        "env": env_name,
        "pilot": pilot_name,
        "eps": eps,
        "copilot": copilot_name,
        "alpha": float(alpha),
        "seeds": list(split_seeds),
        "episodes_per_seed": int(episodes_per_seed),
        "success_mean": agg["success_mean"],
        "success_std": agg["success_std"],
        "crash_mean": agg["crash_mean"],
        "crash_std": agg["crash_std"],
        "timeout_mean": agg["timeout_mean"],
        "return_mean": agg["return_mean"],
        "action_deviation_mean": agg["action_deviation_mean"],
        "action_deviation_std": agg["action_deviation_std"],
        "nfe": 0 if copilot_name == NONE else int(copilot.nfe(alpha)),
        "extra_calls": 0 if copilot_name == NONE else int(copilot.extra_calls(alpha)),
        "latency_ms_mean": None,
        "latency_ms_std": None,
        "length_mean": agg["length_mean"],
        "success_per_seed": agg["success_per_seed"],
        "crash_per_seed": agg["crash_per_seed"],
    }
    return row


def _latency(copilot: Copilot, name: str, alpha: float, repeats: int, warmup: int) -> tuple[float | None, float | None]:
    if name == NONE or alpha == 0.0 or repeats <= 0:
        return None, None
    median, std = copilot.latency_ms(alpha, batch=1, repeats=repeats, warmup=warmup)
    return float(median), float(std)


# --- reports ----------------------------------------------------------------------------------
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


def load_results(out_dir: str) -> dict[str, Any]:
    with open(os.path.join(out_dir, "results.json")) as f:
        return json.load(f)


def strip_nondeterministic(report: Mapping[str, Any]) -> dict[str, Any]:
    """results.json without the latency fields: what must be identical for the same arguments."""
    fields = set(report.get("nondeterministic_fields", LATENCY_FIELDS))
    out = dict(report)
    for key in ("rows", "selection_rows"):
        out[key] = [{k: v for k, v in r.items() if k not in fields} for r in report.get(key, [])]
    return out


__all__ = [
    "LATENCY_FIELDS",
    "RESULT_FILES",
    "aggregate",
    "atomic_write_json",
    "copilot_seed",
    "derived_seed",
    "evaluate",
    "library_versions",
    "load_results",
    "pilot_seed",
    "results_markdown",
    "select_best_alpha",
    "strip_nondeterministic",
]
