"""Distillation error on and off the student's training grid, as JSON on stdout.

    .venv/bin/python bench/grid_error.py --student runs/lander/student/checkpoints/last.ckpt \
        --data data/lander [--teacher runs/lander/teacher/checkpoints/last.ckpt] [--samples 2048]

The consistency student is distilled on a `num_levels`-level Karras grid (conf/stages/student.yaml:
40) but evaluation alphas map to sigmas between levels (`edm.alpha_to_sigma`). For every sigma the
alphas `--alpha-min`..`--alpha-max` cover, on grid levels and half-way between adjacent levels in the
rho space (sigma^(1/rho), where the grid is uniform), and at the evaluation alphas themselves, this
measures on held-out dataset rows (validation episodes):

    x = a + sigma z  (a: the expert action, normalised; z ~ N(0, I), the same z at every sigma)
    student  = f(x, sigma, s[, d])                        one call
    teacher  = Heun from sigma down to sigma_min over a `--heun-steps`-level Karras grid
    error    = mean over rows of ||student - teacher||^2 / action_dim   (normalised action units)

for the state-only condition (CSA) and state + true intent d = direction(s, s_n) (CSA-dagger, as in
training). The consistency function maps to the trajectory's point at sigma_min, so the solve ends
there. `teacher_convergence` compares that solve with one of half as many steps (is the target converged?).

The teacher is the frozen copy inside the student checkpoint (exactly what was distilled) unless
`--teacher` names an EDMTeacher checkpoint. `summary` compares each half-way point with the geometric
mean of its two neighbouring levels: a ratio near 1 means being off the grid costs nothing.
"""

from __future__ import annotations

import argparse
import json
import math
import os
import platform
import sys
import time
from typing import Any

import numpy as np
import torch

sys.path.insert(0, os.path.dirname(os.path.dirname(os.path.abspath(__file__))))

from csa_lightning.datamodules.transitions import TransitionDataModule  # noqa: E402
from csa_lightning.diffusion import edm  # noqa: E402
from csa_lightning.modules.base import load_checkpoint, substate  # noqa: E402
from csa_lightning.modules.teacher import EDMTeacher, build_denoiser, denoiser_inputs  # noqa: E402
from csa_lightning.nets import Normalizer, Preconditioned  # noqa: E402

EVAL_ALPHAS = (0.1, 0.2, 0.3, 0.4, 0.5)


def load_models(student_path: str, teacher_path: str | None) -> tuple[Preconditioned, Preconditioned, Normalizer, dict[str, Any], int]:
    """(student, teacher, normaliser, denoiser config, training grid size) from the checkpoints alone."""
    checkpoint = load_checkpoint(student_path, "consistency_student")
    meta, state = checkpoint["csa"], checkpoint["state_dict"]
    config = meta["denoiser"]
    student = build_denoiser(config, boundary_condition=True)
    prefix = "target.module." if meta.get("deploy_weights", "target") == "target" else "student."
    student.load_state_dict(substate(state, prefix))
    normalizer = Normalizer(meta["state_dim"], meta["action_dim"])
    normalizer.load_state_dict(substate(state, "normalizer."))
    if teacher_path:
        teacher, _, _ = EDMTeacher.denoiser_from_checkpoint(teacher_path)
    else:
        teacher = build_denoiser(config, boundary_condition=False)
        teacher.load_state_dict(substate(state, "teacher."))
    num_levels = int(checkpoint.get("hyper_parameters", {}).get("num_levels", 40))
    return student.eval(), teacher.eval(), normalizer, config, num_levels


def grid_index(sigma: float, config: dict[str, Any], num_levels: int) -> float:
    """Fractional index of sigma on the training grid (0 = sigma_max, num_levels - 1 = sigma_min)."""
    lo, hi, rho = config["sigma_min"] ** (1 / config["rho"]), config["sigma_max"] ** (1 / config["rho"]), config["rho"]
    return (sigma ** (1 / rho) - hi) / (lo - hi) * (num_levels - 1)


