"""Pose maths of the scripted ManiSkill experts: batched torch, quaternions ``(w, x, y, z)`` on the
last dimension, poses as (position [..., 3], quaternion [..., 4]) pairs.

Products and inverses of quaternions are ManiSkill's (`mani_skill.utils.geometry.rotation_conversions`,
taken from pytorch3d), computed bit for bit in fewer torch ops by `csa_lightning.envs.maniskill_speed_ops`. Three helpers stay hand-written although that module has a counterpart,
because the counterpart rounds differently and a seed would then no longer replay the expert's
episodes (nor the evaluation results) of this code base: `quat_apply` (the library's
``quaternion_apply`` computes ``q v q*``; up to 1.2e-6 apart on unit inputs), `quat_to_rotvec`
(``quaternion_to_axis_angle`` after ``standardize_quaternion``; 4.8e-7) and `quat_from_matrix`
(``matrix_to_quaternion``; 1.8e-7). Swapped in one at a time, each moved the observations of
80-step expert episodes by up to 1.5e-3.
"""

from __future__ import annotations

import torch
from csa_lightning.envs.maniskill_speed_ops import quaternion_invert, quaternion_raw_multiply  # ManiSkill's, bit for bit
from torch import Tensor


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
    """Unit quaternions (w, x, y, z), w >= 0, from rotation matrices m[..., 3, 3] (Shepperd's
    method: each of the four candidate formulas is evaluated and the best-conditioned one selected)."""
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


def rotation_error(target_q: Tensor, q: Tensor) -> Tensor:
    """Rotation vector [..., 3] that turns `q` into `target_q` (world frame)."""
    return quat_to_rotvec(quaternion_raw_multiply(target_q, quaternion_invert(q)))


def pose_mul(p1: Tensor, q1: Tensor, p2: Tensor, q2: Tensor) -> tuple[Tensor, Tensor]:
    """(p1, q1) * (p2, q2)."""
    return p1 + quat_apply(q1, p2), quaternion_raw_multiply(q1, q2)


def pose_inv(p: Tensor, q: Tensor) -> tuple[Tensor, Tensor]:
    qi = quaternion_invert(q)
    return -quat_apply(qi, p), qi


def unit(v: Tensor) -> Tensor:
    return v / torch.linalg.norm(v, dim=-1, keepdim=True).clamp_min(1e-8)


def basis_vector(like: Tensor, axis: int) -> Tensor:
    """The unit vector along `axis` (0, 1, 2 = x, y, z), batched like `like` [..., 3]."""
    e = torch.zeros_like(like)
    e[..., axis] = 1.0
    return e


def horizontal_x_axis(q: Tensor) -> Tensor:
    """The x axis of frames `q`, projected onto the horizontal plane and normalised, [..., 3]."""
    x = quat_apply(q, basis_vector(q[..., 1:], 0))
    x[..., 2] = 0.0
    return unit(x)


def top_grasp_quat(closing: Tensor, ref_y: Tensor, pref_x: Tensor | None = None) -> Tensor:
    """TCP quaternion approaching straight down (z = -world z) with y along +-closing.

    The gripper is symmetric under a half turn about z, so the sign of y is free: by default the
    one closest to the current TCP y axis `ref_y` (least rotation); with `pref_x` the one whose TCP
    x axis points along `pref_x` (the wrist camera sits on the TCP's +x side, the forearm on -x)."""
    z = torch.zeros_like(closing)
    z[:, 2] = -1.0
    y = closing.clone()
    y[:, 2] = 0.0
    y = unit(y)
    if pref_x is None:
        flip = (y * ref_y).sum(-1, keepdim=True) < 0
    else:
        flip = (torch.cross(y, z, dim=-1) * pref_x).sum(-1, keepdim=True) < 0
    y = torch.where(flip, -y, y)
    x = torch.cross(y, z, dim=-1)
    m = torch.stack((x, y, z), dim=-1)  # columns
    return quat_from_matrix(m)


def top_grasp_across(axis_h: Tensor, tcp_q: Tensor, pref_x: Tensor | None = None) -> Tensor:
    """Top-down TCP quaternion whose fingers close across the horizontal unit axis `axis_h`
    (the side closest to the current TCP orientation `tcp_q` unless `pref_x`, see `top_grasp_quat`)."""
    closing = torch.cross(torch.zeros_like(axis_h) + axis_h.new_tensor([0.0, 0.0, 1.0]), axis_h, dim=-1)
    tcp_y = quat_apply(tcp_q, basis_vector(axis_h, 1))
    return top_grasp_quat(closing, tcp_y, pref_x)
