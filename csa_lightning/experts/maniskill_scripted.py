"""Closed-loop scripted experts for the ManiSkill tasks, acting from privileged simulator state.

`PegInsertionExpert` (PegInsertionSide-v1) and `PlugChargerExpert` (PlugCharger-v1) map
``(observation, goal, privileged) -> action`` for a batch, where ``privileged`` is the float32[B, 40]
layout of `csa_lightning.envs.maniskill_privileged` (TCP pose, gripper opening, object pose,
object goal pose, hole pose, object size, clearance, is_grasped, TCP velocities). ``observation``
and ``goal`` are accepted for interface compatibility and not used. Pure torch, batched, no Python
loop over envs (works on CUDA tensors too); `act()` also returns the inferred phase per env.

Actions are ``pd_ee_delta_pose``: ``a[:3]`` in [-1, 1] moves the TCP target by ``0.1 * a`` metres
in the world (== robot base) frame; ``a[3:6]`` rotates it by the XYZ Euler angles ``-0.1 * a``
(note the sign) in the world frame (``q_new = dq * q``); ``a[6]`` is the gripper (+1 open, -1
closed). The PD-driven arm reaches only ~40 % of a commanded delta per step (~0.04 m or
~0.04 rad per step at saturation), which bounds the episode length (~50 steps).

No state is stored between calls: every call infers the phase (`PHASES`) from the current state,
so the expert can take over from any state (surrogate pilots call it after corrupted actions):

1. not grasped: ``reach`` the pre-grasp 8 cm above the grasp point (rising first when low and
   off target), yaw-aligned, gripper open; ``descend`` once above it (the xy tolerance shrinks with
   height, so there is no descend / reach toggling); ``close`` at the grasp point; when the
   fingers closed past the object (missed), open and retry.
   Peg: top-down grasp behind the centre (max(5 cm, L/2 + 1 cm) toward the tail; slid toward the
   robot when the grasp point is farther than 0.78 m from the base, where top-down IK fails).
   Charger: top-down grasp of the base centre, the hand tilted 15 deg back about the finger axis
   (otherwise the hand / wrist camera hits the floating receptacle).
2. grasped: ``slow_lift`` (first 8 mm straight up, no rotation, so the object does not slip),
   ``lift`` (up to the goal height while low and far), then move the object with the *measured*
   object-in-hand transform (``T_target = D * P^-1 * T`` for a desired object pose ``D``) to a
   ``far_standoff`` on the hole axis, then a ``near_standoff`` (never retreating while outside),
   then ``push`` along the axis (fast up to the face, then ``insert_step`` per step) once the tip
   and the body are laterally / angularly aligned (tolerance relaxed with the distance to the
   face). Lateral errors get a gain scheduled from ``gain_far`` (>= 2 cm) to ``gain_near`` (0)
   to beat the PD controller's lag.
3. ``back_off``: when the tip is inside the hole but off-axis beyond the clearance, or stalled
   (TCP speed < 5 mm/s short of the target), retreat to the near stand-off and re-align.

Code: the phase logic shared by both tasks is `InsertionExpert`
(`csa_lightning.experts.maniskill_scripted_controller`), the pose maths
`csa_lightning.experts.maniskill_scripted_geometry`; this module holds the two task experts (their
grasps) and the TensorDictModule factories.

Clean-expert results (100 seeded episodes, seeds 0-99 / 100-199, physx_cpu): peg 99 % / 98 %
(~53 steps), charger 100 % / 100 % (~49 steps). Known peg failures: the forearm (panda_link5)
touching a tall box on low holes, or the peg slipping in the fingers.
"""

from __future__ import annotations

import math

import torch
from mani_skill.utils.geometry.rotation_conversions import quaternion_raw_multiply
from tensordict.nn import TensorDictModule
from torch import Tensor

from csa_lightning.envs.maniskill import task_name
from csa_lightning.envs.maniskill_privileged import PRIV_OBJ, PRIV_SIZE, PRIV_TCP, ROBOT_BASE_XY
from csa_lightning.experts.maniskill_scripted_controller import InsertionExpert, pose_field
from csa_lightning.experts.maniskill_scripted_geometry import (
    basis_vector,
    horizontal_x_axis,
    quat_apply,
    top_grasp_across,
)


