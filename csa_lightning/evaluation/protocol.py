"""The paper's evaluation protocol (sec. 4.3, Table 1): pilots x copilots x alpha, seeds x episodes.

For every pilot (surrogate kind -> flaw eps), every copilot and every alpha, each seed is run as
ONE batch of `episodes_per_seed` episodes (one copilot call per env step for the whole batch). The
bare surrogate ("none") runs once, at alpha 0. The best alpha per (pilot, copilot) is chosen on
`selection_seeds`, which are disjoint from the reported `seeds`, and Table 1 reports that alpha.

Every (pilot, copilot, alpha, split, seed) is an independent *work unit*: its episode seeds, the
pilot's generator and a stochastic copilot's generator are fixed by the unit alone (common random
numbers across copilots), so units can run in any order, in any process, and give the same
results: `workers=N` runs them in N processes, and any `concurrent.futures.Executor` can be passed
instead (e.g. `dask.distributed.Client(...).get_executor()` for a cluster). Same plan -> identical
results.json apart from the fields listed in its ``nondeterministic_fields`` (latency) and its
``cost`` (the CPU and wall seconds of the units).
"""

from __future__ import annotations

import json
import os
from concurrent.futures import Executor, Future
from dataclasses import dataclass
from typing import Any, Iterable, Mapping, Sequence

from csa_lightning.atomic import atomic_write_json, atomic_write_text, ensure_writable
from csa_lightning.copilots.base import Copilot, NoCopilot
from csa_lightning.evaluation.copilots import build_copilots, check_dims
from csa_lightning.evaluation.plan import NONE, EvaluationPlan
from csa_lightning.evaluation.report import plot_alpha_sweep, plot_fidelity, results_markdown
from csa_lightning.evaluation.rollout import RolloutResult, rollout
from csa_lightning.evaluation.unit_store import UnitStore
from csa_lightning.evaluation.stats import aggregate, bootstrap_ci, paired_difference_ci
from csa_lightning.pilots import make_pilot
from csa_lightning.seeds import block_seeds, derived_seed, describe
from csa_lightning.versions import device_info, library_versions

LATENCY_FIELDS = ("latency_ms_mean", "latency_ms_std")
COST_FIELD = "cost"  # CPU / wall seconds of the work units: a timing, so not part of the reproducible results
RESULT_FILES = ("results.json", "results.md", "alpha_sweep.png", "fidelity.png")


@dataclass(frozen=True)
class Unit:
    """One batch of episodes: a pilot with a copilot at one alpha on one seed of one split."""

    pilot: str
    copilot: str
    alpha: float
    split: str  # "selection" or "report"
    seed: int


# --- seeds of a unit --------------------------------------------------------------------------
def unit_episode_seeds(plan: EvaluationPlan, unit: Unit) -> list[int]:
    """Block `unit.seed` of the split's stream ("selection" or "report") of the pipeline seed."""
    return block_seeds(unit.split, plan.pipeline_seed, unit.seed, plan.episodes_per_seed)


def pilot_seed(plan: EvaluationPlan, unit: Unit) -> int:
    """The pilot's generator seed: the same for every copilot and alpha (common random numbers)."""
    return derived_seed("pilot", unit.split, plan.pipeline_seed, unit.seed, unit.pilot)


def copilot_seed(plan: EvaluationPlan, unit: Unit) -> int:
    return derived_seed("copilot", unit.split, plan.pipeline_seed, unit.seed, unit.copilot, float(unit.alpha))


# --- running units ----------------------------------------------------------------------------
class UnitRunner:
    """Runs units of one plan in this process, building the env, expert and copilots once."""

    def __init__(self, plan: EvaluationPlan, copilots: Mapping[str, Copilot] | None = None) -> None:
        self.plan = plan
        spec = plan.task.spec
        self.copilots = dict(copilots) if copilots is not None else build_copilots(
            plan.copilots, plan.checkpoints, spec, plan.device, plan.teacher_steps, plan.pipeline_seed, plan.adaptive_rule)
        self.copilots.setdefault(NONE, NoCopilot(spec.state_dim, spec.action_dim))
        self.expert = plan.task.make_expert()
        self.env = plan.task.make_env(plan.episodes_per_seed)
        self.pilots = {name: make_pilot(name, self.expert, eps, spec.action_low, spec.action_high, **plan.pilot_kwargs.get(name, {}))
                       for name, eps in plan.pilots.items()}

    def run(self, unit: Unit) -> RolloutResult:
        copilot = self.copilots[unit.copilot]
        if hasattr(copilot, "reseed"):
            copilot.reseed(copilot_seed(self.plan, unit))
        return rollout(self.env, self.pilots[unit.pilot], copilot, unit.alpha, unit_episode_seeds(self.plan, unit), pilot_seed(self.plan, unit))

    def close(self) -> None:
        self.env.close()


