"""The seed streams: disjoint by construction, and nothing outside csa_lightning.seeds makes episode seeds."""

from __future__ import annotations

import itertools

import pytest

from csa_lightning import seeds

# the largest count any config or default draws from each stream, per pipeline seed
LARGEST = {
    "collection": 200_000 // 40,  # 200K transitions of episodes >= 40 steps, with rejected episodes: < 5000
    "callback": 20,
    "selection": seeds.BLOCK * 2,
    "report": seeds.BLOCK * 10,
    "calibration": 100,
    "rl_train": 3_000_000 // 50,  # 3M env steps of episodes >= 50 steps
    "rl_eval": 300,
    "play": 10_000,  # human sessions (~20 s an episode: 10K episodes is ~55 hours of flying per pipeline seed)
}


def test_streams_are_pairwise_disjoint_for_pipeline_seeds_0_to_99():
    ranges = []
    for stream, count in LARGEST.items():
        for s in range(100):
            first = seeds.episode_seeds(stream, s, 1)[0]
            last = seeds.episode_seeds(stream, s, 1, first=count - 1)[0]
            ranges.append((first, last, stream, s))
    ranges.sort()
    for (a0, a1, sa, pa), (b0, b1, sb, pb) in zip(ranges, ranges[1:]):
        assert a1 < b0, f"{sa}/{pa} [{a0}, {a1}] overlaps {sb}/{pb} [{b0}, {b1}]"
    assert ranges[-1][1] < 2**32  # SAPIEN / NumPy seeds are uint32


def test_a_seed_names_its_stream_and_bad_requests_are_errors():
    for stream, s, k in itertools.product(seeds.STREAMS, (0, 7, seeds.MAX_PIPELINE_SEED), (0, 5, seeds.EPISODES_PER_STREAM - 1)):
        assert seeds.stream_of(seeds.episode_seeds(stream, s, 1, first=k)[0]) == (stream, s, k)
    assert seeds.episode_seeds("collection", 0, 3) == [0, 1, 2]  # collection with seed 0 keeps its old seeds
    with pytest.raises(ValueError, match="unknown seed stream"):
        seeds.episode_seeds("evaluation", 0, 1)
    with pytest.raises(ValueError, match="holds"):
        seeds.episode_seeds("report", 0, 2, first=seeds.EPISODES_PER_STREAM - 1)
    with pytest.raises(ValueError, match="pipeline seed"):
        seeds.episode_seeds("report", seeds.MAX_PIPELINE_SEED + 1, 1)
    with pytest.raises(TypeError, match="integer"):
        seeds.episode_seeds("report", True, 1)
    with pytest.raises(ValueError, match="episodes per seed"):
        seeds.block_seeds("report", 0, 0, seeds.BLOCK + 1)
    assert seeds.block_seeds("report", 3, 2, 30) == seeds.episode_seeds("report", 3, 30, first=2 * seeds.BLOCK)


def test_derived_seeds_are_stable_and_distinct():
    assert seeds.derived_seed(1, "noisy", "pilot") == seeds.derived_seed(1, "noisy", "pilot")
    assert seeds.derived_seed(1, "noisy", "pilot") != seeds.derived_seed(1, "laggy", "pilot")
    assert 0 <= seeds.derived_seed("x", 0.3) < 2**32


def test_callback_episodes_are_never_collected_or_reported(tmp_path):
    """Pipeline seeds 0 and 1: what collection kept, what the callback rolls out, what evaluation reports."""
    from tensordict import TensorDict

    from csa_lightning.callbacks import RolloutCallback
    from csa_lightning.datamodules import collect
    from csa_lightning.evaluation.plan import EvaluationPlan
    from csa_lightning.evaluation.protocol import Unit, unit_episode_seeds
    from csa_lightning.tasks import Task

    used: dict[str, set[int]] = {}
    for s in (0, 1):
        path = collect(str(tmp_path / f"data{s}"), num_transitions=300, num_envs=4, seed=s, frames_per_env=50, progress=False)
        used[f"collection/{s}"] = set(TensorDict.load_memmap(str(path / "tensors"))["episode_seed"].tolist())
        used[f"callback/{s}"] = set(RolloutCallback(episodes=20, seed=s).episode_seeds)
        plan = EvaluationPlan(task=Task(), out_dir=str(tmp_path), pipeline_seed=s)
        for split, blocks in (("report", plan.seeds), ("selection", plan.selection_seeds)):
            used[f"{split}/{s}"] = {e for b in blocks for e in unit_episode_seeds(plan, Unit("noisy", "csa", 0.3, split, b))}
    assert len(used["report/0"]) == 10 * 30 and len(used["selection/0"]) == 2 * 30 and used["collection/0"]
    names = sorted(used)
    for i, a in enumerate(names):
        for b in names[i + 1:]:
            assert not used[a] & used[b], f"{a} and {b} share episode seeds {sorted(used[a] & used[b])[:5]}"
