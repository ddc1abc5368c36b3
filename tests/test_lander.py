"""Goal-randomised Lunar Lander, its batched runner, the heuristic expert and the shared `BatchedEnvBase`."""

from __future__ import annotations

import gymnasium as gym
import numpy as np
import pytest
import torch
from tensordict import TensorDict

from csa_lightning.envs import (
    GOAL_LUNAR_LANDER_ID,
    BatchedEnv,
    EnvSpec,
    GoalLunarLander,
    LanderBatchedEnv,
    env_spec,
    make_batched_env,
)
from csa_lightning.envs.base import BatchedEnvBase
from csa_lightning.experts import LanderHeuristic, make_expert

torch.set_num_threads(1)
OUTCOMES = ("success", "crash", "timeout", "landed_off_pad")


def test_pad_randomised_and_fixed_by_seed():
    env = GoalLunarLander()
    chunks = []
    for seed in range(60):
        obs, info = env.reset(seed=seed)
        c = info["pad_chunk"]
        assert 1 <= c <= 9
        assert env.pad_chunk == c
        np.testing.assert_allclose(obs["goal"], [(c - 5) / 5], atol=1e-6)
        # flags at chunk_x[c-1], chunk_x[c+1] (chunk_x = 2 i), pad at H / 4
        assert env.helipad_x1 == pytest.approx(2.0 * (c - 1))
        assert env.helipad_x2 == pytest.approx(2.0 * (c + 1))
        assert env.helipad_y == pytest.approx(400 / 30 / 4)
        # goal is the pad centre in the units of observation x
        assert obs["goal"][0] == pytest.approx((2.0 * c - 10.0) / 10.0, abs=1e-6)
        # the terrain under the pad is flat at (0.99 x) the pad height
        edges = [f.shape.vertices for f in env.moon.fixtures]
        pad_edges = [v for v in edges if env.helipad_x1 - 1e-6 <= v[0][0] and v[1][0] <= env.helipad_x2 + 1e-6]
        assert len(pad_edges) == 2
        for (_, y1), (_, y2) in pad_edges:
            assert y1 == pytest.approx(0.99 * env.helipad_y) and y2 == pytest.approx(0.99 * env.helipad_y)
        chunks.append(c)
    assert len(set(chunks)) >= 7  # several distinct pads
    # same seed -> same pad, terrain and observation
    o1, i1 = env.reset(seed=7)
    t1 = [f.shape.vertices for f in env.moon.fixtures]
    o2, i2 = GoalLunarLander().reset(seed=7)
    assert i1["pad_chunk"] == i2["pad_chunk"]
    np.testing.assert_array_equal(o1["observation"], o2["observation"])
    np.testing.assert_array_equal(o1["goal"], o2["goal"])
    env.reset(seed=8)
    env.reset(seed=7)
    assert [f.shape.vertices for f in env.moon.fixtures] == t1


def test_observation_space_shapes_and_info_keys():
    env = GoalLunarLander()
    assert isinstance(env.observation_space, gym.spaces.Dict)
    assert env.observation_space["observation"].shape == (8,)
    assert env.observation_space["goal"].shape == (1,)
    assert env.action_space.shape == (2,)
    np.testing.assert_array_equal(env.action_space.low, [-1, -1])
    obs, info = env.reset(seed=0)
    assert obs["observation"].shape == (8,) and obs["observation"].dtype == np.float32
    assert obs["goal"].shape == (1,) and obs["goal"].dtype == np.float32
    assert env.observation_space.contains(obs)
    for k in OUTCOMES:
        assert info[k] is False
    obs, reward, terminated, truncated, info = env.step(np.zeros(2, np.float32))
    assert isinstance(reward, float)
    assert not terminated and not truncated
    for k in OUTCOMES:
        assert info[k] is False


def test_gym_make_registered_id():
    env = gym.make(GOAL_LUNAR_LANDER_ID)
    obs, _ = env.reset(seed=1)
    assert set(obs) == {"observation", "goal"}
    env.step(env.action_space.sample())
    env.close()


def test_free_fall_crash_sets_crash_and_terminated():
    env = GoalLunarLander()
    env.reset(seed=0)
    for _ in range(300):  # engines off: the lander drops onto the terrain body-first
        _, _, terminated, truncated, info = env.step(np.array([-1.0, 0.0], np.float32))
        if terminated or truncated:
            break
    assert terminated and not truncated
    assert info["crash"] and not info["success"] and not info["timeout"]
    assert env.game_over


