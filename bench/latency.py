"""Copilot latency: p50 / p90 of one `act` call at batch 1 and 256, with NFE, all in one process.

    .venv/bin/python bench/latency.py                       # random weights of the paper's sizes
    .venv/bin/python bench/latency.py --student runs/student.ckpt --teacher runs/teacher.ckpt \
        --forward runs/forward.ckpt --ddpm runs/ddpm.ckpt

Latency does not depend on the weights, so without checkpoints the models are built in-process at
the sizes used here (denoiser / forward model 256 wide x 3 layers, DDPM 128 x 3 with K = 50) and the
lander's dims (state 8, action 2). Copilots: csa and csa-dagger (one student call at alpha), the EDM
teacher (Heun from sigma(alpha) over an 18-level Karras grid), and DDPM at the paper's NFE for the
lander (Table 1: k = 24 of K = 50, i.e. alpha = 24 / 49). Inputs are numpy arrays, as in a rollout.

CSA runs as deployed (`CSACopilot.from_checkpoint(..., scripted=True)`): one traced, frozen
TorchScript graph with sigma as an input, serving every alpha. `diagnostics` splits its time into
the network alone, the preconditioned student, `_act` and the eager (untraced) path, for comparison.
"""

from __future__ import annotations

import argparse
import json
import os
import platform
import sys
import time
from typing import Any, Callable

import numpy as np
import torch

sys.path.insert(0, os.path.dirname(os.path.dirname(os.path.abspath(__file__))))

from csa_lightning.copilots.base import Copilot  # noqa: E402
from csa_lightning.copilots.csa import CSACopilot  # noqa: E402
from csa_lightning.copilots.ddpm import DDPMCopilot  # noqa: E402
from csa_lightning.copilots.teacher import DEFAULT_STEPS, TeacherCopilot  # noqa: E402
from csa_lightning.diffusion import ddpm, edm  # noqa: E402
from csa_lightning.modules.ddpm import build_eps_net  # noqa: E402
from csa_lightning.modules.forward_model import build_forward_predictor  # noqa: E402
from csa_lightning.modules.teacher import build_denoiser  # noqa: E402
from csa_lightning.nets import Normalizer  # noqa: E402

CSA_ALPHA = 20 / 29  # public CSA code: level 9 of a 30-level grid (sigma ~ 11.5), see edm.alpha_to_sigma
PAPER_DDPM_K = 24  # paper Table 1, lunar lander: DDPM NFE 24 (of K = 50)
STATE_DIM, ACTION_DIM = 8, 2  # lander: copilot state (goal excluded), action


def random_models(hidden: int = 256, layers: int = 3, ddpm_hidden: int = 128, ddpm_layers: int = 3, ddpm_steps: int = ddpm.NUM_STEPS):
    """Randomly initialised student, teacher, forward model and DDPM net (output layers not zero)."""
    d = {"state_dim": STATE_DIM, "action_dim": ACTION_DIM, "hidden_dim": hidden, "num_layers": layers,
         "sigma_min": edm.SIGMA_MIN, "sigma_max": edm.SIGMA_MAX, "sigma_data": edm.SIGMA_DATA, "rho": edm.RHO}
    student, teacher = build_denoiser(d, boundary_condition=True), build_denoiser(d, boundary_condition=False)
    for m in (student, teacher):  # EDM-style zero init makes F's output 0; give it weights like a trained net
        for p in m.parameters():
            if p.ndim == 2 and p.abs().sum() == 0:
                torch.nn.init.normal_(p, std=0.05)
    forward = build_forward_predictor({"state_dim": STATE_DIM, "action_dim": ACTION_DIM, "hidden_dim": hidden, "num_layers": layers})
    cfg = {"state_dim": STATE_DIM, "action_dim": ACTION_DIM, "num_steps": ddpm_steps, "beta_schedule": "sigmoid",
           "beta_min": ddpm.BETA_MIN, "beta_max": ddpm.BETA_MAX, "hidden_dim": ddpm_hidden, "num_layers": ddpm_layers}
    eps_net = build_eps_net(cfg)
    schedule = ddpm.make_schedule(ddpm_steps, ddpm.BETA_MIN, ddpm.BETA_MAX, "sigmoid")
    return d, student, teacher, forward, eps_net, schedule


