"""How a student treats the slow pilot's action on dataset states, with and without slowed states; JSON.

    CSA_NUM_THREADS=1 .venv/bin/python bench/slowed_state_check.py --config conf/peg.yaml \
        --checkpoint runs/peg/student/checkpoints/best.ckpt --alphas 0.1,0.2,0.3,0.4

No simulator: `--rows` random transitions of the config's dataset, the slow pilot's action
c * a_expert (c = 1 - eps, the config's slow eps), and the state as the expert saw it or slowed
with the same c (`csa_lightning.datamodules.slowed_states.slow_down` at fraction 1, the factor
fixed to c: velocities times c, open fingers at the slowed open command). Per copilot (CSA,
CSA-dagger), state and alpha: the mean |copilot action - expert action| over the six arm dims (the
pilot's own: (1 - c) * mean |a_expert|), the share of rows whose gripper sign is the expert's, and
the median of |arm action| / |expert arm action|. Why: a copilot that treats slowed states as the
expert's would pull the slow action toward the expert's on both (docs/issue14.md, "Slowed training states").
"""

from __future__ import annotations

import argparse
import json
import os
import sys

import torch

sys.path.insert(0, os.path.dirname(os.path.dirname(os.path.abspath(__file__))))

from csa_lightning.copilots.csa import CSACopilot  # noqa: E402
from csa_lightning.datamodules.collection import read_metadata  # noqa: E402
from csa_lightning.datamodules.integrity import load_dataset  # noqa: E402
from csa_lightning.datamodules.slowed_states import KNOWN_GRIPPERS, resolve_velocity_dims, slowed  # noqa: E402
from csa_lightning.pipeline import Pipeline  # noqa: E402
from csa_lightning.seeds import derived_seed  # noqa: E402

ARM, GRIPPER = slice(0, 6), 6


def slowed_states(state: torch.Tensor, env: str, c: float) -> torch.Tensor:
    """Every row slowed by the one factor c, as `slow_down` slows the rows it picks."""
    dims = resolve_velocity_dims(env, None, state.shape[1])
    return slowed(state, dims, torch.full((state.shape[0],), c), KNOWN_GRIPPERS.get(env))


def measure(copilot: CSACopilot, state: torch.Tensor, user: torch.Tensor, expert: torch.Tensor, alpha: float) -> dict:
    out = torch.as_tensor(copilot.act(state.numpy(), user.numpy(), alpha))
    ratio = out[:, ARM].norm(dim=1) / expert[:, ARM].norm(dim=1).clamp_min(1e-3)
    return {"arm_error": round((out[:, ARM] - expert[:, ARM]).abs().mean().item(), 4),
            "gripper_sign_as_expert": round((torch.sign(out[:, GRIPPER]) == torch.sign(expert[:, GRIPPER])).float().mean().item(), 4),
            "arm_magnitude_ratio_median": round(ratio.median().item(), 3)}


def main() -> None:
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--config", required=True, help="a ManiSkill pipeline config (its dataset and slow eps)")
    p.add_argument("--checkpoint", required=True, help="a ConsistencyStudent checkpoint")
    p.add_argument("--alphas", default="0.1,0.2,0.3,0.4")
    p.add_argument("--rows", type=int, default=4000)
    a = p.parse_args()
    torch.set_num_threads(1)
    pipe = Pipeline(a.config)
    task, path = pipe.task, pipe.data["path"]
    data = load_dataset(path, read_metadata(path))
    rows = torch.randperm(len(data["action"]), generator=torch.Generator().manual_seed(derived_seed("slowed_state_check", pipe.seed)))[: a.rows]
    state, expert = data["observation"][rows].clone(), data["action"][rows].clone()
    c = 1.0 - task.eps["slow"]
    user = c * expert
    out = {"env": task.env, "checkpoint": a.checkpoint, "slow_eps": task.eps["slow"], "rows": len(rows),
           "pilot_arm_error": round((user[:, ARM] - expert[:, ARM]).abs().mean().item(), 4), "copilots": {}}
    for name, dagger in (("csa", False), ("csa-dagger", True)):
        copilot = CSACopilot.from_checkpoint(a.checkpoint, dagger=dagger)
        out["copilots"][name] = {
            label: {str(alpha): measure(copilot, s, user, expert, alpha) for alpha in map(float, a.alphas.split(","))}
            for label, s in (("expert_states", state), ("slowed_states", slowed_states(state, task.env, c)))
        }
    print(json.dumps(out, indent=1))


if __name__ == "__main__":
    main()