def test_out_of_bounds_is_crash():
    env = GoalLunarLander()
    env.reset(seed=0)
    env.lander.position = (-0.5, 10.0)  # forced state: past the left edge (obs x = -1.05), high up
    _, _, terminated, _, info = env.step(np.array([-1.0, 0.0], np.float32))
    assert terminated and info["crash"] and not env.game_over


def test_timeout_sets_truncated():
    env = GoalLunarLander(max_episode_steps=5)
    env.reset(seed=0)
    for t in range(5):
        _, _, terminated, truncated, info = env.step(np.zeros(2, np.float32))
        assert not terminated
        assert truncated == (t == 4) == info["timeout"]
    assert not info["crash"] and not info["success"]


def test_expert_lands_seeded_episodes():
    env = make_batched_env("lander", 10)
    assert isinstance(env, BatchedEnv)
    expert = make_expert("heuristic", "lander")
    obs = env.reset(list(range(100, 110)))
    done = np.zeros(10, bool)
    while not done.all():
        td = expert(TensorDict({k: torch.from_numpy(v) for k, v in obs.items()}, batch_size=[10]))
        obs, reward, done, info = env.step(td["action"].numpy())
    assert info["success"].sum() >= 9
    # exactly one outcome per finished episode; success means at rest between the flags
    outcome = np.stack([info[k] for k in OUTCOMES]).astype(int)
    assert (outcome.sum(0) == 1).all()
    for i in np.flatnonzero(info["success"]):
        e = env.envs[i]
        assert not e.lander.awake and e.helipad_x1 <= e.lander.position.x <= e.helipad_x2
    env.close()


def test_batched_env_done_envs_are_frozen():
    env = LanderBatchedEnv(2, max_episode_steps=3)
    env.reset([0, 1])
    for _ in range(3):
        obs, reward, done, info = env.step(np.zeros((2, 2), np.float32))
    assert done.all() and info["timeout"].all()
    obs2, reward2, done2, info2 = env.step(np.ones((2, 2), np.float32))
    np.testing.assert_array_equal(obs2["observation"], obs["observation"])
    assert (reward2 == 0).all() and done2.all() and info2["timeout"].all()
    assert (info2["elapsed_steps"] == 3).all()
    assert obs2["observation"].dtype == np.float32 and reward2.dtype == np.float32


def test_batched_expert_matches_per_sample():
    expert = LanderHeuristic()
    g = torch.Generator().manual_seed(0)
    obs = torch.randn(64, 8, generator=g)
    obs[:, 6:] = (torch.rand(64, 2, generator=g) > 0.7).float()
    goal = (torch.randint(1, 10, (64, 1), generator=g) - 5) / 5
    batched = expert(obs, goal)
    assert batched.shape == (64, 2)
    assert batched.abs().max() <= 1.0
    for i in range(64):
        single = expert(obs[i], goal[i])
        assert single.shape == (2,)
        torch.testing.assert_close(single, batched[i])


def test_expert_retargets_to_pad():
    """A lander right above a pad at x = 0.4 gets the same action as the stock one above x = 0."""
    expert = LanderHeuristic()
    s = torch.tensor([0.4, 0.3, 0.0, -0.1, 0.0, 0.0, 0.0, 0.0])
    s0 = s.clone()
    s0[0] = 0.0
    torch.testing.assert_close(expert(s, torch.tensor([0.4])), expert(s0, torch.tensor([0.0])))


def test_wrong_action_shape_raises():
    env = LanderBatchedEnv(3)
    env.reset([0, 1, 2])
    with pytest.raises(ValueError, match="shape"):
        env.step(np.zeros((3, 3), np.float32))
    with pytest.raises(ValueError, match="shape"):
        env.step(np.zeros((2, 2), np.float32))
    with pytest.raises(ValueError, match="seed"):
        env.reset([0, 1])


def test_partial_reset_only_changes_indices():
    env = LanderBatchedEnv(4)
    env.reset([0, 1, 2, 3])
    for _ in range(5):
        before, _, _, _ = env.step(np.zeros((4, 2), np.float32))
    after = env.reset([10, 11], indices=[1, 3])
    for k in ("observation", "goal"):
        np.testing.assert_array_equal(after[k][[0, 2]], before[k][[0, 2]])
    for i, seed in ((1, 10), (3, 11)):
        fresh, _ = GoalLunarLander().reset(seed=seed)
        np.testing.assert_array_equal(after["observation"][i], fresh["observation"])
        np.testing.assert_array_equal(after["goal"][i], fresh["goal"])
    _, _, _, info = env.step(np.zeros((4, 2), np.float32))
    np.testing.assert_array_equal(info["elapsed_steps"], [6, 1, 6, 1])


