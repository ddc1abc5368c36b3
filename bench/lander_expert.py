"""Run the lander heuristic expert for N seeded episodes through LanderBatchedEnv; print JSON.

    .venv/bin/python bench/lander_expert.py --episodes 300 --batch 50

Episodes use seeds seed0 .. seed0+N-1, in batches of `--batch` episodes stepped together.
"""

from __future__ import annotations

import argparse
import json
import sys
import time
from pathlib import Path

import numpy as np
import torch

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))  # run from a checkout without install

from csa_lightning.envs import LanderBatchedEnv
from csa_lightning.experts import make_expert


def run(episodes: int, batch: int, seed0: int, max_episode_steps: int, **expert_kwargs) -> dict:
    torch.set_num_threads(1)
    expert = make_expert("heuristic", "lander", **expert_kwargs)
    outcome = {k: [] for k in ("success", "crash", "timeout", "landed_off_pad")}
    lengths: list[int] = []
    env_steps = 0
    env_time = 0.0
    t_start = time.perf_counter()
    for start in range(0, episodes, batch):
        seeds = list(range(seed0 + start, seed0 + min(start + batch, episodes)))
        env = LanderBatchedEnv(len(seeds), max_episode_steps=max_episode_steps)
        obs = env.reset(seeds)
        done = np.zeros(len(seeds), dtype=bool)
        info = None
        while not done.all():
            with torch.no_grad():
                act = expert.module(torch.from_numpy(obs["observation"]), torch.from_numpy(obs["goal"]))
            t0 = time.perf_counter()
            n_active = int((~done).sum())
            obs, _, done, info = env.step(act.numpy())
            env_time += time.perf_counter() - t0
            env_steps += n_active
        for k in outcome:
            outcome[k].extend(info[k].tolist())
        lengths.extend(info["elapsed_steps"].tolist())
        env.close()
    wall = time.perf_counter() - t_start
    return {
        "episodes": episodes,
        "batch": batch,
        "seeds": [seed0, seed0 + episodes - 1],
        "max_episode_steps": max_episode_steps,
        "expert": repr(expert.module),
        "success_rate": float(np.mean(outcome["success"])),
        "crash_rate": float(np.mean(outcome["crash"])),
        "timeout_rate": float(np.mean(outcome["timeout"])),
        "off_pad_rate": float(np.mean(outcome["landed_off_pad"])),
        "failed_seeds": [seed0 + i for i, s in enumerate(outcome["success"]) if not s],
        "mean_episode_length": float(np.mean(lengths)),
        "env_steps": env_steps,
        "env_steps_per_s": env_steps / env_time,
        "total_steps_per_s_incl_expert": env_steps / wall,
        "wall_s": wall,
    }


def main() -> None:
    p = argparse.ArgumentParser(description=__doc__)
    p.add_argument("--episodes", type=int, default=300)
    p.add_argument("--batch", type=int, default=50)
    p.add_argument("--seed0", type=int, default=0)
    p.add_argument("--max-episode-steps", type=int, default=1000)
    p.add_argument("--min-hover-alt", type=float, default=None)
    p.add_argument("--above-pad-tol", type=float, default=None)
    p.add_argument("--angle-limit", type=float, default=None)
    a = p.parse_args()
    kw = {
        k: v
        for k, v in dict(
            min_hover_alt=a.min_hover_alt, above_pad_tol=a.above_pad_tol, angle_limit=a.angle_limit
        ).items()
        if v is not None
    }
    print(json.dumps(run(a.episodes, a.batch, a.seed0, a.max_episode_steps, **kw), indent=2))


if __name__ == "__main__":
    main()
