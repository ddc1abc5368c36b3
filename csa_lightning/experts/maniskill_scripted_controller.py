"""The phase logic shared by the scripted ManiSkill experts (see `csa_lightning.experts.maniskill_scripted`).

`InsertionExpert` maps the privileged state (layout: `csa_lightning.envs.maniskill_privileged`)
to a ``pd_ee_delta_pose`` action: grasp -> lift -> align -> insert, with the phase re-inferred from
the state on every call. A task subclass supplies the grasp (`grasp_pose`) and the object's
leading tip (`tip_length`).
"""

from __future__ import annotations

import torch
from torch import Tensor, nn

from csa_lightning.envs.maniskill_privileged import (
    PRIV_GOAL,
    PRIV_GRASPED,
    PRIV_GRIPPER,
    PRIV_OBJ,
    PRIV_SIZE,
    PRIV_TCP,
    PRIV_TCP_ANGVEL,
    PRIV_TCP_LINVEL,
)
from csa_lightning.experts.maniskill_scripted_geometry import (
    pose_inv,
    pose_mul,
    quat_apply,
    quat_to_rotvec,
    rotation_error,
)

CONTROL_DT = 0.05  # seconds per env step (ManiSkill control_freq 20 Hz)
POS_SCALE = 0.1  # metres per unit action
ROT_SCALE = -0.1  # radians per unit action (sign inverted by ManiSkill)


def pose_field(priv: Tensor, field: slice) -> tuple[Tensor, Tensor]:
    """(position [B, 3], quaternion [B, 4]) of a pose field of the privileged state."""
    pose = priv[:, field]
    return pose[:, :3], pose[:, 3:7]


