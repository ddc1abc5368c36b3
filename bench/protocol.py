"""Wall time of the evaluation protocol of a pipeline config (JSON on stdout).

    python bench/protocol.py --config conf/peg.yaml --workers 2             # the paper's 10 x 30 + 2 x 30
    python bench/protocol.py --config conf/lander.yaml --workers 1 --seeds 2

Runs `evaluate` exactly as `python -m csa_lightning evaluate` does (table mode unless --full_sweep)
into --out_dir (default: <run_dir>/eval_bench), and reports the wall time with the plan's size and
the units' CPU time per copilot (results.json's `cost`).
The machine is shared by whatever else runs: say so when you quote a number.
"""

from __future__ import annotations

import argparse
import json
import os
import time

from csa_lightning.cli import configure_threads
from csa_lightning.pipeline import Pipeline
from csa_lightning.versions import device_info, library_versions


def main() -> None:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--config", required=True)
    p.add_argument("--workers", type=int, default=os.cpu_count() or 1)
    p.add_argument("--seeds", type=int, default=None)
    p.add_argument("--selection_seeds", type=int, default=None)
    p.add_argument("--episodes_per_seed", type=int, default=None)
    p.add_argument("--full_sweep", action="store_true", default=None)
    p.add_argument("--out_dir", default=None)
    p.add_argument("--pilots", default=None, help="comma-separated subset of the config's pilots")
    p.add_argument("--copilots", default=None, help="comma-separated copilots (default: the config's)")
    p.add_argument("--alphas", default=None, help="comma-separated alphas (default: the config's)")
    ns = p.parse_args()
    configure_threads()
    pipe = Pipeline(ns.config)
    overrides = {"workers": ns.workers, "seeds": ns.seeds, "selection_seeds": ns.selection_seeds, "episodes_per_seed": ns.episodes_per_seed,
                 "full_sweep": ns.full_sweep, "pilot_names": ns.pilots.split(",") if ns.pilots else None,
                 "copilots": ns.copilots.split(",") if ns.copilots else None,
                 "alphas": [float(a) for a in ns.alphas.split(",")] if ns.alphas else None, "out_dir": ns.out_dir or os.path.join(pipe.run_dir, "eval_bench"), "progress": False}
    plan = pipe.evaluation_plan(overrides)
    t0 = time.perf_counter()
    from csa_lightning.evaluation.protocol import evaluate

    rows = evaluate(plan, progress=False)
    wall = time.perf_counter() - t0
    report = json.load(open(os.path.join(plan.out_dir, "results.json")))
    units = len(report["selection_rows"]) * len(plan.selection_seeds) + len(rows) * len(plan.seeds)
    print(json.dumps({
        "config": ns.config, "env": plan.task.env, "workers": plan.workers, "mode": report["mode"],
        "seeds": len(plan.seeds), "selection_seeds": len(report["selection_seeds"]), "episodes_per_seed": plan.episodes_per_seed,
        "pilots": list(plan.pilots), "copilots": list(plan.copilots), "alphas": list(plan.alphas),
        "work_units": units, "episodes": units * plan.episodes_per_seed, "wall_seconds": round(wall, 1),
        "cost": report["cost"],  # CPU seconds and env steps, in all and per copilot (where the time went)
        "out_dir": plan.out_dir, "device": device_info("cpu"), "library_versions": library_versions(),
    }, indent=2))


if __name__ == "__main__":
    main()
