"""Copilot latency, one process, one JSON: p50 / p90 / p99 of one `act` call at batch 1 and 256.

    .venv/bin/python bench/latency.py                       # random weights of the paper's sizes
    .venv/bin/python bench/latency.py --student runs/student.ckpt --teacher runs/teacher.ckpt \\
        --forward runs/forward.ckpt --ddpm runs/ddpm.ckpt

Latency does not depend on the weights, so without checkpoints the models are built in-process at
the sizes used here (denoiser / forward model 256 wide x 3 layers, DDPM 128 x 3 with K = 50) and the
lander's dims (state 8, action 2). Inputs are numpy float32 arrays, as in a rollout; every number is
the full `act` (input checks, alpha -> sigma, the graph, the output check).

Implementations of csa / csa-dagger (one student call at alpha):
* eager: `CSACopilot(scripted=False)`, the live modules (what the rollout callback runs in training);
* torchscript: `CSACopilot(scripted=True)`, as deployed: the folded, frozen graph (`FoldedCSA.step`)
  with the per-alpha constants cached;
* onnxruntime: `csa_lightning.runtime.OnnxCopilot` on the exported graph (`FoldedCSA.forward`, sigma an
  input: every alpha), one intra-op thread; batch 1 through preallocated io_binding buffers;
* onnxruntime_fixed_alpha: the same, exported with `--alpha` (the sigma-only part computed at export).
csa-adaptive / csa-dagger-adaptive (`AdaptiveCSACopilot`, the method's rule alone: cap 1) over the eager and
TorchScript copilots, and their `export --adaptive` graph under `OnnxCopilot` (the rule in numpy): a probe
call and a call at each row's chosen level (with random weights and inputs, the levels are not a trained
student's; `--student` gives real ones).
The EDM teacher (Heun from sigma(alpha), eager) and DDPM at the paper's NFE (Table 1: k = 24 of K = 50)
are timed in the same run; DDPM also with its epsilon net traced and frozen (`torchscript`), so the
ratio DDPM / CSA compares each at its best implementation. `diagnostics` splits CSA's batch-1 time
into the graph alone and the wrapper around it.

The machine may be shared: every measurement is split into `--rounds` slices, interleaved across all
copilots and implementations, so that a burst of load from elsewhere hits them alike, and the load
average is recorded. Percentiles are over all calls of all rounds.
"""

from __future__ import annotations

import argparse
import json
import os
import platform
import sys
import tempfile
import time
from typing import Any, Callable

import numpy as np
import torch

sys.path.insert(0, os.path.dirname(os.path.dirname(os.path.abspath(__file__))))

from csa_lightning.copilots import CSA_ADAPTIVE, OWN_ALPHAS  # noqa: E402
from csa_lightning.copilots.adaptive import AdaptiveCSACopilot  # noqa: E402
from csa_lightning.copilots.adaptive_rule import AdaptiveRule, recorded_probe_error  # noqa: E402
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
PERCENTILES = (50, 90, 99)


def random_models(hidden: int = 256, layers: int = 3, ddpm_hidden: int = 128, ddpm_layers: int = 3, ddpm_steps: int = ddpm.NUM_STEPS,
                  state_dim: int = STATE_DIM, action_dim: int = ACTION_DIM):
    """Randomly initialised student, teacher, forward model and DDPM net (output layers not zero), the lander's dims by default."""
    d = {"state_dim": state_dim, "action_dim": action_dim, "hidden_dim": hidden, "num_layers": layers,
         "sigma_min": edm.SIGMA_MIN, "sigma_max": edm.SIGMA_MAX, "sigma_data": edm.SIGMA_DATA, "rho": edm.RHO}
    student, teacher = build_denoiser(d, boundary_condition=True), build_denoiser(d, boundary_condition=False)
    for m in (student, teacher):  # EDM-style zero init makes F's output 0; give it weights like a trained net
        for p in m.parameters():
            if p.ndim == 2 and p.abs().sum() == 0:
                torch.nn.init.normal_(p, std=0.05)
    forward = build_forward_predictor({"state_dim": state_dim, "action_dim": action_dim, "hidden_dim": hidden, "num_layers": layers})
    cfg = {"state_dim": state_dim, "action_dim": action_dim, "num_steps": ddpm_steps, "beta_schedule": "sigmoid",
           "beta_min": ddpm.BETA_MIN, "beta_max": ddpm.BETA_MAX, "hidden_dim": ddpm_hidden, "num_layers": ddpm_layers}
    eps_net = build_eps_net(cfg)
    schedule = ddpm.make_schedule(ddpm_steps, ddpm.BETA_MIN, ddpm.BETA_MAX, "sigmoid")
    return d, student, teacher, forward, eps_net, schedule


