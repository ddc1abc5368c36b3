"""Where an evaluation episode's time goes on the ManiSkill tasks; prints JSON.

    CSA_NUM_THREADS=1 .venv/bin/python bench/maniskill_episode_cost.py --task peg --episodes 20
    CSA_NUM_THREADS=1 .venv/bin/python bench/maniskill_episode_cost.py --task charger --episodes 20

Runs `csa_lightning.evaluation.rollout.rollout` (no copilot: the pilot alone, as the ``none``
copilot of an evaluation) with the scripted expert under a surrogate pilot (default ``noisy`` at
its DEFAULT_EPS) over `--episodes` seeded episodes in batches of `--num-envs`, on physx_cpu. Timers
wrap (inclusive times, split into exclusive parts in ``split_s_per_episode``):

* ``reset``: `ManiSkillBatchedEnv.reset`, of which ``scene_rebuild`` is ManiSkill's
  ``_reconfigure`` (new PhysX scene, robot URDF, table, objects), ``dead_scene_gc`` the env's
  periodic collection of replaced scenes, and ``reset_other`` the rest (episode initialisation,
  observation, privileged state);
* ``step``: `ManiSkillBatchedEnv.step`, of which ``physics`` is PhysX (``ManiSkillScene.step``, 5 sub-steps
  per control step), ``controller`` the rest of ManiSkill's ``_step_action`` (PD targets), and
  ``step_other`` ManiSkill's info / obs / reward plus our privileged state and outcome bookkeeping;
* ``pilot``: `Pilot.act` (the scripted expert + the corruption);
* ``other``: the rollout loop itself.

``--gc-every-rebuilds`` is the env's ``gc_every_rebuilds``: 0 keeps ManiSkill's full
``gc.collect()`` inside every scene rebuild (the behaviour before the cheaper rebuild), N > 0 skips
it and collects the dead scenes once every N rebuilds (the default, 64). Compare both on the same
machine state:

    for g in 0 64; do
        CSA_NUM_THREADS=1 .venv/bin/python bench/maniskill_episode_cost.py --task charger --gc-every-rebuilds $g
    done

``--no-speedups`` runs ManiSkill as shipped, without the env's bit-identical speed-ups
(`csa_lightning.envs.maniskill_speed`: rotation algebra, the arm controller, grasp test, pose reads, inference mode). The timers
add a little overhead of their own, the same with or without.
"""

from __future__ import annotations

import argparse
import contextlib
import functools
import gc
import json
import os
import platform
import sys
import time
from collections import defaultdict
from pathlib import Path

import numpy as np
import torch

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))  # run from a checkout without install

from csa_lightning.envs import maniskill_speed  # noqa: E402
from csa_lightning.envs.maniskill import ManiSkillBatchedEnv  # noqa: E402
from csa_lightning.evaluation.rollout import rollout  # noqa: E402
from csa_lightning.experts.maniskill_scripted import make_maniskill_scripted_expert  # noqa: E402
from csa_lightning.pilots import DEFAULT_EPS, make_pilot  # noqa: E402

PER_STEP = ("physics", "controller", "step_other", "pilot")
TIMES: dict[str, float] = defaultdict(float)
CALLS: dict[str, int] = defaultdict(int)


def _wrap(owner, name: str, key: str) -> None:
    """Accumulate the inclusive wall time of `owner.name` (a class or an object) under `key`."""
    original = getattr(owner, name)

    @functools.wraps(original)
    def timed(*args, **kwargs):
        t0 = time.perf_counter()
        try:
            return original(*args, **kwargs)
        finally:
            TIMES[key] += time.perf_counter() - t0
            CALLS[key] += 1

    setattr(owner, name, timed)


def instrument() -> None:
    from mani_skill.envs.sapien_env import BaseEnv
    from mani_skill.envs.scene import ManiSkillScene

    from csa_lightning.pilots import Pilot

    _wrap(ManiSkillBatchedEnv, "reset", "reset")
    _wrap(ManiSkillBatchedEnv, "step", "step")
    _wrap(BaseEnv, "_reconfigure", "scene_rebuild")
    _wrap(ManiSkillBatchedEnv, "_collect_dead_scenes", "dead_scene_gc")
    _wrap(BaseEnv, "_step_action", "step_action")
    _wrap(ManiSkillScene, "step", "physics")
    _wrap(Pilot, "act", "pilot")


def run(
    task: str, episodes: int, num_envs: int, pilot_name: str, eps: float | None, seed0: int, gc_every_rebuilds: int,
    speedups: bool = True,
) -> dict:
    with contextlib.nullcontext() if speedups else maniskill_speed.disabled():
        report = _run(task, episodes, num_envs, pilot_name, eps, seed0, gc_every_rebuilds)
    return {"speedups": speedups, **report}


