"""ManiSkill tasks (peg / charger) behind BatchedEnv, the headless fallback and the scripted experts.

Skipped when mani-skill is not installed. Runs headless (physx_cpu, state obs) in ~1 min on 2 cores.
"""

from __future__ import annotations

import subprocess
import sys

import numpy as np
import pytest
import torch

pytest.importorskip("mani_skill")

from csa_lightning.envs.headless import ensure_render_fallback, render_fallback_applied  # noqa: E402
from csa_lightning.envs.maniskill import (  # noqa: E402
    PRIVILEGED_DIM,
    ManiSkillBatchedEnv,
    maniskill_spec,
)
from csa_lightning.experts.maniskill_scripted import (  # noqa: E402
    make_maniskill_scripted_expert,
    quat_from_matrix,
)

DIMS = {"peg": 43, "charger": 46}


@pytest.fixture(scope="module", params=["peg", "charger"])
def env(request):
    e = ManiSkillBatchedEnv(request.param, 3)
    yield e
    e.close()


def test_render_fallback_idempotent():
    first = ensure_render_fallback()
    assert ensure_render_fallback() == first == render_fallback_applied()
    import sapien

    if first:  # no render device here: every reference to the class was replaced
        import sapien.wrapper.urdf_loader as urdf_loader

        assert sapien.render.RenderMaterial is sapien.pysapien.render.RenderMaterial
        assert urdf_loader.RenderMaterial is sapien.render.RenderMaterial
        mat = sapien.render.RenderMaterial(base_color=[1, 0, 0, 1])
        mat.set_base_color([0, 1, 0, 1])
        mat.roughness = 0.3
        assert mat.get_base_color() == [0, 1, 0, 1]


def test_spec_and_obs_dims(env):
    spec = env.spec
    assert spec == maniskill_spec(env.task)
    assert (spec.state_dim, spec.goal_dim, spec.action_dim) == (DIMS[env.task], 0, 7)
    assert spec.max_episode_steps == {"peg": 200, "charger": 300}[env.task]
    obs = env.reset([0, 1, 2])
    assert obs["observation"].shape == (3, DIMS[env.task]) and obs["observation"].dtype == np.float32
    assert obs["goal"].shape == (3, 0)
    assert obs["privileged"].shape == (3, PRIVILEGED_DIM) and obs["privileged"].dtype == np.float32
    # the flat state contains the TCP pose at [18:25] and matches the privileged TCP pose
    np.testing.assert_allclose(obs["observation"][:, 18:25], obs["privileged"][:, 0:7], atol=1e-5)
    obs, reward, done, info = env.step(np.zeros((3, 7), np.float32))
    assert reward.shape == (3,) and done.shape == (3,) and not done.any()
    for k in ("success", "crash", "timeout"):
        assert info[k].dtype == bool and info[k].shape == (3,)
    assert (info["elapsed_steps"] == 1).all()


def test_seeded_and_partial_reset(env):
    a = env.reset([5, 6, 7])
    rng = np.random.default_rng(0)
    for _ in range(3):
        env.step(rng.uniform(-1, 1, (3, 7)).astype(np.float32))
    moved = env.step(np.zeros((3, 7), np.float32))[0]
    b = env.reset([5], indices=[1])  # only env 1 is reset, from seed 5
    np.testing.assert_allclose(b["observation"][1], a["observation"][0], atol=1e-5)
    np.testing.assert_allclose(b["observation"][[0, 2]], moved["observation"][[0, 2]])
    info = env.step(np.zeros((3, 7), np.float32))[3]
    assert info["elapsed_steps"].tolist() == [5, 1, 5]


def test_timeout_and_done_envs_ignore_actions():
    e = ManiSkillBatchedEnv("charger", 2, max_episode_steps=3)
    try:
        e.reset([0, 1])
        for _ in range(3):
            obs, _, done, info = e.step(np.zeros((2, 7), np.float32))
        assert done.all() and info["timeout"].all() and not info["success"].any()
        frozen = obs["observation"].copy()
        obs, reward, done, info = e.step(np.ones((2, 7), np.float32))
        np.testing.assert_array_equal(obs["observation"], frozen)
        assert done.all() and info["timeout"].all() and (reward == 0).all()
        assert (info["elapsed_steps"] == 3).all()
    finally:
        e.close()


def test_registry_is_lazy():
    code = (
        "import sys, csa_lightning.envs as e; "
        "assert {'peg', 'charger'} <= set(e.available_envs()); "
        "assert e.env_spec('peg').state_dim == 43 and e.env_spec('charger').state_dim == 46; "
        "assert 'mani_skill' not in sys.modules and 'sapien' not in sys.modules"
    )
    subprocess.run([sys.executable, "-c", code], check=True)


def test_quat_from_matrix_half_turns():
    # the top-down grasp orientations are half turns (w ~ 0), where naive formulas lose signs
    from scipy.spatial.transform import Rotation

    rots = Rotation.from_rotvec(np.pi * np.array([[1, 0, 0], [0, 1, 0], [0.6, 0.8, 0], [0.8, -0.6, 0]]))
    q = quat_from_matrix(torch.tensor(rots.as_matrix()))
    ref = torch.tensor(rots.as_quat()[:, [3, 0, 1, 2]])
    err = torch.minimum((q - ref).abs().amax(-1), (q + ref).abs().amax(-1))
    assert float(err.max()) < 1e-6


@pytest.mark.parametrize("task", ["peg", "charger"])
def test_scripted_expert_succeeds(task):
    """The clean expert on 5 seeded episodes stepped as one batch (>= 99% / 100% over 100 seeds)."""
    torch.set_num_threads(1)
    expert = make_maniskill_scripted_expert(task)
    e = ManiSkillBatchedEnv(task, 5)
    try:
        obs = e.reset([0, 1, 2, 3, 4])
        from tensordict import TensorDict

        while not e.done.all():
            td = TensorDict({k: torch.from_numpy(v) for k, v in obs.items()}, batch_size=[5])
            action = expert(td)["action"]
            assert action.shape == (5, 7) and float(action.abs().max()) <= 1.0
            obs, _, _, info = e.step(action.numpy())
        assert int(info["success"].sum()) >= 4, info
        assert not info["crash"].any()
    finally:
        e.close()


def test_expert_recovers_from_random_actions():
    """Phases are inferred from the state: after 15 random actions the expert still succeeds."""
    torch.set_num_threads(1)
    expert = make_maniskill_scripted_expert("charger").module
    e = ManiSkillBatchedEnv("charger", 3)
    rng = np.random.default_rng(1)
    try:
        obs = e.reset([10, 11, 12])
        t = 0
        while not e.done.all():
            a = expert(None, None, torch.from_numpy(obs["privileged"])).numpy()
            if t < 15:
                a = rng.uniform(-1, 1, a.shape).astype(np.float32)
            obs, _, _, info = e.step(a)
            t += 1
        assert int(info["success"].sum()) >= 2, info
    finally:
        e.close()
