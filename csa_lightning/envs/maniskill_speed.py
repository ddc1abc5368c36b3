"""Bit-identical speed-ups of ManiSkill 3's CPU step; on by default, one switch for all of them.

On ``physx_cpu`` a ManiSkill step is hundreds of torch ops on tensors of one row (pose algebra in
the ``pd_ee_delta_pose`` controller, ``evaluate()``, the grasp test), so it costs what torch's
per-op dispatch costs, not arithmetic. Each replacement below returns exactly what ManiSkill's code
returns (the same operations on the same elements, or work whose result is not used skipped):

* `quaternion_raw_multiply` makes the same 16 products and 12 sums in 8 ops instead of 30 (all 16
  products in one multiply, the signs as an exact multiplication by +-1, then three sums in the
  original left-to-right order; IEEE: ``x - y`` is ``x + (-y)``, ``-(a * b)`` is ``a * (-b)``). It
  is called ~37 times per step, by ``quaternion_multiply``, ``quaternion_apply``, ``Pose.__mul__``.
* One end-effector pose per action: ``PDEEPoseController.set_action`` reads the property
  ``ee_pose_at_base`` (two pose reads, an inverse and a product) twice with no simulation step
  between, and on the CPU backend the second value is not even used (``Kinematics.compute_ik``
  reads ``current_pose`` only on its GPU path); the first value is handed to the second read. The
  inverse of the robot's root pose is kept while the root pose's bits stay the same.
* The Panda's grasp test ``is_grasping`` is the AND of "each finger pushes with at least
  ``min_force``" and an angle condition. The finger forces come from one pass over PhysX's contacts
  instead of one per finger (ManiSkill's loop reads each contact's bodies up to four times); when a
  finger's force is below ``min_force`` on every row the test is False and stops there (every step
  before the grasp); the angles read one column of each finger's rotation instead of a 4x4 matrix.
* A CPU link / actor pose read (``Pose.create`` of one ``sapien.Pose``) makes one float32 copy of
  p and q instead of two tensors and a stack.
* ``matrix_to_quaternion`` (the controller's delta rotation) builds only the candidate it keeps,
  and ``quaternion_to_axis_angle`` (the charger's success test) selects instead of masked writes,
  for one row; other shapes go to ManiSkill's own.
* `step_context` runs the env's construction, resets and steps under ``torch.inference_mode()``,
  which skips the autograd bookkeeping of every op.

`enable` installs the replacements in ManiSkill's modules and classes; `disabled` restores the
originals. Measured by `bench/maniskill_episode_cost.py` (with and without ``--no-speedups``);
tests/test_maniskill_speed.py checks each replacement against ManiSkill's function bit for bit,
and whole trajectories against ManiSkill as shipped.
"""

from __future__ import annotations

import contextlib
import functools
import importlib
import threading
from typing import Any, Callable, Iterator

import numpy as np
import torch

_LOCK = threading.Lock()
_STATE: dict[str, Any] = {"enabled": True, "installed": False, "original": None}

# out[i] = sum_j sign[i, j] * a[j] * b[_B_INDEX[i, j]] (real part first), terms in ManiSkill's order
_B_INDEX = torch.tensor([[0, 1, 2, 3], [1, 0, 3, 2], [2, 3, 0, 1], [3, 2, 1, 0]])
_SIGN = torch.tensor([[1.0, -1.0, -1.0, -1.0], [1.0, 1.0, 1.0, -1.0], [1.0, -1.0, 1.0, 1.0], [1.0, 1.0, -1.0, 1.0]])


def quaternion_raw_multiply(a: torch.Tensor, b: torch.Tensor) -> torch.Tensor:
    """Hamilton product of quaternions (..., 4), real part first, broadcasting like ManiSkill's.

    Bit-identical to ``mani_skill.utils.geometry.rotation_conversions.quaternion_raw_multiply``:
    the same products, the same signs and the same summation order, in 8 ops instead of 30."""
    index, sign = _tables(b.device, b.dtype)
    terms = a.unsqueeze(-2) * (b[..., index] * sign)
    t0, t1, t2, t3 = terms.unbind(-1)
    return t0 + t1 + t2 + t3


