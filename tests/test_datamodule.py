"""Collection with rejection sampling and the memory-mapped TransitionDataModule."""

import json

import numpy as np
import pytest
import torch

from csa_lightning.datamodules import TransitionDataModule, collect, read_metadata
from csa_lightning.datamodules.slowed_states import KNOWN_GRIPPERS, GripperTargets, resolve_velocity_dims, slow_down
from csa_lightning.envs import EnvSpec, register_env
from csa_lightning.envs.lander import LanderBatchedEnv


@pytest.fixture(scope="module")
def dataset(tmp_path_factory):
    path = tmp_path_factory.mktemp("data") / "lander"
    collect(str(path), num_transitions=3000, num_envs=4, seed=3, progress=False)
    return path


def test_dataset_layout_and_metadata(dataset):
    meta = read_metadata(dataset)
    assert meta["num_transitions"] == 3000 and meta["state_dim"] == 8 and meta["action_dim"] == 2
    assert meta["episodes_kept"] >= 1 and meta["episodes_tried"] >= meta["episodes_kept"]
    assert meta["action_low"] == [-1.0, -1.0] and "torch" in meta["library_versions"]
    dm = TransitionDataModule(str(dataset), batch_size=256)
    data = dm.data
    assert data["observation"].shape == (3000, 8) and data["next", "observation"].shape == (3000, 8)
    assert data["goal"].shape == (3000, 1) and data["action"].shape == (3000, 2)
    # transitions are consecutive within an episode: next/observation[t] == observation[t + 1]
    ep = data["episode"]
    same = (ep[1:] == ep[:-1]).nonzero().flatten()
    torch.testing.assert_close(data["next", "observation"][same], data["observation"][same + 1])
    assert not list(dataset.parent.glob("lander.tmp-*")), "temporary folder left behind"


def test_second_collect_reuses_and_mismatch_refuses(dataset):
    before = (dataset / "metadata.json").stat().st_mtime_ns
    collect(str(dataset), num_transitions=3000, num_envs=4, seed=3, progress=False)
    assert (dataset / "metadata.json").stat().st_mtime_ns == before
    with pytest.raises(FileExistsError, match="different settings"):
        collect(str(dataset), num_transitions=4000, num_envs=4, seed=3, progress=False)


def test_incomplete_folder_is_not_taken_for_a_dataset(tmp_path):
    (tmp_path / "half").mkdir()
    with pytest.raises(FileExistsError, match="not a complete dataset"):
        collect(str(tmp_path / "half"), num_transitions=100, progress=False)
    with pytest.raises(FileNotFoundError, match="Collect it first"):
        TransitionDataModule(str(tmp_path / "half"))


def test_split_by_episode_batches_and_stats(dataset):
    dm = TransitionDataModule(str(dataset), batch_size=128, val_fraction=0.2)
    train, val = dm.split
    episodes = dm.data["episode"]
    assert set(episodes[train].tolist()).isdisjoint(episodes[val].tolist())
    assert len(train) + len(val) == 3000 and len(val) > 0
    batch = next(iter(dm.train_dataloader()))
    assert batch["observation"].shape == (128, 8) and batch["action"].shape == (128, 2)
    stats = dm.normalizer_stats
    np.testing.assert_allclose(stats["state_mean"], dm.data["observation"][train].mean(0).numpy(), atol=1e-4)
    assert dm.state_dim == 8 and dm.action_dim == 2


def test_dataset_that_does_not_match_the_env_is_a_clear_error(dataset):
    register_env(
        "fake5",
        LanderBatchedEnv,
        lambda **_: EnvSpec("fake5", state_dim=5, goal_dim=1, action_dim=2, action_low=(-1, -1), action_high=(1, 1), max_episode_steps=10),
    )
    with pytest.raises(ValueError, match="state_dim=8 .* has state_dim=5"):
        TransitionDataModule(str(dataset), env="fake5")


