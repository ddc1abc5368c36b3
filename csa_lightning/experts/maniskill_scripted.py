"""Closed-loop scripted experts for the ManiSkill tasks, acting from privileged simulator state.

`PegInsertionExpert` (PegInsertionSide-v1) and `PlugChargerExpert` (PlugCharger-v1) map
``(observation, goal, privileged) -> action`` for a batch, where ``privileged`` is the float32[B, 40]
layout documented in `csa_lightning.envs.maniskill` (TCP pose, gripper opening, object pose,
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

Clean-expert results (100 seeded episodes, seeds 0-99 / 100-199, physx_cpu): peg 99 % / 98 %
(~53 steps), charger 100 % / 100 % (~49 steps). Known peg failures: the forearm (panda_link5)
touching a tall box on low holes, or the peg slipping in the fingers.
"""

from __future__ import annotations

import math

import torch
from tensordict.nn import TensorDictModule
from torch import Tensor, nn

# privileged layout (duplicated from csa_lightning.envs.maniskill to avoid importing mani_skill)
PRIV_TCP = slice(0, 7)
PRIV_GRIPPER = 7
PRIV_OBJ = slice(8, 15)
PRIV_GOAL = slice(15, 22)
PRIV_HOLE = slice(22, 29)
PRIV_SIZE = slice(29, 32)
PRIV_CLEARANCE = 32
PRIV_GRASPED = 33
PRIV_TCP_LINVEL = slice(34, 37)
PRIV_TCP_ANGVEL = slice(37, 40)

CONTROL_DT = 0.05  # seconds per env step (ManiSkill control_freq 20 Hz)
ROBOT_BASE_XY = (-0.615, 0.0)
POS_SCALE = 0.1  # metres per unit action
ROT_SCALE = -0.1  # radians per unit action (sign inverted by ManiSkill)


# ----------------------------------------------------------------------------- quaternion helpers
# quaternions are (w, x, y, z), batched on the last dimension


def quat_mul(a: Tensor, b: Tensor) -> Tensor:
    aw, ax, ay, az = a.unbind(-1)
    bw, bx, by, bz = b.unbind(-1)
    return torch.stack(
        (
            aw * bw - ax * bx - ay * by - az * bz,
            aw * bx + ax * bw + ay * bz - az * by,
            aw * by - ax * bz + ay * bw + az * bx,
            aw * bz + ax * by - ay * bx + az * bw,
        ),
        dim=-1,
    )


def quat_conj(q: Tensor) -> Tensor:
    return q * torch.tensor([1.0, -1.0, -1.0, -1.0], dtype=q.dtype, device=q.device)


def quat_apply(q: Tensor, v: Tensor) -> Tensor:
    """Rotate vectors v[..., 3] by unit quaternions q[..., 4]."""
    w = q[..., :1]
    u = q[..., 1:]
    t = 2.0 * torch.cross(u, v, dim=-1)
    return v + w * t + torch.cross(u, t, dim=-1)


def quat_to_rotvec(q: Tensor) -> Tensor:
    """Axis-angle vector of unit quaternions (shortest rotation, angle in [0, pi])."""
    q = torch.where(q[..., :1] < 0, -q, q)
    v = q[..., 1:]
    s = torch.linalg.norm(v, dim=-1, keepdim=True)
    angle = 2.0 * torch.atan2(s, q[..., :1])
    scale = torch.where(s > 1e-8, angle / s.clamp_min(1e-8), torch.full_like(s, 2.0))
    return v * scale


def quat_from_matrix(m: Tensor) -> Tensor:
    """Unit quaternions (w, x, y, z) from rotation matrices m[..., 3, 3] (Shepperd's method: each
    of the four candidate formulas is evaluated and the best-conditioned one selected)."""
    m00, m01, m02 = m[..., 0, 0], m[..., 0, 1], m[..., 0, 2]
    m10, m11, m12 = m[..., 1, 0], m[..., 1, 1], m[..., 1, 2]
    m20, m21, m22 = m[..., 2, 0], m[..., 2, 1], m[..., 2, 2]
    cands = torch.stack(
        (
            torch.stack((1.0 + m00 + m11 + m22, m21 - m12, m02 - m20, m10 - m01), dim=-1),
            torch.stack((m21 - m12, 1.0 + m00 - m11 - m22, m01 + m10, m02 + m20), dim=-1),
            torch.stack((m02 - m20, m01 + m10, 1.0 - m00 + m11 - m22, m12 + m21), dim=-1),
            torch.stack((m10 - m01, m02 + m20, m12 + m21, 1.0 - m00 - m11 + m22), dim=-1),
        ),
        dim=-2,
    )  # [..., 4, 4]; candidate k has 4 * q_k^2 at position k
    diag = torch.stack((1.0 + m00 + m11 + m22, 1.0 + m00 - m11 - m22, 1.0 - m00 + m11 - m22, 1.0 - m00 - m11 + m22), -1)
    best = diag.argmax(dim=-1, keepdim=True)
    q = torch.gather(cands, -2, best[..., None].expand(*best.shape[:-1], 1, 4)).squeeze(-2)
    q = q / torch.linalg.norm(q, dim=-1, keepdim=True).clamp_min(1e-12)
    return torch.where(q[..., :1] < 0, -q, q)


