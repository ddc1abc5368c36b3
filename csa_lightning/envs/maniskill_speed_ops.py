"""Bit-identical replacements of ManiSkill 3's rotation helpers, for `maniskill_speed`.

Pure tensor functions: each returns exactly what the ManiSkill function it names returns (the same
IEEE operations on the same elements, in the same order), with fewer torch calls. On ``physx_cpu``
these run on tensors of one row, where a torch call costs its dispatch, not its arithmetic. The
one-row versions take the original and hand every other shape to it.

For one row the arithmetic itself moves to NumPy float32 where that is exact: ``+ - * /``,
negation, comparisons and selections are correctly rounded (IEEE 754) in both libraries, so the
same operations in the same order give the same bits, at a fraction of torch's per-call cost.
What is not the same across libraries stays in torch: its float32 ``sqrt`` (1 ulp from NumPy's
on some inputs), transcendental functions (sin, cos, atan2), reductions (norms, sums), whose
order is the library's, and matrix products.
tests/test_maniskill_speed.py checks each against ManiSkill's own, bit for bit.
"""

from __future__ import annotations

import functools
from typing import Any, Callable

import numpy as np
import torch

Original = Callable[..., Any]

# out[i] = sum_j sign[i, j] * a[j] * b[_B_INDEX[i, j]] (real part first), terms in ManiSkill's order
_B_INDEX = torch.tensor([[0, 1, 2, 3], [1, 0, 3, 2], [2, 3, 0, 1], [3, 2, 1, 0]])
_SIGN = torch.tensor([[1.0, -1.0, -1.0, -1.0], [1.0, 1.0, 1.0, -1.0], [1.0, -1.0, 1.0, 1.0], [1.0, 1.0, -1.0, 1.0]])
_CONJUGATE = torch.tensor([1, -1, -1, -1])  # ManiSkill's `quaternion_invert` multiplies by this int64 tensor
# euler_angles_to_matrix("XYZ") one row: the 27 entries of the three axis rotations, as indices into
# [0, 1, cos x, cos y, cos z, sin x, sin y, sin z, -sin x, -sin y, -sin z] (`_axis_angle_rotation`)
_EULER_XYZ_INDEX = torch.tensor([
    [1, 0, 0, 0, 2, 8, 0, 5, 2],  # X: (one, zero, zero, zero, cos, -sin, zero, sin, cos)
    [3, 0, 6, 0, 1, 0, 9, 0, 3],  # Y: (cos, zero, sin, zero, one, zero, -sin, zero, cos)
    [4, 10, 0, 7, 4, 0, 0, 0, 1],  # Z: (cos, -sin, zero, sin, cos, zero, zero, zero, one)
])

# matrix_to_quaternion one row, on m = matrix.reshape(9): the diagonal terms of the four candidates
# (1 +- m00 +- m11 +- m22), the off-diagonal terms m21 - m12, m02 - m20, m10 - m01, m10 + m01,
# m02 + m20, m12 + m21, and each candidate's row as indices into [q^2, those six]
_NP_M_DIAGONAL = np.array([[0, 4, 8]] * 4)
_NP_M_DIAGONAL_SIGN = np.array([[1, 1, 1], [1, -1, -1], [-1, 1, -1], [-1, -1, 1]], dtype=np.float32)
_NP_M_LEFT, _NP_M_RIGHT = np.array([7, 2, 3, 3, 2, 5]), np.array([5, 6, 1, 1, 6, 7])
_NP_M_OFF_SIGN = np.array([-1, -1, -1, 1, 1, 1], dtype=np.float32)
_NP_M_ROWS = np.array([[0, 1, 2, 3], [1, 0, 4, 5], [2, 4, 0, 6], [3, 5, 6, 0]])
# the quaternion product's and inverse's tables for the NumPy kernels (float32: float64 would promote)
_NP_B_INDEX, _NP_SIGN = _B_INDEX.numpy(), _SIGN.numpy().astype(np.float32)
NP_CONJUGATE = _CONJUGATE.numpy().astype(np.float32)  # q * this: `quaternion_invert`
_NP_FLOOR = np.float32(0.1)  # ManiSkill's torch.tensor(0.1): float32


