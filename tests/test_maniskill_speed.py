"""The bit-identical speed-ups of ManiSkill's CPU step (`csa_lightning.envs.maniskill_speed`).

Each replacement against ManiSkill's own function on the same inputs, bit for bit, and whole
trajectories against ManiSkill as shipped. Skipped without mani-skill; ~30 s on 2 cores.
"""

from __future__ import annotations

import math

import numpy as np
import pytest
import torch

pytest.importorskip("mani_skill")

from csa_lightning.envs import maniskill_speed, maniskill_speed_ops  # noqa: E402
from csa_lightning.envs.maniskill import STATE_DIMS, ManiSkillBatchedEnv  # noqa: E402
from csa_lightning.envs.maniskill_privileged import PRIV_GRASPED  # noqa: E402
from csa_lightning.experts.maniskill_scripted import make_maniskill_scripted_expert  # noqa: E402
from csa_lightning.pilots import make_pilot  # noqa: E402


def _bits(x: torch.Tensor) -> torch.Tensor:
    return x.contiguous().view(torch.int64 if x.dtype == torch.float64 else torch.int32)


def _same_bits(a: torch.Tensor, b: torch.Tensor) -> bool:
    return a.shape == b.shape and a.dtype == b.dtype and torch.equal(_bits(a), _bits(b))


def _shipped():
    """ManiSkill's own functions, as they are with the speed-ups off."""
    import importlib

    with maniskill_speed.disabled():
        conversions = importlib.import_module("mani_skill.utils.geometry.rotation_conversions")
        ee_pose = importlib.import_module("mani_skill.agents.controllers.pd_ee_pose")
        panda = importlib.import_module("mani_skill.agents.robots.panda.panda")
        pose = importlib.import_module("mani_skill.utils.structs.pose")
        kinematics = importlib.import_module("mani_skill.agents.controllers.utils.kinematics")
        plug_charger = importlib.import_module("mani_skill.envs.tasks.tabletop.plug_charger")
        return {
            "charger_distance": plug_charger.PlugChargerEnv._compute_distance,
            "product": conversions.quaternion_raw_multiply,
            "matrix_to_quaternion": ee_pose.matrix_to_quaternion,
            "quaternion_to_axis_angle": conversions.quaternion_to_axis_angle,
            "euler_angles_to_matrix": conversions.euler_angles_to_matrix,
            "ee_pose_at_base": ee_pose.PDEEPosController.ee_pose_at_base,
            "is_grasping": panda.Panda.is_grasping,
            "create": pose.Pose.create,
            "pose_product": pose.Pose.__mul__,
            "invert": conversions.quaternion_invert,
            "clip_and_scale": ee_pose.PDEEPoseController._clip_and_scale_action,
            "target_pose": ee_pose.PDEEPoseController.compute_target_pose,
            "ik": kinematics.Kinematics.compute_ik,
        }


def test_enable_and_disabled_swap_every_replacement_in_and_out():
    shipped = _shipped()
    maniskill_speed.enable()
    from mani_skill.agents.controllers import pd_ee_pose
    from mani_skill.agents.robots.panda.panda import Panda
    from mani_skill.utils.geometry import rotation_conversions

    assert rotation_conversions.quaternion_raw_multiply is maniskill_speed_ops.quaternion_raw_multiply
    assert pd_ee_pose.matrix_to_quaternion is not shipped["matrix_to_quaternion"]
    assert Panda.is_grasping is not shipped["is_grasping"]
    from mani_skill.utils.structs.pose import Pose

    assert Pose.__mul__ is not shipped["pose_product"]
    with maniskill_speed.disabled():
        assert Pose.__mul__ is shipped["pose_product"]
        assert rotation_conversions.quaternion_raw_multiply is shipped["product"]
        assert pd_ee_pose.matrix_to_quaternion is shipped["matrix_to_quaternion"]
        assert Panda.is_grasping is shipped["is_grasping"]
        assert pd_ee_pose.PDEEPosController.ee_pose_at_base is shipped["ee_pose_at_base"]
    assert Panda.is_grasping is not shipped["is_grasping"]  # back on after the block


def test_the_fast_quaternion_product_is_bit_identical_to_maniskills():
    """Same rounding, signed zeros and broadcasting as ManiSkill's own (which it replaces)."""
    original = _shipped()["product"]
    assert original is not maniskill_speed_ops.quaternion_raw_multiply
    g = torch.Generator().manual_seed(0)
    q = torch.randn(512, 4, generator=g) * torch.logspace(-6, 3, 512).unsqueeze(1)
    q[::7] = torch.nn.functional.normalize(q[::7], dim=1)
    q[::11, 1:] = 0.0
    q[::13, 0] = -0.0
    shapes = [((512, 4), (512, 4)), ((1, 4), (512, 4)), ((4,), (512, 4)), ((512, 1, 4), (1, 3, 4))]
    for sa, sb in shapes:
        a = q[: int(np.prod(sa[:-1]))].reshape(sa)
        b = q.flip(0)[: int(np.prod(sb[:-1]))].reshape(sb)
        for da, db in [(torch.float32, torch.float32), (torch.float64, torch.float64), (torch.float32, torch.float64)]:
            want, got = original(a.to(da), b.to(db)), maniskill_speed_ops.quaternion_raw_multiply(a.to(da), b.to(db))
            assert _same_bits(got, want), (sa, sb, da, db)


