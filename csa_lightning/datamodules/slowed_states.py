"""Slowed states: expert transitions whose joint velocities are scaled down (issue 14, the slow pilot).

A slow operator (the paper's slow surrogate, (1 - eps) * expert action) drives the arm along the
expert's path at a fraction of its speed, so its states carry joint velocities the expert's data
never shows. A copilot trained on the expert's states alone reads them as the expert's pause
before a grasp and answers with a pause: assistance then slows the arm further (README, issue 14).

`slow_down` shows the copilot those states during training: a random `fraction` of the states in
each training batch get their velocity entries multiplied by a factor drawn from U(0, 1); every
other entry, and the action label, stay as collected. The next state's velocities get the same
factor, so the intent direction d(s, s_n) keeps the real transition's position change. The label
is the expert's action at the unslowed state: it is the action a slowed state still calls for, up
to the scripted expert's velocity damping term (experts/maniskill_scripted_controller.py, which
the data does not let us recompute). Only the teacher and the student train on slowed states;
the forward model must learn real dynamics and does not.
"""

from __future__ import annotations

from typing import Mapping, Sequence

import torch
from torch import Tensor

# What a ManiSkill flat state observation holds at 9..17 (qpos 9, then qvel 9; envs/maniskill.py)
from csa_lightning.envs.maniskill import JOINT_VELOCITY_DIMS as MANISKILL_VELOCITY_DIMS

# env name -> the state entries that are velocities, for the tasks this package ships
KNOWN_VELOCITY_DIMS: dict[str, tuple[int, ...]] = {"peg": MANISKILL_VELOCITY_DIMS, "charger": MANISKILL_VELOCITY_DIMS}


def resolve_velocity_dims(env: str, given: Sequence[int] | None, state_dim: int) -> tuple[int, ...]:
    """The state entries to slow down: `given`, else the env's known ones; checked against `state_dim`."""
    if given is None:
        if env not in KNOWN_VELOCITY_DIMS:
            raise ValueError(
                f"slowed states need to know which state entries of env {env!r} are velocities: set "
                f"data.velocity_dims (known for {sorted(KNOWN_VELOCITY_DIMS)})"
            )
        dims = KNOWN_VELOCITY_DIMS[env]
    else:
        dims = tuple(int(d) for d in given)
    if not dims or len(set(dims)) != len(dims) or any(not 0 <= d < state_dim for d in dims):
        raise ValueError(f"velocity_dims must be distinct state indices in [0, {state_dim}), got {list(dims)}")
    return dims


def check_fraction(fraction: float) -> float:
    fraction = float(fraction)
    if not 0.0 <= fraction <= 1.0:
        raise ValueError(f"slowed_state_fraction must be in [0, 1] (the share of training states slowed down), got {fraction}")
    return fraction


def slow_down(batch: Mapping[str, Tensor], dims: Sequence[int], fraction: float, generator: torch.Generator) -> dict[str, Tensor]:
    """A copy of `batch` whose rows, each with probability `fraction`, have their `dims` entries of
    ``observation`` and ``next_observation`` scaled by one factor c ~ U(0, 1) per row."""
    out = dict(batch)
    if fraction <= 0.0:
        return out
    rows = batch["observation"].shape[0]
    chosen = torch.rand(rows, generator=generator) < fraction
    factor = torch.where(chosen, torch.rand(rows, generator=generator), torch.ones(rows))
    index = torch.as_tensor(list(dims), dtype=torch.long)
    for key in ("observation", "next_observation"):
        x = batch[key].clone()
        x[:, index] = x[:, index] * factor.to(x.dtype)[:, None]
        out[key] = x
    return out


__all__ = ["KNOWN_VELOCITY_DIMS", "check_fraction", "resolve_velocity_dims", "slow_down"]
