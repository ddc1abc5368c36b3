"""The adaptive copilots' per-row alpha on numpy, for an exported graph (`export --adaptive`).

`csa_lightning.copilots.adaptive.AdaptiveCSACopilot._act` without torch: one probe call of the graph at
sigma(probe_alpha), the rule's magnitude restoration where it is on (`restore_magnitude`: an action aligned with
the probe lengthened onto it, within the data's action range), sigma_hat = ||(a_u - a_probe) * scale||_2 per row
(the normalised RMS displacement, `noise_level`, of the restored action), the row's alpha = the level of sigma_hat's bucket (capped by the `alpha` of `act`;
0 for a row that restoration explains, `restore_explained`), then one call per distinct level (level 0: a copy of a_u; the probe level: the probe's output).

The lookup (thresholds, levels) and the per-dimension scale are not recomputed here: the export writes
the torch copilot's own (`AdaptiveCSACopilot.table`) into the metadata (`csa.adaptive`), so the rule
has one home and the runtime only reads it.
"""

from __future__ import annotations

import math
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
    thresholds: np.ndarray  # [K - 1] float32, increasing (+inf: gain 0; JSON null)
    levels: np.ndarray  # [K] float64, in [0, 1]
    scale: np.ndarray  # [A] float32
    rule: Mapping[str, Any]  # the AdaptiveRule's constants (restore_max / restore_cos are applied from here)
    action_min: np.ndarray | None = None  # [A] float32: the data's action range, the restored action's bounds
    action_max: np.ndarray | None = None

    @property
    def restores(self) -> bool:
        """Whether the rule lengthens aligned actions (`restore_magnitude`; exports before it have no such constant)."""
        return float(self.rule.get("restore_max", 1.0)) > 1.0

    @property
    def plain_probe(self) -> bool:
        """Whether a CSA-dagger graph probes as the plain student (`AdaptiveRule.probe_intent` off; exports before it have
        no such constant and probe under a_u's intent)."""
        return not bool(self.rule.get("probe_intent", True))

    @property
    def lengthened_probe(self) -> bool:
        """Whether a CSA-dagger graph's probe reads the intent of a_u lengthened restore_max times
        (`AdaptiveRule.lengthens_probe`; exports before it have no such constant and probe under a_u's own)."""
        rule = self.rule
        return (bool(rule.get("probe_lengthen", False)) and not self.plain_probe and self.restores and not self.constant)

    def probe_intent_action(self, user_action: np.ndarray) -> np.ndarray:
        """The action whose intent the lengthened probe reads (`AdaptiveCSACopilot.probe_intent_action`, in float32): on
        the rows with room to grow (exports before `probe_lengthen_room` lengthen every row)."""
        room, rows = float(self.rule.get("probe_lengthen_room", 1.0)), None
        if room != 1.0:
            roomy = user_action * np.float32(room)
            rows = ((roomy <= self.action_max) & (roomy >= self.action_min)).all(-1, keepdims=True)
            if not rows.any():  # no row with room: a_u itself
                return user_action
        lengthened = self._within_range(user_action * np.float32(self.rule["restore_max"]))
        return lengthened if rows is None else np.where(rows, lengthened, user_action)

    def _within_range(self, action: np.ndarray) -> np.ndarray:
        """`action` clamped to the data's action range, where every lengthened action stays (`AdaptiveCSACopilot._within_range`)."""
        return np.maximum(np.minimum(action, self.action_max), self.action_min)

    @property
    def constant(self) -> bool:
        """The rule's constant form (alpha_min == alpha_max): no probe, every row at min(that alpha, cap)."""
        return self.rule.get("alpha_min") == self.rule.get("alpha_max")

    @classmethod
    def from_metadata(cls, meta: Mapping[str, Any], action_dim: int, source: str = "the model") -> "AdaptiveTable":
        try:
            thresholds = [math.inf if t is None else float(t) for t in meta["thresholds"]]  # the export writes inf as null
            bounds = [None if meta.get(k) is None else np.asarray(meta[k], np.float32) for k in ("action_min", "action_max")]
            table = cls(float(meta["probe_alpha"]), np.asarray(thresholds, np.float32),
                        np.asarray(meta["levels"], np.float64), np.asarray(meta["scale"], np.float32), dict(meta["rule"]), *bounds)
            constants = (float(table.rule.get("restore_max", 1.0)), float(table.rule.get("restore_cos", 1.0)),
                       float(table.rule.get("restore_explained", 0.0)), float(table.rule.get("probe_lengthen_room", 1.0)))
        except (KeyError, TypeError, ValueError) as err:
            raise ValueError(f"{source} has an unreadable csa.adaptive entry ({err!r}): re-export it with `export --adaptive`") from None
        t, levels, scale = table.thresholds, table.levels, table.scale
        if (levels.ndim != 1 or t.shape != (levels.size - 1,) or scale.shape != (action_dim,) or np.isnan(t).any()
                or np.any(np.diff(t) < 0) or not np.isfinite(levels).all() or not np.isfinite(scale).all() or not (scale > 0).all()
                or not (0.0 <= levels.min() and levels.max() <= 1.0)
                or not (np.isfinite(constants).all() and constants[0] >= 1.0 and 0.0 < constants[1] <= 1.0 and 0.0 <= constants[2] < 1.0
                        and constants[3] >= 1.0)
                or (table.restores and any(b is None or b.shape != (action_dim,) or not np.isfinite(b).all()
                                           for b in (table.action_min, table.action_max)))):
            raise ValueError(f"{source} has an inconsistent csa.adaptive table: re-export it with `export --adaptive`")
        if float(table.rule.get("error_memory", 0.0)) != 0.0:  # `export` refuses it: a file that holds one was edited
            raise ValueError(f"{source}'s adaptive rule has an error memory (error_memory {table.rule['error_memory']}), which this "
                             "runtime does not apply: re-export it with `export --adaptive --adaptive_rule error_memory=0`")
        return table

    def restore(self, user_action: np.ndarray, probe: np.ndarray) -> np.ndarray:
        """The user actions after `restore_magnitude` (the torch rule's, in float32), within the data's action range."""
        dot = (user_action * probe).sum(-1, dtype=np.float32)
        user_sq = (user_action * user_action).sum(-1, dtype=np.float32)
        probe_sq = (probe * probe).sum(-1, dtype=np.float32)
        aligned = (dot >= np.float32(self.rule["restore_cos"]) * np.sqrt(user_sq * probe_sq)) & (user_sq > 0)
        k = np.clip(dot / np.maximum(user_sq, np.finfo(np.float32).tiny), 1.0, self.rule["restore_max"]).astype(np.float32)
        k = np.where(aligned, k, np.float32(1.0))
        return self._within_range(user_action * k[:, None])

    def choose(self, user_action: np.ndarray, probe: np.ndarray, cap: float, original: np.ndarray | None = None) -> np.ndarray:
        """alpha [B] (float64) of each row (`AdaptiveCSACopilot.choose_alpha` after its probe call); `user_action`:
        the restored action where the rule restores, `original` then the action before it (for `restore_explained`)."""
        sigma_hat = np.sqrt(np.square((user_action - probe) * self.scale).sum(axis=-1, dtype=np.float32))
        alpha = self.levels[np.searchsorted(self.thresholds, sigma_hat, side="left")]  # == torch.bucketize(right=False)
        alpha = np.minimum(alpha, cap) if cap < 1.0 else alpha
        explained = float(self.rule.get("restore_explained", 0.0))
        changed = None if original is None or explained == 0.0 else (user_action != original).any(-1)
        if changed is not None and changed.any():  # `explained_by_restoration`: returned as restored
            before = np.sqrt(np.square(original - probe).sum(-1, dtype=np.float32))
            after = np.sqrt(np.square(user_action - probe).sum(-1, dtype=np.float32))
            alpha = np.where(changed & (after <= np.float32(explained) * before), 0.0, alpha)
        return alpha