class ScriptedEps(torch.nn.Module):
    """DDPM's epsilon net traced and frozen (its best torch implementation here): the reverse loop stays
    in Python, since every step draws fresh noise."""

    def __init__(self, net: torch.nn.Module) -> None:
        super().__init__()
        self.input_dim, self.num_steps = net.input_dim, net.num_steps
        device = next(net.parameters()).device
        x, step = torch.zeros(2, net.input_dim, device=device), torch.zeros(2, dtype=torch.long, device=device)
        with torch.no_grad():
            self.graph = torch.jit.freeze(torch.jit.trace(net.eval(), (x, step)))

    def forward(self, x: torch.Tensor, step: torch.Tensor) -> torch.Tensor:
        return self.graph(x, step)


def build_copilots(args, onnx_dir: str) -> tuple[dict[str, dict[str, tuple[Any, float]]], dict[str, str]]:
    """copilot -> implementation -> (object with act(), alpha), and copilot -> where its weights came from."""
    from csa_lightning.deploy.export import export_copilot
    from csa_lightning.runtime import OnnxCopilot

    d, student, teacher, forward, eps_net, schedule = random_models()
    dev = args.device
    source: dict[str, str] = {}
    out: dict[str, dict[str, tuple[Any, float]]] = {}
    if args.student:
        csa = CSACopilot.from_checkpoint(args.student, dagger=False, device=dev, scripted=False)
        source["csa"] = args.student
    else:
        csa = CSACopilot(student, Normalizer(STATE_DIM, ACTION_DIM), d["sigma_min"], d["sigma_max"], d["rho"], forward, False, dev, scripted=False)
        source["csa"] = "random init"
    variants = [("csa", csa)]
    if csa.forward_model is not None:
        variants.append(("csa-dagger", csa.with_dagger(True)))
        source["csa-dagger"] = source["csa"]
    for name, eager in variants:
        impls: dict[str, tuple[Any, float]] = {"eager": (eager, args.alpha)}
        scripted = CSACopilot(eager.student, eager.normalizer, eager.sigma_min, eager.sigma_max, eager.rho, eager.forward_model, eager.dagger, dev, scripted=True)
        impls["torchscript"] = (scripted, args.alpha)
        if torch.device(dev).type == "cpu" and not args.no_onnx:
            path = os.path.join(onnx_dir, f"{name}.onnx")
            export_copilot(eager, path)
            impls["onnxruntime"] = (OnnxCopilot(path, threads=args.threads), args.alpha)
            fixed = os.path.join(onnx_dir, f"{name}-fixed.onnx")
            export_copilot(eager, fixed, alpha=args.alpha)
            impls["onnxruntime_fixed_alpha"] = (OnnxCopilot(fixed, threads=args.threads), args.alpha)
        out[name] = impls
        if not args.no_adaptive:  # its rule alone (cap 1, copilots.OWN_ALPHAS): the probe and the chosen level's call
            # the method's rule; random weights record no probe error, so there it runs unscaled (the same calls per act)
            overrides = AdaptiveRule.parse_overrides(args.adaptive_rule) or {}
            rule, cap = AdaptiveRule.from_settings(overrides), max(OWN_ALPHAS[CSA_ADAPTIVE])
            error = recorded_probe_error(args.student, rule.probe_alpha) if args.student else None
            if error is None:
                rule = AdaptiveRule.from_settings({**overrides, "error_reference": 0.0})
            adaptive = {impl: (AdaptiveCSACopilot(c, rule, error), cap) for impl, (c, _) in impls.items() if impl in ("eager", "torchscript")}
            if "onnxruntime" in impls:
                path = os.path.join(onnx_dir, f"{name}-adaptive.onnx")
                export_copilot(eager, path, rule=rule, probe_error=error)
                adaptive["onnxruntime"] = (OnnxCopilot(path, threads=args.threads), cap)
            out[f"{name}-adaptive"] = adaptive
            source[f"{name}-adaptive"] = source[name]
    if args.teacher:
        tc = TeacherCopilot.from_checkpoint(args.teacher, forward_path=args.forward, dagger=False, steps=args.teacher_steps, device=dev)
        source["edm-teacher"] = args.teacher
    else:
        tc = TeacherCopilot(teacher, Normalizer(STATE_DIM, ACTION_DIM), d["sigma_min"], d["sigma_max"], d["rho"], args.teacher_steps, forward, False, dev)
        source["edm-teacher"] = "random init"
    out["edm-teacher"] = {"eager": (tc, args.alpha)}
    if args.ddpm:
        dc = DDPMCopilot.from_checkpoint(args.ddpm, device=dev, seed=0)
        source["ddpm"] = args.ddpm
    else:
        dc = DDPMCopilot(eps_net, Normalizer(STATE_DIM, ACTION_DIM), schedule, dev, seed=0)
        source["ddpm"] = "random init"
    ddpm_alpha = args.ddpm_k / (dc.num_steps - 1)
    if dc.nfe(ddpm_alpha) != args.ddpm_k:
        raise RuntimeError(f"alpha {ddpm_alpha} gives k = {dc.nfe(ddpm_alpha)}, expected {args.ddpm_k}")
    dc_script = DDPMCopilot(ScriptedEps(dc.net), dc.normalizer, dc.schedule, dev, seed=0)
    out["ddpm"] = {"eager": (dc, ddpm_alpha), "torchscript": (dc_script, ddpm_alpha)}
    return out, source