_RUNNERS: dict[str, UnitRunner] = {}  # one runner per plan in each worker process


def run_unit(plan: EvaluationPlan, unit: Unit) -> RolloutResult:
    """Worker entry point (picklable): the runner of this plan is built on first use."""
    key = json.dumps(plan.to_dict(), sort_keys=True)
    if key not in _RUNNERS:
        import torch

        torch.set_num_threads(1)
        _RUNNERS[key] = UnitRunner(plan)
    return _RUNNERS[key].run(unit)


# How often (s) a worker checks that the evaluation that started it is still running: once it is gone (killed, e.g.
# SIGKILL or a session's end), its workers stop within this time instead of running out their queued units as orphans.
PARENT_POLL_S = 1.0


def _exit_with_parent(parent: int, poll_s: float = PARENT_POLL_S) -> None:
    """Worker initializer: a daemon thread ends this worker when its parent is gone (the worker is re-parented, so
    `getppid` changes). A killed parent runs no cleanup, and a spawn worker would otherwise finish every unit already
    queued to it, holding the cores that a rerun (which resumes from the kept units) needs."""
    import threading
    import time

    def watch() -> None:
        while os.getppid() == parent:
            time.sleep(poll_s)
        os._exit(1)  # nothing of this worker's is lost: a unit is kept only once the parent has its result

    threading.Thread(target=watch, name="csa-parent-watch", daemon=True).start()


def _process_pool(workers: int) -> Executor:
    import multiprocessing
    from concurrent.futures import ProcessPoolExecutor

    return ProcessPoolExecutor(max_workers=workers, mp_context=multiprocessing.get_context("spawn"),
                               initializer=_exit_with_parent, initargs=(os.getpid(),))


def run_units(plan: EvaluationPlan, units: Sequence[Unit], runner: UnitRunner | None, executor: Executor | None, bar: Any,
              store: UnitStore | None = None) -> list[RolloutResult]:
    """Results in the order of `units`, whichever process ran them; units kept in `store` are not rerun,
    and each unit that finishes is kept there at once (a kill loses only the units in flight)."""
    results: list[RolloutResult | None] = [store.get(u) if store is not None else None for u in units]
    bar.update(sum(r is not None for r in results))
    todo = [i for i, r in enumerate(results) if r is None]

    def keep(unit: Unit, result: RolloutResult) -> RolloutResult:
        if store is not None:
            store.put(unit, result)
        bar.update(1)
        return result

    if executor is None:
        for i in todo:
            unit = units[i]
            bar.set_postfix_str(f"{unit.pilot} | {unit.copilot} | alpha={unit.alpha:g} | {unit.split}")
            results[i] = keep(unit, runner.run(unit))
        return results  # type: ignore[return-value]
    def on_done(unit: Unit) -> Any:
        return lambda f: keep(unit, f.result()) if f.exception() is None else None

    futures: dict[int, Future] = {i: executor.submit(run_unit, plan, units[i]) for i in todo}
    for i, f in futures.items():
        f.add_done_callback(on_done(units[i]))
    for i, f in futures.items():
        results[i] = f.result()
    return results  # type: ignore[return-value]


# --- selection --------------------------------------------------------------------------------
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


def _units(plan: EvaluationPlan, split: str, seeds: Sequence[int], cells: Sequence[tuple[str, str, float]]) -> list[Unit]:
    """Units of (pilot, copilot, alpha) cells on each seed of a split."""
    return [Unit(pilot, copilot, alpha, split, seed) for pilot, copilot, alpha in cells for seed in seeds]


def sweep_cells(plan: EvaluationPlan, names: Sequence[str]) -> list[tuple[str, str, float]]:
    """Every (pilot, copilot, alpha) of each copilot's grid (`plan.alphas_for`); the bare surrogate once, at alpha 0."""
    return [(p, c, a) for p in plan.pilots for c in names for a in plan.alphas_for(c)]


def swept(plan: EvaluationPlan, names: Sequence[str]) -> list[str]:
    """The copilots with an alpha to choose (more than one on their grid)."""
    return [c for c in names if len(plan.alphas_for(c)) > 1]


def single_alpha(plan: EvaluationPlan, names: Sequence[str]) -> list[str]:
    """The copilots (not the bare surrogate) whose grid holds one alpha: nothing to select."""
    return [c for c in names if c != NONE and len(plan.alphas_for(c)) == 1]


