"""ManiSkill tasks (peg / charger) behind BatchedEnv, the headless fallback and the scripted experts.

Skipped when mani-skill is not installed. Runs headless (physx_cpu, state obs) in ~1 min on 2 cores.
"""

from __future__ import annotations

import os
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
from csa_lightning.experts.maniskill_scripted import make_maniskill_scripted_expert  # noqa: E402
from csa_lightning.experts.maniskill_scripted_geometry import quat_from_matrix  # noqa: E402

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



def test_privileged_layout_is_one_contiguous_table():
    from csa_lightning.envs.maniskill_privileged import PRIVILEGED_FIELDS, PRIVILEGED_INDEX

    columns = []
    for name, width in PRIVILEGED_FIELDS:
        index = PRIVILEGED_INDEX[name]
        columns += [index] if width == 1 else list(range(index.start, index.stop))
    assert columns == list(range(PRIVILEGED_DIM)) and PRIVILEGED_DIM == 40


def test_rebuilds_skip_maniskill_gc_and_collect_dead_scenes_in_batches():
    """A CPU rebuild skips ManiSkill's full gc.collect(); the dead scenes go every gc_every_rebuilds."""
    import gc

    import mani_skill.envs.sapien_env as sapien_env
    from mani_skill.envs.scene import ManiSkillScene

    def scenes():
        return sum(type(o) is ManiSkillScene for o in gc.get_objects())

    e = ManiSkillBatchedEnv("charger", 2, gc_every_rebuilds=4)
    try:
        gc.collect()
        live = scenes()  # one per env
        e.reset([0, 1])
        assert sapien_env.gc is gc  # ManiSkill's module is restored after the reset
        assert scenes() == live + 2  # the two replaced scenes wait for the batched collection
        e.reset([2, 3])
        assert scenes() == live
    finally:
        e.close()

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


def test_charger_tolerance_and_dense_reward():
    """A looser tolerance succeeds earlier on the same expert path; the dense reward grows along it."""
    from tensordict import TensorDict

    expert = make_maniskill_scripted_expert("charger")
    steps = {}
    for tol in (None, 0.018):
        env = ManiSkillBatchedEnv("charger", 1, reward_mode="normalized_dense", success_tolerance=tol)
        obs, rewards = env.reset([0]), []
        for t in range(120):
            td = TensorDict({k: torch.as_tensor(v) for k, v in obs.items()}, batch_size=[1])
            obs, r, done, info = env.step(expert(td)["action"].numpy())
            rewards.append(float(r[0]))
            if done[0]:
                break
        env.close()
        assert info["success"][0], f"scripted expert failed at tolerance {tol}"
        assert rewards[-1] == 1.0 and 0.0 <= min(rewards) and max(rewards[:-1]) < 1.0
        assert np.mean(rewards[len(rewards) // 2 : -1]) > np.mean(rewards[:5])  # progress is rewarded
        steps[tol] = t
    assert steps[0.018] < steps[None]
    with pytest.raises(ValueError, match="only defined for the charger"):
        ManiSkillBatchedEnv("peg", 1, success_tolerance=0.01)
    with pytest.raises(ValueError, match="reward_mode"):
        ManiSkillBatchedEnv("charger", 1, reward_mode="shaped")


def test_ppo_with_curriculum_on_charger(tmp_path):
    """A few hundred PPO steps on the charger: the curriculum reaches the env, the expert reloads and acts."""
    from csa_lightning.experts.learned import load_learned_expert
    from csa_lightning.rl.ppo import train_ppo
    from csa_lightning.rl.envs import find_batched_env, make_torchrl_env

    built = []

    def env_fn():
        built.append(make_torchrl_env("charger", num_envs=2, env_kwargs={"max_episode_steps": 50}))
        return built[-1]

    curriculum = {"start": 0.018, "end": 0.005, "mode": "linear", "duration_steps": 128}
    summary = train_ppo(env="charger", env_fn=env_fn, out_dir=str(tmp_path / "ppo"), total_frames=256,
                        hidden_sizes=(32, 32), frames_per_batch=128, minibatch_size=64, ppo_epochs=1,
                        eval_every=0, eval_episodes=2, eval_num_envs=2, log_every=128, curriculum=curriculum)
    assert summary["env_steps"] == 256 and summary["tolerance"] == 0.005
    assert find_batched_env(built[0]).success_tolerance == 0.005  # the default setter found the env
    assert os.path.isfile(tmp_path / "ppo" / "last.pt")
    expert = load_learned_expert(summary["expert_path"], "charger")
    env = ManiSkillBatchedEnv("charger", 2)
    obs = env.reset([0, 1])
    from tensordict import TensorDict

    action = expert(TensorDict({k: torch.as_tensor(v) for k, v in obs.items()}, batch_size=[2]))["action"]
    env.close()
    assert action.shape == (2, 7) and bool(torch.isfinite(action).all()) and float(action.abs().max()) <= 1.0
    with pytest.raises(ValueError, match="set_success_tolerance"):
        train_ppo(env="lander", out_dir=str(tmp_path / "bad"), total_frames=128, curriculum=curriculum)


def test_sac_on_peg_runs_and_resumes(tmp_path):
    """The SAC path on a ManiSkill task: batched CPU envs, dense reward, checkpoint, resume, export."""
    from csa_lightning.experts.learned import load_learned_expert
    from csa_lightning.rl.sac import train_sac

    kwargs = dict(env="peg", out_dir=str(tmp_path / "sac"), num_envs=2, env_kwargs={"max_episode_steps": 50},
                  hidden_sizes=(32, 32), batch_size=32, init_random_frames=100, learning_starts=100,
                  frames_per_batch=100, eval_every=0, eval_episodes=2, eval_num_envs=2, checkpoint_every=100,
                  log_every=100)
    first = train_sac(total_frames=200, **kwargs)
    assert first["env_steps"] == 200 and first["updates"] > 0
    resumed = train_sac(total_frames=300, **kwargs)
    assert resumed["resumed_from"] == 200 and resumed["env_steps"] == 300 and resumed["updates"] > first["updates"]
    expert = load_learned_expert(resumed["expert_path"], "peg")
    from tensordict import TensorDict

    obs = {"observation": torch.zeros(3, 43), "goal": torch.zeros(3, 0)}
    action = expert(TensorDict(obs, batch_size=[3]))["action"]
    assert action.shape == (3, 7) and bool(torch.isfinite(action).all())
    with pytest.raises(ValueError, match="observation"):
        load_learned_expert(resumed["expert_path"], "charger")


def test_a_seed_fixes_the_episode_whatever_ran_before():
    """Replaying a seed with the same (seeded) pilot gives the same trajectory on the CPU backend."""
    from csa_lightning.pilots import make_pilot

    env = ManiSkillBatchedEnv("charger", 2, max_episode_steps=60)
    pilot = make_pilot("noised", make_maniskill_scripted_expert("charger"), 0.05, (-1.0,) * 7, (1.0,) * 7)

    def trajectory():
        obs, out = env.reset([3, 4]), []
        pilot.reset(2, 0)
        for _ in range(60):
            obs, _, _, _ = env.step(pilot.act(obs))
            out.append(obs["observation"])
        return np.stack(out)

    first, second = trajectory(), trajectory()
    env.close()
    np.testing.assert_array_equal(first, second)
