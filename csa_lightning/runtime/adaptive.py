"""The adaptive copilots' per-row alpha on numpy, for an exported graph (`export --adaptive`).

`csa_lightning.copilots.adaptive.AdaptiveCSACopilot._act` without torch: one probe call of the graph at
sigma(probe_alpha), sigma_hat = ||(a_u - a_probe) * scale||_2 per row (the normalised RMS displacement,
`noise_level`), the row's alpha = the level of sigma_hat's bucket (capped by the `alpha` of `act`),
then one call per distinct level (level 0: a_u itself; the probe level: the probe's output).

The lookup (thresholds, levels) and the per-dimension scale are not recomputed here: the export writes
the torch copilot's own (`AdaptiveCSACopilot.table`) into the metadata (`csa.adaptive`), so the rule
has one home and the runtime only reads it.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Any, Callable, Mapping

import numpy as np

# (state [B, S], user_action [B, A], alpha) -> action [B, A]: one call of the exported graph
GraphCall = Callable[[np.ndarray, np.ndarray, float], np.ndarray]


@dataclass(frozen=True)
class AdaptiveTable:
    """What the runtime needs of an `AdaptiveRule`: the probe level, the bucket thresholds of sigma_hat,
    the level of each bucket and the per-dimension scale from raw action units to sigma_hat's."""

    probe_alpha: float
    thresholds: np.ndarray  # [K - 1] float32, increasing
    levels: np.ndarray  # [K] float64, in [0, 1]
    scale: np.ndarray  # [A] float32
    rule: Mapping[str, Any]  # the AdaptiveRule's constants, for the record

    @classmethod
    def from_metadata(cls, meta: Mapping[str, Any], action_dim: int, source: str = "the model") -> "AdaptiveTable":
        try:
            table = cls(float(meta["probe_alpha"]), np.asarray(meta["thresholds"], np.float32),
                        np.asarray(meta["levels"], np.float64), np.asarray(meta["scale"], np.float32), dict(meta["rule"]))
        except (KeyError, TypeError, ValueError) as err:
            raise ValueError(f"{source} has an unreadable csa.adaptive entry ({err!r}): re-export it with `export --adaptive`") from None
        if (table.levels.ndim != 1 or table.thresholds.shape != (table.levels.size - 1,) or table.scale.shape != (action_dim,)
                or np.any(np.diff(table.thresholds) < 0) or not (0.0 <= table.levels.min() and table.levels.max() <= 1.0)):
            raise ValueError(f"{source} has an inconsistent csa.adaptive table: re-export it with `export --adaptive`")
        return table

    def choose(self, user_action: np.ndarray, probe: np.ndarray, cap: float) -> np.ndarray:
        """alpha [B] (float64) of each row (`AdaptiveCSACopilot.choose_alpha` after its probe call)."""
        sigma_hat = np.sqrt(np.square((user_action - probe) * self.scale).sum(axis=-1, dtype=np.float32))
        alpha = self.levels[np.searchsorted(self.thresholds, sigma_hat, side="left")]  # == torch.bucketize(right=False)
        return np.minimum(alpha, cap) if cap < 1.0 else alpha


def adaptive_act(call: GraphCall, table: AdaptiveTable, state: np.ndarray, user_action: np.ndarray, cap: float) -> tuple[np.ndarray, np.ndarray]:
    """(action [B, A], alpha [B]) for validated float32 inputs: the probe call, then one call per distinct level."""
    probe = call(state, user_action, table.probe_alpha)
    alpha = table.choose(user_action, probe, cap)

    def at(level: float, rows: np.ndarray | slice) -> np.ndarray:
        if level == 0.0:
            return user_action[rows]
        if level == table.probe_alpha:
            return probe[rows]
        return call(state[rows], user_action[rows], level)

    if alpha.shape[0] == 1:  # a control loop's batch: one level, no grouping
        return at(float(alpha[0]), slice(None)), alpha
    levels = np.unique(alpha)  # sorted: the torch copilot's order
    if levels.size == 1:
        return at(float(levels[0]), slice(None)), alpha
    out = user_action.copy()
    for level in levels:
        rows = alpha == level
        out[rows] = at(float(level), rows)
    return out, alpha


__all__ = ["AdaptiveTable", "GraphCall", "adaptive_act"]