class PegInsertionExpert(InsertionExpert):
    """Scripted expert for PegInsertionSide-v1 (grasp the peg behind its centre, insert the head)."""

    # the peg's values of `InsertionExpert`'s parameters (keyword arguments still override them)
    TUNING = {"gain_near": 4.0, "insert_step": 0.02, "fine_tol": 0.0025, "jam_tol": 0.003}

    def __init__(self, grasp_back: float = 0.05, grasp_extra: float = 0.01, min_grasp_back: float = 0.045,
                 reach_radius: float = 0.78, wrist_away: bool = False, **kwargs):
        super().__init__(**{**self.TUNING, **kwargs})
        self.grasp_back, self.grasp_extra, self.min_grasp_back = grasp_back, grasp_extra, min_grasp_back
        self.reach_radius, self.wrist_away = reach_radius, wrist_away

    def grasp_pose(self, priv: Tensor) -> tuple[Tensor, Tensor, Tensor]:
        obj_p, obj_q = pose_field(priv, PRIV_OBJ)
        half = priv[:, PRIV_SIZE]
        length, radius = half[:, 0], half[:, 1]
        px_h = horizontal_x_axis(obj_q)
        back = torch.minimum(torch.clamp(length / 2 + self.grasp_extra, min=self.grasp_back), length - 0.02)
        # far from the robot (top-down grasps fail IK beyond ~0.75 m): slide the grasp point along
        # the tail half toward the robot base
        base = obj_p.new_tensor(ROBOT_BASE_XY)
        u = -px_h[:, :2]  # tail direction
        dist = torch.linalg.norm(obj_p[:, :2] + back[:, None] * u - base, dim=-1)
        s_best = ((base - obj_p[:, :2]) * u).sum(-1)
        s_best = torch.minimum(torch.maximum(s_best, torch.full_like(s_best, self.min_grasp_back)), length - 0.015)
        back = torch.where(dist > self.reach_radius, s_best, back)
        g_p = obj_p - back[:, None] * px_h
        g_p[:, 2] = obj_p[:, 2]
        g_q = top_grasp_across(px_h, pose_field(priv, PRIV_TCP)[1], px_h if self.wrist_away else None)
        return g_p, g_q, 2 * radius

    def tip_length(self, priv: Tensor) -> Tensor:
        return priv[:, PRIV_SIZE][:, 0]


class PlugChargerExpert(InsertionExpert):
    """Scripted expert for PlugCharger-v1 (grasp the charger base, push the prongs in)."""

    PRONG_LENGTH = 0.016

    # the charger's values of `InsertionExpert`'s parameters (keyword arguments still override them)
    TUNING = {"fine_tol": 0.0004, "fine_ang_tol": 0.01, "jam_tol": 0.001, "jam_ang_tol": 0.03,
              "insert_step": 0.005, "insert_target": 0.002, "inside_radius": 0.015}

    def __init__(self, grasp_back: float = 0.0, grasp_tilt: float = 0.26, **kwargs):
        super().__init__(**{**self.TUNING, **kwargs})
        self.grasp_back, self.grasp_tilt = grasp_back, grasp_tilt

    def grasp_pose(self, priv: Tensor) -> tuple[Tensor, Tensor, Tensor]:
        obj_p, obj_q = pose_field(priv, PRIV_OBJ)
        half = priv[:, PRIV_SIZE]
        off = torch.zeros_like(obj_p)
        off[:, 0] = -half[:, 0] - self.grasp_back
        g_p = obj_p + quat_apply(obj_q, off)
        px = horizontal_x_axis(obj_q)
        g_q = top_grasp_across(px, pose_field(priv, PRIV_TCP)[1])
        if self.grasp_tilt:
            # lean the hand (and its camera on the TCP's +x side, here toward the receptacle) back
            half_t = 0.5 * self.grasp_tilt
            tilt = g_q.new_tensor([math.cos(half_t), 0.0, math.sin(half_t), 0.0]).expand_as(g_q)
            x_axis = quat_apply(g_q, basis_vector(px, 0))
            sign = torch.where((x_axis * px).sum(-1, keepdim=True) >= 0, 1.0, -1.0)
            tilt = torch.cat((tilt[:, :1], tilt[:, 1:] * sign), dim=-1)
            g_q = quaternion_raw_multiply(g_q, tilt)
        return g_p, g_q, 2 * half[:, 1]

    def tip_length(self, priv: Tensor) -> Tensor:
        return torch.full_like(priv[:, 0], self.PRONG_LENGTH)


def _as_module(expert: InsertionExpert) -> TensorDictModule:
    return TensorDictModule(expert, in_keys=["observation", "goal", "privileged"], out_keys=["action"])


def make_peg_scripted_expert(**kwargs) -> TensorDictModule:
    """`PegInsertionExpert(**kwargs)` as a TensorDictModule: (observation, goal, privileged) -> action."""
    return _as_module(PegInsertionExpert(**kwargs))


def make_charger_scripted_expert(**kwargs) -> TensorDictModule:
    """`PlugChargerExpert(**kwargs)` as a TensorDictModule: (observation, goal, privileged) -> action."""
    return _as_module(PlugChargerExpert(**kwargs))


def make_maniskill_scripted_expert(task: str, **kwargs) -> TensorDictModule:
    """Scripted expert for "peg" / "charger" (or the ManiSkill env ids)."""
    try:
        key = task_name(task)
    except ValueError:
        raise ValueError(f"no scripted ManiSkill expert for task {task!r}") from None
    return make_peg_scripted_expert(**kwargs) if key == "peg" else make_charger_scripted_expert(**kwargs)


__all__ = [
    "InsertionExpert",
    "PegInsertionExpert",
    "PlugChargerExpert",
    "make_charger_scripted_expert",
    "make_maniskill_scripted_expert",
    "make_peg_scripted_expert",
]
