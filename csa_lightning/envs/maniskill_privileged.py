"""The privileged-state layout of the ManiSkill tasks: written by the env, read by the scripted experts.

``obs["privileged"]`` is float32[B, 40], the fixed-layout simulator state that
`csa_lightning.envs.maniskill.privileged_state` writes and
`csa_lightning.experts.maniskill_scripted` reads, independent of ManiSkill's flattening order.
All poses are world-frame ``(x, y, z, qw, qx, qy, qz)`` (robot base frame == world rotation).

======  ===========================================================================
index   content
======  ===========================================================================
0:7     TCP pose (``agent.tcp.pose``, panda_hand_tcp: z = approach, y = finger axis)
7       gripper opening (sum of the two finger joints, 0 .. 0.08 m)
8:15    object pose: peg centre / charger (frame at the plug's front face)
15:22   object goal pose: peg-centre pose with the head at the hole centre
        (``env.goal_pose``) / charger goal pose (``env.goal_pose``)
22:29   hole pose: ``box_hole_pose`` (x = insertion axis) / receptacle pose
29:32   object half size: peg (half length, radius, radius) / charger base half size
32      clearance: peg hole radius / charger single-side clearance (5e-4)
33      is_grasped (ManiSkill ``agent.is_grasping(obj)``: both fingers in contact), 0 / 1
34:37   TCP linear velocity (world, m/s)
37:40   TCP angular velocity (world, rad/s)
======  ===========================================================================

This module imports neither mani_skill nor sapien, so the experts can be used without them.
"""

from __future__ import annotations

from typing import Mapping

import numpy as np
import torch

# (name, width) in layout order; `PRIVILEGED_FIELDS` is the single definition of the table above
PRIVILEGED_FIELDS: tuple[tuple[str, int], ...] = (
    ("tcp_pose", 7),
    ("gripper_opening", 1),
    ("object_pose", 7),
    ("object_goal_pose", 7),
    ("hole_pose", 7),
    ("object_half_size", 3),
    ("clearance", 1),
    ("is_grasped", 1),
    ("tcp_linear_velocity", 3),
    ("tcp_angular_velocity", 3),
)


def _field_index() -> dict[str, int | slice]:
    """Column of each width-1 field, column slice of the others."""
    out: dict[str, int | slice] = {}
    start = 0
    for name, width in PRIVILEGED_FIELDS:
        out[name] = start if width == 1 else slice(start, start + width)
        start += width
    return out


PRIVILEGED_INDEX = _field_index()
PRIVILEGED_DIM = sum(width for _, width in PRIVILEGED_FIELDS)  # 40

PRIV_TCP = PRIVILEGED_INDEX["tcp_pose"]
PRIV_GRIPPER = PRIVILEGED_INDEX["gripper_opening"]
PRIV_OBJ = PRIVILEGED_INDEX["object_pose"]
PRIV_GOAL = PRIVILEGED_INDEX["object_goal_pose"]
PRIV_HOLE = PRIVILEGED_INDEX["hole_pose"]
PRIV_SIZE = PRIVILEGED_INDEX["object_half_size"]
PRIV_CLEARANCE = PRIVILEGED_INDEX["clearance"]
PRIV_GRASPED = PRIVILEGED_INDEX["is_grasped"]
PRIV_TCP_LINVEL = PRIVILEGED_INDEX["tcp_linear_velocity"]
PRIV_TCP_ANGVEL = PRIVILEGED_INDEX["tcp_angular_velocity"]

# Scene facts shared by the env (workspace crash test) and the experts (reach limits): both tasks
# place the Panda's base at (-0.615, 0, 0) in the world.
ROBOT_BASE_XY = (-0.615, 0.0)


def pack_privileged(fields: Mapping[str, torch.Tensor], n: int) -> torch.Tensor:
    """float32[n, PRIVILEGED_DIM] from one tensor per field (each reshaped to [n, width])."""
    missing = [name for name, _ in PRIVILEGED_FIELDS if name not in fields]
    if missing:
        raise KeyError(f"privileged fields missing: {missing}")
    parts = [(fields[name], width) for name, width in PRIVILEGED_FIELDS]
    if all(t.device.type == "cpu" and not t.requires_grad for t, _ in parts):
        # one NumPy concatenation instead of a float() and a reshape per field (the same float32 values)
        return torch.from_numpy(np.concatenate([t.numpy().astype(np.float32, copy=False).reshape(n, width) for t, width in parts], axis=1))
    return torch.cat([t.float().reshape(n, width) for t, width in parts], dim=1)