def time_calls(fn: Callable[[], Any], repeats: int, warmup: int, sync: Callable[[], None], budget_s: float) -> dict[str, Any]:
    """Per-call wall times after warm-up: `repeats` calls, or fewer (at least 50) once `budget_s` is spent."""
    return summarise(sample_calls(fn, repeats, warmup, sync, budget_s))


def sample_calls(fn: Callable[[], Any], repeats: int, warmup: int, sync: Callable[[], None], budget_s: float) -> list[float]:
    """Wall times (s) of up to `repeats` calls after `warmup` ones (at least 50 once `budget_s` is spent)."""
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
    return times


def summarise(times: list[float]) -> dict[str, Any]:
    ms = np.asarray(times) * 1e3
    return {**{f"p{q}_ms": round(float(np.percentile(ms, q)), 4) for q in PERCENTILES}, "calls": len(times)}


def inputs(batch: int, seed: int = 0) -> tuple[np.ndarray, np.ndarray]:
    rng = np.random.default_rng(seed)
    return rng.standard_normal((batch, STATE_DIM)).astype(np.float32), rng.uniform(-1, 1, (batch, ACTION_DIM)).astype(np.float32)


def best(impls: dict[str, Any], batch: int) -> tuple[str, float]:
    """The implementation with the lowest p50 at this batch size."""
    timed = {k: v[f"batch_{batch}"]["p50_ms"] for k, v in impls.items() if isinstance(v, dict) and f"batch_{batch}" in v}
    name = min(timed, key=timed.get)
    return name, timed[name]


