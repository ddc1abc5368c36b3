"""Slowed states: expert transitions as a slower operator would reach them (issue 14, the slow pilot).

A slow operator (the paper's slow surrogate, c * expert action with c = 1 - eps) drives the arm along
the expert's path at a fraction of its speed, and its gripper command is scaled too, so its open
fingers stop where the scaled command's position target holds them. Its states carry joint
velocities and finger openings the expert's data never shows. A copilot trained on the expert's
states alone reads them as the expert's pause before a grasp, or as a grasp under way, and answers
with a pause or a flipped gripper (docs/issue14.md, "Slowed training states").

`slow_down` shows the copilot those states during training: a random `fraction` of the states in
each training batch get a factor c ~ U(0, 1); their velocity entries are multiplied by c and, where
the gripper is known (`GripperTargets`), each finger is held no wider than the target of the open
command c (a closed or closing finger is left as it is). Every other entry, and the action label,
stay as collected. The next state gets the same c, so the intent direction d(s, s_n) keeps the real
transition's arm motion. The label is the expert's action at the unslowed state: the action a
slowed state still calls for, up to the scripted expert's velocity damping term
(experts/maniskill_scripted_controller.py; the data does not let us recompute it). Only the
teacher and the student train on slowed states; the forward model must learn real dynamics.
"""

from __future__ import annotations

from typing import Mapping, NamedTuple, Sequence

import torch
from torch import Tensor

from csa_lightning.envs.maniskill import FINGER_DIMS, GRIPPER_TARGET_RANGE, JOINT_VELOCITY_DIMS


class GripperTargets(NamedTuple):
    """Where a position-controlled gripper's fingers sit in the state, and the finger position targets
    of the gripper actions -1 and +1 (the action maps linearly in between)."""

    dims: tuple[int, ...]
    closed: float
    open: float

    def open_target(self, command: Tensor) -> Tensor:
        """The finger target of the gripper action `command` in [-1, 1]."""
        return self.closed + (command + 1.0) / 2.0 * (self.open - self.closed)


# env name -> the state entries that are velocities / the gripper, for the tasks this package ships
KNOWN_VELOCITY_DIMS: dict[str, tuple[int, ...]] = {"peg": JOINT_VELOCITY_DIMS, "charger": JOINT_VELOCITY_DIMS}
KNOWN_GRIPPERS: dict[str, GripperTargets] = {task: GripperTargets(FINGER_DIMS, *GRIPPER_TARGET_RANGE) for task in ("peg", "charger")}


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


def slowed(x: Tensor, dims: Sequence[int], factor: Tensor, gripper: GripperTargets | None = None,
           rows: Tensor | None = None) -> Tensor:
    """A copy of states `x` [B, S] with each row's `dims` scaled by its `factor` [B] and, with a
    `gripper`, its fingers capped at `gripper.open_target(factor)`; only `rows` (a bool mask; default
    all) are changed."""
    rows = torch.ones(x.shape[0], dtype=torch.bool) if rows is None else rows
    factor = torch.where(rows, factor, torch.ones_like(factor))
    out = x.clone()
    index = torch.as_tensor(list(dims), dtype=torch.long)
    out[:, index] = out[:, index] * factor.to(x.dtype)[:, None]
    if gripper is not None:
        fingers = torch.as_tensor(gripper.dims, dtype=torch.long)
        cap = torch.where(rows, gripper.open_target(factor), torch.full_like(factor, float("inf"))).to(x.dtype)
        out[:, fingers] = torch.minimum(out[:, fingers], cap[:, None])
    return out


def slow_down(batch: Mapping[str, Tensor], dims: Sequence[int], fraction: float, generator: torch.Generator,
              gripper: GripperTargets | None = None) -> dict[str, Tensor]:
    """A copy of `batch` whose rows, each with probability `fraction`, get one factor c ~ U(0, 1): their
    ``observation`` and ``next_observation`` become `slowed(..., c)`."""
    out = dict(batch)
    if fraction <= 0.0:
        return out
    n = batch["observation"].shape[0]
    chosen = torch.rand(n, generator=generator) < fraction
    factor = torch.rand(n, generator=generator)
    for key in ("observation", "next_observation"):
        out[key] = slowed(batch[key], dims, factor, gripper, chosen)
    return out


__all__ = ["GripperTargets", "KNOWN_GRIPPERS", "KNOWN_VELOCITY_DIMS", "check_fraction", "resolve_velocity_dims", "slow_down", "slowed"]
