"""Bit-identical speed-ups of ManiSkill 3's arm controller (``PDEEPoseController``) on the CPU,
for `maniskill_speed` (which lists them, installs them and switches them off).

Each is a factory: it takes ManiSkill's original and returns the replacement, which hands every
case it does not cover (the GPU backend, batches, other frames or dtypes) to the original.
"""

from __future__ import annotations

import functools
import importlib
from typing import Any, Callable

import numpy as np
import torch

from csa_lightning.envs import maniskill_speed_ops as ops

ONE_ROW_FRAME = "root_translation:root_aligned_body_rotation"  # the Panda's pd_ee_delta_pose frame
cached_import = functools.lru_cache(maxsize=None)(importlib.import_module)  # per-step callers: no import machinery


def memoised_pose_at_base(original: property) -> property:
    """``ee_pose_at_base``: inside `one_pose_per_action`, computed once and handed to the second
    read; the robot root's inverse kept while the root pose's bits stay the same."""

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


def one_pose_per_action(original: Callable[..., Any]) -> Callable[..., Any]:
    """``PDEEPosController.set_action`` with a memo for `memoised_pose_at_base`: it reads the pose
    twice with no simulation step between (on the CPU the second value is not used)."""

    @functools.wraps(original)
    def set_action(self: Any, action: Any) -> Any:
        self.__dict__["_csa_pose_memo"] = []  # no simulation step happens inside set_action
        try:
            return original(self, action)
        finally:
            self.__dict__["_csa_pose_memo"] = None

    return set_action


def _kept_range(self: Any, low: torch.Tensor, high: torch.Tensor, key: str) -> tuple[torch.Tensor, torch.Tensor]:
    """``0.5 * (high + low)`` and ``0.5 * (high - low)`` of `gym_utils.clip_and_scale_action`, kept
    on the controller while its bounds are the same tensors (ManiSkill sets them once)."""
    kept = self.__dict__.get(key)
    if kept is None or kept[0] is not self.action_space_low or kept[1] is not self.action_space_high:
        kept = self.__dict__[key] = (self.action_space_low, self.action_space_high, 0.5 * (high + low), 0.5 * (high - low))
    return kept[2], kept[3]


def clip_and_scale_with_kept_range(original: Callable[..., torch.Tensor]) -> Callable[..., torch.Tensor]:
    """``BaseController._clip_and_scale_action`` (the gripper's): ``centre + half * clip(a, -1, 1)``."""

    @functools.wraps(original)
    def _clip_and_scale_action(self: Any, action: Any) -> Any:
        if not isinstance(action, torch.Tensor):
            return original(self, action)
        centre, half = _kept_range(self, self.action_space_low, self.action_space_high, "_csa_action_range")
        return centre + half * torch.clip(action, -1, 1)

    return _clip_and_scale_action


def clip_and_scale_one_row(original: Callable[..., torch.Tensor]) -> Callable[..., torch.Tensor]:
    """``PDEEPoseController._clip_and_scale_action`` for one action: the position as the gripper's
    (`_kept_range`), the rotation scaled only when its norm exceeds 1 (what ManiSkill's masked
    write does for one row), no clone."""

    @functools.wraps(original)
    def _clip_and_scale_action(self: Any, action: torch.Tensor) -> torch.Tensor:
        rot_lower = self.config.rot_lower
        if action.shape != (1, 6) or action.device.type != "cpu" or not isinstance(rot_lower, (int, float)):
            return original(self, action)
        centre, half = _kept_range(self, self.action_space_low[:3], self.action_space_high[:3], "_csa_position_range")
        position = centre + half * torch.clip(action[:, :3], -1, 1)
        rotation = action[:, 3:]
        norm = torch.linalg.norm(rotation, axis=1)
        if bool(norm[0] > 1):
            rotation = torch.mul(rotation, 1 / norm[:, None])
        return torch.cat((position, rotation * rot_lower), 1)

    return _clip_and_scale_action


