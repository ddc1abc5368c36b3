"""The adaptive copilots' per-row alpha on numpy, for an exported graph (`export --adaptive`).

`csa_lightning.copilots.adaptive.AdaptiveCSACopilot._act` without torch: one probe call of the graph at
sigma(probe_alpha), the rule's magnitude restoration where it is on (`restore_magnitude`: an action aligned with
the probe lengthened onto it, within the data's action range), sigma_hat = ||(a_u - a_probe) * scale||_2 per row
(the normalised RMS displacement, `noise_level`, of the restored action), the row's alpha = the level of sigma_hat's bucket (capped by the `alpha` of `act`;
0 for a row that restoration explains, `restore_explained`), then one call per distinct level (level 0: a copy of a_u; the probe level: the probe's output).
With the rule's error memory (`ErrorMemory`, whose one home this is), sigma_hat first loses the student's own error;
with its fresh-noise floor, a row whose displacement is mostly fresh noise (`fresh_noise`) is assisted at that floor
at least (`fresh_floor`); `RuleMemory` keeps both memories.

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


class ErrorMemory:
    """Each episode's estimate of the student's own squared error at its state (`AdaptiveRule.error_memory`, its comment
    `ERROR_MEMORY`: the pilot's noise is drawn afresh each step, the student's error moves smoothly with the state), from
    the lag-1 product of consecutive displacements: e2_t = beta e2_(t-1) + (1 - beta) d_t . d_(t-1), 0 on an episode's
    first step, d in the scaled units of sigma_hat. A held action (a_u equal to the episode's last one: a laggy pilot's
    repeat, a key held down) keeps e2 as it was: its displacement is the pilot's own, persistent, and says nothing of the
    student. The torch copilot and the exported one both keep theirs here, so the rule has one home. Deterministic for
    a given history of inputs since the last `reset`."""

    def __init__(self, beta: float) -> None:
        self.beta = float(beta)
        self.size = 0
        self._last = np.zeros((0, 0), np.float32)  # [N, A]: each episode's last displacement
        self._e2 = np.zeros(0, np.float32)  # [N]
        self._seen = np.zeros(0, bool)  # [N]: has a last displacement
        self._user = np.zeros((0, 0), np.float32)  # [N, A]: each episode's last user action (a held one keeps e2)

    def reset(self, num_rows: int, action_dim: int) -> None:
        """New episodes in rows 0 .. num_rows - 1."""
        if isinstance(num_rows, bool) or not isinstance(num_rows, (int, np.integer)) or num_rows < 1:
            raise ValueError(f"reset takes the number of episodes (an integer >= 1), got {num_rows!r}")
        self.size = int(num_rows)
        self._last = np.zeros((self.size, action_dim), np.float32)
        self._e2 = np.zeros(self.size, np.float32)
        self._seen = np.zeros(self.size, bool)
        self._user = np.zeros((self.size, action_dim), np.float32)

    def update(self, displacement: np.ndarray, user_action: np.ndarray, rows: Any = None) -> np.ndarray:
        """e2 [B] (float32) of the episodes `rows` (None: 0 .. B - 1), given their displacements [B, A] and user actions
        [B, A] (raw, before any restoration); remembers them. A memory never reset takes its first batch as one stream of
        episodes in those rows (a control loop)."""
        batch = displacement.shape[0]
        if self.size == 0 and rows is None:
            self.reset(batch, displacement.shape[1])
        index = np.arange(batch) if rows is None else np.asarray(rows, dtype=np.int64).reshape(-1)
        if index.shape[0] != batch or (batch and (index.min() < 0 or index.max() >= self.size)):
            raise ValueError(f"the error memory holds {self.size} episode(s) and this act has {batch} row(s) (rows "
                             f"{None if rows is None else index.tolist()}): call copilot.reset(num_episodes) at the start of each "
                             "batch of episodes, and pass act(..., rows=) when acting on some of them")
        d, user = np.asarray(displacement, np.float32), np.asarray(user_action, np.float32)
        seen, before = self._seen[index], self._e2[index]
        lag = (d * self._last[index]).sum(-1, dtype=np.float32)
        e2 = np.where(seen, np.float32(self.beta) * before + np.float32(1.0 - self.beta) * lag, np.float32(0.0)).astype(np.float32)
        e2 = np.where(seen & (user == self._user[index]).all(-1), before, e2)  # a held action: e2 as it was
        self._e2[index], self._last[index], self._user[index], self._seen[index] = e2, d, user, True
        return e2


def without_own_error(sigma_hat: np.ndarray, e2: np.ndarray) -> np.ndarray:
    """sigma_noise = sqrt(max(sigma_hat^2 - max(e2, 0), 0)): the noise level left once the student's own error is out."""
    return np.sqrt(np.maximum(sigma_hat * sigma_hat - np.maximum(e2, 0.0), 0.0)).astype(np.float32)


