"""GPU check in one call (under 8 minutes): what this project does on CUDA, as one JSON.

    .venv/bin/python bench/gpu_check.py [--out gpu_check.json] [--budget 450]

Parts, each in its own process with its own time limit (a crash, a hang or an exception in one is
reported as that part's error and the others still run; the limits add up to less than `--budget`):

* latency: the copilots' `act` on CUDA, synchronised, batch 1 and 256, p50 / p90 / p99: CSA and
  CSA-dagger (frozen graph and eager), DDPM at the paper's k = 24 (eager and with its epsilon net
  frozen); inputs both as CUDA tensors (the torch path, checks included) and as numpy arrays (a
  rollout: with the copies to and from the device);
* train: consistency-student training samples/s on CUDA (batch 4096 and 16384; the public code's
  batch is 4096), one optimiser step at a time as bench/throughput.py;
* maniskill_256, maniskill_1024: PegInsertionSide-v1 on `physx_cuda` with 256 / 1024 parallel envs,
  random actions: env steps/s (num_envs x steps per second) and the reset time;
* collection: the project's `collect()` of scripted-expert peg episodes on `physx_cuda`, 256 envs:
  transitions/s into a temporary dataset;
* render: whether SAPIEN has a render device and a ManiSkill camera frame comes back (shape, mean).

Without CUDA it prints {"cuda": false, ...} and exits 0 within seconds, starting none of the parts.
"""

from __future__ import annotations

import argparse
import json
import os
import platform
import subprocess
import sys
import tempfile
import time
import traceback
from typing import Any, Callable

HERE = os.path.dirname(os.path.abspath(__file__))
sys.path.insert(0, os.path.dirname(HERE))

# part -> time limit (s); together ~7 minutes, under the 8 of one device call
PARTS: dict[str, float] = {"latency": 70, "train": 60, "maniskill_256": 75, "maniskill_1024": 90, "collection": 80, "render": 45}
DEFAULT_BUDGET = 450.0  # s for all parts together (the parent's own start-up comes on top: ~3 s)
MIN_PART_S = 15.0  # a part with less time left than this is skipped, not started
CSA_ALPHA = 20 / 29
PAPER_DDPM_K = 24
DEVICE = "cuda"  # the parts' torch device (a CPU dry run of the latency / train parts sets it to "cpu")


# ---------------------------------------------------------------------------------------------- parts
def part_latency() -> dict[str, Any]:
    import numpy as np
    import torch
    from latency import ScriptedEps, random_models, time_calls

    from csa_lightning.copilots.csa import CSACopilot
    from csa_lightning.copilots.ddpm import DDPMCopilot
    from csa_lightning.nets import Normalizer

    device = torch.device(DEVICE)
    sync = (lambda: torch.cuda.synchronize(device)) if device.type == "cuda" else (lambda: None)  # noqa: E731
    d, student, _, forward, eps_net, schedule = random_models()
    S, A = d["state_dim"], d["action_dim"]
    copilots: dict[str, tuple[Any, float]] = {}
    for dagger in (False, True):
        for scripted in (True, False):
            c = CSACopilot(student, Normalizer(S, A), d["sigma_min"], d["sigma_max"], d["rho"], forward, dagger, device, scripted=scripted)
            copilots[f"{c.name}/{'torchscript' if scripted else 'eager'}"] = (c, CSA_ALPHA)
    dc = DDPMCopilot(eps_net, Normalizer(S, A), schedule, device, seed=0)
    alpha = PAPER_DDPM_K / (dc.num_steps - 1)
    copilots["ddpm/eager"] = (dc, alpha)
    copilots["ddpm/torchscript"] = (DDPMCopilot(ScriptedEps(dc.net).to(device), dc.normalizer, dc.schedule, device, seed=0), alpha)
    out: dict[str, Any] = {}
    rng = np.random.default_rng(0)
    for name, (copilot, a) in copilots.items():
        entry = {}
        for batch in (1, 256):
            s_np = rng.standard_normal((batch, S)).astype(np.float32)
            a_np = rng.uniform(-1, 1, (batch, A)).astype(np.float32)
            s_t, a_t = torch.from_numpy(s_np).to(device), torch.from_numpy(a_np).to(device)
            entry[f"batch_{batch}_cuda_tensors"] = time_calls(lambda: copilot.act(s_t, a_t, a), 2000, 50, sync, 1.5)
            entry[f"batch_{batch}_numpy"] = time_calls(lambda: copilot.act(s_np, a_np, a), 2000, 50, sync, 1.5)
        out[name] = entry
    b1 = lambda k: out[k]["batch_1_cuda_tensors"]["p50_ms"]  # noqa: E731
    out["ratio_ddpm_over_csa_p50_batch_1"] = round(min(b1("ddpm/eager"), b1("ddpm/torchscript")) / min(b1("csa/eager"), b1("csa/torchscript")), 2)
    return out