def test_the_one_row_rotation_conversions_are_bit_identical_to_maniskills():
    """Rotations from small to half turns (every branch of the candidate choice), perturbed
    matrices, identity, zero-angle and negative-real quaternions; batches go to ManiSkill's own."""
    shipped = _shipped()
    to_quaternion = maniskill_speed_ops.matrix_to_quaternion_one_row(shipped["matrix_to_quaternion"])
    to_axis_angle = maniskill_speed_ops.quaternion_to_axis_angle_one_row(shipped["quaternion_to_axis_angle"])
    g = torch.Generator().manual_seed(0)
    euler = torch.randn(1500, 3, generator=g) * torch.tensor([0.05, 1.0, 4.0]).repeat_interleave(500)[:, None]
    euler[::50] = 0.0
    euler[1::50, 0] = math.pi
    euler[2::50] = torch.tensor([math.pi, 0.0, math.pi / 2])
    matrices = shipped["euler_angles_to_matrix"](euler, "XYZ")
    matrices[::3] += 1e-3 * torch.randn(matrices[::3].shape, generator=g)
    for m in matrices.split(1):
        assert _same_bits(to_quaternion(m), shipped["matrix_to_quaternion"](m))
    q = torch.randn(1500, 4, generator=g)
    q[::7] = torch.nn.functional.normalize(q[::7], dim=1)
    q[::11, 1:] *= 1e-8
    q[::13, 1:] = 0.0
    q[::17, 0] = -q[::17, 0].abs()
    for row in q.split(1):
        assert _same_bits(to_axis_angle(row), shipped["quaternion_to_axis_angle"](row))
    to_matrix = maniskill_speed_ops.euler_xyz_to_matrix_one_row(shipped["euler_angles_to_matrix"])
    for row in euler.split(1):
        assert _same_bits(to_matrix(row, "XYZ"), shipped["euler_angles_to_matrix"](row, "XYZ"))
    assert _same_bits(to_matrix(euler[:5], "XYZ"), shipped["euler_angles_to_matrix"](euler[:5], "XYZ"))
    assert _same_bits(to_quaternion(matrices[:5]), shipped["matrix_to_quaternion"](matrices[:5]))
    assert _same_bits(to_axis_angle(q[:5]), shipped["quaternion_to_axis_angle"](q[:5]))


def test_the_pose_product_and_inverse_are_bit_identical_to_maniskills():
    """`Pose.__mul__` of one-row poses and `quaternion_invert`, against ManiSkill's with its own
    quaternion product (the speed-ups off)."""
    from mani_skill.utils.structs.pose import Pose

    shipped = _shipped()
    g = torch.Generator().manual_seed(1)
    p = torch.randn(400, 3, generator=g) * torch.logspace(-4, 1, 400)[:, None]
    q = torch.nn.functional.normalize(torch.randn(400, 4, generator=g), dim=1)
    q[::9, 0] = -q[::9, 0].abs()
    q[::10] = torch.tensor([1.0, 0.0, 0.0, 0.0])
    raw = torch.cat((p, q), 1)
    fast = [Pose(raw_pose=a[None]) * Pose(raw_pose=b[None]) for a, b in zip(raw, raw.flip(0))]
    with maniskill_speed.disabled():
        want = [shipped["pose_product"](Pose(raw_pose=a[None]), Pose(raw_pose=b[None])) for a, b in zip(raw, raw.flip(0))]
        want_inverse = shipped["invert"](q)
    for got, expected in zip(fast, want):
        assert _same_bits(got.raw_pose, expected.raw_pose)
    assert _same_bits(maniskill_speed_ops.quaternion_invert(q), want_inverse)


