"""Bit-identical speed-ups of ManiSkill 3's CPU step; on by default, one switch for all of them.

On ``physx_cpu`` a ManiSkill step is hundreds of torch ops on tensors of one row (pose algebra in
the ``pd_ee_delta_pose`` controller, ``evaluate()``, the grasp test), so it costs what torch's
per-op dispatch costs, not arithmetic. Each replacement below returns exactly what ManiSkill's code
returns (the same operations on the same elements, or work whose result is not used skipped):

* Rotation algebra (pure functions in `maniskill_speed_ops`): the quaternion product makes the
  same 16 products and 12 sums in 8 ops instead of 30 (it is called ~37 times per step, by
  ``quaternion_multiply``, ``quaternion_apply``, ``Pose.__mul__``); ``quaternion_invert`` keeps its
  sign tensor instead of building it per call; for one row, ``matrix_to_quaternion`` builds only the
  candidate it keeps, ``euler_angles_to_matrix`` gathers its three axis rotations from one cos /
  sin, ``quaternion_to_axis_angle`` selects instead of masked writes, and ``Pose.__mul__`` skips
  its conversions and batch-size checks. Other shapes go to ManiSkill's own.
* The arm controller (``PDEEPoseController.set_action``, about a third of a charger step):
  - one end-effector pose per action: it reads the property ``ee_pose_at_base`` (two pose reads,
    an inverse and a product) twice with no simulation step between, and on the CPU backend the
    second value is not even used (``Kinematics.compute_ik`` reads ``current_pose`` only on its
    GPU path); the first value is handed to the second read, and the inverse of the robot's root
    pose is kept while the root pose's bits stay the same;
  - the action scaling keeps ``0.5 * (high + low)`` and ``0.5 * (high - low)`` (the gripper's too)
    and scales the rotation only when its norm exceeds 1, which is what the masked write does;
  - the target pose is built without the intermediate delta ``Pose`` (only its quaternion is read);
  - the inverse kinematics hands Pinocchio the pose as one array read and converts its result
    once; the joints' drive targets are set from one NumPy view instead of a tensor per joint.
* The Panda's grasp test ``is_grasping`` is the AND of "each finger pushes with at least
  ``min_force``" and an angle condition. The finger forces come from one pass over PhysX's contacts
  instead of one per finger, matching rigid bodies instead of reading each contact's entities, a
  finger without contact gets its zero force without the impulse sum, and a contact's point
  impulses are added in their order without building an array (``np.sum`` of a list); when a
  finger's force is below ``min_force`` the test is False and stops there (every step before the
  grasp); the angles read one column of each finger's rotation instead of a 4x4 matrix, the two
  fingers as the two rows of one batch of the same per-row ops.
* A CPU link / actor pose read (``Pose.create`` of one ``sapien.Pose``) makes one float32 copy of
  p and q instead of two tensors and a stack.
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

from csa_lightning.envs import maniskill_speed_arm as arm
from csa_lightning.envs import maniskill_speed_ops as ops

_LOCK = threading.Lock()
_STATE: dict[str, Any] = {"enabled": True, "installed": False, "original": None}


def _patches() -> list[tuple[Any, str, Callable[[Any], Any]]]:
    """(owner, attribute, original -> replacement) for every speed-up above."""
    # importlib: `import mani_skill.utils.geometry...` before mani_skill.envs fails on a circular import
    importlib.import_module("mani_skill.envs")
    conversions = importlib.import_module("mani_skill.utils.geometry.rotation_conversions")
    ee_pose = importlib.import_module("mani_skill.agents.controllers.pd_ee_pose")
    kinematics = importlib.import_module("mani_skill.agents.controllers.utils.kinematics")
    base_controller = importlib.import_module("mani_skill.agents.controllers.base_controller")
    panda = importlib.import_module("mani_skill.agents.robots.panda.panda")
    pose = importlib.import_module("mani_skill.utils.structs.pose")
    articulation = importlib.import_module("mani_skill.utils.structs.articulation")
    plug_charger = importlib.import_module("mani_skill.envs.tasks.tabletop.plug_charger")
    return [
        (conversions, "quaternion_raw_multiply", lambda original: ops.quaternion_raw_multiply),
        (conversions, "quaternion_invert", lambda original: ops.quaternion_invert),
        (conversions, "quaternion_to_axis_angle", ops.quaternion_to_axis_angle_one_row),
        (ee_pose, "matrix_to_quaternion", ops.matrix_to_quaternion_one_row),
        (ee_pose, "euler_angles_to_matrix", ops.euler_xyz_to_matrix_one_row),
        (ee_pose.PDEEPosController, "ee_pose_at_base", arm.memoised_pose_at_base),
        (ee_pose.PDEEPosController, "set_action", arm.one_pose_per_action),
        (base_controller.BaseController, "_clip_and_scale_action", arm.clip_and_scale_with_kept_range),
        (ee_pose.PDEEPoseController, "_clip_and_scale_action", arm.clip_and_scale_one_row),
        (ee_pose.PDEEPoseController, "compute_target_pose", arm.target_pose_one_row),
        (kinematics.Kinematics, "compute_ik", arm.cpu_ik_conversions),
        (articulation.Articulation, "set_joint_drive_targets", arm.drive_targets_from_one_array),
        (panda.Panda, "is_grasping", _grasp_test_after_force),
        (pose.Pose, "create", _one_copy_per_pose_read),
        (pose.Pose, "__mul__", _pose_product_one_row),
        (plug_charger.PlugChargerEnv, "_compute_distance", _charger_distance_one_row),
    ]


def _grasp_test_after_force(original: Callable[..., torch.Tensor]) -> Callable[..., torch.Tensor]:
    common = arm.cached_import("mani_skill.utils.common")

    @functools.wraps(original)
    def is_grasping_or_not_touching(self: Any, object: Any, min_force: float = 0.5, max_angle: float = 85) -> torch.Tensor:
        if self.scene.gpu_sim_enabled or self.scene.num_envs != 1:
            return original(self, object, min_force, max_angle)
        # the two fingers as the two rows of one batch: every op below is per row (norms, products, arccos)
        forces = torch.cat(_pairwise_contact_forces(self.scene, (self.finger1_link, self.finger2_link), object))
        strong = torch.linalg.norm(forces, axis=1) >= min_force
        pushing = strong[0:1] & strong[1:2]
        if not bool(pushing[0]):  # ManiSkill's lflag or rflag is False
            return pushing
        # ManiSkill's test from here on, with the 4x4 matrices of the finger poses reduced to the
        # one column it reads ("direction to open the gripper"), computed by the same operations;
        # the right finger's direction negated (times -1: the same bits as ManiSkill's unary minus)
        directions = ops.y_axis(torch.cat((self.finger1_link.pose.q, self.finger2_link.pose.q))) * _FINGER_SIGNS
        within = torch.rad2deg(common.compute_angle_between(directions, forces)) <= max_angle
        return pushing & within[0:1] & within[1:2]

    return is_grasping_or_not_touching


def _pairwise_contact_forces(scene: Any, links: tuple[Any, ...], other: Any) -> list[torch.Tensor]:
    """``scene.get_pairwise_contact_forces(link, other)`` for each link (CPU), in one pass over
    PhysX's contacts instead of one pass per link, each reading a contact's bodies once: the same
    contacts in the same order, summed as ManiSkill's `compute_total_impulse` sums them
    (`_total_impulse`), then converted as its ``to_tensor`` converts float64. ManiSkill matches
    a contact's bodies by their entities; a CPU link or actor entity has one rigid body, so its
    component (``_bodies[0]``) is compared instead, which skips two getter calls per contact."""
    bodies = [link._bodies[0] for link in links]
    target = other._bodies[0]
    pairs: list[list[tuple[Any, bool]]] = [[] for _ in links]
    for contact in scene.px.get_contacts():
        body0, body1 = contact.bodies
        if body1 == target:
            for k, body in enumerate(bodies):
                if body0 == body:
                    pairs[k].append((contact, True))
        elif body0 == target:
            for k, body in enumerate(bodies):
                if body1 == body:
                    pairs[k].append((contact, False))
    # no contact: ManiSkill's float64 zeros as float32, divided by the timestep, are float32 zeros
    return [torch.from_numpy(_total_impulse(p).astype(np.float32))[None, :] / scene.px.timestep if p
            else torch.zeros((1, 3), dtype=torch.float32) for p in pairs]


def _total_impulse(pairs: list[tuple[Any, bool]]) -> np.ndarray:
    """``sapien_utils.compute_total_impulse``: per contact the sum of its points' impulses in their
    order (what ``np.sum(list, axis=0)`` computes, without building the array), signed, added to a
    float64 total. A contact without points adds ``np.sum([])`` = 0.0, which changes nothing (the total
    starts at +0.0 and round-to-nearest never makes it -0.0)."""
    total = np.zeros(3)
    for contact, flag in pairs:
        points = contact.points
        if not points:
            continue
        impulse = points[0].impulse
        for point in points[1:]:
            impulse = impulse + point.impulse
        total += impulse if flag else -impulse
    return total


_FINGER_SIGNS = torch.tensor([[1.0], [-1.0]])  # left finger's direction, right finger's negated


def _pose_product_one_row(original: Callable[..., Any]) -> Callable[..., Any]:
    """``Pose.__mul__`` of two CPU poses of one row: ManiSkill's product (`ops.pose_product_one_row`)
    without its conversions and batch-size checks."""

    @functools.wraps(original)
    def __mul__(self: Any, other: Any) -> Any:
        a, b = self.raw_pose, getattr(other, "raw_pose", None)
        if b is None or not ops.numpy_rows((1, 7), a, b):
            return original(self, other)
        return type(self)(raw_pose=ops.pose_product_one_row(a, b))

    return __mul__


def _charger_distance_one_row(original: Callable[..., Any]) -> Callable[..., Any]:
    """``PlugChargerEnv._compute_distance`` (its success test) for one env: the position difference
    and the relative quaternion ``q_goal* q_obj`` in NumPy, the norms and the axis angle in torch."""
    conversions = arm.cached_import("mani_skill.utils.geometry.rotation_conversions")

    @functools.wraps(original)
    def _compute_distance(self: Any) -> tuple[torch.Tensor, torch.Tensor]:
        obj, goal = self.charger.pose.raw_pose, self.goal_pose.raw_pose
        if self.gpu_sim_enabled or not ops.numpy_rows((1, 7), obj, goal):
            return original(self)
        obj, goal = obj.numpy(), goal.numpy()
        distance = torch.linalg.norm(torch.from_numpy(goal[:, :3] - obj[:, :3]), axis=1)
        relative = ops.np_standardize_quaternion(ops.np_quaternion_raw_multiply(goal[:, 3:] * ops.NP_CONJUGATE, obj[:, 3:]))
        angle = torch.linalg.norm(conversions.quaternion_to_axis_angle(torch.from_numpy(relative)), axis=1)
        return distance, torch.min(angle, torch.pi * 2 - angle)

    return _compute_distance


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
