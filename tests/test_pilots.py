"""Surrogate pilots corrupt the expert the way the paper defines, reproducibly."""

import numpy as np
import pytest
import torch
from tensordict.nn import TensorDictModule

from csa_lightning.pilots import make_pilot


class ConstantExpert(torch.nn.Module):
    def forward(self, observation, goal):
        return torch.full((observation.shape[0], 2), 0.5) * torch.sign(observation[:, :2] + 1e-6)


EXPERT = TensorDictModule(ConstantExpert(), in_keys=["observation", "goal"], out_keys=["action"])


def obs(n=4000, t=0):
    o = np.ones((n, 8), np.float32) * (1 if t % 2 == 0 else -1)
    return {"observation": o, "goal": np.zeros((n, 1), np.float32)}


def test_slow_scales_the_expert():
    p = make_pilot("slow", EXPERT, 0.4, (-1, -1), (1, 1))
    p.reset(4, 0)
    np.testing.assert_allclose(p.act(obs(4)), 0.6 * 0.5)


def test_noisy_replaces_a_fraction_eps_with_uniform_actions():
    p = make_pilot("noisy", EXPERT, 0.3, (-1, -1), (1, 1))
    p.reset(4000, 0)
    a = p.act(obs())
    replaced = np.any(a != 0.5, axis=1)
    assert abs(replaced.mean() - 0.3) < 0.03
    assert a.min() >= -1 and a.max() <= 1


def test_laggy_repeats_the_previous_action_with_probability_eps():
    p = make_pilot("laggy", EXPERT, 0.85, (-1, -1), (1, 1))
    p.reset(4000, 0)
    first = p.act(obs(t=0))  # +0.5 everywhere
    second = p.act(obs(t=1))  # the expert now says -0.5
    assert np.all(first == 0.5)
    assert abs((second[:, 0] == 0.5).mean() - 0.85) < 0.03


def test_noised_adds_gaussian_noise_of_std_eps():
    p = make_pilot("noised", EXPERT, 0.1, (-1, -1), (1, 1))
    p.reset(4000, 0)
    a = p.act(obs())
    assert abs((a - 0.5).std() - 0.1) < 0.01


def test_same_seed_same_actions_and_bad_eps():
    p = make_pilot("noisy", EXPERT, 0.5, (-1, -1), (1, 1))
    p.reset(10, 3)
    a = p.act(obs(10))
    p.reset(10, 3)
    np.testing.assert_array_equal(a, p.act(obs(10)))
    with pytest.raises(ValueError, match="eps"):
        make_pilot("noisy", EXPERT, 1.5, (-1, -1), (1, 1))
    with pytest.raises(ValueError, match="unknown pilot"):
        make_pilot("sleepy", EXPERT, 0.1, (-1, -1), (1, 1))


def test_rollout_callback_alpha_defaults_follow_the_task():
    """The training-time alpha sweep defaults to the task's grid (low for millimetre tasks); bad grids fail early."""
    from types import SimpleNamespace

    from csa_lightning.callbacks import RolloutCallback
    from csa_lightning.pilots import DEFAULT_ALPHAS, DEFAULT_EPS

    def setup(cb, env, expert):
        trainer = SimpleNamespace(datamodule=SimpleNamespace(metadata={"env": env, "expert": expert}))
        cb.setup(trainer, None, "fit")
        return cb

    peg = setup(RolloutCallback(), "peg", "scripted")
    assert peg.alphas == list(DEFAULT_ALPHAS["peg"]) and max(peg.alphas) < max(DEFAULT_ALPHAS["lander"])
    assert peg.pilots == DEFAULT_EPS["peg"]
    assert setup(RolloutCallback(), "lander", "heuristic").alphas == list(DEFAULT_ALPHAS["lander"])
    assert setup(RolloutCallback(alphas=[0.5]), "peg", "scripted").alphas == [0.5]
    with pytest.raises(ValueError, match="alphas"):
        setup(RolloutCallback(alphas=[0.0, 1.5]), "lander", "heuristic")