def test_grasp_test_forces_poses_and_end_effector_pose_match_maniskills_along_an_episode():
    """On a charger episode through its grasp, every step: the one-pass finger forces, the grasp
    flag, a link's pose read and the controller's end-effector pose equal ManiSkill's own."""
    shipped = _shipped()
    env = ManiSkillBatchedEnv("charger", 1, max_episode_steps=60)
    pilot = make_pilot("noisy", make_maniskill_scripted_expert("charger"), 0.1, (-1.0,) * 7, (1.0,) * 7)
    obs = env.reset([6])
    pilot.reset(1, 0)
    uenv = env.unwrapped_envs[0]
    agent, plug = uenv.agent, uenv.charger
    arm = agent.controller.controllers["arm"]
    grasped = []
    g = torch.Generator().manual_seed(2)
    for _ in range(45):
        obs, _, _, _ = env.step(pilot.act(obs))
        with maniskill_speed.step_context():
            _check_arm_controller(arm, shipped, torch.randn(1, 6, generator=g) * torch.tensor([2.0, 2.0, 2.0, 0.3, 0.3, 1.5]))
            distance = uenv._compute_distance()
            with maniskill_speed.disabled():
                want = shipped["charger_distance"](uenv)
            assert all(_same_bits(a, b) for a, b in zip(distance, want))
            fingers = (agent.finger1_link, agent.finger2_link)
            fast = maniskill_speed._pairwise_contact_forces(uenv.scene, fingers, plug)
            for finger, force in zip(fingers, fast):
                assert _same_bits(force, uenv.scene.get_pairwise_contact_forces(finger, plug))
            flag = agent.is_grasping(plug)
            assert torch.equal(flag, shipped["is_grasping"](agent, plug))
            grasped.append(bool(flag[0]))
            link = agent.tcp
            assert _same_bits(link.pose.raw_pose, shipped["create"]([o.entity_pose for o in link._objs], device=link.device).raw_pose)
            assert _same_bits(arm.ee_pose_at_base.raw_pose, shipped["ee_pose_at_base"].fget(arm).raw_pose)
    env.close()
    assert any(grasped) and not all(grasped)  # both sides of the grasp test ran


def test_packing_the_privileged_state_through_numpy_keeps_every_value():
    """`pack_privileged` on CPU tensors (one NumPy concatenation) equals the torch path it replaces:
    float32 copies, float64 rounded to float32, booleans as 0 / 1."""
    from csa_lightning.envs.maniskill_privileged import PRIVILEGED_FIELDS, pack_privileged

    g = torch.Generator().manual_seed(3)
    fields = {name: torch.randn(2, width, generator=g, dtype=torch.float64 if k % 2 else torch.float32) * 1e3
              for k, (name, width) in enumerate(PRIVILEGED_FIELDS)}
    fields["is_grasped"] = torch.tensor([True, False])
    fields["object_goal_pose"] = fields["object_goal_pose"][:1].expand(2, -1)
    want = torch.cat([fields[name].float().reshape(2, width) for name, width in PRIVILEGED_FIELDS], dim=1)
    assert _same_bits(pack_privileged(fields, 2), want)


def _check_arm_controller(arm, shipped, raw_action: torch.Tensor) -> None:
    """The arm controller's action scaling (both sides of the rotation's norm-1 clip), target pose
    and inverse kinematics against ManiSkill's own on the same inputs."""
    action = arm._clip_and_scale_action(raw_action)
    assert _same_bits(action, shipped["clip_and_scale"](arm, raw_action))
    prev = arm.ee_pose_at_base
    target = arm.compute_target_pose(prev, action)
    q0 = arm.articulation.get_qpos()
    ik = arm.kinematics.compute_ik(pose=target, q0=q0, current_pose=prev, solver_config=arm.config.delta_solver_config)
    with maniskill_speed.disabled():
        want_target = shipped["target_pose"](arm, prev, action)
        want_ik = shipped["ik"](arm.kinematics, pose=want_target, q0=q0, current_pose=prev, solver_config=arm.config.delta_solver_config)
    assert _same_bits(target.raw_pose, want_target.raw_pose)
    assert (ik is None and want_ik is None) or _same_bits(ik, want_ik)


@pytest.mark.parametrize("task", ["peg", "charger"])
def test_the_speedups_leave_trajectories_bit_identical(task):
    """The env with its speed-ups (the default) steps exactly as ManiSkill as shipped, before the
    grasp (where the grasp test stops at the finger forces) and after it."""

    def trajectory():
        env = ManiSkillBatchedEnv(task, 2, max_episode_steps=40)
        pilot = make_pilot("noisy", make_maniskill_scripted_expert(task), 0.1, (-1.0,) * 7, (1.0,) * 7)
        obs, out = env.reset([5, 6]), []
        pilot.reset(2, 0)
        for _ in range(40):
            obs, _, _, _ = env.step(pilot.act(obs))
            out.append(np.concatenate([obs["observation"], obs["privileged"]], axis=1))
        env.close()
        return np.stack(out)

    with maniskill_speed.disabled():
        shipped = trajectory()
    fast = trajectory()
    assert np.abs(np.diff(shipped, axis=0)).sum() > 0  # the robot moved
    grasped = shipped[:, :, STATE_DIMS[task] + PRIV_GRASPED]
    assert set(np.unique(grasped)) == {0.0, 1.0}  # both sides of the grasp test ran
    np.testing.assert_array_equal(fast.view(np.int32), shipped.view(np.int32))
