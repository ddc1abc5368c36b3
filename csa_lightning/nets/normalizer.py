"""Normalisation that travels inside every model and its checkpoint (as in diffusion_policy / LeRobot).

States are standardised (mean / std over the training split); actions are min-max scaled to
[-1, 1] over the data (public CSA code) and clipped to the env's action bounds on the way out.
All statistics are buffers, so `state_dict()` carries them and a checkpoint needs no dataset.

The clipping bounds (``action_low`` / ``action_high``) are the env's, never the data's range: an
expert that used only part of the action box (e.g. [-0.63, 0.67] where the env allows [-1, 1])
would otherwise confine every copilot output to that part. Unknown bounds are left open (+-inf:
no clipping) with a warning that says where to pass them.
"""

from __future__ import annotations

import warnings
from typing import Iterable, Mapping, Sequence

import torch
from torch import Tensor, nn

STAT_KEYS = ("state_mean", "state_std", "delta_mean", "delta_std", "action_min", "action_max", "action_low", "action_high")


NO_BOUNDS_HINT = (
    "no action bounds given, so the copilot will not clip its actions (the data's range is never used: it "
    "would confine the copilot to the box the expert happened to span). Pass the env's bounds: "
    "compute_stats(..., action_low=..., action_high=...), a module's init args action_low / action_high "
    "(e.g. EDMTeacher(..., action_low=[-1, -1], action_high=[1, 1])), or a datamodule attribute "
    "action_bounds = (low, high)"
)


def check_action_bounds(
    action_low: Sequence[float] | None, action_high: Sequence[float] | None, action_dim: int, where: str = "action bounds"
) -> tuple[list[float], list[float]] | None:
    """Both bounds as float lists of length `action_dim` with low < high, or None when both are None."""
    if action_low is None and action_high is None:
        return None
    if action_low is None or action_high is None:
        raise ValueError(f"{where}: give both action_low and action_high (got only one)")
    low, high = [float(v) for v in action_low], [float(v) for v in action_high]
    if len(low) != action_dim or len(high) != action_dim:
        raise ValueError(f"{where}: action_low / action_high need {action_dim} values each (the action_dim), got {len(low)} and {len(high)}")
    bad = [i for i, (lo, hi) in enumerate(zip(low, high)) if not lo < hi]
    if bad:
        raise ValueError(f"{where}: action_low must be below action_high in every dimension; not in {bad} ({low} vs {high})")
    return low, high


def compute_stats(
    observation: Tensor,
    action: Tensor,
    next_observation: Tensor,
    action_low: Sequence[float] | None = None,
    action_high: Sequence[float] | None = None,
) -> dict[str, list[float]]:
    """Statistics of a batch of transitions, as plain lists (they go into hparams and YAML).

    `action_low` / `action_high` are the env's action bounds (`EnvSpec.action_low` / `action_high`,
    a dataset's metadata.json): what the copilot clips its outputs to. Without them the bounds are
    +-inf (no clipping) and a warning says where to pass them; they are never the data's min / max.
    """
    observation, action, next_observation = observation.double(), action.double(), next_observation.double()
    delta = next_observation - observation
    a_min, a_max = action.amin(0), action.amax(0)
    bounds = check_action_bounds(action_low, action_high, action.shape[-1], "compute_stats")
    if bounds is None:
        warnings.warn(NO_BOUNDS_HINT, UserWarning, stacklevel=2)
        bounds = ([float("-inf")] * action.shape[-1], [float("inf")] * action.shape[-1])
    low, high = (torch.as_tensor(b, dtype=torch.float64) for b in bounds)
    return {
        "state_mean": observation.mean(0).tolist(),
        "state_std": observation.std(0).clamp_min(1e-2).tolist(),  # floor: near-constant dims (leg contacts) must not explode
        "delta_mean": delta.mean(0).tolist(),
        "delta_std": delta.std(0).clamp_min(1e-6).tolist(),
        "action_min": a_min.tolist(),
        "action_max": a_max.tolist(),
        "action_low": low.tolist(),
        "action_high": high.tolist(),
    }


class Normalizer(nn.Module):
    """State / action scaling with its statistics as buffers."""

    def __init__(self, state_dim: int, action_dim: int, stats: Mapping[str, Iterable[float]] | None = None) -> None:
        super().__init__()
        self.state_dim, self.action_dim = state_dim, action_dim
        dims = {"state": state_dim, "delta": state_dim, "action": action_dim}
        for key in STAT_KEYS:
            size = dims[key.split("_")[0]]
            default = torch.zeros(size) if key.endswith(("mean", "min", "low")) else torch.ones(size)
            if key in ("action_min", "action_low"):
                default = -torch.ones(size)
            self.register_buffer(key, default)
        self.register_buffer("fitted", torch.tensor(False))
        if stats is not None:
            self.load_stats(stats)

    def load_stats(self, stats: Mapping[str, Iterable[float]]) -> None:
        missing = [k for k in STAT_KEYS if k not in stats]
        if missing:
            raise ValueError(f"normaliser statistics are missing {missing}; compute them with compute_stats()")
        for key in STAT_KEYS:
            value = torch.as_tensor(list(stats[key]), dtype=torch.float32)
            buf = getattr(self, key)
            if value.shape != buf.shape:
                raise ValueError(
                    f"normaliser statistic {key!r} has shape {tuple(value.shape)}, expected {tuple(buf.shape)}: "
                    "the dataset's dimensions do not match the model's (state_dim / action_dim)"
                )
            buf.copy_(value)
        self.fitted.fill_(True)

    def stats(self) -> dict[str, list[float]]:
        return {k: getattr(self, k).tolist() for k in STAT_KEYS}

    def set_action_bounds(self, action_low: Sequence[float], action_high: Sequence[float]) -> None:
        """Replace the clipping bounds (an explicit argument wins over the ones in the statistics)."""
        low, high = check_action_bounds(action_low, action_high, self.action_dim, "Normalizer.set_action_bounds")
        self.action_low.copy_(torch.as_tensor(low))
        self.action_high.copy_(torch.as_tensor(high))

    def normalize_state(self, state: Tensor) -> Tensor:
        return (state - self.state_mean) / self.state_std

    def normalize_action(self, action: Tensor) -> Tensor:
        span = (self.action_max - self.action_min).clamp_min(1e-6)
        return 2.0 * (action - self.action_min) / span - 1.0

    def unnormalize_action(self, action: Tensor) -> Tensor:
        span = (self.action_max - self.action_min).clamp_min(1e-6)
        return (action + 1.0) * 0.5 * span + self.action_min

    def clip_action(self, action: Tensor) -> Tensor:
        """Clip to [action_low, action_high]. NaN stays NaN (never silently mapped to a bound):
        `Copilot.act` raises on a non-finite output instead."""
        return torch.maximum(torch.minimum(action, self.action_high), self.action_low)

    def normalize_delta(self, delta: Tensor) -> Tensor:
        return (delta - self.delta_mean) / self.delta_std

    def unnormalize_delta(self, delta: Tensor) -> Tensor:
        return delta * self.delta_std + self.delta_mean

    def direction(self, state: Tensor, next_state: Tensor) -> Tensor:
        """The intent d = (s_n - s) / ||s_n - s|| (the paper's cond2, sec. 3.1), measured in standardised
        state units so that no single state dimension dominates; zero where the state does not move."""
        delta = (next_state - state) / self.state_std
        norm = delta.norm(dim=-1, keepdim=True)
        return torch.where(norm > 1e-8, delta / norm.clamp_min(1e-8), torch.zeros_like(delta))
