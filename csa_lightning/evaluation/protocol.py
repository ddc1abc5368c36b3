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
results.json apart from the fields listed in its ``nondeterministic_fields`` (latency).
"""

from __future__ import annotations

import json
import os
from concurrent.futures import Executor, Future
from dataclasses import dataclass
from typing import Any, Iterable, Mapping, Sequence

from csa_lightning.atomic import atomic_write_json, atomic_write_text
from csa_lightning.copilots.base import Copilot, NoCopilot
from csa_lightning.evaluation.copilots import build_copilots, check_dims
from csa_lightning.evaluation.plan import NONE, EvaluationPlan
from csa_lightning.evaluation.report import plot_alpha_sweep, plot_fidelity, results_markdown
from csa_lightning.evaluation.rollout import RolloutResult, evaluation_seeds, rollout
from csa_lightning.evaluation.stats import aggregate
from csa_lightning.pilots import make_pilot
from csa_lightning.seeds import derived_seed
from csa_lightning.versions import device_info, library_versions

LATENCY_FIELDS = ("latency_ms_mean", "latency_ms_std")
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
    return evaluation_seeds(unit.seed, plan.episodes_per_seed)


def pilot_seed(plan: EvaluationPlan, unit: Unit) -> int:
    """The pilot's generator seed: the same for every copilot and alpha (common random numbers)."""
    return derived_seed(unit.seed, unit.pilot, "pilot")


def copilot_seed(plan: EvaluationPlan, unit: Unit) -> int:
    return derived_seed(unit.seed, unit.copilot, float(unit.alpha), "copilot")


# --- running units ----------------------------------------------------------------------------
class UnitRunner:
    """Runs units of one plan in this process, building the env, expert and copilots once."""

    def __init__(self, plan: EvaluationPlan, copilots: Mapping[str, Copilot] | None = None) -> None:
        self.plan = plan
        spec = plan.task.spec
        self.copilots = dict(copilots) if copilots is not None else build_copilots(
            plan.copilots, plan.checkpoints, spec, plan.device, plan.teacher_steps, plan.pipeline_seed)
        self.copilots.setdefault(NONE, NoCopilot(spec.state_dim, spec.action_dim))
        self.expert = plan.task.make_expert()
        self.env = plan.task.make_env(plan.episodes_per_seed)
        self.pilots = {name: make_pilot(name, self.expert, eps, spec.action_low, spec.action_high) for name, eps in plan.pilots.items()}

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


def _process_pool(workers: int) -> Executor:
    import multiprocessing
    from concurrent.futures import ProcessPoolExecutor

    return ProcessPoolExecutor(max_workers=workers, mp_context=multiprocessing.get_context("spawn"))


def run_units(plan: EvaluationPlan, units: Sequence[Unit], runner: UnitRunner | None, executor: Executor | None, bar: Any) -> list[RolloutResult]:
    """Results in the order of `units`, whichever process ran them."""
    if executor is None:
        out = []
        for unit in units:
            bar.set_postfix_str(f"{unit.pilot} | {unit.copilot} | alpha={unit.alpha:g} | {unit.split}")
            out.append(runner.run(unit))
            bar.update(1)
        return out
    futures: list[Future] = [executor.submit(run_unit, plan, unit) for unit in units]
    for f in futures:
        f.add_done_callback(lambda _: bar.update(1))
    return [f.result() for f in futures]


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


def _plan_units(plan: EvaluationPlan, copilots: Sequence[str], split: str, seeds: Sequence[int]) -> list[Unit]:
    return [
        Unit(pilot, name, alpha, split, seed)
        for pilot in plan.pilots
        for name in copilots
        for alpha in ([0.0] if name == NONE else plan.alphas)
        for seed in seeds
    ]


def _rows(plan: EvaluationPlan, copilots: Mapping[str, Copilot], units: Sequence[Unit], results: Sequence[RolloutResult], seeds: Sequence[int]) -> list[dict]:
    """One row per (pilot, copilot, alpha), in the order the units were planned."""
    grouped: dict[tuple, list[RolloutResult]] = {}
    for unit, result in zip(units, results):
        grouped.setdefault((unit.pilot, unit.copilot, unit.alpha), []).append(result)
    return [_row(plan, p, c, copilots[c], a, seeds, rs) for (p, c, a), rs in grouped.items()]