def test_collection_is_reproducible(tmp_path):
    a = collect(str(tmp_path / "a"), num_transitions=800, num_envs=2, seed=7, progress=False)
    b = collect(str(tmp_path / "b"), num_transitions=800, num_envs=2, seed=7, progress=False)
    da, db = TransitionDataModule(str(a)).data, TransitionDataModule(str(b)).data
    torch.testing.assert_close(da["action"].clone(), db["action"].clone())
    assert json.loads((a / "metadata.json").read_text())["episodes_tried"] == json.loads((b / "metadata.json").read_text())["episodes_tried"]


def test_successful_episodes_keeps_whole_successful_episodes_across_batches():
    from csa_lightning.datamodules.collection import BATCH_KEYS, SuccessfulEpisodes

    def batch(steps, done, success):  # one env; each step's fields carry its global step number
        steps = np.asarray(steps)[None]
        fields = {k: steps[..., None].astype(np.float32) for k in BATCH_KEYS}
        fields["reward"] = fields["reward"][..., 0]
        fields["episode_seed"] = steps.astype(np.int64)
        return fields, np.asarray(done, bool)[None], np.asarray(success, bool)[None]

    kept = SuccessfulEpisodes(num_envs=1, num_transitions=6)
    # steps 0-2: an episode that succeeds at 2, then 3-4 one that fails at 4, then 5 opens an episode ...
    kept.add(*batch([0, 1, 2, 3, 4, 5], [0, 0, 1, 0, 1, 0], [0, 0, 1, 0, 0, 0]))
    assert (kept.kept, kept.tried, kept.succeeded) == (3, 2, 1) and not kept.full
    # ... that spans into this batch and succeeds at 7; 8-9 would succeed but only 6 transitions are asked for
    kept.add(*batch([6, 7, 8, 9], [0, 1, 0, 1], [0, 1, 0, 1]))
    data = kept.tensordict()
    assert kept.full and kept.kept == 6 and len(data) == 6
    assert data["episode_seed"].tolist() == [0, 1, 2, 5, 6, 7]  # the failed episode (3, 4) is gone; 5-7 is whole
    assert data["episode"].tolist() == [0, 0, 0, 1, 1, 1]
    assert data["action"].dtype == torch.float32 and data["next", "observation"][:, 0].tolist() == [0, 1, 2, 5, 6, 7]


def _batch(rows: int = 2000, state_dim: int = 8) -> dict[str, torch.Tensor]:
    g = torch.Generator().manual_seed(0)
    return {"observation": torch.randn(rows, state_dim, generator=g), "action": torch.randn(rows, 2, generator=g),
            "next_observation": torch.randn(rows, state_dim, generator=g)}


def test_slowed_states_scale_only_the_velocities_of_a_share_of_rows_by_one_factor_in_0_1():
    batch, dims = _batch(), [2, 3, 5]
    out = slow_down(batch, dims, 0.5, torch.Generator().manual_seed(1))
    others = [d for d in range(8) if d not in dims]
    torch.testing.assert_close(out["action"], batch["action"], rtol=0, atol=0)
    for key in ("observation", "next_observation"):
        torch.testing.assert_close(out[key][:, others], batch[key][:, others], rtol=0, atol=0)
    ratio = out["observation"][:, dims] / batch["observation"][:, dims]
    factor = ratio[:, :1]
    torch.testing.assert_close(ratio, factor.expand_as(ratio))  # one factor per row, on every velocity
    torch.testing.assert_close(out["next_observation"][:, dims] / batch["next_observation"][:, dims], ratio)
    assert ((factor >= 0) & (factor <= 1)).all()
    slowed = (factor < 1).float().mean().item()
    assert 0.45 < slowed < 0.55, slowed
    assert factor[factor < 1].std() > 0.2  # spread over (0, 1), not one value
    again = slow_down(batch, dims, 0.5, torch.Generator().manual_seed(1))
    torch.testing.assert_close(again["observation"], out["observation"], rtol=0, atol=0)
    other = slow_down(batch, dims, 0.5, torch.Generator().manual_seed(2))
    assert not torch.equal(other["observation"], out["observation"])
    unchanged = slow_down(batch, dims, 0.0, torch.Generator().manual_seed(1))
    assert all(torch.equal(unchanged[k], batch[k]) for k in batch)