def table_cells(plan: EvaluationPlan, names: Sequence[str], best: Mapping[str, Mapping[str, float]]) -> list[tuple[str, str, float]]:
    """The bare surrogate and each copilot at its selected alpha only (Table 1)."""
    return [(p, c, 0.0 if c == NONE else best[p][c]) for p in plan.pilots for c in names]


def with_fixed_alphas(plan: EvaluationPlan, names: Sequence[str], best: Mapping[str, Mapping[str, float]]) -> dict[str, dict[str, float]]:
    """`best` plus each copilot whose grid holds one alpha, at that alpha (nothing to select)."""
    return {p: {**best.get(p, {}), **{c: plan.alphas_for(c)[0] for c in single_alpha(plan, names)}} for p in plan.pilots}


def _rows(plan: EvaluationPlan, copilots: Mapping[str, Copilot], units: Sequence[Unit], results: Sequence[RolloutResult], seeds: Sequence[int]) -> list[dict]:
    """One row per (pilot, copilot, alpha), in the order the units were planned; copilot rows carry
    the paired difference to the bare surrogate on the same episodes."""
    grouped: dict[tuple, list[RolloutResult]] = {}
    for unit, result in zip(units, results):
        grouped.setdefault((unit.pilot, unit.copilot, unit.alpha), []).append(result)
    rows = [_row(plan, p, c, copilots[c], a, seeds, rs) for (p, c, a), rs in grouped.items()]
    surrogate = {r["pilot"]: r for r in rows if r["copilot"] == NONE}
    for r in rows:
        base = surrogate.get(r["pilot"])
        if r["copilot"] != NONE and base is not None:
            seed = _ci_seed(r["pilot"], r["copilot"], r["alpha"])
            r["success_vs_surrogate"] = paired_difference_ci(r["success_episodes"], base["success_episodes"], seed=seed)
            r["crash_vs_surrogate"] = paired_difference_ci(r["crash_episodes"], base["crash_episodes"], seed=seed)
    return rows


def _ci_seed(pilot: str, copilot: str, alpha: float) -> int:
    """The bootstrap's generator: fixed per cell, so results.json is reproducible."""
    return derived_seed("bootstrap", pilot, copilot, float(alpha))


# --- the protocol -----------------------------------------------------------------------------
def evaluate(plan: EvaluationPlan, copilots: Mapping[str, Copilot] | None = None, executor: Executor | None = None,
             progress: bool = True) -> list[dict]:
    """Run the protocol and write results.json, results.md, alpha_sweep.png, fidelity.png into out_dir.

    Table mode (the default): every alpha runs on the selection seeds, then only the selected alpha
    per (pilot, copilot) on the reported seeds; `plan.full_sweep` reports every alpha too.
    `copilots` (name -> Copilot) overrides building them from `plan.checkpoints` and runs in this
    process. `executor` (or `plan.workers > 1`) runs the units in other processes, where each
    copilot is rebuilt from the plan's checkpoints. Returns the reported rows.
    """
    from tqdm.auto import tqdm

    ensure_writable(plan.out_dir, "evaluation folder")  # fail before any work, not after it
    spec = plan.task.spec
    parallel = copilots is None and (executor is not None or plan.workers > 1)
    local = None if parallel else UnitRunner(plan, copilots)
    in_main = local.copilots if local is not None else build_copilots(
        plan.copilots, plan.checkpoints, spec, plan.device, plan.teacher_steps, plan.pipeline_seed, plan.adaptive_rule)
    in_main = {NONE: NoCopilot(spec.state_dim, spec.action_dim), **in_main}
    check_dims(in_main, spec)
    names = [NONE, *[c for c in (plan.copilots if copilots is None else in_main) if c != NONE]]
    stray = sorted(set(plan.copilot_alphas) - set(names))
    if stray:
        raise ValueError(f"copilot_alphas names copilot(s) {stray} that are not evaluated ({names}): add them to the copilots or drop their alphas")
    select = bool(plan.selection_seeds) and bool(swept(plan, names))
    selection_units = _units(plan, "selection", plan.selection_seeds, sweep_cells(plan, [NONE, *swept(plan, names)])) if select else []
    sweep_report = plan.full_sweep or not select
    report_cells = len(sweep_cells(plan, names)) if sweep_report else len(names) * len(plan.pilots)
    store = UnitStore(plan) if plan.resume and copilots is None else None
    own_pool = _process_pool(plan.workers) if parallel and executor is None else None
    pool = executor or own_pool
    try:
        with tqdm(total=len(selection_units) + report_cells * len(plan.seeds), disable=not progress, unit="batch",
                  desc=f"evaluate {plan.task.env}", dynamic_ncols=True) as bar:
            selection_results = run_units(plan, selection_units, local, pool, bar, store) if select else []
            selection_rows = _rows(plan, in_main, selection_units, selection_results, plan.selection_seeds) if select else []
            if select:
                best = with_fixed_alphas(plan, names, select_best_alpha(selection_rows))
                cells = sweep_cells(plan, names) if plan.full_sweep else table_cells(plan, names, best)
            else:
                cells = sweep_cells(plan, names)
            report_units = _units(plan, "report", plan.seeds, cells)
            report_results = run_units(plan, report_units, local, pool, bar, store)
            rows = _rows(plan, in_main, report_units, report_results, plan.seeds)
            all_results = [*selection_results, *report_results]
            if not select:
                best = select_best_alpha(rows)
    finally:
        if own_pool is not None:
            own_pool.shutdown()
        if local is not None:
            local.close()
    latency: dict[tuple[str, float], tuple[float | None, float | None]] = {}
    for row in rows:
        key = (row["copilot"], row["alpha"])
        if key not in latency:
            latency[key] = _latency(in_main[row["copilot"]], row["copilot"], row["alpha"], plan.latency_repeats, plan.latency_warmup)
        row["latency_ms_mean"], row["latency_ms_std"] = latency[key]
    report = _report(plan, in_main, names, rows, selection_rows, best, select)
    report[COST_FIELD] = _cost([*selection_units, *report_units], all_results)
    write_outputs(plan.out_dir, report)
    return rows