def pose_mul(p1: Tensor, q1: Tensor, p2: Tensor, q2: Tensor) -> tuple[Tensor, Tensor]:
    """(p1, q1) * (p2, q2)."""
    return p1 + quat_apply(q1, p2), quat_mul(q1, q2)


def pose_inv(p: Tensor, q: Tensor) -> tuple[Tensor, Tensor]:
    qi = quat_conj(q)
    return -quat_apply(qi, p), qi


def _unit(v: Tensor) -> Tensor:
    return v / torch.linalg.norm(v, dim=-1, keepdim=True).clamp_min(1e-8)


# ----------------------------------------------------------------------------- the expert


class _InsertionExpert(nn.Module):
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
        w = quat_to_rotvec(quat_mul(tgt_q, quat_conj(tcp_q)))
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
        tcp_p, tcp_q = priv[:, 0:3], priv[:, 3:7]
        width = priv[:, PRIV_GRIPPER]
        obj_p, obj_q = priv[:, 8:11], priv[:, 11:15]
        goal_p, goal_q = priv[:, 15:18], priv[:, 18:22]
        grasped_flag = priv[:, PRIV_GRASPED] > 0.5
        lin_v, ang_v = priv[:, PRIV_TCP_LINVEL], priv[:, PRIV_TCP_ANGVEL]

        # ---------------- not grasped: reach / descend / close ----------------
        g_p, g_q, thick = self.grasp_pose(priv)
        pre_p = g_p.clone()
        pre_p[:, 2] = pre_p[:, 2] + self.pregrasp_height
        d_xy = torch.linalg.norm(tcp_p[:, :2] - g_p[:, :2], dim=-1)
        d_3 = torch.linalg.norm(tcp_p - g_p, dim=-1)
        yaw_err = torch.linalg.norm(quat_to_rotvec(quat_mul(g_q, quat_conj(tcp_q))), dim=-1)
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


def _top_grasp_quat(closing: Tensor, ref_y: Tensor, pref_x: Tensor | None = None) -> Tensor:
    """TCP quaternion approaching straight down (z = -world z) with y along +-closing.

    The gripper is symmetric under a half turn about z, so the sign of y is free: by default the
    one closest to the current TCP y axis `ref_y` (least rotation); with `pref_x` the one whose TCP
    x axis points along `pref_x` (the wrist camera sits on the TCP's +x side, the forearm on -x)."""
    z = torch.zeros_like(closing)
    z[:, 2] = -1.0
    y = closing.clone()
    y[:, 2] = 0.0
    y = _unit(y)
    if pref_x is None:
        flip = (y * ref_y).sum(-1, keepdim=True) < 0
    else:
        flip = (torch.cross(y, z, dim=-1) * pref_x).sum(-1, keepdim=True) < 0
    y = torch.where(flip, -y, y)
    x = torch.cross(y, z, dim=-1)
    m = torch.stack((x, y, z), dim=-1)  # columns
    return quat_from_matrix(m)


class PegInsertionExpert(_InsertionExpert):
    """Scripted expert for PegInsertionSide-v1 (grasp the peg behind its centre, insert the head)."""

    def __init__(
        self,
        grasp_back: float = 0.05,
        grasp_extra: float = 0.01,
        min_grasp_back: float = 0.045,
        reach_radius: float = 0.78,
        wrist_away: bool = False,
        **kwargs,
    ):
        kwargs.setdefault("gain_near", 4.0)
        kwargs.setdefault("insert_step", 0.02)
        kwargs.setdefault("fine_tol", 0.0025)
        kwargs.setdefault("jam_tol", 0.003)
        super().__init__(**kwargs)
        self.grasp_back = grasp_back
        self.grasp_extra = grasp_extra
        self.min_grasp_back = min_grasp_back
        self.reach_radius = reach_radius
        self.wrist_away = wrist_away

    def grasp_pose(self, priv: Tensor) -> tuple[Tensor, Tensor, Tensor]:
        obj_p, obj_q = priv[:, 8:11], priv[:, 11:15]
        half = priv[:, PRIV_SIZE]
        length, radius = half[:, 0], half[:, 1]
        ex = torch.zeros_like(obj_p)
        ex[:, 0] = 1.0
        ey = torch.zeros_like(obj_p)
        ey[:, 1] = 1.0
        px = quat_apply(obj_q, ex)
        px_h = px.clone()
        px_h[:, 2] = 0.0
        px_h = _unit(px_h)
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
        closing = torch.cross(torch.zeros_like(px_h) + torch.tensor([0.0, 0.0, 1.0]), px_h, dim=-1)
        tcp_y = quat_apply(priv[:, 3:7], ey)
        g_q = _top_grasp_quat(closing, tcp_y, px_h if self.wrist_away else None)
        return g_p, g_q, 2 * radius

    def tip_length(self, priv: Tensor) -> Tensor:
        return priv[:, PRIV_SIZE][:, 0]