def build_copilots(args) -> tuple[dict[str, tuple[Copilot, float]], dict[str, str]]:
    """name -> (copilot, alpha), and name -> where its weights came from."""
    d, student, teacher, forward, eps_net, schedule = random_models()
    source: dict[str, str] = {}
    copilots: dict[str, tuple[Copilot, float]] = {}
    dev = args.device
    if args.student:
        csa = CSACopilot.from_checkpoint(args.student, dagger=False, device=dev)
        source["csa"] = args.student
    else:
        csa = CSACopilot(student, Normalizer(STATE_DIM, ACTION_DIM), d["sigma_min"], d["sigma_max"], d["rho"], forward, False, dev, scripted=True)
        source["csa"] = "random init"
    copilots["csa"] = (csa, args.alpha)
    if csa.forward_model is not None:
        copilots["csa-dagger"] = (csa.with_dagger(True), args.alpha)
        source["csa-dagger"] = source["csa"]
    if args.teacher:
        tc = TeacherCopilot.from_checkpoint(args.teacher, forward_path=args.forward, dagger=False, steps=args.teacher_steps, device=dev)
        source["edm-teacher"] = args.teacher
    else:
        tc = TeacherCopilot(teacher, Normalizer(STATE_DIM, ACTION_DIM), d["sigma_min"], d["sigma_max"], d["rho"], args.teacher_steps, forward, False, dev)
        source["edm-teacher"] = "random init"
    copilots["edm-teacher"] = (tc, args.alpha)
    if args.ddpm:
        dc = DDPMCopilot.from_checkpoint(args.ddpm, device=dev, seed=0)
        source["ddpm"] = args.ddpm
    else:
        dc = DDPMCopilot(eps_net, Normalizer(STATE_DIM, ACTION_DIM), schedule, dev, seed=0)
        source["ddpm"] = "random init"
    ddpm_alpha = args.ddpm_k / (dc.num_steps - 1)
    if dc.nfe(ddpm_alpha) != args.ddpm_k:
        raise RuntimeError(f"alpha {ddpm_alpha} gives k = {dc.nfe(ddpm_alpha)}, expected {args.ddpm_k}")
    copilots["ddpm"] = (dc, ddpm_alpha)
    return copilots, source


def time_calls(fn: Callable[[], Any], repeats: int, warmup: int, sync: Callable[[], None], budget_s: float = 3.0) -> dict[str, Any]:
    """Per-call wall times after warm-up: `repeats` calls, or fewer (at least 50) once `budget_s` is spent."""
    start = time.perf_counter()
    for _ in range(warmup):
        fn()
        if time.perf_counter() - start > budget_s / 4:
            break
    sync()
    times = []
    start = time.perf_counter()
    for _ in range(repeats):
        t0 = time.perf_counter()
        fn()
        sync()
        t1 = time.perf_counter()
        times.append(t1 - t0)
        if t1 - start > budget_s and len(times) >= 50:
            break
    ms = np.asarray(times) * 1e3
    return {"p50_ms": round(float(np.percentile(ms, 50)), 4), "p90_ms": round(float(np.percentile(ms, 90)), 4), "calls": len(times)}


def inputs(batch: int, seed: int = 0) -> tuple[np.ndarray, np.ndarray]:
    rng = np.random.default_rng(seed)
    return rng.standard_normal((batch, STATE_DIM)).astype(np.float32), rng.uniform(-1, 1, (batch, ACTION_DIM)).astype(np.float32)


