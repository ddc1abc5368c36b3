"""What a copilot does to a surrogate pilot's actions on the ManiSkill tasks, step by step.

    CSA_NUM_THREADS=1 .venv/bin/python bench/assist_diagnosis.py --config conf/charger.yaml \
        --checkpoint runs/charger/student/checkpoints/best.ckpt --pilot slow --alphas 0,0.1 --episodes 30
    CSA_NUM_THREADS=1 .venv/bin/python bench/assist_diagnosis.py --config conf/peg.yaml --copilot ddpm \
        --checkpoint runs/peg/ddpm/checkpoints/last.ckpt --pilot noisy --alphas 0.1 --episodes 30

Rolls `--episodes` episodes of the config's `--pilot` (its calibrated eps) with the copilot at each
alpha (0: the bare surrogate), on the first episodes of the "report" stream's seed 0
(csa_lightning.seeds; the same episodes for every alpha), and prints JSON per alpha: success, whether
the object was ever grasped, its closest and final distance to the goal (mm); the share of steps on
which the copilot flipped the sign of the pilot's gripper command; and, over the steps at or after
`--late-step` (the fine approach), the mean |pilot action| and mean |copilot shift| per arm dimension
(the six pose dims of pd_ee_delta_pose).

Why: the slow pilot scales the expert's action by (1 - eps), so near the goal its corrections are
tiny and a shift of the same size moves the closed loop's resting point; a copilot that flips the
gripper drops the object.
"""

from __future__ import annotations

import argparse
import json
import os
import sys

import numpy as np
import torch

sys.path.insert(0, os.path.dirname(os.path.dirname(os.path.abspath(__file__))))

from csa_lightning.copilots.base import Copilot  # noqa: E402
from csa_lightning.evaluation.copilots import CHECKPOINTS_READ, build_copilots  # noqa: E402
from csa_lightning.envs.maniskill_privileged import PRIV_GOAL, PRIV_GRASPED, PRIV_OBJ  # noqa: E402
from csa_lightning.pilots import make_pilot  # noqa: E402
from csa_lightning.pipeline import Pipeline  # noqa: E402
from csa_lightning.seeds import block_seeds  # noqa: E402

ARM = slice(0, 6)  # pd_ee_delta_pose: 3 translation + 3 rotation dims, then the gripper
GRIPPER = 6


def episodes(task, pilot_name: str, copilot: Copilot, alpha: float, n: int, late_step: int) -> dict:
    spec = task.spec
    env = task.make_env(n)
    pilot = make_pilot(pilot_name, task.make_expert(), task.eps[pilot_name], spec.action_low, spec.action_high)
    obs = env.reset(block_seeds("report", 0, 0, n))
    pilot.reset(n, 0)
    copilot.reset(n)
    done = np.zeros(n, bool)
    grasped = np.zeros(n, bool)
    closest = np.full(n, np.inf)
    user_late, shift_late, flips, steps = [], [], 0, 0
    info: dict = {}
    for t in range(spec.max_episode_steps + 1):
        user = pilot.act(obs)
        action = user.copy()
        live = ~done
        if alpha > 0:
            action[live] = copilot.act(obs["observation"][live], user[live], alpha, rows=np.flatnonzero(live))
        flips += int((np.sign(action[live, GRIPPER]) != np.sign(user[live, GRIPPER])).sum())
        steps += int(live.sum())
        if t >= late_step and live.any():
            user_late.append(np.abs(user[live, ARM]))
            shift_late.append(np.abs(action[live, ARM] - user[live, ARM]))
        obs, _, new_done, info = env.step(action)
        priv = obs["privileged"]
        grasped |= live & (priv[:, PRIV_GRASPED].reshape(n) > 0.5)
        distance = np.linalg.norm(priv[:, PRIV_OBJ][:, :3] - priv[:, PRIV_GOAL][:, :3], axis=1) * 1000
        closest = np.where(live, np.minimum(closest, distance), closest)
        done = new_done.astype(bool)
        if done.all():
            break
    env.close()
    late = {"mean_abs_pilot_action": np.concatenate(user_late).astype(np.float64).mean(0).round(4).tolist() if user_late else None,
            "mean_abs_copilot_shift": np.concatenate(shift_late).astype(np.float64).mean(0).round(4).tolist() if shift_late else None}
    return {"success_pct": float(info["success"].mean() * 100), "grasped_pct": float(grasped.mean() * 100),
            "closest_goal_mm_median": float(np.median(closest)), "final_goal_mm_median": float(np.median(distance)),
            "gripper_flipped_pct_of_steps": round(100.0 * flips / max(steps, 1), 2), f"steps_from_{late_step}": late}


def main() -> None:
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--config", required=True, help="a ManiSkill pipeline config (conf/peg.yaml, conf/charger.yaml)")
    p.add_argument("--checkpoint", required=True, help="the student's (csa, csa-dagger) or the DDPM baseline's checkpoint")
    p.add_argument("--copilot", default="csa", choices=("csa", "csa-dagger", "ddpm"))
    p.add_argument("--pilot", default="slow", help="a surrogate pilot of the config (its eps)")
    p.add_argument("--alphas", default="0,0.1,0.2")
    p.add_argument("--episodes", type=int, default=30)
    p.add_argument("--late-step", type=int, default=150, help="the fine approach: steps at or after this one")
    a = p.parse_args()
    torch.set_num_threads(1)
    task = Pipeline(a.config).task
    if a.pilot not in task.eps:
        raise SystemExit(f"{a.config} has no eps for pilot {a.pilot!r}; its pilots: {sorted(task.eps)}")
    (stage,) = CHECKPOINTS_READ[a.copilot]  # each of the choices is built from one checkpoint
    copilot = build_copilots((a.copilot,), {stage: a.checkpoint}, task.spec)[a.copilot]
    out = {"env": task.env, "pilot": a.pilot, "eps": task.eps[a.pilot], "copilot": a.copilot, "checkpoint": a.checkpoint, "episodes": a.episodes,
           "by_alpha": {str(alpha): episodes(task, a.pilot, copilot, alpha, a.episodes, a.late_step) for alpha in map(float, a.alphas.split(","))}}
    print(json.dumps(out, indent=1))


if __name__ == "__main__":
    main()
