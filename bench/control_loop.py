"""A fixed-rate control loop around the exported copilot: deadline misses and jitter, JSON out.

    .venv/bin/python bench/control_loop.py                          # 50 Hz lander and 500 Hz robot, 60 s each
    .venv/bin/python bench/control_loop.py --rates 500 --seconds 60 --onnx copilot.onnx
    .venv/bin/python bench/control_loop.py --checkpoint runs/lander/student.ckpt --alpha 0.69

Each period T = 1 / rate, step k is released at t0 + k T and must finish by the next release (implicit
deadline = period). A step reads a fresh (state, user action) pair (drawn beforehand from the data's
range, the normaliser statistics in the model's metadata) and calls `OnnxCopilot.act`, the full contract:
input checks, the graph, the output check. The loop sleeps until `--spin-us` before the release and
spins the rest (time.sleep alone wakes up 50-100 us late on Linux). Reported: misses (a step finishing
after its deadline), release jitter (start - release: p50 / p99 / max), the act() time and the worst
overrun. Python's garbage collector is frozen during the loop (`--keep-gc` to measure with it):
a collection of the young generation can take longer than a period.

A real-time controller runs at a real-time priority; `--fifo PRIO` does that here (SCHED_FIFO, needs
root or CAP_SYS_NICE; the kernel's RT throttling still leaves 5% to everything else), `--cpu N` pins
the loop to one core. Without them the loop competes with every other process for the CPU, and on a
loaded machine the wake-up after each sleep is what misses deadlines, not the copilot.

Without --onnx / --checkpoint, each rate gets a copilot of random weights at the paper's size (256 x 3,
with CSA-dagger's forward model with --dagger) and its task's dims (50 Hz: lander 8 / 2; 500 Hz and any
other rate: peg insertion 43 / 7), exported to a temporary file; alpha is 20/29 (public CSA code).
"""

from __future__ import annotations

import argparse
import gc
import json
import os
import platform
import sys
import tempfile
import time
from typing import Any

import numpy as np

sys.path.insert(0, os.path.dirname(os.path.dirname(os.path.abspath(__file__))))

from csa_lightning.runtime import OnnxCopilot  # noqa: E402

DEFAULT_RATES = (50, 500)  # lander (gymnasium LunarLander: 50 FPS), robot (a 500 Hz arm controller)
DIMS = {50: (8, 2)}  # lander: copilot state 8, action 2
ROBOT_DIMS = (43, 7)  # PegInsertionSide-v1: obs 43, pd_ee_delta_pose action 7
CSA_ALPHA = 20 / 29
SPIN_US = 300.0  # sleep until this long before a release, then spin
PAIRS = 4096  # distinct inputs the loop cycles through


def random_export(rate: int, dagger: bool, alpha: float | None, folder: str) -> str:
    """A copilot of random weights at the paper's size and the rate's task dims, exported to ONNX."""
    from latency import random_models

    from csa_lightning.copilots.csa import CSACopilot
    from csa_lightning.deploy.export import export_copilot
    from csa_lightning.nets import Normalizer

    state_dim, action_dim = DIMS.get(rate, ROBOT_DIMS)
    d, student, _, forward, _, _ = random_models(state_dim=state_dim, action_dim=action_dim)
    copilot = CSACopilot(student, Normalizer(state_dim, action_dim), d["sigma_min"], d["sigma_max"], d["rho"], forward, dagger, "cpu")
    path = os.path.join(folder, f"random-{rate}hz.onnx")
    export_copilot(copilot, path, alpha=alpha)
    return path


def loop_inputs(copilot: OnnxCopilot, n: int = PAIRS, seed: int = 0) -> tuple[np.ndarray, np.ndarray]:
    """(state, user action) rows from the data's range: states in mean +- 3 std, actions in [min, max]."""
    stats = copilot.metadata["normalizer"]
    rng = np.random.default_rng(seed)
    mean, std = np.asarray(stats["state_mean"]), np.asarray(stats["state_std"])
    lo, hi = np.asarray(stats["action_min"]), np.asarray(stats["action_max"])
    state = mean + 3.0 * std * rng.uniform(-1, 1, (n, mean.size))
    action = lo + (hi - lo) * rng.uniform(0, 1, (n, lo.size))
    return state.astype(np.float32), action.astype(np.float32)


