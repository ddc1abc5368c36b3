"""Statistics of an evaluation: per-seed rates, their mean / std, and bootstrap confidence intervals.

The paper reports mean +- std over seeds of the per-seed success rate. On top of that, every
success / crash cell gets a 95% bootstrap interval (episodes resampled within each seed, so the
seed structure is kept), and each copilot is compared with the bare surrogate on the *same*
episodes (common random numbers make the two paired): the interval of the paired difference.
"""

from __future__ import annotations

import math
from typing import Any, Sequence

import numpy as np

METRICS = ("success", "crash", "timeout", "return", "length", "action_deviation")
BOOTSTRAP_SAMPLES = 2000  # Efron & Tibshirani: 1000-2000 resamples for a percentile interval
CONFIDENCE = 0.95


def finite_or_none(x: float) -> float | None:
    return float(x) if math.isfinite(x) else None


def aggregate(per_seed: Sequence[dict[str, float]]) -> dict[str, Any]:
    """Per-seed summaries (rates in percent) -> mean and std over seeds (population std, ddof 0)."""
    out: dict[str, Any] = {}
    for m in METRICS:
        values = np.array([s[m] for s in per_seed], dtype=np.float64)
        out[f"{m}_mean"] = finite_or_none(values.mean())
        out[f"{m}_std"] = finite_or_none(values.std())
        out[f"{m}_per_seed"] = [finite_or_none(v) for v in values]
    return out


def _resample_means(outcomes: np.ndarray, samples: int, seed: int) -> np.ndarray:
    """Bootstrap distribution of the mean over seeds of the per-seed mean; outcomes [seeds, episodes]."""
    rng = np.random.default_rng(seed)
    n_seeds, n_episodes = outcomes.shape
    idx = rng.integers(0, n_episodes, size=(samples, n_seeds, n_episodes))
    picked = np.take_along_axis(np.broadcast_to(outcomes, (samples, n_seeds, n_episodes)), idx, axis=2)
    return picked.mean(axis=(1, 2))


def bootstrap_ci(outcomes: Sequence[Sequence[float]], samples: int = BOOTSTRAP_SAMPLES, seed: int = 0,
                 confidence: float = CONFIDENCE) -> tuple[float, float]:
    """Percentile interval (in percent) of the mean rate, episodes resampled within seeds."""
    x = np.asarray(outcomes, dtype=np.float64)
    if x.ndim != 2 or x.size == 0:
        raise ValueError(f"outcomes must be [seeds, episodes] with at least one episode, got shape {x.shape}")
    means = _resample_means(x, samples, seed) * 100.0
    tail = (1.0 - confidence) / 2.0 * 100.0
    lo, hi = np.percentile(means, [tail, 100.0 - tail])
    return float(lo), float(hi)


def paired_difference_ci(treated: Sequence[Sequence[float]], control: Sequence[Sequence[float]],
                         samples: int = BOOTSTRAP_SAMPLES, seed: int = 0, confidence: float = CONFIDENCE) -> dict[str, float | bool]:
    """Mean and interval (percentage points) of treated - control on the same episodes.

    Both arrays are [seeds, episodes] over the same episode seeds; the difference is taken per
    episode, so the shared randomness of the pilot and the env cancels (a paired comparison).
    """
    a, b = np.asarray(treated, dtype=np.float64), np.asarray(control, dtype=np.float64)
    if a.shape != b.shape:
        raise ValueError(f"paired outcomes must have the same shape, got {a.shape} and {b.shape}")
    diff = a - b
    lo, hi = bootstrap_ci(diff, samples, seed, confidence)
    mean = float(diff.mean() * 100.0)
    return {"mean": mean, "ci_low": lo, "ci_high": hi, "excludes_zero": bool(lo > 0.0 or hi < 0.0)}


__all__ = ["BOOTSTRAP_SAMPLES", "CONFIDENCE", "METRICS", "aggregate", "bootstrap_ci", "finite_or_none", "paired_difference_ci"]
