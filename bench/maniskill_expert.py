"""Run the scripted ManiSkill expert for N seeded episodes through ManiSkillBatchedEnv; print JSON.

    .venv/bin/python bench/maniskill_expert.py --task peg --episodes 100
    .venv/bin/python bench/maniskill_expert.py --task charger --episodes 100 --num-envs 4

Episodes use seeds seed0 .. seed0+N-1. `--num-envs` envs are stepped together; a finished env is
reset at once (partial reset) with the next seed, so the batch stays full. Reports success / crash /
timeout rates, mean episode length (all and successful), env steps/s (env.step time only, per env
step), total steps/s including the expert and resets, and the mean per-env reset time.
"""

from __future__ import annotations

import argparse
import json
import time

import numpy as np
import torch

from csa_lightning.envs.maniskill import ManiSkillBatchedEnv
from csa_lightning.experts.maniskill_scripted import make_maniskill_scripted_expert


def run(
    task: str,
    episodes: int = 100,
    num_envs: int = 1,
    sim_backend: str = "physx_cpu",
    seed0: int = 0,
    max_episode_steps: int | None = None,
    **expert_kwargs,
) -> dict:
    torch.set_num_threads(1)
    expert = make_maniskill_scripted_expert(task, **expert_kwargs).module
    num_envs = max(1, min(num_envs, episodes))
    t_build = time.perf_counter()
    env = ManiSkillBatchedEnv(task, num_envs, sim_backend=sim_backend, max_episode_steps=max_episode_steps)
    build_s = time.perf_counter() - t_build
    results: list[dict] = []
    next_seed = seed0
    env_steps = 0
    env_time = 0.0
    reset_time = 0.0
    n_resets = 0
    t_start = time.perf_counter()

    t0 = time.perf_counter()
    seeds = list(range(next_seed, next_seed + num_envs))
    next_seed += num_envs
    slot_seed = np.array(seeds)
    obs = env.reset(seeds)
    reset_time += time.perf_counter() - t0
    n_resets += num_envs
    active = np.ones(num_envs, dtype=bool)
    while active.any():
        with torch.no_grad():
            act = expert(
                torch.from_numpy(obs["observation"]),
                torch.from_numpy(obs["goal"]),
                torch.from_numpy(obs["privileged"]),
            )
        t0 = time.perf_counter()
        n_step = int((active & ~env.done).sum())
        obs, _, done, info = env.step(act.numpy())
        env_time += time.perf_counter() - t0
        env_steps += n_step
        finished = np.flatnonzero(done & active)
        if finished.size:
            for i in finished:
                results.append(
                    dict(
                        seed=int(slot_seed[i]),
                        success=bool(info["success"][i]),
                        crash=bool(info["crash"][i]),
                        timeout=bool(info["timeout"][i]),
                        length=int(info["elapsed_steps"][i]),
                    )
                )
            n_new = min(finished.size, seed0 + episodes - next_seed)
            if n_new > 0:
                idx = finished[:n_new]
                new_seeds = list(range(next_seed, next_seed + n_new))
                next_seed += n_new
                t0 = time.perf_counter()
                obs = env.reset(new_seeds, indices=idx.tolist())
                reset_time += time.perf_counter() - t0
                n_resets += n_new
                slot_seed[idx] = new_seeds
            active[finished[n_new:]] = False
    wall = time.perf_counter() - t_start
    env.close()
    results.sort(key=lambda r: r["seed"])
    succ = np.array([r["success"] for r in results])
    lengths = np.array([r["length"] for r in results])
    return {
        "task": task,
        "episodes": len(results),
        "num_envs": num_envs,
        "sim_backend": sim_backend,
        "seeds": [seed0, seed0 + episodes - 1],
        "max_episode_steps": env.max_episode_steps,
        "success_rate": float(succ.mean()),
        "crash_rate": float(np.mean([r["crash"] for r in results])),
        "timeout_rate": float(np.mean([r["timeout"] for r in results])),
        "failed_seeds": [r["seed"] for r in results if not r["success"]],
        "mean_episode_length": float(lengths.mean()),
        "mean_success_length": float(lengths[succ].mean()) if succ.any() else None,
        "env_steps": env_steps,
        "env_steps_per_s": env_steps / env_time,
        "total_steps_per_s_incl_expert_and_resets": env_steps / wall,
        "mean_reset_s_per_env": reset_time / n_resets,
        "env_build_s": build_s,
        "wall_s": wall,
    }


def main() -> None:
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--task", choices=["peg", "charger"], required=True)
    p.add_argument("--episodes", type=int, default=100)
    p.add_argument("--num-envs", type=int, default=1)
    p.add_argument("--sim-backend", default="physx_cpu")
    p.add_argument("--seed0", type=int, default=0)
    p.add_argument("--max-episode-steps", type=int, default=None)
    p.add_argument("--expert-kwargs", default="{}", help="JSON dict of expert constructor kwargs")
    a = p.parse_args()
    res = run(
        a.task,
        episodes=a.episodes,
        num_envs=a.num_envs,
        sim_backend=a.sim_backend,
        seed0=a.seed0,
        max_episode_steps=a.max_episode_steps,
        **json.loads(a.expert_kwargs),
    )
    print(json.dumps(res, indent=2))


if __name__ == "__main__":
    main()