def matrix_to_quaternion_one_row(original: Callable[..., torch.Tensor]) -> Callable[..., torch.Tensor]:
    """ManiSkill's ``matrix_to_quaternion`` builds all four candidate quaternions (r, i, j, k times
    the quaternion) and keeps the best-conditioned one; for one matrix this builds only that one,
    with the same operations on the same elements. Other shapes go to ManiSkill's own."""

    @functools.wraps(original)
    def matrix_to_quaternion(matrix: torch.Tensor) -> torch.Tensor:
        if matrix.shape != (1, 3, 3):
            return original(matrix)
        m00, m01, m02, m10, m11, m12, m20, m21, m22 = torch.unbind(matrix.reshape(1, 9), dim=-1)
        diagonal = torch.stack([1.0 + m00 + m11 + m22, 1.0 + m00 - m11 - m22, 1.0 - m00 + m11 - m22,
                                1.0 - m00 - m11 + m22], dim=-1)
        q_abs = torch.where(diagonal > 0, torch.sqrt(diagonal), torch.zeros_like(diagonal))  # _sqrt_positive_part
        best = int(q_abs.argmax(dim=-1))
        square = q_abs[..., best] ** 2
        row = (
            [square, m21 - m12, m02 - m20, m10 - m01],
            [m21 - m12, square, m10 + m01, m02 + m20],
            [m02 - m20, m10 + m01, square, m12 + m21],
            [m10 - m01, m20 + m02, m21 + m12, square],
        )[best]
        floor = torch.tensor(0.1).to(dtype=q_abs.dtype, device=q_abs.device)
        out = torch.stack(row, dim=-1) / (2.0 * q_abs[..., best, None].max(floor))
        return torch.where(out[..., 0:1] < 0, -out, out)  # standardize_quaternion

    return matrix_to_quaternion


def quaternion_to_axis_angle_one_row(original: Callable[..., torch.Tensor]) -> Callable[..., torch.Tensor]:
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
        # for x small, sin(x/2) is about x/2 - (x/2)^3/6, so sin(x/2)/x is about 1/2 - (x*x)/48
        ratio = torch.where(small_angles, 0.5 - (angles * angles) / 48, torch.sin(half_angles) / angles)
        return quaternions[..., 1:] / ratio

    return quaternion_to_axis_angle


_module = functools.lru_cache(maxsize=None)(importlib.import_module)  # per-step callers: no import machinery


@functools.lru_cache(maxsize=None)
def _tables(device: torch.device, dtype: torch.dtype) -> tuple[torch.Tensor, torch.Tensor]:
    with torch.inference_mode(False):
        return _B_INDEX.to(device), _SIGN.to(device, dtype)


def _patches() -> list[tuple[Any, str, Callable[[Any], Any]]]:
    """(owner, attribute, original -> replacement) for every speed-up above."""
    # importlib: `import mani_skill.utils.geometry...` before mani_skill.envs fails on a circular import
    importlib.import_module("mani_skill.envs")
    conversions = importlib.import_module("mani_skill.utils.geometry.rotation_conversions")
    ee_pose = importlib.import_module("mani_skill.agents.controllers.pd_ee_pose")
    panda = importlib.import_module("mani_skill.agents.robots.panda.panda")
    pose = importlib.import_module("mani_skill.utils.structs.pose")
    return [
        (conversions, "quaternion_raw_multiply", lambda original: quaternion_raw_multiply),
        (ee_pose.PDEEPosController, "ee_pose_at_base", _memoised_pose_at_base),
        (ee_pose.PDEEPosController, "set_action", _one_pose_per_action),
        (panda.Panda, "is_grasping", _grasp_test_after_force),
        (pose.Pose, "create", _one_copy_per_pose_read),
        (ee_pose, "matrix_to_quaternion", matrix_to_quaternion_one_row),
        (conversions, "quaternion_to_axis_angle", quaternion_to_axis_angle_one_row),
    ]


def _memoised_pose_at_base(original: property) -> property:
    def ee_pose_at_base(self: Any) -> Any:
        memo = self.__dict__.get("_csa_pose_memo")
        if memo:
            return memo[0]
        if self.scene.gpu_sim_enabled:
            return original.fget(self)
        # ManiSkill's `root_link.pose.inv() * ee_pose`, the inverse kept while the root's bits stay the same
        root = self.root_link.pose
        bits = root.raw_pose.view(torch.int32)
        kept = self.__dict__.get("_csa_root_inverse")
        if kept is None or kept[0].shape != bits.shape or not torch.equal(kept[0], bits):
            kept = self.__dict__["_csa_root_inverse"] = (bits.clone(), root.inv())
        pose = kept[1] * self.ee_pose
        if memo is not None:  # inside set_action
            memo.append(pose)
        return pose

    return property(ee_pose_at_base, doc=original.__doc__)


def _one_pose_per_action(original: Callable[..., Any]) -> Callable[..., Any]:
    @functools.wraps(original)
    def set_action(self: Any, action: Any) -> Any:
        self.__dict__["_csa_pose_memo"] = []  # no simulation step happens inside set_action
        try:
            return original(self, action)
        finally:
            self.__dict__["_csa_pose_memo"] = None

    return set_action