def _run(
    task: str, episodes: int, num_envs: int, pilot_name: str, eps: float | None, seed0: int, gc_every_rebuilds: int
) -> dict:
    torch.set_num_threads(1)
    instrument()
    eps = DEFAULT_EPS[task][pilot_name] if eps is None else float(eps)
    t0 = time.perf_counter()
    env = ManiSkillBatchedEnv(task, num_envs, gc_every_rebuilds=gc_every_rebuilds)
    build_s = time.perf_counter() - t0
    pilot = make_pilot(pilot_name, make_maniskill_scripted_expert(task), eps, env.spec.action_low, env.spec.action_high)
    TIMES.clear()
    CALLS.clear()
    outcomes = {"success": [], "crash": [], "timeout": []}
    lengths: list[int] = []
    t_start = time.perf_counter()
    for start in range(0, episodes, num_envs):
        seeds = list(range(seed0 + start, seed0 + start + num_envs))
        res = rollout(env, pilot, None, 0.0, seeds, pilot_seed=seed0 + start)
        for k in outcomes:
            outcomes[k].extend(res.__dict__[k].tolist())
        lengths.extend(res.episode_length.tolist())
    wall = time.perf_counter() - t_start
    t0 = time.perf_counter()
    gc.collect()  # what one periodic collection of the dead scenes costs in this process
    full_gc_s = time.perf_counter() - t0
    env.close()
    n = len(lengths)
    t = dict(TIMES)
    split = {
        "scene_rebuild": t.get("scene_rebuild", 0.0),
        "dead_scene_gc": t.get("dead_scene_gc", 0.0),
        "reset_other": t["reset"] - t.get("scene_rebuild", 0.0) - t.get("dead_scene_gc", 0.0),
        "physics": t["physics"],
        "controller": t["step_action"] - t["physics"],
        "step_other": t["step"] - t["step_action"],
        "pilot": t["pilot"],
    }
    split["other"] = wall - sum(split.values())
    return {
        "task": task,
        "gc_every_rebuilds": gc_every_rebuilds,
        "episodes": n,
        "num_envs": num_envs,
        "pilot": pilot_name,
        "eps": eps,
        "seeds": [seed0, seed0 + n - 1],
        "success_rate": float(np.mean(outcomes["success"])),
        "crash_rate": float(np.mean(outcomes["crash"])),
        "timeout_rate": float(np.mean(outcomes["timeout"])),
        "mean_episode_length": float(np.mean(lengths)),
        "env_steps": int(np.sum(lengths)),
        "s_per_episode": wall / n,
        "split_s_per_episode": {k: v / n for k, v in split.items()},
        "split_fraction": {k: v / wall for k, v in split.items()},
        "ms_per_env_step": {k: 1e3 * split[k] / max(1, sum(lengths)) for k in PER_STEP},
        "scene_rebuilds": CALLS.get("scene_rebuild", 0),
        "full_gc_s": full_gc_s,
        # with N > 0 the periodic collection costs full_gc_s per N rebuilds (~1 rebuild per episode)
        "amortised_dead_scene_gc_s_per_episode": full_gc_s / gc_every_rebuilds if gc_every_rebuilds else 0.0,
        "env_build_s": build_s,
        "wall_s": wall,
        "machine": f"{platform.node()} ({os.cpu_count()} cores, shared with other jobs; load {os.getloadavg()[0]:.1f})",
    }


def main() -> None:
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--task", choices=["peg", "charger"], required=True)
    p.add_argument("--episodes", type=int, default=20)
    p.add_argument("--num-envs", type=int, default=10)
    p.add_argument("--pilot", default="noisy", choices=["expert", "noisy", "laggy", "noised", "slow"])
    p.add_argument("--eps", type=float, default=None, help="pilot flaw (default: DEFAULT_EPS[task][pilot])")
    p.add_argument("--seed0", type=int, default=0)
    p.add_argument("--gc-every-rebuilds", type=int, default=64, help="0: ManiSkill's full gc in every rebuild")
    p.add_argument("--no-speedups", action="store_true", help="ManiSkill as shipped (see the docstring)")
    a = p.parse_args()
    eps = 0.0 if a.pilot == "expert" and a.eps is None else a.eps
    report = run(a.task, a.episodes, a.num_envs, a.pilot, eps, a.seed0, a.gc_every_rebuilds, speedups=not a.no_speedups)
    print(json.dumps(report, indent=2))


if __name__ == "__main__":
    main()