def ratios(results: dict[str, Any], batch_sizes: list[int]) -> dict[str, Any]:
    """Speed-ups computed from this run's numbers: each copilot at its best implementation, and like for like."""
    out: dict[str, Any] = {}
    c = results
    for batch in batch_sizes:
        csa_name, csa_ms = best(c["csa"]["implementations"], batch)
        ddpm_name, ddpm_ms = best(c["ddpm"]["implementations"], batch)
        _, teacher_ms = best(c["edm-teacher"]["implementations"], batch)
        entry = {
            "ddpm_over_csa_best": round(ddpm_ms / csa_ms, 2),
            "best": {"csa": csa_name, "ddpm": ddpm_name},
            "teacher_over_csa_best": round(teacher_ms / csa_ms, 2),
        }
        for impl in ("eager", "torchscript"):
            if impl in c["csa"]["implementations"] and impl in c["ddpm"]["implementations"]:
                entry[f"ddpm_over_csa_{impl}"] = round(c["ddpm"]["implementations"][impl][f"batch_{batch}"]["p50_ms"]
                                                       / c["csa"]["implementations"][impl][f"batch_{batch}"]["p50_ms"], 2)
        out[f"batch_{batch}_p50"] = entry
    return out


def diagnostics(copilots: dict[str, dict[str, tuple[Any, float]]], args, sync) -> dict[str, Any]:
    """Where CSA's batch-1 time goes: the frozen graph alone, the wrapper, ONNX Runtime without the contract."""
    diag: dict[str, Any] = {}
    s_np, a_np = inputs(1)
    s, a = torch.from_numpy(s_np), torch.from_numpy(a_np)
    csa, alpha = copilots["csa"]["torchscript"]
    csa.act(s_np, a_np, alpha)
    constants = csa._sigmas.get(alpha, csa.step_constants)
    graph = csa._graph
    t = lambda fn: time_calls(fn, args.repeats, args.warmup, sync, args.budget)  # noqa: E731
    if graph is not None:
        diag["torchscript_graph_only"] = t(lambda: graph(s, a, *constants))
        diag["torchscript_graph_ops"] = sum(1 for n in graph.graph.nodes() if n.kind().startswith("aten::"))
    diag["torchscript_act_minus_validation"] = t(lambda: csa._act_numpy(s_np, a_np, alpha))
    if "onnxruntime" in copilots["csa"]:
        runtime, _ = copilots["csa"]["onnxruntime"]
        sigma = np.array([runtime.sigma(alpha)], np.float32)
        feeds = {"state": s_np, "user_action": a_np, "sigma": sigma}
        diag["onnxruntime_session_run_only"] = t(lambda: runtime.session.run(("action",), feeds))
        if runtime._binding is not None:
            diag["onnxruntime_io_binding_run_only"] = t(lambda: runtime.session.run_with_iobinding(runtime._binding))
        diag["onnxruntime_graph_nodes"] = _onnx_nodes(runtime.path)
    return diag


def _onnx_nodes(path: str) -> int | None:
    try:
        import onnx
    except ImportError:  # pragma: no cover
        return None
    return len(onnx.load(path).graph.node)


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
    p.add_argument("--repeats", type=int, default=5000, help="timed calls per measurement (fewer, at least 50, once --budget is spent)")
    p.add_argument("--warmup", type=int, default=200)
    p.add_argument("--budget", type=float, default=2.0, help="seconds of timed calls per measurement (all rounds together)")
    p.add_argument("--rounds", type=int, default=4, help="slices each measurement is split into, interleaved across copilots")
    p.add_argument("--threads", type=int, default=1, help="torch intra-op threads (and onnxruntime's)")
    p.add_argument("--device", default="cpu")
    p.add_argument("--no-onnx", action="store_true", help="skip the ONNX Runtime rows")
    p.add_argument("--no-adaptive", action="store_true", help="skip the adaptive copilots (csa-adaptive, csa-dagger-adaptive)")
    p.add_argument("--adaptive_rule", default=None, metavar="NAME=V,...", help="overrides of the adaptive copilots' rule, as evaluate's "
                   "(e.g. probe_intent=0)")
    p.add_argument("--no-diagnostics", action="store_true")
    p.add_argument("--out", help="also write the JSON here")
    args = p.parse_args()

    torch.set_num_threads(args.threads)
    device = torch.device(args.device)
    sync = (lambda: torch.cuda.synchronize(device)) if device.type == "cuda" else (lambda: None)
    with tempfile.TemporaryDirectory() as onnx_dir:
        copilots, source = build_copilots(args, onnx_dir)
        result = run(copilots, source, args, device, sync)
    text = json.dumps(result, indent=2)
    if args.out:
        from csa_lightning.atomic import atomic_write_text

        atomic_write_text(args.out, text + "\n")
    print(text)