def test_registries():
    spec = env_spec("lander", max_episode_steps=123)
    assert (spec.state_dim, spec.goal_dim, spec.action_dim, spec.max_episode_steps) == (8, 1, 2, 123)
    assert make_batched_env("lander", 2, max_episode_steps=123).spec == spec
    with pytest.raises(ValueError, match="lander"):
        make_batched_env("nope", 2)
    with pytest.raises(ValueError, match="lander"):
        env_spec("nope")
    with pytest.raises(ValueError, match="heuristic"):
        make_expert("nope", "lander")
    with pytest.raises(ValueError, match="needs its checkpoint"):
        make_expert("sac", "lander")
    module = make_expert("heuristic", "lander", min_hover_alt=0.5)
    assert module.in_keys == ["observation", "goal"] and module.out_keys == ["action"]
    assert module.module.min_hover_alt == 0.5


def test_landing_off_the_pad_is_neither_success_nor_crash():
    """Steer to a spot two chunks away from the pad: the landings there count as landed_off_pad."""
    expert = LanderHeuristic()
    env = LanderBatchedEnv(10)
    obs = env.reset(list(range(10)))
    done = np.zeros(10, bool)
    while not done.all():
        goal = torch.from_numpy(obs["goal"])
        wrong_goal = torch.where(goal > 0, goal - 0.4, goal + 0.4)
        obs, _, done, info = env.step(expert(torch.from_numpy(obs["observation"]), wrong_goal).numpy())
    assert not info["success"].any()
    off = np.flatnonzero(info["landed_off_pad"])
    assert len(off) >= 2
    for i in off:
        e = env.envs[i]
        assert not e.lander.awake and not e.game_over
        assert not e.helipad_x1 <= e.lander.position.x <= e.helipad_x2
        assert not info["crash"][i] and not info["timeout"][i]


class _CountdownEnv(BatchedEnvBase):
    """A task without a simulator: env i ends with outcome `plan[i]` after `after[i]` steps."""

    outcome_keys = ("success", "crash", "timeout")

    def __init__(self, plan, after, max_episode_steps=4):
        spec = EnvSpec("countdown", 1, 0, 1, (-1.0,), (1.0,), max_episode_steps)
        super().__init__(len(plan), spec, {"extra": 2})
        self.plan, self.after, self.calls = plan, after, []

    def _reset_envs(self, env_ids, seeds):
        self._set_obs(env_ids, observation=np.asarray(seeds, np.float32)[:, None])

    def _step_envs(self, actions, active):
        self.calls.append(active.tolist())
        self._obs_buffers["observation"][active] += actions[active]
        ends = self._elapsed[active] + 1 >= np.asarray(self.after)[active]
        terminal = {k: ends & np.isin(np.asarray(self.plan)[active], [k, "both"]) for k in ("success", "crash")}
        return np.ones(active.size, np.float32), terminal


def test_batched_env_base_bookkeeping():
    env = _CountdownEnv(["success", "crash", "both", None], [1, 2, 1, 99], max_episode_steps=3)
    assert isinstance(env, BatchedEnv)
    with pytest.raises(RuntimeError, match="never reset"):
        env.step(np.zeros((4, 1)))
    obs = env.reset([10, 20, 30, 40])
    assert set(obs) == {"observation", "goal", "extra"} and obs["extra"].shape == (4, 2)
    for t in range(4):
        obs, reward, done, info = env.step(torch.ones(4, 1))  # torch actions are accepted
    # live envs only reach the task; an ended env keeps its final obs, gets reward 0, stays done
    assert env.calls == [[0, 1, 2, 3], [1, 3], [3]]
    np.testing.assert_array_equal(obs["observation"][:, 0], [11, 22, 31, 43])
    assert done.all() and (reward == 0).all()
    # exclusive in outcome_keys order (env 2 reported both), timeout after max_episode_steps, sticky
    assert info["success"].tolist() == [True, False, True, False]
    assert info["crash"].tolist() == [False, True, False, False]
    assert info["timeout"].tolist() == [False, False, False, True]
    assert info["elapsed_steps"].tolist() == [1, 2, 1, 3]
    env.reset([0], indices=[1])
    _, _, done, info = env.step(np.zeros((4, 1)))
    assert done.tolist() == [True, False, True, True] and not info["crash"][1] and info["elapsed_steps"][1] == 1
    with pytest.raises(ValueError, match="shape"):
        env.step(np.zeros((4, 2)))
