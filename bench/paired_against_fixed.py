"""Pair `bench/rule_variants.py` rows with fixed CSA at its selected alpha, from an evaluation's kept units (issue 14).

The fixed copilot runs by the protocol itself (`python -m csa_lightning evaluate --config conf/<task>.yaml --copilots csa
--out_dir runs/<task>/eval_fixed`); its units (`<out_dir>/units/*.json`, `evaluation.unit_store`) hold each episode's
outcome, on the same episodes as the variants' rows (the protocol's own units). Per pilot: the alpha the protocol selects
from those units' selection seeds (`protocol.select_best_alpha`), then each variant's paired difference on the reported episodes, and the action
deviation of both (the issue's fidelity target: no worse than the fixed copilot's; the mean over seeds of each seed's
mean, as `bench/rule_variants.py` writes it). For example:

    python bench/paired_against_fixed.py runs/peg/eval_fixed peg_rows.jsonl 'rule;with:error_memory=0.5,fresh_floor=0.2'
"""
from __future__ import annotations

import argparse
import json
from pathlib import Path

import numpy as np

from csa_lightning.evaluation.protocol import select_best_alpha
from csa_lightning.evaluation.rollout import RolloutResult
from csa_lightning.evaluation.stats import paired_difference_ci
from csa_lightning.evaluation.unit_store import result_from_dict


def fixed_units(out_dir: Path, copilot: str = "csa") -> dict[tuple[str, float, str, int], RolloutResult]:
    """(pilot, alpha, split, seed) -> the result of `copilot`'s kept unit."""
    units = {}
    for path in sorted((out_dir / "units").glob("*.json")):
        stored = json.loads(path.read_text())
        key = stored["key"]
        if key["copilot"] == copilot:
            units[(key["pilot"], key["alpha"], key["split"], key["seed"])] = result_from_dict(stored["result"])
    return units


def main() -> None:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("out_dir", type=Path, help="the fixed copilot's evaluation --out_dir")
    p.add_argument("rows", help="comma-separated JSON-lines files written by bench/rule_variants.py --out")
    p.add_argument("variants", help="';'-separated variants to pair")
    p.add_argument("--copilot", default="csa", help="the fixed copilot (csa, csa-dagger)")
    a = p.parse_args()
    units = fixed_units(a.out_dir, a.copilot)
    rows = {}
    for name in a.rows.split(","):
        for line in open(name):
            r = json.loads(line)
            if r["split"] == "report" and r["dagger"] == (a.copilot == "csa-dagger"):
                rows[(r["variant"], r["pilot"])] = r
    selection: dict[tuple[str, float], list[RolloutResult]] = {}
    for (pilot, alpha, split, _), result in units.items():
        if split == "selection":
            selection.setdefault((pilot, alpha), []).append(result)
    rates = {cell: (np.mean([r.success.mean() for r in rs]) * 100, np.mean([r.crash.mean() for r in rs]) * 100)
             for cell, rs in selection.items()}  # mean over seeds of each seed's rate, as the protocol's rows
    chosen = select_best_alpha({"pilot": pilot, "copilot": a.copilot, "alpha": alpha, "success_mean": success, "crash_mean": crash}
                               for (pilot, alpha), (success, crash) in rates.items())
    for pilot in sorted(chosen):
        best = chosen[pilot][a.copilot]
        seeds = sorted(k[3] for k in units if k[0] == pilot and k[1] == best and k[2] == "report")
        reported = [units[(pilot, best, "report", s)] for s in seeds]
        fixed = [r.success.astype(float).tolist() for r in reported]
        out = {"pilot": pilot, "alpha": best, "fixed": float(np.mean(fixed)) * 100, "seeds": len(seeds),
               "fixed_deviation": float(np.mean([r.action_deviation.mean() for r in reported])),
               "selection": {str(alpha): float(rates[(p_, alpha)][0]) for p_, alpha in sorted(rates) if p_ == pilot}}
        for variant in a.variants.split(";"):
            row = rows.get((variant, pilot))
            if row is not None and len(row["per_episode"]) == len(fixed):
                out[variant] = {"success": row["success"], "deviation": row["deviation"],
                                "vs_fixed": paired_difference_ci(row["per_episode"], fixed)}
        print(json.dumps(out))


if __name__ == "__main__":
    main()