def part_train() -> dict[str, Any]:
    import lightning as L
    import torch
    from throughput import silence

    from csa_lightning.modules import ConsistencyStudent, EDMTeacher

    device = torch.device(DEVICE)
    sync = (lambda: torch.cuda.synchronize(device)) if device.type == "cuda" else (lambda: None)  # noqa: E731
    out: dict[str, Any] = {}
    with tempfile.TemporaryDirectory() as tmp:
        teacher = EDMTeacher(8, 2)
        ckpt = os.path.join(tmp, "teacher.ckpt")
        trainer = L.Trainer(max_steps=0, logger=False, enable_checkpointing=False, enable_progress_bar=False, accelerator="cpu")
        trainer.strategy.connect(teacher)
        trainer.save_checkpoint(ckpt)
        student = ConsistencyStudent(ckpt).to(device)
        silence(student)
        params = [p for p in student.parameters() if p.requires_grad]
        opt = torch.optim.RAdam(params, lr=3e-4)
        for batch_size in (4096, 16384):
            batch = {"observation": torch.randn(batch_size, 8, device=device), "action": torch.rand(batch_size, 2, device=device) * 2 - 1,
                     "next_observation": torch.randn(batch_size, 8, device=device)}
            steps, warmup = 50, 5
            for i in range(warmup + steps):
                if i == warmup:
                    sync()
                    t0 = time.perf_counter()
                loss = student.training_step(batch, i)
                opt.zero_grad(set_to_none=True)
                loss.backward()
                opt.step()
                student.on_train_batch_end(None, batch, i)
            sync()
            dt = (time.perf_counter() - t0) / steps
            out[f"batch_{batch_size}"] = {"ms_per_step": round(dt * 1e3, 3), "samples_per_s": round(batch_size / dt)}
        if device.type == "cuda":
            out["peak_memory_mib"] = round(torch.cuda.max_memory_allocated(device) / 2**20, 1)
    return out


def _maniskill(num_envs: int, steps: int = 200) -> dict[str, Any]:
    import gymnasium as gym
    import mani_skill.envs  # noqa: F401  (registers the envs)
    import torch

    t0 = time.perf_counter()
    env = gym.make("PegInsertionSide-v1", num_envs=num_envs, sim_backend="physx_cuda", obs_mode="state",
                   control_mode="pd_ee_delta_pose", reward_mode="sparse", render_mode=None)
    built = time.perf_counter() - t0
    t0 = time.perf_counter()
    env.reset(seed=0)
    torch.cuda.synchronize()
    reset = time.perf_counter() - t0
    action_space = env.action_space
    actions = [torch.as_tensor(action_space.sample(), device="cuda") for _ in range(8)]
    for i in range(10):
        env.step(actions[i % 8])
    torch.cuda.synchronize()
    t0 = time.perf_counter()
    for i in range(steps):
        obs, *_ = env.step(actions[i % 8])
    torch.cuda.synchronize()
    dt = time.perf_counter() - t0
    env.close()
    return {"num_envs": num_envs, "steps": steps, "env_steps_per_s": round(num_envs * steps / dt), "step_ms": round(dt / steps * 1e3, 3),
            "build_s": round(built, 2), "reset_s": round(reset, 3), "obs_shape": list(obs.shape)}


def part_maniskill_256() -> dict[str, Any]:
    return _maniskill(256)


def part_maniskill_1024() -> dict[str, Any]:
    return _maniskill(1024)


def part_collection() -> dict[str, Any]:
    from csa_lightning.datamodules import collect

    transitions = 20_000
    with tempfile.TemporaryDirectory() as tmp:
        t0 = time.perf_counter()
        collect(os.path.join(tmp, "peg"), env="peg", expert="scripted", num_transitions=transitions, num_envs=256, frames_per_env=50,
                env_kwargs={"sim_backend": "physx_cuda"}, progress=False)
        dt = time.perf_counter() - t0
    return {"env": "peg", "expert": "scripted", "num_envs": 256, "transitions": transitions, "seconds": round(dt, 2),
            "transitions_per_s": round(transitions / dt), "note": "successful episodes only; includes env build and GPU start-up"}