class PlugChargerExpert(_InsertionExpert):
    """Scripted expert for PlugCharger-v1 (grasp the charger base, push the prongs in)."""

    PRONG_LENGTH = 0.016

    def __init__(self, grasp_back: float = 0.0, grasp_tilt: float = 0.26, **kwargs):
        kwargs.setdefault("fine_tol", 0.0004)
        kwargs.setdefault("fine_ang_tol", 0.01)
        kwargs.setdefault("jam_tol", 0.001)
        kwargs.setdefault("jam_ang_tol", 0.03)
        kwargs.setdefault("insert_step", 0.005)
        kwargs.setdefault("insert_target", 0.002)
        kwargs.setdefault("inside_radius", 0.015)
        super().__init__(**kwargs)
        self.grasp_back = grasp_back
        self.grasp_tilt = grasp_tilt

    def grasp_pose(self, priv: Tensor) -> tuple[Tensor, Tensor, Tensor]:
        obj_p, obj_q = priv[:, 8:11], priv[:, 11:15]
        half = priv[:, PRIV_SIZE]
        ex = torch.zeros_like(obj_p)
        ex[:, 0] = 1.0
        ey = torch.zeros_like(obj_p)
        ey[:, 1] = 1.0
        off = torch.zeros_like(obj_p)
        off[:, 0] = -half[:, 0] - self.grasp_back
        g_p = obj_p + quat_apply(obj_q, off)
        px = quat_apply(obj_q, ex)
        px[:, 2] = 0.0
        px = _unit(px)
        closing = torch.cross(torch.zeros_like(px) + torch.tensor([0.0, 0.0, 1.0]), px, dim=-1)
        tcp_y = quat_apply(priv[:, 3:7], ey)
        g_q = _top_grasp_quat(closing, tcp_y)
        if self.grasp_tilt:
            # lean the hand (and its camera on the TCP's +x side, here toward the receptacle) back
            half_t = 0.5 * self.grasp_tilt
            tilt = g_q.new_tensor([math.cos(half_t), 0.0, math.sin(half_t), 0.0]).expand_as(g_q)
            x_axis = quat_apply(g_q, ex)
            sign = torch.where((x_axis * px).sum(-1, keepdim=True) >= 0, 1.0, -1.0)
            tilt = torch.cat((tilt[:, :1], tilt[:, 1:] * sign), dim=-1)
            g_q = quat_mul(g_q, tilt)
        return g_p, g_q, 2 * half[:, 1]

    def tip_length(self, priv: Tensor) -> Tensor:
        return torch.full_like(priv[:, 0], self.PRONG_LENGTH)


def make_peg_scripted_expert(**kwargs) -> TensorDictModule:
    """`PegInsertionExpert(**kwargs)` as a TensorDictModule: (observation, goal, privileged) -> action."""
    return TensorDictModule(
        PegInsertionExpert(**kwargs), in_keys=["observation", "goal", "privileged"], out_keys=["action"]
    )


def make_charger_scripted_expert(**kwargs) -> TensorDictModule:
    """`PlugChargerExpert(**kwargs)` as a TensorDictModule: (observation, goal, privileged) -> action."""
    return TensorDictModule(
        PlugChargerExpert(**kwargs), in_keys=["observation", "goal", "privileged"], out_keys=["action"]
    )


def make_maniskill_scripted_expert(task: str, **kwargs) -> TensorDictModule:
    """Scripted expert for "peg" / "charger" (or the ManiSkill env ids)."""
    key = {"PegInsertionSide-v1": "peg", "PlugCharger-v1": "charger"}.get(task, task)
    if key == "peg":
        return make_peg_scripted_expert(**kwargs)
    if key == "charger":
        return make_charger_scripted_expert(**kwargs)
    raise ValueError(f"no scripted ManiSkill expert for task {task!r}")


__all__ = [
    "PegInsertionExpert",
    "PlugChargerExpert",
    "make_charger_scripted_expert",
    "make_maniskill_scripted_expert",
    "make_peg_scripted_expert",
]