def sigmas_to_measure(config: dict[str, Any], num_levels: int, alpha_min: float, alpha_max: float) -> list[dict[str, Any]]:
    """The grid levels bracketing [sigma(alpha_min), sigma(alpha_max)], the half-way points between them, the eval alphas."""
    smin, smax, rho = config["sigma_min"], config["sigma_max"], config["rho"]
    lo, hi = edm.alpha_to_sigma(alpha_min, smin, smax, rho), edm.alpha_to_sigma(alpha_max, smin, smax, rho)
    first, last = math.floor(grid_index(hi, config, num_levels) + 1e-9), math.ceil(grid_index(lo, config, num_levels) - 1e-9)
    grid = edm.karras_sigmas(num_levels, smin, smax, rho).tolist()
    points = []
    for i in range(max(first, 0), min(last, num_levels - 1) + 1):
        points.append({"kind": "level", "index": float(i), "sigma": grid[i]})
        if i < min(last, num_levels - 1):
            mid = ((grid[i] ** (1 / rho) + grid[i + 1] ** (1 / rho)) / 2) ** rho
            points.append({"kind": "half-way", "index": i + 0.5, "sigma": mid})
    for alpha in EVAL_ALPHAS:
        s = edm.alpha_to_sigma(alpha, smin, smax, rho)
        points.append({"kind": f"alpha {alpha:g}", "index": round(grid_index(s, config, num_levels), 3), "sigma": s})
    return sorted(points, key=lambda p: -p["sigma"])


@torch.no_grad()
def teacher_solve(teacher: Preconditioned, x: torch.Tensor, sigma: float, steps: int, config: dict[str, Any], state, intent) -> torch.Tensor:
    """Heun over a `steps`-level Karras grid from sigma down to sigma_min (the consistency function's end)."""
    sigmas = edm.karras_sigmas(steps, config["sigma_min"], sigma, config["rho"], dtype=torch.float32)
    return edm.heun_sample(lambda y, s: teacher(y, s, state, intent), x, sigmas)


def sig(x: float, digits: int = 4) -> float:
    """x to `digits` significant figures (errors span five decades over the alpha range)."""
    return float(f"{x:.{digits}g}")


def mean_sem(per_row: torch.Tensor) -> tuple[float, float]:
    return sig(float(per_row.mean())), sig(float(per_row.std() / math.sqrt(per_row.numel())), 2)


def _maybe(x: float | None) -> float | None:
    return None if x is None else sig(x)


def geometric_mean(values: list[float]) -> float:
    return float(np.exp(np.mean(np.log(np.maximum(values, 1e-30)))))