def fresh_noise(sigma_hat: np.ndarray, e2: np.ndarray, ratio: float) -> np.ndarray:
    """[B] bool: rows whose displacement is mostly noise drawn afresh at this step (`AdaptiveRule.fresh_floor`): the
    part that persists from step to step (the selector memory's e2) at most `ratio` times sigma_hat^2, in float64."""
    return np.asarray(e2, np.float64) <= float(ratio) * np.square(np.asarray(sigma_hat, np.float64))


def fresh_floor(alpha: np.ndarray, fresh: np.ndarray, floor: float, cap: float) -> np.ndarray:
    """alpha [B] with the fresh-noise floor: a fresh row the rule assists (alpha > 0) at min(floor, cap) at least."""
    return np.where(fresh & (alpha > 0), np.maximum(alpha, min(float(floor), cap)), alpha)


class RuleMemory:
    """What a rule remembers per episode (`AdaptiveRule.remembers`): the error memory, whose e2 leaves sigma_hat
    (`error_memory`), and the fresh-noise floor's selector, a memory of its own read beside sigma_hat (`fresh_floor`,
    weight `fresh_memory`, ratio `fresh_ratio`). Each is None where the rule has it off; both see the same displacements.
    The torch copilot, the exported one and the export's check keep theirs here, so the two agree."""

    def __init__(self, rule: Mapping[str, Any]) -> None:
        error, self.floor = float(rule.get("error_memory", 0.0)), float(rule.get("fresh_floor", 0.0))
        self.ratio = float(rule.get("fresh_ratio", 0.0))
        self.error = ErrorMemory(error) if error > 0.0 else None
        self.fresh = ErrorMemory(float(rule.get("fresh_memory", 0.0))) if self.floor > 0.0 else None

    @staticmethod
    def keeps(rule: Mapping[str, Any]) -> bool:
        """Whether a rule's constants ask for a memory at all (a constant rule, which makes no probe, keeps none even so)."""
        return float(rule.get("error_memory", 0.0)) > 0.0 or float(rule.get("fresh_floor", 0.0)) > 0.0

    def reset(self, num_rows: int, action_dim: int) -> None:
        """New episodes in rows 0 .. num_rows - 1 (`ErrorMemory.reset`)."""
        for memory in (self.error, self.fresh):
            if memory is not None:
                memory.reset(num_rows, action_dim)

    def read(self, sigma_hat: np.ndarray, displacement: np.ndarray, user_action: np.ndarray,
             rows: Any = None) -> tuple[np.ndarray, np.ndarray | None]:
        """(sigma_hat less the error memory's e2 where it is on, the fresh rows where the selector is on) of one step of
        the episodes `rows`, given its displacements and raw user actions (`ErrorMemory.update`); remembers them."""
        error, fresh = (None if m is None else m.update(displacement, user_action, rows) for m in (self.error, self.fresh))
        return (sigma_hat if error is None else without_own_error(sigma_hat, error)), (
            None if fresh is None else fresh_noise(sigma_hat, fresh, self.ratio))

    def lift(self, alpha: np.ndarray, fresh: np.ndarray | None, cap: float) -> np.ndarray:
        """alpha [B] with the fresh-noise floor on the fresh rows (`fresh_floor`); alpha itself without the selector."""
        return alpha if fresh is None else fresh_floor(alpha, fresh, self.floor, cap)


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
    def remembers(self) -> bool:
        """Whether the rule keeps each episode's last displacement (`AdaptiveRule.remembers`; exports before it have none)."""
        return RuleMemory.keeps(self.rule) and not self.constant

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
        for name, ok in (("error_memory", lambda v: 0.0 <= v < 1.0), ("fresh_memory", lambda v: 0.0 <= v < 1.0),
                         ("fresh_floor", lambda v: 0.0 <= v <= 1.0), ("fresh_ratio", lambda v: math.isfinite(v) and v >= 0.0)):
            value = table.rule.get(name, 0.0)
            if isinstance(value, bool) or not isinstance(value, (int, float)) or not ok(value):
                raise ValueError(f"{source} has an inconsistent csa.adaptive table ({name} {value!r}): re-export it with `export --adaptive`")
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

    def choose(self, user_action: np.ndarray, probe: np.ndarray, cap: float, original: np.ndarray | None = None,
               memory: RuleMemory | None = None, rows: Any = None) -> np.ndarray:
        """alpha [B] (float64) of each row (`AdaptiveCSACopilot.choose_alpha` after its probe call); `user_action`:
        the restored action where the rule restores, `original` then the action before it (for `restore_explained`);
        `memory` (with the episodes' `rows`): the rule's memories, where it remembers."""
        displacement = (user_action - probe) * self.scale
        sigma_hat, fresh = np.sqrt(np.square(displacement).sum(axis=-1, dtype=np.float32)), None
        if memory is not None:
            sigma_hat, fresh = memory.read(sigma_hat, displacement, user_action if original is None else original, rows)
        alpha = self.levels[np.searchsorted(self.thresholds, sigma_hat, side="left")]  # == torch.bucketize(right=False)
        alpha = np.minimum(alpha, cap) if cap < 1.0 else alpha
        if memory is not None:
            alpha = memory.lift(alpha, fresh, cap)
        explained = float(self.rule.get("restore_explained", 0.0))
        changed = None if original is None or explained == 0.0 else (user_action != original).any(-1)
        if changed is not None and changed.any():  # `explained_by_restoration`: returned as restored
            before = np.sqrt(np.square(original - probe).sum(-1, dtype=np.float32))
            after = np.sqrt(np.square(user_action - probe).sum(-1, dtype=np.float32))
            alpha = np.where(changed & (after <= np.float32(explained) * before), 0.0, alpha)
        return alpha