def _grasp_test_after_force(original: Callable[..., torch.Tensor]) -> Callable[..., torch.Tensor]:
    common = _module("mani_skill.utils.common")

    @functools.wraps(original)
    def is_grasping_or_not_touching(self: Any, object: Any, min_force: float = 0.5, max_angle: float = 85) -> torch.Tensor:
        if self.scene.gpu_sim_enabled:
            return original(self, object, min_force, max_angle)
        forces = _pairwise_contact_forces(self.scene, (self.finger1_link, self.finger2_link), object)
        pushing = (torch.linalg.norm(forces[0], axis=1) >= min_force) & (torch.linalg.norm(forces[1], axis=1) >= min_force)
        if not bool(pushing.any()):  # ManiSkill's lflag or rflag is False on every row
            return pushing
        # ManiSkill's test from here on, with the 4x4 matrices of the finger poses reduced to the
        # one column it reads ("direction to open the gripper"), computed by the same operations
        ldirection = _y_axis(self.finger1_link.pose.q)
        rdirection = -_y_axis(self.finger2_link.pose.q)
        langle = common.compute_angle_between(ldirection, forces[0])
        rangle = common.compute_angle_between(rdirection, forces[1])
        return pushing & (torch.rad2deg(langle) <= max_angle) & (torch.rad2deg(rangle) <= max_angle)

    return is_grasping_or_not_touching


def _pairwise_contact_forces(scene: Any, links: tuple[Any, ...], other: Any) -> list[torch.Tensor]:
    """``scene.get_pairwise_contact_forces(link, other)`` for each link (CPU), in one pass over
    PhysX's contacts instead of one pass per link, each reading a contact's bodies once: the same
    contacts in the same order, summed by ManiSkill's own `compute_total_impulse`."""
    common, sapien_utils = _module("mani_skill.utils.common"), _module("mani_skill.utils.sapien_utils")
    entities = [link._bodies[0].entity for link in links]
    target = other._bodies[0].entity
    pairs: list[list[tuple[Any, bool]]] = [[] for _ in links]
    for contact in scene.px.get_contacts():
        body0, body1 = contact.bodies
        entity0, entity1 = body0.entity, body1.entity
        if entity1 == target:
            for k, entity in enumerate(entities):
                if entity0 == entity:
                    pairs[k].append((contact, True))
        elif entity0 == target:
            for k, entity in enumerate(entities):
                if entity1 == entity:
                    pairs[k].append((contact, False))
    return [common.to_tensor(sapien_utils.compute_total_impulse(p))[None, :] / scene.px.timestep for p in pairs]


def _y_axis(q: torch.Tensor) -> torch.Tensor:
    """Column 1 of ``rotation_conversions.quaternion_to_matrix(q)`` (real part first), with its ops."""
    r, i, j, k = torch.unbind(q, -1)
    two_s = 2.0 / (q * q).sum(-1)
    return torch.stack((two_s * (i * j - k * r), 1 - two_s * (i * i + k * k), two_s * (j * k + i * r)), -1)


def _one_copy_per_pose_read(original: classmethod) -> classmethod:
    sapien = importlib.import_module("sapien")
    create = original.__func__

    def create_pose(cls: Any, pose: Any, device: Any = None) -> Any:
        if type(pose) is list and len(pose) == 1 and isinstance(pose[0], sapien.Pose) and _on_cpu(device):
            # a CPU link / actor pose read: one float32 copy of p and q instead of two tensors and a stack
            raw = np.concatenate((pose[0].p, pose[0].q)).astype(np.float32, copy=False)
            return cls(raw_pose=torch.from_numpy(raw)[None])
        return create(cls, pose, device)

    return classmethod(functools.wraps(create)(create_pose))


def _on_cpu(device: Any) -> bool:
    return device is None or torch.device(device).type == "cpu"


def _install(on: bool) -> None:
    if _STATE["original"] is None:
        _STATE["original"] = [(owner, name, owner.__dict__[name] if isinstance(owner, type) else getattr(owner, name), make)
                              for owner, name, make in _patches()]
    for owner, name, original, make in _STATE["original"]:
        setattr(owner, name, make(original) if on else original)


def enable() -> None:
    """Install the speed-ups unless `disabled` is active (idempotent; the env calls it)."""
    with _LOCK:
        if _STATE["enabled"] and not _STATE["installed"]:
            _install(True)
            _STATE["installed"] = True


def step_context() -> contextlib.AbstractContextManager:
    """What the env wraps its ManiSkill calls in: inference mode while the speed-ups are on."""
    return torch.inference_mode(_STATE["enabled"])


@contextlib.contextmanager
def disabled() -> Iterator[None]:
    """ManiSkill exactly as shipped inside the block (for benchmarks and equivalence tests).

    Build the env inside the block too: tensors made under inference mode cannot be updated
    in place outside it."""
    with _LOCK:
        previous = _STATE["enabled"]
        _STATE["enabled"] = False
        _install(False)
        _STATE["installed"] = False
    try:
        yield
    finally:
        with _LOCK:
            _STATE["enabled"] = previous
            if previous:
                _install(True)
                _STATE["installed"] = True