def run_loop(copilot: OnnxCopilot, rate: float, seconds: float, alpha: float, spin_us: float = SPIN_US, keep_gc: bool = False) -> dict[str, Any]:
    """Run the loop for `seconds` at `rate` Hz and summarise misses, jitter and act() times."""
    period = 1.0 / rate
    steps = max(1, int(round(seconds * rate)))
    states, actions = loop_inputs(copilot)
    for i in range(200):  # warm-up outside the timed loop: first calls allocate
        copilot.act(states[i % PAIRS], actions[i % PAIRS], alpha)
    jitter = np.empty(steps)
    busy = np.empty(steps)
    lateness = np.empty(steps)  # finish - deadline (> 0: a miss)
    spin = spin_us * 1e-6
    sleep, clock = time.sleep, time.perf_counter
    gc_was_enabled = gc.isenabled()
    if not keep_gc:
        gc.collect()
        gc.freeze()
        gc.disable()
    try:
        t0 = clock() + 0.01
        for k in range(steps):
            release = t0 + k * period
            wait = release - clock() - spin
            if wait > 0:
                sleep(wait)
            while clock() < release:
                pass
            start = clock()
            copilot.act(states[k % PAIRS], actions[k % PAIRS], alpha)
            end = clock()
            jitter[k], busy[k], lateness[k] = start - release, end - start, end - (release + period)
    finally:
        if not keep_gc:
            gc.unfreeze()
            if gc_was_enabled:
                gc.enable()
    us = lambda x, q: round(float(np.percentile(x, q)) * 1e6, 2)  # noqa: E731
    misses = int((lateness > 0).sum())
    return {
        "rate_hz": rate,
        "period_us": round(period * 1e6, 1),
        "seconds": seconds,
        "steps": steps,
        "deadline_misses": misses,
        "miss_fraction": misses / steps,
        "worst_lateness_us": round(float(lateness.max()) * 1e6, 2),
        "jitter_us": {"p50": us(jitter, 50), "p99": us(jitter, 99), "max": round(float(jitter.max()) * 1e6, 2)},
        "act_us": {"p50": us(busy, 50), "p99": us(busy, 99), "max": round(float(busy.max()) * 1e6, 2)},
        "gc": "enabled" if keep_gc else "frozen and disabled during the loop",
    }


def realtime(fifo: int | None, cpu: int | None) -> str:
    """Apply --fifo / --cpu to this process; what was applied, in words."""
    applied = []
    if cpu is not None:
        os.sched_setaffinity(0, {cpu})
        applied.append(f"pinned to CPU {cpu}")
    if fifo is not None:
        try:
            os.sched_setscheduler(0, os.SCHED_FIFO, os.sched_param(fifo))
        except (PermissionError, OSError) as err:
            raise SystemExit(f"--fifo {fifo}: cannot set SCHED_FIFO ({err}); run as root or grant CAP_SYS_NICE, or drop --fifo") from None
        applied.append(f"SCHED_FIFO priority {fifo}")
    return ", ".join(applied) or "default (SCHED_OTHER, any CPU)"


def main(argv: list[str] | None = None) -> dict[str, Any]:
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--rates", type=float, nargs="+", default=list(DEFAULT_RATES), help="loop rates in Hz (default: 50 lander, 500 robot)")
    p.add_argument("--seconds", type=float, default=60.0, help="duration of each loop (default 60 s)")
    p.add_argument("--onnx", help="an exported copilot (python -m csa_lightning export); used for every rate")
    p.add_argument("--checkpoint", help="a student checkpoint, exported here first")
    p.add_argument("--dagger", action="store_true", help="CSA-dagger (the forward model in the loop)")
    p.add_argument("--alpha", type=float, default=None, help="assistance alpha (default: the graph's fixed alpha, else 20/29)")
    p.add_argument("--fixed-alpha", action="store_true", help="export with the alpha folded in (export --alpha): faster")
    p.add_argument("--threads", type=int, default=1, help="onnxruntime intra-op threads")
    p.add_argument("--spin-us", type=float, default=SPIN_US, help="busy-wait this long before each release (default 300 us)")
    p.add_argument("--keep-gc", action="store_true", help="leave Python's garbage collector running during the loop")
    p.add_argument("--fifo", type=int, metavar="PRIO", help="run the loops at SCHED_FIFO priority PRIO (1-99)")
    p.add_argument("--cpu", type=int, help="pin the loops to this CPU")
    p.add_argument("--out", help="also write the JSON here")
    args = p.parse_args(argv)

    result: dict[str, Any] = {
        "machine": f"{platform.machine()}, {os.cpu_count()} cores, load average {os.getloadavg()[0]:.2f} at start",
        "python": platform.python_version(),
        "scheduling": realtime(args.fifo, args.cpu),
        "loops": [],
    }
    with tempfile.TemporaryDirectory() as folder:
        fixed = (args.alpha if args.alpha is not None else CSA_ALPHA) if args.fixed_alpha else None
        path = args.onnx
        if path is None and args.checkpoint:
            from csa_lightning.deploy.export import export_onnx

            path = os.path.join(folder, "copilot.onnx")
            export_onnx(args.checkpoint, path, dagger=args.dagger, alpha=fixed)
        for rate in args.rates:
            model = path or random_export(int(rate), args.dagger, fixed, folder)
            copilot = OnnxCopilot(model, threads=args.threads)
            alpha = args.alpha if args.alpha is not None else copilot.fixed_alpha if copilot.fixed_alpha is not None else CSA_ALPHA
            entry = run_loop(copilot, rate, args.seconds, alpha, args.spin_us, args.keep_gc)
            entry.update(copilot=copilot.name, model=os.path.basename(model) if path else f"random weights, dims {copilot.state_dim} / {copilot.action_dim}",
                         alpha=alpha, fixed_alpha=copilot.fixed_alpha is not None)
            result["loops"].append(entry)
    result["machine"] += f", {os.getloadavg()[0]:.2f} at end"
    text = json.dumps(result, indent=2)
    if args.out:
        from csa_lightning.atomic import atomic_write_text

        atomic_write_text(args.out, text + "\n")
    print(text)
    return result


if __name__ == "__main__":
    main()