def run(copilots, source, args, device, sync) -> dict[str, Any]:
    from csa_lightning.versions import library_versions

    out: dict[str, Any] = {
        "device": args.device if device.type != "cuda" else torch.cuda.get_device_name(device),
        "cpu": f"{platform.machine()}, {os.cpu_count()} cores, load average {os.getloadavg()[0]:.2f} at start",
        "threads": torch.get_num_threads(),
        "versions": library_versions() | {k: _version(k) for k in ("onnxruntime", "onnx")},
        "inputs": "numpy float32, as in a rollout; time of one copilot.act call (checks included)",
        "copilots": {},
    }
    for name, impls in copilots.items():
        first: Copilot = next(iter(impls.values()))[0]
        alpha = next(iter(impls.values()))[1]
        entry: dict[str, Any] = {"alpha": round(alpha, 6), "nfe": first.nfe(alpha), "extra_calls": first.extra_calls(alpha),
                                 "weights": source[name], "implementations": {}}
        if isinstance(first, DDPMCopilot):
            entry["k_of_K"] = f"{first.nfe(alpha)} of {first.num_steps}"
        if isinstance(first, TeacherCopilot):
            entry["heun_sigmas"] = [round(s, 4) for s in first.sigmas(alpha)]
        if isinstance(first, AdaptiveCSACopilot):
            entry["rule"] = first.rule.to_dict()
        out["copilots"][name] = entry
    cells = [(name, impl, batch, copilot, alpha) for name, impls in copilots.items() for impl, (copilot, alpha) in impls.items()
             for batch in args.batch_sizes]
    samples: dict[tuple[str, str, int], list[float]] = {(c[0], c[1], c[2]): [] for c in cells}
    feeds = {batch: inputs(batch) for batch in args.batch_sizes}
    for _ in range(args.rounds):
        for name, impl, batch, copilot, alpha in cells:
            s, a = feeds[batch]
            copilot.reset(batch)  # new episodes in this batch's rows: a rule with the error memory holds one per row
            if device.type == "cuda" and not hasattr(copilot, "session"):
                s, a = torch.from_numpy(s).to(device), torch.from_numpy(a).to(device)
            samples[name, impl, batch] += sample_calls(lambda: copilot.act(s, a, alpha), args.repeats // args.rounds, args.warmup,
                                                       sync, args.budget / args.rounds)
    for (name, impl, batch), times in samples.items():
        out["copilots"][name]["implementations"].setdefault(impl, {})[f"batch_{batch}"] = summarise(times)
    out["ratios"] = ratios(out["copilots"], args.batch_sizes)
    if not args.no_diagnostics and device.type == "cpu":
        out["diagnostics"] = diagnostics(copilots, args, sync)
    out["cpu"] += f", {os.getloadavg()[0]:.2f} at end"
    return out


def _version(name: str) -> str:
    from importlib import metadata

    try:
        return metadata.version(name)
    except metadata.PackageNotFoundError:
        return "not installed"


if __name__ == "__main__":
    main()