def adaptive_act(call: GraphCall, table: AdaptiveTable, state: np.ndarray, user_action: np.ndarray, cap: float,
                 probe_call: GraphCall | None = None) -> tuple[np.ndarray, np.ndarray]:
    """(action [B, A], alpha [B]) for validated float32 inputs: the probe call (none for a constant rule), then one
    call per distinct level; the result never shares memory with `user_action` (level 0 returns a copy).
    `probe_call`: the graph call the probe runs when it is not `call` (CSA-dagger's plain probe, `AdaptiveTable.plain_probe`,
    or its lengthened one, `AdaptiveTable.lengthened_probe`)."""
    if table.constant:
        probe, alpha = None, np.full(user_action.shape[0], min(float(table.levels[0]), cap))
    else:
        probe = (call if probe_call is None else probe_call)(state, user_action, table.probe_alpha)
        if table.restores:  # CSA denoises the restored action; the probe (of a_u) is not its output
            original, user_action = user_action, table.restore(user_action, probe)
            alpha, probe = table.choose(user_action, probe, cap, original), None
        else:
            alpha = table.choose(user_action, probe, cap)
        if probe_call is not None:  # another call's output (another student, another intent): never a level's
            probe = None

    def at(level: float, rows: np.ndarray | slice) -> np.ndarray:
        if level == 0.0:
            return user_action[rows].copy()
        if probe is not None and level == table.probe_alpha:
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
