"""Training throughput of each stage (samples/s) and collection rate (transitions/s), as JSON.

    .venv/bin/python bench/throughput.py [--batch 4096] [--steps 30] [--threads 1]

Stages run one optimiser step at a time on random batches of the lander's dims (state 8, action 2)
with the default architectures, outside Lightning (its per-step overhead is small at these batch
sizes); collection runs the heuristic expert through the TorchRL Collector into a temporary folder.
"""

from __future__ import annotations

import argparse
import json
import os
import platform
import tempfile
import time

import torch

from csa_lightning.modules import ConsistencyStudent, EDMTeacher, ForwardModel


def silence(module) -> None:
    module.log = lambda *a, **k: None
    module.log_dict = lambda *a, **k: None
    if hasattr(module, "log_buckets"):
        module.log_buckets = lambda *a, **k: None


def time_steps(module, batch, steps: int, warmup: int = 3) -> float:
    params = [p for p in module.parameters() if p.requires_grad]
    opt = torch.optim.RAdam(params, lr=1e-4)
    for i in range(warmup + steps):
        if i == warmup:
            t0 = time.perf_counter()
        loss = module.training_step(batch, i)
        opt.zero_grad(set_to_none=True)
        loss.backward()
        opt.step()
        if hasattr(module, "on_train_batch_end"):
            module.on_train_batch_end(None, batch, i)
    return (time.perf_counter() - t0) / steps


def main() -> None:
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--batch", type=int, default=4096)
    p.add_argument("--steps", type=int, default=30)
    p.add_argument("--threads", type=int, default=1)
    p.add_argument("--collect", type=int, default=20000, help="transitions to collect (0 skips)")
    args = p.parse_args()
    torch.set_num_threads(args.threads)
    torch.manual_seed(0)
    b = args.batch
    batch = {"observation": torch.randn(b, 8), "action": torch.rand(b, 2) * 2 - 1, "next_observation": torch.randn(b, 8)}
    out = {"cpu": f"{platform.machine()}, {os.cpu_count()} cores", "torch_threads": torch.get_num_threads(), "batch": b, "stages": {}}
    with tempfile.TemporaryDirectory() as tmp:
        teacher = EDMTeacher(8, 2)
        silence(teacher)
        dt = time_steps(teacher, batch, args.steps)
        out["stages"]["teacher"] = {"ms_per_step": round(dt * 1e3, 2), "samples_per_s": round(b / dt)}
        forward = ForwardModel(8, 2)
        silence(forward)
        dt = time_steps(forward, batch, args.steps)
        out["stages"]["forward"] = {"ms_per_step": round(dt * 1e3, 2), "samples_per_s": round(b / dt)}
        import lightning as L

        ckpt = os.path.join(tmp, "teacher.ckpt")
        trainer = L.Trainer(max_steps=0, logger=False, enable_checkpointing=False, enable_progress_bar=False)
        trainer.strategy.connect(teacher)
        trainer.save_checkpoint(ckpt)
        student = ConsistencyStudent(ckpt)
        silence(student)
        dt = time_steps(student, batch, args.steps)
        out["stages"]["student"] = {"ms_per_step": round(dt * 1e3, 2), "samples_per_s": round(b / dt)}
        if args.collect:
            from csa_lightning.datamodules import collect

            t0 = time.perf_counter()
            collect(os.path.join(tmp, "data"), num_transitions=args.collect, num_envs=16, progress=False)
            dt = time.perf_counter() - t0
            out["collection"] = {"transitions": args.collect, "seconds": round(dt, 2), "transitions_per_s": round(args.collect / dt)}
    print(json.dumps(out, indent=2))


if __name__ == "__main__":
    main()