def test_slowed_states_hold_open_fingers_at_the_slowed_open_command():
    batch, dims, gripper = _batch(), [2, 3, 5], GripperTargets((0, 1), -0.01, 0.04)
    for key in ("observation", "next_observation"):
        batch[key][:, :2] = torch.where(torch.arange(2000)[:, None] % 2 == 0, 0.04, 0.015)  # open / closed on an object
    out = slow_down(batch, dims, 0.5, torch.Generator().manual_seed(1), gripper)
    factor = out["observation"][:, 2] / batch["observation"][:, 2]
    slowed = factor < 1
    for key in ("observation", "next_observation"):
        expected = torch.minimum(batch[key][:, :2], (-0.01 + (factor[:, None] + 1) / 2 * 0.05))
        torch.testing.assert_close(out[key][slowed, :2], expected[slowed])
        assert torch.equal(out[key][~slowed], batch[key][~slowed])  # rows not chosen: as collected
    is_open = batch["observation"][:, 0] == 0.04
    assert (out["observation"][slowed & is_open, 0] < 0.04).all()
    assert torch.equal(out["observation"][~is_open, :2], batch["observation"][~is_open, :2])  # closed: cap >= -0.01 + 0.025
    # without the gripper, the fingers are left alone
    plain = slow_down(batch, dims, 0.5, torch.Generator().manual_seed(1))
    assert torch.equal(plain["observation"][:, :2], batch["observation"][:, :2])


def test_only_training_batches_get_slowed_states(dataset):
    dm = TransitionDataModule(str(dataset), batch_size=256, val_fraction=0.2, slowed_state_fraction=1.0, velocity_dims=[2, 3, 5])
    rows = list(range(256))
    for loader, slowed in ((dm.train_dataloader(), True), (dm.val_dataloader(), False)):
        ds = loader.dataset
        got = ds.__getitems__(rows)["observation"]
        raw = ds.data[ds.indices[torch.as_tensor(rows)]]["observation"]
        assert torch.equal(got[:, [0, 1, 4, 6, 7]], raw[:, [0, 1, 4, 6, 7]])
        assert (got[:, [2, 3, 5]].abs() <= raw[:, [2, 3, 5]].abs()).all()
        assert torch.equal(got, raw) is not slowed
    plain = TransitionDataModule(str(dataset), batch_size=256, val_fraction=0.2)
    assert plain.train_dataloader().dataset.transform is None


@pytest.mark.parametrize(
    "kwargs, match",
    [({"slowed_state_fraction": 1.5, "velocity_dims": [2]}, "slowed_state_fraction must be in"),
     ({"slowed_state_fraction": 0.5}, "set data.velocity_dims"),
     ({"slowed_state_fraction": 0.5, "velocity_dims": [2, 8]}, r"distinct state indices in \[0, 8\)"),
     ({"slowed_state_fraction": 0.5, "velocity_dims": [2, 2]}, "distinct state indices")],
)
def test_slowed_states_refuse_bad_settings(dataset, kwargs, match):
    with pytest.raises(ValueError, match=match):
        TransitionDataModule(str(dataset), **kwargs)


def test_maniskill_tasks_know_their_velocity_entries():
    from csa_lightning.envs.maniskill import STATE_DIMS

    for task in ("peg", "charger"):
        assert resolve_velocity_dims(task, None, STATE_DIMS[task]) == tuple(range(9, 18))
        gripper = KNOWN_GRIPPERS[task]
        assert gripper.dims == (7, 8)
        torch.testing.assert_close(gripper.open_target(torch.tensor([-1.0, 1.0])), torch.tensor([-0.01, 0.04]))
