"""Learned experts: SAC / PPO trainers (tiny runs), checkpoints, resume, export, loading, curriculum."""

from __future__ import annotations

import os

import numpy as np
import pytest
import torch
from tensordict import TensorDict

torch.set_num_threads(1)

# tiny, fast settings: a few hundred env steps, small nets
SAC_TINY = dict(
    env="lander",
    hidden_sizes=(32, 32),
    batch_size=32,
    init_random_frames=100,
    learning_starts=100,
    frames_per_batch=100,
    eval_every=0,
    eval_episodes=4,
    checkpoint_every=100,
    log_every=100,
)


@pytest.fixture(scope="module")
def sac_run(tmp_path_factory):
    from csa_lightning.rl.sac import train_sac

    out = str(tmp_path_factory.mktemp("sac"))
    summary = train_sac(out_dir=out, total_frames=300, **SAC_TINY)
    return out, summary


def _batch(n: int = 7, seed: int = 0) -> TensorDict:
    g = torch.Generator().manual_seed(seed)
    return TensorDict(
        {"observation": torch.randn(n, 8, generator=g), "goal": torch.rand(n, 1, generator=g) * 1.6 - 0.8},
        batch_size=[n],
    )


def test_sac_trains_and_writes_files(sac_run):
    out, summary = sac_run
    assert summary["env_steps"] == 300
    assert summary["updates"] > 0
    for name in ("last.pt", "expert.pt", "expert_last.pt", "summary.json", "eval_history.jsonl"):
        assert os.path.isfile(os.path.join(out, name)), name
    assert summary["final_eval"]["episodes"] == 4
    assert 0.0 <= summary["final_eval"]["success"] <= 100.0
    assert not any(f.endswith(".tmp") for f in os.listdir(out))  # atomic writes leave no temp files

    from tensorboard.backend.event_processing.event_accumulator import EventAccumulator

    acc = EventAccumulator(os.path.join(out, "tb"))
    acc.Reload()
    tags = set(acc.Tags()["scalars"])
    for tag in ("charts/episode_return", "charts/success_rate", "charts/env_steps_per_s", "charts/updates_per_s",
                "losses/actor", "losses/qvalue", "losses/alpha"):
        assert tag in tags, tag


def test_expert_file_is_self_contained_and_acts(sac_run):
    out, _ = sac_run
    path = os.path.join(out, "expert.pt")
    ckpt = torch.load(path, weights_only=True)
    assert ckpt["algorithm"] == "sac"
    assert ckpt["obs_spec"] == {
        "env_name": "lander", "observation_dim": 8, "goal_dim": 1, "action_dim": 2,
        "action_low": [-1.0, -1.0], "action_high": [1.0, 1.0],
    }
    assert ckpt["arch"]["hidden_sizes"] == [32, 32]

    from csa_lightning.experts import make_expert
    from csa_lightning.experts.learned import load_learned_expert

    expert = load_learned_expert(path, "lander")
    assert list(expert.in_keys) == ["observation", "goal"] and list(expert.out_keys) == ["action"]
    a1 = expert(_batch())["action"]
    a2 = expert(_batch())["action"]
    assert a1.shape == (7, 2) and a1.dtype == torch.float32
    assert torch.equal(a1, a2)  # deterministic
    assert (a1.abs() <= 1.0).all()
    via_registry = make_expert("sac", "lander", path=path)
    assert torch.equal(via_registry(_batch())["action"], a1)


def test_expert_matches_training_actor_on_env_observations():
    """The exported expert concatenates (observation, goal) exactly like the training env."""
    from torchrl.envs.utils import ExplorationType, set_exploration_type

    from csa_lightning.experts.learned import PILOT_OBS_IN_KEYS, build_actor, expert_module, obs_spec_for
    from csa_lightning.rl.envs import make_torchrl_env

    env = make_torchrl_env("lander", seed=1)
    td = env.rollout(20)  # [20] steps of the random-init actor's inputs
    env.close()
    torch.testing.assert_close(td["pilot_observation"], torch.cat([td[k] for k in PILOT_OBS_IN_KEYS], -1))
    torch.manual_seed(0)
    actor = build_actor(9, [-1.0, -1.0], [1.0, 1.0], (16, 16))
    with torch.no_grad(), set_exploration_type(ExplorationType.DETERMINISTIC):
        trained_view = actor(td.select("pilot_observation").clone())["action"]
    expert = expert_module(actor, obs_spec_for("lander", 8, 1, [-1.0, -1.0], [1.0, 1.0]))
    with torch.no_grad():
        expert_view = expert(td.select("observation", "goal").clone())["action"]
    torch.testing.assert_close(expert_view, trained_view)