def _cost(units: Sequence[Unit], results: Sequence[RolloutResult]) -> dict[str, Any]:
    """What the units cost where they ran (kept units included), in all and per copilot: CPU seconds / N
    is about the wall time with N workers on N idle cores, whatever else shared the machine meanwhile.
    Per env step, because a unit costs what its episodes' lengths add up to (a copilot that lets
    episodes fail runs them to the time limit)."""
    def summed(rs: Sequence[RolloutResult]) -> dict[str, Any]:
        steps = int(sum(int(r.episode_length.sum()) for r in rs))
        cpu = sum(r.cpu_seconds for r in rs)
        return {"units": len(rs), "episodes": int(sum(len(r.seeds) for r in rs)), "env_steps": steps,
                "cpu_seconds": round(cpu, 1), "wall_seconds": round(sum(r.wall_seconds for r in rs), 1),
                "cpu_ms_per_env_step": round(1e3 * cpu / steps, 3) if steps else None}

    by_copilot: dict[str, list[RolloutResult]] = {}
    for unit, result in zip(units, results):
        by_copilot.setdefault(unit.copilot, []).append(result)
    return {**summed(results), "by_copilot": {name: summed(rs) for name, rs in by_copilot.items()},
            "note": "sums over the work units, each in its own process; cpu_seconds / N ~ wall time with N workers on N idle cores"}


def _alpha_selection(plan: EvaluationPlan, names: Sequence[str], select: bool) -> str:
    fixed = single_alpha(plan, names)
    note = f"; one alpha, nothing to select: {', '.join(fixed)}" if fixed else ""
    if select:
        return "selection_seeds (the 'selection' seed stream, disjoint from the reported 'report' stream)" + note
    if not swept(plan, names):
        return "one alpha per copilot: nothing to select"
    return "evaluation_seeds (no selection_seeds given: optimistic)" + note


def _report(plan: EvaluationPlan, copilots: Mapping[str, Copilot], names: Sequence[str], rows: list[dict], selection_rows: list[dict],
            best: Mapping[str, Mapping[str, float]], select: bool) -> dict[str, Any]:
    streams = {split: describe(split, plan.pipeline_seed, [s for b in blocks for s in block_seeds(split, plan.pipeline_seed, b, plan.episodes_per_seed)])
               for split, blocks in (("report", plan.seeds), ("selection", plan.selection_seeds if select else ()))}
    return {
        "env": plan.task.env,
        "expert": plan.task.expert,
        "env_kwargs": dict(plan.task.env_kwargs),
        "pipeline_seed": int(plan.pipeline_seed),
        "pilots": dict(plan.pilots),
        "pilot_kwargs": dict(plan.pilot_kwargs),
        "copilots": {name: _copilot_entry(copilots[name], plan.alphas_for(name)) for name in names},
        "alphas": list(plan.alphas),
        "copilot_alphas": {name: list(plan.alphas_for(name)) for name in names if name != NONE},
        "mode": "full_sweep" if plan.full_sweep or not select else "table",
        "episodes_per_seed": int(plan.episodes_per_seed),
        "evaluation_seeds": list(plan.seeds),
        "selection_seeds": list(plan.selection_seeds) if select else [],
        "episode_seeds": "seed j of a split is block j of its stream: csa_lightning.seeds.block_seeds(split, pipeline_seed, j, episodes_per_seed)",
        "seed_streams": streams,
        "alpha_selection": _alpha_selection(plan, names, select),
        "best_alpha": best,
        "std": "population std (ddof 0) over seeds of the per-seed rate",
        "ci": "95% percentile bootstrap of the mean rate, episodes resampled within seeds (csa_lightning.evaluation.stats)",
        "nondeterministic_fields": list(LATENCY_FIELDS),
        "rows": rows,
        "selection_rows": selection_rows,
        "library_versions": library_versions(),
        "device": device_info(plan.device),
    }