def part_render() -> dict[str, Any]:
    import gymnasium as gym
    import mani_skill.envs  # noqa: F401
    import numpy as np

    from csa_lightning.envs.headless import ensure_render_fallback

    headless = ensure_render_fallback()
    out: dict[str, Any] = {"render_device": not headless}
    if headless:
        out["renders"] = False
        out["why"] = "SAPIEN found no Vulkan render device (csa_lightning.envs.headless applied its fallback)"
        return out
    env = gym.make("PegInsertionSide-v1", num_envs=1, sim_backend="physx_cuda", obs_mode="state", render_mode="rgb_array")
    env.reset(seed=0)
    frame = env.render()
    frame = frame.cpu().numpy() if hasattr(frame, "cpu") else np.asarray(frame)
    env.close()
    out.update(renders=bool(frame.size and frame.mean() > 0), frame_shape=list(frame.shape), frame_mean=round(float(frame.mean()), 2))
    return out


PART_FUNCTIONS: dict[str, Callable[[], dict[str, Any]]] = {
    "latency": part_latency, "train": part_train, "maniskill_256": part_maniskill_256, "maniskill_1024": part_maniskill_1024,
    "collection": part_collection, "render": part_render,
}


# ---------------------------------------------------------------------------------------------- driver
def cuda_info() -> dict[str, Any]:
    """Whether CUDA is usable, and which device; cheap (torch only)."""
    try:
        import torch
    except ImportError as err:  # pragma: no cover
        return {"cuda": False, "reason": f"torch is not importable: {err}"}
    if not torch.cuda.is_available():
        build = torch.version.cuda
        reason = "this torch build has no CUDA (CPU wheel)" if build is None else f"torch {torch.__version__} (CUDA {build}) sees no GPU"
        return {"cuda": False, "reason": reason, "torch": torch.__version__}
    props = torch.cuda.get_device_properties(0)
    return {"cuda": True, "device": torch.cuda.get_device_name(0), "memory_gib": round(props.total_memory / 2**30, 1),
            "torch": torch.__version__, "cuda_version": torch.version.cuda, "devices": torch.cuda.device_count()}


def run_part(name: str, timeout: float) -> dict[str, Any]:
    """Run one part in a child process; its JSON, or why there is none."""
    with tempfile.TemporaryDirectory() as tmp:
        out_file = os.path.join(tmp, "part.json")
        t0 = time.perf_counter()
        try:
            done = subprocess.run([sys.executable, os.path.abspath(__file__), "--part", name, "--part-out", out_file],
                                  capture_output=True, text=True, timeout=timeout)
        except subprocess.TimeoutExpired:
            return {"ok": False, "error": f"timed out after {timeout:.0f} s", "seconds": round(time.perf_counter() - t0, 1)}
        seconds = round(time.perf_counter() - t0, 1)
        if os.path.isfile(out_file):
            with open(out_file) as f:
                result = json.load(f)
            result["seconds"] = seconds
            return result
        tail = (done.stderr or done.stdout or "").strip().splitlines()[-12:]
        return {"ok": False, "error": f"the part's process exited with {done.returncode} and no result", "stderr_tail": tail, "seconds": seconds}


def child(name: str, out_file: str) -> None:
    """Inside the child: run the part, write {"ok": ..., "result" | "error"} to `out_file`."""
    try:
        result: dict[str, Any] = {"ok": True, "result": PART_FUNCTIONS[name]()}
    except Exception as err:  # every failure is reported, never raised: the other parts must run
        result = {"ok": False, "error": f"{type(err).__name__}: {err}", "traceback": traceback.format_exc().splitlines()[-8:]}
    with open(out_file, "w") as f:
        json.dump(result, f, indent=2, default=str)


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--out", help="also write the JSON here")
    p.add_argument("--budget", type=float, default=DEFAULT_BUDGET, help="seconds for all parts together (default 450)")
    p.add_argument("--parts", nargs="+", choices=list(PARTS), default=list(PARTS), help="run only these parts")
    p.add_argument("--part", choices=list(PARTS), help=argparse.SUPPRESS)  # internal: run one part (child process)
    p.add_argument("--part-out", help=argparse.SUPPRESS)
    args = p.parse_args(argv)
    if args.part:
        child(args.part, args.part_out)
        return 0
    start = time.perf_counter()
    report: dict[str, Any] = {"machine": f"{platform.machine()}, {os.cpu_count()} CPU cores", "python": platform.python_version()}
    report.update(cuda_info())
    if report["cuda"]:
        report["parts"] = {}
        for name in args.parts:
            left = args.budget - (time.perf_counter() - start)
            if left < MIN_PART_S:
                report["parts"][name] = {"ok": False, "error": f"skipped: {left:.0f} s of the {args.budget:.0f} s budget left"}
                continue
            report["parts"][name] = run_part(name, min(PARTS[name], left))
    report["total_seconds"] = round(time.perf_counter() - start, 1)
    text = json.dumps(report, indent=2, default=str)
    if args.out:
        with open(args.out, "w") as f:
            f.write(text + "\n")
    print(text)
    return 0


if __name__ == "__main__":
    sys.exit(main())