def test_resume_continues_from_saved_step(sac_run, tmp_path):
    import shutil

    from csa_lightning.rl.sac import train_sac

    out, first = sac_run
    copy = str(tmp_path / "resumed")
    shutil.copytree(out, copy)
    saved = torch.load(os.path.join(copy, "last.pt"), weights_only=True)
    assert saved["env_steps"] == 300 and saved["updates"] == first["updates"]
    summary = train_sac(out_dir=copy, total_frames=500, **SAC_TINY)
    assert summary["resumed_from"] == 300
    assert summary["env_steps"] == 500
    assert summary["updates"] > first["updates"]
    assert len(summary["history"]) == len(first["history"]) + 1
    # nothing left to do: a second call returns at once
    again = train_sac(out_dir=copy, total_frames=500, **SAC_TINY)
    assert again["env_steps"] == 500 and again["updates"] == summary["updates"]


def test_wrong_env_spec_raises(sac_run, tmp_path):
    from csa_lightning.experts.learned import check_obs_spec, load_learned_expert

    out, _ = sac_run
    ckpt = torch.load(os.path.join(out, "expert.pt"), weights_only=True)
    bad = dict(ckpt)
    bad["obs_spec"] = dict(ckpt["obs_spec"], goal_dim=0, observation_dim=46, env_name="charger")
    bad_path = str(tmp_path / "bad.pt")
    torch.save(bad, bad_path)
    with pytest.raises(ValueError, match=r"does not match env 'lander'.*observation_dim"):
        load_learned_expert(bad_path, "lander")
    with pytest.raises(ValueError, match="action_high"):
        check_obs_spec(dict(ckpt["obs_spec"], action_high=[2.0, 1.0]), "lander")
    with pytest.raises(ValueError, match="not a learned expert file"):
        load_learned_expert(os.path.join(out, "last.pt"), "lander")
    with pytest.raises(ValueError, match="unknown env"):
        load_learned_expert(os.path.join(out, "expert.pt"), "no-such-env")


def test_pad_shaping_matches_stock_for_centre_pad():
    """With the pad at the centre (goal 0) the re-targeted reward equals the stock one on
    non-terminal steps; terminal rewards follow the outcome."""
    from csa_lightning.rl.envs import make_lander_gym_env

    pad = make_lander_gym_env("pad")
    stock = make_lander_gym_env("stock")
    rng = np.random.default_rng(0)
    o1, _ = pad.reset(seed=3, options={"pad_chunk": 5})
    o2, _ = stock.reset(seed=3, options={"pad_chunk": 5})
    assert o1["goal"][0] == 0.0
    for _ in range(400):
        a = rng.uniform(-1, 1, size=2).astype(np.float32)
        o1, r1, t1, tr1, i1 = pad.step(a)
        o2, r2, t2, tr2, _ = stock.step(a)
        np.testing.assert_allclose(o1["observation"], o2["observation"])
        if t1 or tr1:
            expected = 100.0 if i1["success"][0] else (-100.0 if i1["crash"][0] else 0.0)
            if t1:
                assert r1 == expected
            break
        assert r1 == pytest.approx(r2, abs=1e-3)
    # an off-centre pad changes the shaping
    o, _ = pad.reset(seed=3, options={"pad_chunk": 1})
    assert o["goal"][0] == pytest.approx(-0.8)


def test_curriculum_schedule():
    from csa_lightning.rl.ppo import CurriculumSchedule

    lin = CurriculumSchedule(start=0.018, end=0.005, mode="linear", warmup_steps=100, duration_steps=1000)
    assert lin.update(0) == pytest.approx(0.018)
    assert lin.update(100) == pytest.approx(0.018)
    assert lin.update(600) == pytest.approx(0.0115)
    assert lin.update(1100) == 0.005 and lin.update(10_000) == 0.005 and lin.done

    exp = CurriculumSchedule(start=0.018, end=0.005, mode="exponential", duration_steps=1000)
    assert exp.update(500) == pytest.approx((0.018 * 0.005) ** 0.5)
    assert exp.update(1000) == 0.005

    suc = CurriculumSchedule(start=0.018, end=0.005, mode="success", success_threshold=0.8,
                             shrink_factor=0.5, patience_steps=100, warmup_steps=50)
    assert suc.update(10, 1.0) == 0.018  # warm-up
    assert suc.update(60, 0.5) == 0.018  # below threshold
    assert suc.update(60, None) == 0.018  # no success estimate yet
    assert suc.update(70, 0.9) == pytest.approx(0.009)
    assert suc.update(120, 0.9) == pytest.approx(0.009)  # patience
    assert suc.update(170, 0.8) == 0.005  # clipped at end
    assert suc.done and suc.num_shrinks == 2
    assert suc.update(1000, 1.0) == 0.005
    state = suc.state_dict()
    fresh = CurriculumSchedule(**state["config"])
    fresh.load_state_dict(state)
    assert fresh.value == 0.005 and fresh.num_shrinks == 2 and fresh.last_shrink_step == 170

    with pytest.raises(ValueError, match="mode"):
        CurriculumSchedule(mode="sometimes")
    with pytest.raises(ValueError, match="shrinks"):
        CurriculumSchedule(start=0.005, end=0.018)