def _copilot_entry(copilot: Copilot, alphas: Sequence[float]) -> dict[str, Any]:
    """What results.json says of a copilot: its class, its calls beyond the student's, an adaptive one's rule."""
    entry: dict[str, Any] = {"class": type(copilot).__name__, "extra_calls_per_act": copilot.extra_calls(max(alphas))}
    rule = getattr(copilot, "rule", None)
    if rule is not None:
        entry["rule"] = rule.to_dict()
        entry["effective_gain"], entry["probe_error"] = copilot.effective_gain, copilot.probe_error
    return entry


def write_outputs(out_dir: str, report: Mapping[str, Any]) -> None:
    atomic_write_json(os.path.join(out_dir, "results.json"), report)
    atomic_write_text(os.path.join(out_dir, "results.md"), results_markdown(report))
    plot_alpha_sweep(report, os.path.join(out_dir, "alpha_sweep.png"))
    plot_fidelity(report, os.path.join(out_dir, "fidelity.png"))


def _row(plan: EvaluationPlan, pilot_name: str, copilot_name: str, copilot: Copilot, alpha: float, seeds: Sequence[int], results: Sequence[RolloutResult]) -> dict:
    agg = aggregate([r.summary() for r in results])
    success = [r.success.astype(int).tolist() for r in results]
    crash = [r.crash.astype(int).tolist() for r in results]
    ci_seed = _ci_seed(pilot_name, copilot_name, alpha)
    return {
        "env": plan.task.env,
        "pilot": pilot_name,
        "eps": float(plan.pilots[pilot_name]),
        "copilot": copilot_name,
        "alpha": float(alpha),
        "sigma": _sigma(copilot, alpha),
        "seeds": list(seeds),
        "episodes_per_seed": int(plan.episodes_per_seed),
        "success_mean": agg["success_mean"],
        "success_std": agg["success_std"],
        "success_ci": list(bootstrap_ci(success, seed=ci_seed)),
        "crash_mean": agg["crash_mean"],
        "crash_std": agg["crash_std"],
        "crash_ci": list(bootstrap_ci(crash, seed=ci_seed)),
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
        "success_episodes": success,
        "crash_episodes": crash,
    }


def _sigma(copilot: Copilot, alpha: float) -> float | None:
    """The noise level the copilot denoises from at this alpha (None for copilots without one)."""
    fn = getattr(copilot, "sigma", None)
    return float(fn(alpha)) if callable(fn) and alpha > 0 else None


def _latency(copilot: Copilot, name: str, alpha: float, repeats: int, warmup: int) -> tuple[float | None, float | None]:
    if name == NONE or alpha == 0.0 or repeats <= 0:
        return None, None
    median, std = copilot.latency_ms(alpha, batch=1, repeats=repeats, warmup=warmup)
    return float(median), float(std)


def load_results(out_dir: str) -> dict[str, Any]:
    with open(os.path.join(out_dir, "results.json")) as f:
        return json.load(f)


def strip_nondeterministic(report: Mapping[str, Any]) -> dict[str, Any]:
    """results.json without the latency fields: what must be identical for the same arguments."""
    fields = set(report.get("nondeterministic_fields", LATENCY_FIELDS))
    out = {k: v for k, v in report.items() if k != COST_FIELD}
    for key in ("rows", "selection_rows"):
        out[key] = [{k: v for k, v in r.items() if k not in fields} for r in report.get(key, [])]
    return out


__all__ = ["LATENCY_FIELDS", "RESULT_FILES", "Unit", "evaluate", "load_results", "run_unit", "select_best_alpha", "strip_nondeterministic"]