def numpy_rows(shape: tuple[int, ...], *tensors: torch.Tensor) -> bool:
    """Whether the NumPy kernels below apply: every tensor a float32 CPU tensor of `shape`."""
    return all(t.shape == shape and t.dtype == torch.float32 and t.device.type == "cpu" for t in tensors)


def np_quaternion_raw_multiply(a: np.ndarray, b: np.ndarray) -> np.ndarray:
    """`quaternion_raw_multiply` on float32 arrays: the same products, signs and sums."""
    terms = a[..., None, :] * (b[..., _NP_B_INDEX] * _NP_SIGN)
    return terms[..., 0] + terms[..., 1] + terms[..., 2] + terms[..., 3]


def np_standardize_quaternion(q: np.ndarray) -> np.ndarray:
    """`standardize_quaternion`: the real part made non-negative."""
    return np.where(q[..., 0:1] < 0, -q, q)


def np_pose_product(p1: np.ndarray, q1: np.ndarray, p2: np.ndarray, q2: np.ndarray) -> np.ndarray:
    """The raw pose of ``Pose.__mul__`` on float32 arrays: ``p1 + q1 (0, p2) q1*``, ``q1 q2``
    standardised (`quaternion_apply`, `quaternion_multiply`)."""
    as_quaternion = np.concatenate((np.zeros(p2.shape[:-1] + (1,), dtype=p2.dtype), p2), -1)
    rotated = np_quaternion_raw_multiply(np_quaternion_raw_multiply(q1, as_quaternion), q1 * NP_CONJUGATE)[..., 1:]
    return np.concatenate((p1 + rotated, np_standardize_quaternion(np_quaternion_raw_multiply(q1, q2))), -1)


def np_matrix_to_quaternion(flat: np.ndarray) -> np.ndarray:
    """`matrix_to_quaternion` of one float32 matrix given as its 9 entries (row-major), shape (1, 9)."""
    signed = flat[:, _NP_M_DIAGONAL] * _NP_M_DIAGONAL_SIGN  # (1, 4, 3)
    diagonal = (1.0 + signed[..., 0]) + signed[..., 1] + signed[..., 2]
    root = torch.sqrt(torch.from_numpy(diagonal)).numpy()  # torch's float32 sqrt is not always NumPy's (1 ulp)
    q_abs = np.where(diagonal > 0, root, np.zeros_like(diagonal))  # _sqrt_positive_part
    best = int(q_abs[0].argmax())
    off = flat[:, _NP_M_LEFT] + flat[:, _NP_M_RIGHT] * _NP_M_OFF_SIGN
    values = np.concatenate((q_abs[:, best, None] ** 2, off), -1)
    return np_standardize_quaternion(values[:, _NP_M_ROWS[best]] / (2.0 * np.maximum(q_abs[:, best, None], _NP_FLOOR)))


@functools.lru_cache(maxsize=None)
def _on(device: torch.device, dtype: torch.dtype | None, table: str) -> torch.Tensor:
    """A constant table on `device` (made outside inference mode, so that any caller may use it)."""
    with torch.inference_mode(False):
        value = {"index": _B_INDEX, "sign": _SIGN, "conjugate": _CONJUGATE, "euler": _EULER_XYZ_INDEX,
                 "zero_one": torch.tensor([[0.0, 1.0]])}[table]
        return value.to(device) if dtype is None else value.to(device, dtype)


def quaternion_raw_multiply(a: torch.Tensor, b: torch.Tensor) -> torch.Tensor:
    """Hamilton product of quaternions (..., 4), real part first, broadcasting like ManiSkill's.

    ``rotation_conversions.quaternion_raw_multiply``'s 16 products and 12 sums in 8 ops instead of
    30: all products in one multiply, the signs as an exact multiplication by +-1 (IEEE: ``x - y``
    is ``x + (-y)``, ``-(a * b)`` is ``a * (-b)``), then three sums in its left-to-right order."""
    terms = a.unsqueeze(-2) * (b[..., _on(b.device, None, "index")] * _on(b.device, b.dtype, "sign"))
    t0, t1, t2, t3 = terms.unbind(-1)
    return t0 + t1 + t2 + t3