def target_pose_one_row(original: Callable[..., Any]) -> Callable[..., Any]:
    """``PDEEPoseController.compute_target_pose`` for one delta action in the Panda's frame: the
    same rotation conversions and products, without the intermediate delta ``Pose`` (only its
    quaternion is read) and ``create_from_pq``'s checks."""
    ee_pose = cached_import("mani_skill.agents.controllers.pd_ee_pose")

    @functools.wraps(original)
    def compute_target_pose(self: Any, prev_ee_pose_at_base: Any, action: torch.Tensor) -> Any:
        if (not self.config.use_delta or self.config.frame != ONE_ROW_FRAME or self.scene.gpu_sim_enabled
                or not ops.numpy_rows((1, 6), action) or not ops.numpy_rows((1, 7), prev_ee_pose_at_base.raw_pose)):
            return original(self, prev_ee_pose_at_base, action)
        matrix = ee_pose.euler_angles_to_matrix(action[:, 3:6], "XYZ")  # sin, cos and matrix products: torch's
        delta_quat = ops.np_matrix_to_quaternion(matrix.reshape(1, 9).numpy())
        prev = prev_ee_pose_at_base.raw_pose.numpy()
        q = ops.np_standardize_quaternion(ops.np_quaternion_raw_multiply(delta_quat, prev[:, 3:]))  # quaternion_multiply
        raw = np.concatenate((prev[:, :3] + action[:, 0:3].numpy(), q), 1)
        return type(prev_ee_pose_at_base)(raw_pose=torch.from_numpy(raw))

    return compute_target_pose


def cpu_ik_conversions(original: Callable[..., Any]) -> Callable[..., Any]:
    """``Kinematics.compute_ik`` on the CPU (Pinocchio) path for one target pose: the same call,
    with the pose handed over as one array read and the result as one tensor conversion."""
    sapien = importlib.import_module("sapien")

    @functools.wraps(original)
    def compute_ik(self: Any, pose: Any, q0: torch.Tensor, is_delta_pose: bool = False, current_pose: Any = None,
                   solver_config: dict = dict(type="levenberg_marquardt", solver_iterations=1, alpha=1.0)) -> Any:
        raw = getattr(pose, "raw_pose", None)
        if self.use_gpu_ik or raw is None or raw.shape != (1, 7) or raw.device.type != "cpu":
            return original(self, pose, q0, is_delta_pose, current_pose, solver_config)
        active, controlled, mask = _numpy_indices(self)
        raw = raw[0].numpy()  # ManiSkill's `pose.sp`
        result, success, _ = self.pmodel.compute_inverse_kinematics(
            self.end_link_idx, sapien.Pose(raw[:3], raw[3:]), initial_qpos=q0.cpu().numpy()[0][active],
            active_qmask=mask, max_iterations=100)
        if not success:
            return None
        target = torch.from_numpy(result[controlled][None])  # common.to_tensor([result[...]])
        return target.to(torch.float32) if target.dtype == torch.float64 else target

    return compute_ik


def _numpy_indices(kinematics: Any) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """The Pinocchio model's joint index tensors and joint mask as NumPy arrays, made once per
    `Kinematics` (ManiSkill sets them once; a tensor argument is converted on every call)."""
    kept = kinematics.__dict__.get("_csa_numpy_indices")
    if kept is None:
        kept = kinematics.__dict__["_csa_numpy_indices"] = (
            kinematics.pmodel_active_joint_indices.cpu().numpy().astype(np.int64),
            kinematics.pmodel_controlled_joint_indices.cpu().numpy().astype(np.int64),
            kinematics.qmask.cpu().numpy())
    return kept


def drive_targets_from_one_array(original: Callable[..., Any]) -> Callable[..., Any]:
    """``Articulation.set_joint_drive_targets`` on the CPU: each joint's PhysX drive target set from
    one NumPy view of the targets instead of a tensor conversion, check and copy per joint."""

    @functools.wraps(original)
    def set_joint_drive_targets(self: Any, targets: Any, joints: Any = None, joint_indices: Any = None) -> None:
        if (self.scene.gpu_sim_enabled or joints is None or not isinstance(targets, torch.Tensor)
                or targets.dtype != torch.float32 or targets.device.type != "cpu" or targets.dim() != 2):
            return original(self, targets, joints, joint_indices)
        row = targets[0].numpy()
        for i, joint in enumerate(joints):
            assert joint.active_index is not None, "Cannot set drive position targets of inactive joints"
            joint._objs[0].drive_target = row[i : i + 1]

    return set_joint_drive_targets