def main() -> None:
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--student", required=True, help="ConsistencyStudent checkpoint")
    p.add_argument("--teacher", help="EDMTeacher checkpoint (default: the frozen teacher inside the student checkpoint)")
    p.add_argument("--data", required=True, help="the dataset folder the student was trained on")
    p.add_argument("--samples", type=int, default=2048, help="held-out rows (validation episodes)")
    p.add_argument("--heun-steps", type=int, default=40, help="Karras levels of the teacher's solve from sigma")
    p.add_argument("--alpha-min", type=float, default=0.05)
    p.add_argument("--alpha-max", type=float, default=0.6)
    p.add_argument("--seed", type=int, default=0)
    p.add_argument("--threads", type=int, default=int(os.environ.get("CSA_NUM_THREADS", "1")))
    args = p.parse_args()
    torch.set_num_threads(args.threads)
    started = time.perf_counter()

    student, teacher, normalizer, config, num_levels = load_models(args.student, args.teacher)
    data = TransitionDataModule(args.data, env=None)
    train_rows, val_rows = data.split
    rows = val_rows if len(val_rows) else train_rows
    generator = torch.Generator().manual_seed(args.seed)
    rows = rows[torch.randperm(len(rows), generator=generator)[: args.samples]]
    batch = data.data[rows]
    batch = {"observation": batch["observation"].float(), "action": batch["action"].float(), "next_observation": batch["next", "observation"].float()}
    action, state, intent = denoiser_inputs(normalizer, batch)
    noise = torch.randn(action.shape, generator=generator)

    results = []
    for point in sigmas_to_measure(config, num_levels, args.alpha_min, args.alpha_max):
        sigma = point["sigma"]
        x = action + sigma * noise
        sigmas = torch.full((x.shape[0],), sigma)
        entry = {**point, "sigma": sig(sigma, 5), "alpha": round(1 - point["index"] / (num_levels - 1), 4)}
        for name, d in (("csa", None), ("csa_dagger", intent)):
            with torch.no_grad():
                target = teacher_solve(teacher, x, sigma, args.heun_steps, config, state, d)
                one_step = student(x, sigmas, state, d)
            m, se = mean_sem((one_step - target).pow(2).mean(-1))
            entry[f"{name}_mse"], entry[f"{name}_sem"] = m, se
            entry[f"{name}_relative"] = sig(m / max(float((target - x).pow(2).mean()), 1e-30), 3)  # error / the teacher's own move
            if name == "csa":
                coarse = teacher_solve(teacher, x, sigma, max(2, args.heun_steps // 2), config, state, d)
                entry["teacher_convergence_mse"] = sig(float((coarse - target).pow(2).mean()), 2)
        results.append(entry)

    summary: dict[str, Any] = {}
    levels = {r["index"]: r for r in results if r["kind"] == "level"}

    def neighbours(index: float, name: str) -> float | None:
        lo, hi = math.floor(index), math.ceil(index)
        if lo == hi or lo not in levels or hi not in levels:
            return None
        return geometric_mean([levels[lo][f"{name}_mse"], levels[hi][f"{name}_mse"]])

    for name in ("csa", "csa_dagger"):
        ratios = {r["index"]: r[f"{name}_mse"] / max(neighbours(r["index"], name) or 0.0, 1e-30)
                  for r in results if r["kind"] == "half-way" and neighbours(r["index"], name) is not None}
        upper = [v for k, v in ratios.items() if levels[math.floor(k)]["sigma"] >= 1.0]
        lower = [v for k, v in ratios.items() if levels[math.floor(k)]["sigma"] < 1.0]
        summary[name] = {
            "half_way_over_neighbour_levels": {  # mse half-way / geometric mean of the two levels' mse
                "all": {"geometric_mean": sig(geometric_mean(list(ratios.values())), 3), "min": sig(min(ratios.values()), 3),
                        "max": sig(max(ratios.values()), 3), "pairs": len(ratios)} if ratios else None,
                "sigma_at_least_1": sig(geometric_mean(upper), 3) if upper else None,
                "sigma_below_1": sig(geometric_mean(lower), 3) if lower else None,
            },
            "eval_alphas": {
                r["kind"].split()[1]: {"index": r["index"], "mse": r[f"{name}_mse"], "neighbour_levels_mse": _maybe(neighbours(r["index"], name)),
                                       "nearest_level_alpha": round(1 - round(r["index"]) / (num_levels - 1), 4),
                                       "nearest_level_mse": levels[round(r["index"])][f"{name}_mse"] if round(r["index"]) in levels else None}
                for r in results if r["kind"].startswith("alpha")
            },
        }
    out = {
        "student": os.path.abspath(args.student),
        "teacher": os.path.abspath(args.teacher) if args.teacher else "frozen teacher inside the student checkpoint",
        "data": os.path.abspath(args.data),
        "rows": int(len(rows)),
        "rows_from": "validation episodes" if len(val_rows) else "all rows",
        "num_levels": num_levels,
        "heun_steps": args.heun_steps,
        "alpha_range": [args.alpha_min, args.alpha_max],
        "sigma_range": [round(edm.alpha_to_sigma(a, config["sigma_min"], config["sigma_max"], config["rho"]), 5) for a in (args.alpha_min, args.alpha_max)],
        "units": "mse in normalised action units ([-1, 1] per dim), mean over rows and action dims",
        "results": results,
        "summary": summary,
        "seconds": round(time.perf_counter() - started, 1),
        "torch_threads": torch.get_num_threads(),
        "cpu": f"{platform.machine()}, {os.cpu_count()} cores",
    }
    print(json.dumps(out, indent=2))


if __name__ == "__main__":
    main()