# --- the protocol -----------------------------------------------------------------------------
def evaluate(plan: EvaluationPlan, copilots: Mapping[str, Copilot] | None = None, executor: Executor | None = None,
             progress: bool = True) -> list[dict]:
    """Run the protocol and write results.json, results.md, alpha_sweep.png, fidelity.png into out_dir.

    `copilots` (name -> Copilot) overrides building them from `plan.checkpoints`; it runs in this
    process only. `executor` (or `plan.workers > 1`) runs the units in other processes, where each
    copilot is rebuilt from the plan's checkpoints. Returns the reported rows.
    """
    from tqdm.auto import tqdm

    os.makedirs(plan.out_dir, exist_ok=True)  # fail before any work if the folder cannot be made
    spec = plan.task.spec
    parallel = executor is not None or plan.workers > 1
    if parallel and copilots is not None:
        raise ValueError("copilot objects run in this process only: for workers > 1 pass checkpoints in the plan instead")
    local = UnitRunner(plan, copilots) if not parallel else None
    in_main = local.copilots if local is not None else build_copilots(
        plan.copilots, plan.checkpoints, spec, plan.device, plan.teacher_steps, plan.pipeline_seed)
    in_main = {NONE: NoCopilot(spec.state_dim, spec.action_dim), **in_main}
    check_dims(in_main, spec)
    names = [c for c in plan.copilots if c != NONE] if copilots is None else [c for c in in_main if c != NONE]
    names = [NONE, *names]
    selection_units = _plan_units(plan, names, "selection", plan.selection_seeds) if plan.selection_seeds else []
    report_units = _plan_units(plan, names, "report", plan.seeds)
    own_pool = _process_pool(plan.workers) if executor is None and parallel else None
    try:
        with tqdm(total=len(selection_units) + len(report_units), disable=not progress, unit="batch",
                  desc=f"evaluate {plan.task.env}", dynamic_ncols=True) as bar:
            pool = executor or own_pool
            selection_rows = _rows(plan, in_main, selection_units, run_units(plan, selection_units, local, pool, bar), plan.selection_seeds) if selection_units else []
            rows = _rows(plan, in_main, report_units, run_units(plan, report_units, local, pool, bar), plan.seeds)
    finally:
        if own_pool is not None:
            own_pool.shutdown()
        if local is not None:
            local.close()
    latency = {}
    for row in rows:
        key = (row["copilot"], row["alpha"])
        if key not in latency:
            latency[key] = _latency(in_main[row["copilot"]], row["copilot"], row["alpha"], plan.latency_repeats, plan.latency_warmup)
        row["latency_ms_mean"], row["latency_ms_std"] = latency[key]
    report = _report(plan, in_main, names, rows, selection_rows)
    write_outputs(plan.out_dir, report)
    return rows


def _report(plan: EvaluationPlan, copilots: Mapping[str, Copilot], names: Sequence[str], rows: list[dict], selection_rows: list[dict]) -> dict[str, Any]:
    best = select_best_alpha(selection_rows if selection_rows else rows)
    return {
        "env": plan.task.env,
        "expert": plan.task.expert,
        "env_kwargs": dict(plan.task.env_kwargs),
        "pilots": dict(plan.pilots),
        "copilots": {name: {"class": type(copilots[name]).__name__, "extra_calls_per_act": copilots[name].extra_calls(max(plan.alphas, default=0.0))} for name in names},
        "alphas": list(plan.alphas),
        "episodes_per_seed": int(plan.episodes_per_seed),
        "evaluation_seeds": list(plan.seeds),
        "selection_seeds": list(plan.selection_seeds),
        "episode_seeds": "evaluation_seeds(seed, episodes_per_seed) = 1_000_000 + seed * 100_000 + i, i < episodes_per_seed",
        "alpha_selection": "selection_seeds (disjoint from evaluation_seeds)" if selection_rows else "evaluation_seeds (no selection_seeds given: optimistic)",
        "best_alpha": best,
        "std": "population std (ddof 0) over seeds of the per-seed rate",
        "nondeterministic_fields": list(LATENCY_FIELDS),
        "rows": rows,
        "selection_rows": selection_rows,
        "library_versions": library_versions(),
        "device": device_info(plan.device),
    }


def write_outputs(out_dir: str, report: Mapping[str, Any]) -> None:
    atomic_write_json(os.path.join(out_dir, "results.json"), report)
    atomic_write_text(os.path.join(out_dir, "results.md"), results_markdown(report))
    plot_alpha_sweep(report, os.path.join(out_dir, "alpha_sweep.png"))
    plot_fidelity(report, os.path.join(out_dir, "fidelity.png"))


def _row(plan: EvaluationPlan, pilot_name: str, copilot_name: str, copilot: Copilot, alpha: float, seeds: Sequence[int], results: Sequence[RolloutResult]) -> dict:
    agg = aggregate([r.summary() for r in results])
    return {
        "env": plan.task.env,
        "pilot": pilot_name,
        "eps": float(plan.pilots[pilot_name]),
        "copilot": copilot_name,
        "alpha": float(alpha),
        "seeds": list(seeds),
        "episodes_per_seed": int(plan.episodes_per_seed),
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
    out = dict(report)
    for key in ("rows", "selection_rows"):
        out[key] = [{k: v for k, v in r.items() if k not in fields} for r in report.get(key, [])]
    return out


__all__ = ["LATENCY_FIELDS", "RESULT_FILES", "Unit", "evaluate", "load_results", "run_unit", "select_best_alpha", "strip_nondeterministic"]