def main() -> None:
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--student", help="ConsistencyStudent checkpoint (csa; csa-dagger if it has a forward model)")
    p.add_argument("--teacher", help="EDMTeacher checkpoint (edm-teacher)")
    p.add_argument("--forward", help="ForwardModel checkpoint (for the teacher's dagger variant; unused for timing)")
    p.add_argument("--ddpm", help="DDPMBaseline checkpoint")
    p.add_argument("--alpha", type=float, default=CSA_ALPHA, help="alpha for csa / csa-dagger / edm-teacher (default 20/29, public CSA code)")
    p.add_argument("--ddpm-k", type=int, default=PAPER_DDPM_K, help="DDPM reverse steps (paper Table 1, lander: 24)")
    p.add_argument("--teacher-steps", type=int, default=DEFAULT_STEPS, help="Karras levels of the teacher's Heun grid")
    p.add_argument("--batch-sizes", type=int, nargs="+", default=[1, 256])
    p.add_argument("--repeats", type=int, default=2000, help="timed calls per measurement (fewer, at least 50, once --budget is spent)")
    p.add_argument("--warmup", type=int, default=200)
    p.add_argument("--budget", type=float, default=3.0, help="seconds of timed calls per measurement")
    p.add_argument("--threads", type=int, default=1, help="torch intra-op threads")
    p.add_argument("--device", default="cpu")
    p.add_argument("--no-diagnostics", action="store_true")
    args = p.parse_args()

    torch.set_num_threads(args.threads)
    device = torch.device(args.device)
    sync = (lambda: torch.cuda.synchronize(device)) if device.type == "cuda" else (lambda: None)
    copilots, source = build_copilots(args)
    out: dict[str, Any] = {
        "device": args.device if device.type != "cuda" else torch.cuda.get_device_name(device),
        "cpu": f"{platform.machine()}, {os.cpu_count()} cores",
        "torch_threads": torch.get_num_threads(),
        "torch": torch.__version__,
        "python": platform.python_version(),
        "inputs": "numpy float32, as in a rollout; time of one copilot.act call",
        "copilots": {},
    }
    for name, (copilot, alpha) in copilots.items():
        entry: dict[str, Any] = {"alpha": round(alpha, 6), "nfe": copilot.nfe(alpha), "extra_calls": copilot.extra_calls(alpha), "weights": source[name]}
        if isinstance(copilot, DDPMCopilot):
            entry["k_of_K"] = f"{copilot.nfe(alpha)} of {copilot.num_steps}"
        if isinstance(copilot, TeacherCopilot):
            entry["heun_sigmas"] = [round(s, 4) for s in copilot.sigmas(alpha)]
        for batch in args.batch_sizes:
            s, a = inputs(batch)
            if device.type == "cuda":
                s, a = torch.from_numpy(s).to(device), torch.from_numpy(a).to(device)
            entry[f"batch_{batch}"] = time_calls(lambda: copilot.act(s, a, alpha), args.repeats, args.warmup, sync, args.budget)
        out["copilots"][name] = entry
    c = out["copilots"]
    if "batch_1" in c["csa"]:
        out["ratio_ddpm_over_csa_p50_batch_1"] = round(c["ddpm"]["batch_1"]["p50_ms"] / c["csa"]["batch_1"]["p50_ms"], 2)
        out["ratio_teacher_over_csa_p50_batch_1"] = round(c["edm-teacher"]["batch_1"]["p50_ms"] / c["csa"]["batch_1"]["p50_ms"], 2)

    if not args.no_diagnostics and device.type == "cpu":
        csa, alpha = copilots["csa"]
        s_np, a_np = inputs(1)
        s, a = torch.from_numpy(s_np), torch.from_numpy(a_np)
        n = csa.normalizer
        sigma = torch.full((1,), csa.sigma(alpha))
        diag: dict[str, Any] = {}
        with torch.no_grad():
            state, x = n.normalize_state(s), n.normalize_action(a)
            c_noise = edm.noise_conditioning(sigma)
            _, _, c_in = edm.consistency_scalings(sigma[:, None], csa.sigma_min, edm.SIGMA_DATA)
            diag["csa_net_F_only"] = time_calls(lambda: csa.student.net(c_in * x, c_noise, state, None), args.repeats, args.warmup, sync, args.budget)
            diag["csa_preconditioned_student"] = time_calls(lambda: csa.student(x, sigma, state, None), args.repeats, args.warmup, sync, args.budget)
            diag["csa__act_torch_inputs"] = time_calls(lambda: csa._act(s, a, alpha), args.repeats, args.warmup, sync, args.budget)
        diag["csa_act_numpy_inputs"] = c["csa"]["batch_1"] if "batch_1" in c["csa"] else None
        diag["csa_eager_act_numpy_inputs"] = time_calls(lambda: CSACopilot._eager(csa, s, a, sigma), args.repeats, args.warmup, sync, args.budget)
        out["diagnostics"] = diag
    print(json.dumps(out, indent=2))


if __name__ == "__main__":
    main()