def adaptive_act(call: GraphCall, table: AdaptiveTable, state: np.ndarray, user_action: np.ndarray, cap: float,
                 probe_call: GraphCall | None = None, memory: RuleMemory | None = None, rows: Any = None) -> tuple[np.ndarray, np.ndarray]:
    """(action [B, A], alpha [B]) for validated float32 inputs: the probe call (none for a constant rule), then one
    call per distinct level; the result never shares memory with `user_action` (level 0 returns a copy).
    `probe_call`: the graph call the probe runs when it is not `call` (CSA-dagger's plain probe, `AdaptiveTable.plain_probe`,
    or its lengthened one, `AdaptiveTable.lengthened_probe`). `memory`, `rows`: the memories of a rule that
    remembers (`AdaptiveTable.remembers`) and the episodes this call's rows belong to."""
    if table.constant:
        probe, alpha = None, np.full(user_action.shape[0], min(float(table.levels[0]), cap))
    else:
        probe = (call if probe_call is None else probe_call)(state, user_action, table.probe_alpha)
        if table.restores:  # CSA denoises the restored action; the probe (of a_u) is not its output
            original, user_action = user_action, table.restore(user_action, probe)
            alpha, probe = table.choose(user_action, probe, cap, original, memory, rows), None
        else:
            alpha = table.choose(user_action, probe, cap, memory=memory, rows=rows)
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


__all__ = ["AdaptiveTable", "ErrorMemory", "GraphCall", "RuleMemory", "adaptive_act", "fresh_floor", "fresh_noise", "without_own_error"]
