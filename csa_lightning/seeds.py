"""The one home of every seed: named streams of episode seeds, and derived generator seeds.

An episode seed fixes one episode's initial state (goal, terrain, object poses). Every consumer
draws its episodes from its own *stream*, and a stream is a disjoint range of 32-bit seeds for
every pipeline seed, by construction (bit fields, NumPy / SAPIEN seeds are uint32)::

    episode_seed = stream_index << 29 | pipeline_seed << 20 | k        k < 2**20

so no two (stream, pipeline seed) pairs can ever share an episode, whatever the counts. Collection
with pipeline seed 0 keeps the seeds 0, 1, 2, ... it always used. Within the evaluation streams the
paper's "seeds" are blocks of `BLOCK` consecutive episodes: block j holds k = j * BLOCK + i.

No other module computes an episode seed: they call `episode_seeds` / `block_seeds` / `stream_start`.
Generator seeds (a pilot's noise, a DDPM copilot's sampler) come from `derived_seed`.
"""

from __future__ import annotations

import zlib
from typing import Any

import numpy as np

# stream name -> index (the top 3 bits). Append new streams; never reorder (it would change data).
STREAMS: dict[str, int] = {
    "collection": 0,  # expert data collection (datamodules/collection.py)
    "callback": 1,  # training-time rollouts that pick the student's best checkpoint (RolloutCallback)
    "selection": 2,  # alpha selection in `evaluate`
    "report": 3,  # the reported evaluation (Table 1)
    "calibration": 4,  # surrogate eps calibration
    "rl_train": 5,  # RL expert training episodes
    "rl_eval": 6,  # RL expert evaluation episodes
    "play": 7,  # human play sessions and the scripted human's (csa_lightning/human); the last index STREAM_BITS = 3 allows
}
STREAM_BITS, SEED_BITS, EPISODE_BITS = 3, 9, 20
MAX_PIPELINE_SEED = 2**SEED_BITS - 1  # 511
EPISODES_PER_STREAM = 2**EPISODE_BITS  # 1,048,576 episodes per (stream, pipeline seed)
BLOCK = 1024  # episodes per evaluation seed (block); up to EPISODES_PER_STREAM // BLOCK blocks
MAX_BLOCKS = EPISODES_PER_STREAM // BLOCK


def _check(stream: str, pipeline_seed: int) -> int:
    if stream not in STREAMS:
        raise ValueError(f"unknown seed stream {stream!r}; streams: {sorted(STREAMS)}")
    if isinstance(pipeline_seed, bool) or not isinstance(pipeline_seed, (int, np.integer)):
        raise TypeError(f"the pipeline seed must be an integer, got {pipeline_seed!r}")
    if not 0 <= int(pipeline_seed) <= MAX_PIPELINE_SEED:
        raise ValueError(f"the pipeline seed must be in [0, {MAX_PIPELINE_SEED}], got {pipeline_seed}")
    return STREAMS[stream]


def stream_start(stream: str, pipeline_seed: int) -> int:
    """The first episode seed of a stream for one pipeline seed."""
    index = _check(stream, pipeline_seed)
    return index << (SEED_BITS + EPISODE_BITS) | int(pipeline_seed) << EPISODE_BITS


def episode_seeds(stream: str, pipeline_seed: int, count: int, first: int = 0) -> list[int]:
    """Episodes `first .. first + count - 1` of a stream (a resumed run passes `first`)."""
    first, count = int(first), int(count)
    if count < 0 or first < 0 or first + count > EPISODES_PER_STREAM:
        raise ValueError(
            f"stream {stream!r} holds {EPISODES_PER_STREAM} episodes per pipeline seed; asked for "
            f"{count} from episode {first}"
        )
    start = stream_start(stream, pipeline_seed) + first
    return list(range(start, start + count))


def block_seeds(stream: str, pipeline_seed: int, block: int, episodes: int) -> list[int]:
    """The episodes of evaluation seed (block) `block`: the paper's "seed" of `episodes` rollouts."""
    if not 0 <= int(block) < MAX_BLOCKS:
        raise ValueError(f"block must be in [0, {MAX_BLOCKS}), got {block}")
    if not 1 <= int(episodes) <= BLOCK:
        raise ValueError(f"episodes per seed must be in [1, {BLOCK}], got {episodes}")
    return episode_seeds(stream, pipeline_seed, int(episodes), first=int(block) * BLOCK)


def stream_of(episode_seed: int) -> tuple[str, int, int]:
    """(stream, pipeline seed, k) of an episode seed: what `results.json` and datasets record."""
    s = int(episode_seed)
    index, seed, k = s >> (SEED_BITS + EPISODE_BITS), (s >> EPISODE_BITS) & MAX_PIPELINE_SEED, s & (EPISODES_PER_STREAM - 1)
    name = next((n for n, i in STREAMS.items() if i == index), None)
    if name is None or s >= 2**32:
        raise ValueError(f"{episode_seed} is not an episode seed of any stream")
    return name, seed, k


def describe(stream: str, pipeline_seed: int, seeds: list[int]) -> dict[str, Any]:
    """A JSON record of which stream and range a consumer used (datasets, results.json)."""
    return {
        "stream": stream,
        "pipeline_seed": int(pipeline_seed),
        "first": min(seeds) if seeds else None,
        "last": max(seeds) if seeds else None,
        "count": len(seeds),
        "layout": "stream_index << 29 | pipeline_seed << 20 | k (csa_lightning/seeds.py)",
    }


def derived_seed(*parts: Any) -> int:
    """A 32-bit generator seed from ints / strings / floats, stable across processes and Pythons."""
    entropy = []
    for p in parts:
        if isinstance(p, str):
            entropy.append(zlib.crc32(p.encode()))
        elif isinstance(p, float):
            entropy.append(int(round(p * 1_000_000)))
        else:
            entropy.append(int(p))
    return int(np.random.SeedSequence(entropy).generate_state(1)[0])


__all__ = [
    "BLOCK",
    "EPISODES_PER_STREAM",
    "MAX_PIPELINE_SEED",
    "STREAMS",
    "block_seeds",
    "derived_seed",
    "describe",
    "episode_seeds",
    "stream_of",
    "stream_start",
]