def test_ppo_runs_on_lander_with_curriculum(tmp_path):
    from csa_lightning.experts.learned import load_learned_expert
    from csa_lightning.rl.ppo import CurriculumSchedule, train_ppo

    seen: list[float] = []
    cur = CurriculumSchedule(start=0.018, end=0.005, mode="linear", duration_steps=256)
    kwargs = dict(env="lander", out_dir=str(tmp_path / "ppo"), hidden_sizes=(32, 32), frames_per_batch=128,
                  minibatch_size=64, ppo_epochs=2, eval_every=0, eval_episodes=4, log_every=128,
                  curriculum=cur, curriculum_setter=lambda env, tol: seen.append(tol))
    summary = train_ppo(total_frames=256, **kwargs)
    assert summary["env_steps"] == 256 and summary["updates"] == 2 * 2 * 2
    assert seen[0] == 0.018 and seen[-1] == 0.005 and summary["tolerance"] == 0.005
    expert = load_learned_expert(summary["expert_path"], "lander")
    assert expert(_batch(3))["action"].shape == (3, 2)
    resumed = train_ppo(total_frames=384, **dict(kwargs, curriculum=CurriculumSchedule(
        start=0.018, end=0.005, mode="linear", duration_steps=256)))
    assert resumed["resumed_from"] == 256 and resumed["env_steps"] == 384


def test_train_expert_dispatch():
    from csa_lightning.rl.train import train_expert

    with pytest.raises(ValueError, match="unknown algorithm"):
        train_expert("dqn")


def test_resumed_training_env_continues_the_episode_seed_stream():
    """A resumed RL run draws fresh episode seeds (no replay of the first episodes, no uint32 overflow)."""
    from csa_lightning.envs import make_batched_env
    from csa_lightning.envs.torchrl_env import TorchRLBatchedEnv
    from csa_lightning.rl.envs import seed_training_env
    from csa_lightning.seeds import episode_seeds

    env = TorchRLBatchedEnv(make_batched_env("lander", 2), seed=3)
    assert env.reset()["episode_seed"].flatten().tolist() == episode_seeds("collection", 3, 2)
    seed_training_env(env, 3, env_steps=27_600, episodes=10)
    assert env.reset()["episode_seed"].flatten().tolist() == episode_seeds("collection", 3, 2, first=12)
    with pytest.raises(ValueError, match="2\\*\\*32"):
        env.seed_episodes(27_600)


def test_training_env_pad_shaping_matches_the_gymnasium_reference():
    """The lander's training reward (a TorchRL transform on the batched env) is the reference shaping."""
    from csa_lightning.rl.envs import make_lander_gym_env, make_torchrl_env

    env = make_torchrl_env("lander", seed=0)
    td = env.rollout(400)[0]  # the random-action episode of the first "rl_train" seed
    env.close()
    ref = make_lander_gym_env("pad")
    obs, _ = ref.reset(seed=int(td["episode_seed"][0]))
    np.testing.assert_allclose(obs["observation"], td["observation"][0].numpy(), atol=1e-6)
    rewards = []
    for action in td["action"].numpy():
        obs, r, terminated, truncated, _ = ref.step(action)
        rewards.append(r)
        if terminated or truncated:
            break
    assert len(rewards) == td.shape[0] and bool(td["next", "done"][-1])
    np.testing.assert_allclose(td["next", "reward"][:, 0].numpy(), rewards, atol=1e-3)
    assert float(td["next", "episode_reward"][-1]) == pytest.approx(sum(rewards), abs=1e-2)