class InsertionExpert(nn.Module):
    """Shared grasp -> lift -> align -> insert logic; subclasses define the grasp and geometry."""

    def __init__(
        self,
        gain_far: float = 1.0,
        gain_near: float = 2.0,
        rot_gain_far: float = 1.0,
        rot_gain_near: float = 2.0,
        pregrasp_height: float = 0.08,
        grasp_xy_tol: float = 0.008,
        grasp_yaw_tol: float = 0.1,
        grasp_pos_tol: float = 0.008,
        far_standoff: float = 0.04,
        near_standoff: float = 0.01,
        coarse_tol: float = 0.01,
        coarse_ang_tol: float = 0.1,
        fine_tol: float = 0.002,
        fine_ang_tol: float = 0.02,
        jam_tol: float = 0.004,
        jam_ang_tol: float = 0.05,
        insert_step: float = 0.01,
        insert_target: float = 0.005,
        lift_clearance: float = 0.03,
        damping: float = 0.0,
        rot_damping: float = 0.0,
        stall_speed: float = 0.005,
        stall_margin: float = 0.004,
        slow_lift_height: float = 0.008,
        slow_lift_speed: float = 0.02,
        descend_xy_slope: float = 0.15,
        approach_step: float = 0.03,
        fine_slope: float = 0.1,
        fine_ang_slope: float = 1.0,
        inside_radius: float = 0.03,
    ):
        super().__init__()
        self.gain_far = gain_far
        self.gain_near = gain_near
        self.rot_gain_far = rot_gain_far
        self.rot_gain_near = rot_gain_near
        self.pregrasp_height = pregrasp_height
        self.grasp_xy_tol = grasp_xy_tol
        self.grasp_yaw_tol = grasp_yaw_tol
        self.grasp_pos_tol = grasp_pos_tol
        self.far_standoff = far_standoff
        self.near_standoff = near_standoff
        self.coarse_tol = coarse_tol
        self.coarse_ang_tol = coarse_ang_tol
        self.fine_tol = fine_tol
        self.fine_ang_tol = fine_ang_tol
        self.jam_tol = jam_tol
        self.jam_ang_tol = jam_ang_tol
        self.insert_step = insert_step
        self.insert_target = insert_target
        self.lift_clearance = lift_clearance
        self.damping = damping
        self.rot_damping = rot_damping
        self.stall_speed = stall_speed
        self.stall_margin = stall_margin
        self.slow_lift_height = slow_lift_height
        self.slow_lift_speed = slow_lift_speed
        self.descend_xy_slope = descend_xy_slope
        self.approach_step = approach_step
        self.fine_slope = fine_slope
        self.fine_ang_slope = fine_ang_slope
        self.inside_radius = inside_radius

    def extra_repr(self) -> str:
        keys = ("gain_near", "rot_gain_near", "fine_tol", "fine_ang_tol", "insert_step", "pregrasp_height")
        return ", ".join(f"{k}={getattr(self, k)}" for k in keys)

    # --- task-specific -------------------------------------------------------------------
    def grasp_pose(self, priv: Tensor) -> tuple[Tensor, Tensor, Tensor]:
        """(TCP grasp position, TCP grasp quaternion, object thickness across the fingers)."""
        raise NotImplementedError

    def tip_length(self, priv: Tensor) -> Tensor:
        """Distance from the object origin to its leading tip along the object x axis, [B]."""
        raise NotImplementedError

    # --- control helpers -----------------------------------------------------------------
    def _gain(self, dist: Tensor, far: float, near: float, scale: float) -> Tensor:
        w = (1.0 - dist / scale).clamp(0.0, 1.0)
        return far + (near - far) * w

    def _move(
        self,
        tcp_p: Tensor,
        tcp_q: Tensor,
        tgt_p: Tensor,
        tgt_q: Tensor,
        lin_v: Tensor,
        ang_v: Tensor,
        pos_gain: bool = True,
    ) -> Tensor:
        """pd_ee_delta_pose arm action [B, 6] moving the TCP toward (tgt_p, tgt_q).

        Proportional on the pose error, damped by the TCP velocity (the PD-driven arm keeps moving
        after each step: subtract `damping * v * dt` from the commanded displacement)."""
        dp = tgt_p - tcp_p
        dist = torch.linalg.norm(dp, dim=-1, keepdim=True)
        k = self._gain(dist, self.gain_far, self.gain_near, 0.02) if pos_gain else 1.0
        cmd = dp * k - self.damping * lin_v * CONTROL_DT
        a_pos = cmd / POS_SCALE
        m = a_pos.abs().amax(dim=-1, keepdim=True).clamp_min(1.0)
        a_pos = a_pos / m
        w = rotation_error(tgt_q, tcp_q)
        ang = torch.linalg.norm(w, dim=-1, keepdim=True)
        rcmd = w * self._gain(ang, self.rot_gain_far, self.rot_gain_near, 0.05) - self.rot_damping * ang_v * CONTROL_DT
        a_rot = rcmd / ROT_SCALE
        n = torch.linalg.norm(a_rot, dim=-1, keepdim=True).clamp_min(1.0)
        a_rot = a_rot / n
        return torch.cat((a_pos, a_rot), dim=-1)

    # --- main ----------------------------------------------------------------------------
    PHASES = ("reach", "descend", "close", "slow_lift", "lift", "far_standoff", "near_standoff", "push", "back_off")

    @torch.no_grad()
    def forward(self, observation: Tensor, goal: Tensor, privileged: Tensor) -> Tensor:  # noqa: ARG002
        return self.act(privileged)[0]

    @torch.no_grad()
    def act(self, privileged: Tensor) -> tuple[Tensor, Tensor]:
        """(action [B, 7], phase index [B] into `PHASES`) from the privileged state alone."""
        priv = privileged.float()
        tcp_p, tcp_q = pose_field(priv, PRIV_TCP)
        width = priv[:, PRIV_GRIPPER]
        obj_p, obj_q = pose_field(priv, PRIV_OBJ)
        goal_p, goal_q = pose_field(priv, PRIV_GOAL)
        grasped_flag = priv[:, PRIV_GRASPED] > 0.5
        lin_v, ang_v = priv[:, PRIV_TCP_LINVEL], priv[:, PRIV_TCP_ANGVEL]

        # ---------------- not grasped: reach / descend / close ----------------
        g_p, g_q, thick = self.grasp_pose(priv)
        pre_p = g_p.clone()
        pre_p[:, 2] = pre_p[:, 2] + self.pregrasp_height
        d_xy = torch.linalg.norm(tcp_p[:, :2] - g_p[:, :2], dim=-1)
        d_3 = torch.linalg.norm(tcp_p - g_p, dim=-1)
        yaw_err = torch.linalg.norm(rotation_error(g_q, tcp_q), dim=-1)
        # the xy tolerance shrinks while descending (no toggling between descend and pre-grasp)
        height = (tcp_p[:, 2] - g_p[:, 2]).clamp(0.0, self.pregrasp_height)
        aligned_above = (d_xy < self.grasp_xy_tol + self.descend_xy_slope * height) & (yaw_err < self.grasp_yaw_tol)
        at_grasp = (d_3 < self.grasp_pos_tol) & (yaw_err < self.grasp_yaw_tol)
        missed = width < thick - 0.006  # fingers closed past the object
        # object held between the fingers (also accepts a grasp not yet flagged by contacts)
        grasped = grasped_flag & (width > thick - 0.01) & (width < thick + 0.01)

        # reach target: pre-grasp when not aligned, grasp when aligned above
        reach_p = torch.where(aligned_above[:, None], g_p, pre_p)
        low_and_far = (tcp_p[:, 2] < g_p[:, 2] + 0.5 * self.pregrasp_height) & (d_xy > 2 * self.grasp_xy_tol)
        rise_p = tcp_p.clone()
        rise_p[:, 2] = pre_p[:, 2]
        reach_p = torch.where(low_and_far[:, None], rise_p, reach_p)
        reach_act = self._move(tcp_p, tcp_q, reach_p, g_q, lin_v, ang_v)
        grip_open = torch.ones_like(width)
        close_now = at_grasp & ~missed
        reach_grip = torch.where(close_now, -grip_open, grip_open)
        # while closing, hold the pose
        reach_act = torch.where(close_now[:, None], self._move(tcp_p, tcp_q, g_p, g_q, lin_v, ang_v) * 0.5, reach_act)

        # ---------------- grasped: lift / align / insert ----------------
        # object pose in the goal frame (goal x = insertion axis, the hole face at x = tip length)
        gi_p, gi_q = pose_inv(goal_p, goal_q)
        c_p, c_q = pose_mul(gi_p, gi_q, obj_p, obj_q)
        tip = self.tip_length(priv)
        tip_vec = torch.zeros_like(c_p)
        tip_vec[:, 0] = tip
        t_p = c_p + quat_apply(c_q, tip_vec)  # object tip in the goal frame
        lat_c = torch.linalg.norm(c_p[:, 1:], dim=-1)
        lat_t = torch.linalg.norm(t_p[:, 1:], dim=-1)
        lat = torch.maximum(lat_c, lat_t)
        ang = torch.linalg.norm(quat_to_rotvec(c_q), dim=-1)
        inside = (t_p[:, 0] > 0.0) & (lat_t < self.inside_radius)  # the tip has entered the hole
        # the fine tolerance is needed at the face only: relax it with the tip's distance to the face
        gap = (-t_p[:, 0]).clamp_min(0.0)
        fine = (lat < self.fine_tol + self.fine_slope * gap) & (ang < self.fine_ang_tol + self.fine_ang_slope * gap)
        coarse = (lat < self.coarse_tol) & (ang < self.coarse_ang_tol)
        speed = torch.linalg.norm(lin_v, dim=-1)
        misaligned_inside = inside & ((lat_t > self.jam_tol) | (ang > self.jam_ang_tol))
        stalled = inside & (speed < self.stall_speed) & (c_p[:, 0] < self.insert_target - self.stall_margin)
        jammed = misaligned_inside | stalled

        near_x = -(tip + self.near_standoff)
        far_x = -(tip + self.far_standoff)
        # coarse: go to the near stand-off, but never retreat while outside (hold x, fix laterally)
        tx = torch.where(coarse, torch.maximum(near_x, c_p[:, 0]), far_x)
        push = (fine & ~inside) | (inside & ~jammed)
        tx = torch.where(push, torch.full_like(tx, self.insert_target), tx)
        tx = torch.where(jammed, near_x, tx)
        # axial motion: fast far away, at most `insert_step` per step when pushing
        dx = tx - c_p[:, 0]
        step = torch.where(inside, torch.full_like(dx, self.insert_step), torch.full_like(dx, self.approach_step))
        # outside the hole: fast up to the face, then `insert_step`
        step = torch.where(inside, step, torch.minimum(step, (-t_p[:, 0]).clamp_min(0.0) + self.insert_step))
        dx = torch.where(push, torch.minimum(dx, step), dx)
        # lateral correction with a high gain near the axis (the PD arm lags small commands)
        k_lat = self._gain(lat, self.gain_far, self.gain_near, 0.02)
        d_p = c_p.clone()
        d_p[:, 0] = c_p[:, 0] + dx
        d_p[:, 1:] = c_p[:, 1:] * (1.0 - k_lat[:, None])
        # beside the hole / receptacle (past its face but off the axis): first back out along the
        # axis without lateral motion
        beside = (t_p[:, 0] > -self.near_standoff) & ~inside & (lat > self.coarse_tol)
        d_p[:, 1:] = torch.where(beside[:, None], c_p[:, 1:], d_p[:, 1:])
        # desired object pose in the world: D = G * (d_p, identity)
        ident = torch.zeros_like(goal_q)
        ident[:, 0] = 1.0
        dw_p, dw_q = pose_mul(goal_p, goal_q, d_p, ident)
        # TCP target = D * P^-1 * T  (measured object-in-hand transform)
        pi_p, pi_q = pose_inv(obj_p, obj_q)
        h_p, h_q = pose_mul(pi_p, pi_q, tcp_p, tcp_q)
        tgt_p, tgt_q = pose_mul(dw_p, dw_q, h_p, h_q)
        # lift first while the object is low and far from the goal; the first centimetre slowly and
        # without rotation so that the object does not slip in the fingers
        rest_z = priv[:, PRIV_SIZE][:, 2]
        lifted = obj_p[:, 2] > rest_z + self.slow_lift_height
        low = obj_p[:, 2] < goal_p[:, 2].clamp(max=0.3) - self.lift_clearance
        far_from_goal = torch.linalg.norm(obj_p[:, :2] - dw_p[:, :2], dim=-1) > 0.05
        lift = low & far_from_goal
        lift_p = tcp_p.clone()
        lift_p[:, 2] = tcp_p[:, 2] + (goal_p[:, 2] - obj_p[:, 2])
        lift_p[:, :2] = tcp_p[:, :2] + 0.3 * (tgt_p[:, :2] - tcp_p[:, :2])
        tgt_p = torch.where(lift[:, None], lift_p, tgt_p)
        slow_p = tcp_p.clone()
        slow_p[:, 2] = tcp_p[:, 2] + self.slow_lift_speed
        tgt_p = torch.where(~lifted[:, None], slow_p, tgt_p)
        tgt_q = torch.where(~lifted[:, None], tcp_q, tgt_q)
        held_act = self._move(tcp_p, tcp_q, tgt_p, tgt_q, lin_v, ang_v, pos_gain=False)
        held_grip = -torch.ones_like(width)

        arm = torch.where(grasped[:, None], held_act, reach_act)
        grip = torch.where(grasped, held_grip, reach_grip)
        action = torch.cat((arm, grip[:, None]), dim=-1).clamp(-1.0, 1.0)

        phase_reach = torch.where(close_now, 2, torch.where(aligned_above & ~low_and_far, 1, 0))
        phase_held = torch.where(coarse, 6, 5)
        phase_held = torch.where(push, 7, phase_held)
        phase_held = torch.where(jammed, 8, phase_held)
        phase_held = torch.where(lift, 4, phase_held)
        phase_held = torch.where(~lifted, 3, phase_held)
        phase = torch.where(grasped, phase_held, phase_reach)
        return action, phase