def quaternion_invert(quaternion: torch.Tensor) -> torch.Tensor:
    """``rotation_conversions.quaternion_invert`` without building its sign tensor on every call."""
    return quaternion * _on(quaternion.device, None, "conjugate")


def pose_product_one_row(a: torch.Tensor, b: torch.Tensor) -> torch.Tensor:
    """The raw pose (1, 7) of ``Pose.__mul__`` of two float32 CPU poses of one row (`np_pose_product`)."""
    a, b = a.numpy(), b.numpy()
    return torch.from_numpy(np_pose_product(a[:, :3], a[:, 3:], b[:, :3], b[:, 3:]))


def euler_xyz_to_matrix_one_row(original: Original) -> Original:
    """ManiSkill's ``euler_angles_to_matrix`` builds each axis rotation from its own cos / sin /
    ones / zeros and a stack; for one row and convention "XYZ" the three come from one gather of
    the same cos and sin values, then the same two matrix products."""

    @functools.wraps(original)
    def euler_angles_to_matrix(euler_angles: torch.Tensor, convention: str) -> torch.Tensor:
        if convention != "XYZ" or euler_angles.shape != (1, 3):
            return original(euler_angles, convention)
        sin = torch.sin(euler_angles)
        zero_one = _on(euler_angles.device, euler_angles.dtype, "zero_one")
        values = torch.cat((zero_one, torch.cos(euler_angles), sin, -sin), -1)
        x, y, z = values[0, _on(euler_angles.device, None, "euler")].reshape(3, 1, 3, 3)
        return torch.matmul(torch.matmul(x, y), z)

    return euler_angles_to_matrix


def matrix_to_quaternion_one_row(original: Original) -> Original:
    """ManiSkill's ``matrix_to_quaternion`` builds all four candidate quaternions (r, i, j, k times
    the quaternion) and keeps the best-conditioned one; for one float32 CPU matrix this builds only
    that one (`np_matrix_to_quaternion`): the same sums in the same order, batched, ``1 + m00 - m11
    - m22`` as ``((1 + m00) + (-m11)) + (-m22)`` and the six off-diagonal sums and differences in
    one op (IEEE: ``x - y`` is ``x + (-y)``, ``x + y`` is ``y + x``). Other shapes go to ManiSkill's own."""

    @functools.wraps(original)
    def matrix_to_quaternion(matrix: torch.Tensor) -> torch.Tensor:
        if not numpy_rows((1, 3, 3), matrix):
            return original(matrix)
        return torch.from_numpy(np_matrix_to_quaternion(matrix.reshape(1, 9).numpy()))

    return matrix_to_quaternion


def quaternion_to_axis_angle_one_row(original: Original) -> Original:
    """ManiSkill's ``quaternion_to_axis_angle`` without its masked writes (a select instead) for
    one quaternion, where the masked and the whole-tensor ops see the same single element."""

    @functools.wraps(original)
    def quaternion_to_axis_angle(quaternions: torch.Tensor) -> torch.Tensor:
        if quaternions.shape != (1, 4):
            return original(quaternions)
        norms = torch.norm(quaternions[..., 1:], p=2, dim=-1, keepdim=True)
        half_angles = torch.atan2(norms, quaternions[..., :1])
        angles = 2 * half_angles
        small_angles = angles.abs() < 1e-6
        # for x small, sin(x/2) is about x/2 - (x*x)/48 ... so sin(x/2)/x is about 1/2 - (x*x)/48
        ratio = torch.where(small_angles, 0.5 - (angles * angles) / 48, torch.sin(half_angles) / angles)
        return quaternions[..., 1:] / ratio

    return quaternion_to_axis_angle


def y_axis(q: torch.Tensor) -> torch.Tensor:
    """Column 1 of ``rotation_conversions.quaternion_to_matrix(q)`` (real part first), with its ops."""
    r, i, j, k = torch.unbind(q, -1)
    two_s = 2.0 / (q * q).sum(-1)
    return torch.stack((two_s * (i * j - k * r), 1 - two_s * (i * i + k * k), two_s * (j * k + i * r)), -1)
