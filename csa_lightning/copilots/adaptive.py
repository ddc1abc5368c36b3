"""Adaptive CSA: alpha chosen per step (per batch row) from how noisy the user's action looks.

The paper's named future work (FlashBack, sec. 6: "gauge the professionalism of each user action ...
and adjust alpha accordingly"), without a per-task sweep. CSA reads the user action a_u as a sample
of the PF ODE at noise level sigma(alpha) (`edm.alpha_to_sigma`); a fixed alpha assumes every action
is equally noisy. Here that noise level is *estimated* per action, in two student calls:

1. probe: a_p = f(a_u, sigma(probe_alpha), s) at a probe level above the pilots' noise, i.e. mostly
   the student's estimate of the expert's action at s; the displacement estimates a_u's noise. For
   a_u = a_0 + sigma z, z ~ N(0, I_A) in the student's normalised action units,
   ||a_u - a_0||_2 / sqrt(A) ~ sigma, so
       sigma_hat = ||norm(a_u) - norm(a_p)||_2 / sqrt(A)                         (`noise_level`)
   (the same reading of a_u as a noisy sample that the paper's alpha rests on, sec. 3.2).
2. alpha_row = clip(round_to_grid(sigma_to_alpha(gain * sigma_hat)), alpha_min, alpha_max),
   capped by the `alpha` passed to `act` (`rule_alpha`), then a_out = f(a_u, sigma(alpha_row), s):
   CSA itself at that row's alpha. An expert-like action (sigma_hat ~ 0.1) is left nearly untouched
   (alpha ~ 0.17, c_skip ~ 0.99), a random one (sigma_hat ~ 0.6-1.2 on the lander) gets alpha ~ 0.3-0.35.

Between 1 and 2 (`restore_magnitude`; `AdaptiveRule.restore_max` = 1 turns it off), an action that points where the probe
points but is shorter is first lengthened onto the probe's magnitude along its own direction (raw units, within the
data's action range), and step 2 reads the rest of its displacement as noise: a slowed action's flaw is a bias
along the expert's direction, which the noise estimate alone reads as noise and answers with more assistance. A
restored row whose lengthening explains its displacement (`explained_by_restoration`, `AdaptiveRule.restore_explained`;
0 turns it off) is returned as restored, alpha 0, with no second call: a timid expert action, not a noisy one.

Meaning of the `alpha` argument of `act`: an upper bound on the per-row alpha (alpha = 1: the rule
alone decides; alpha = 0: no assistance, as for every copilot). The chosen alpha stays in [0, 1].

The constants are fixed once for the method, never per task or pilot (`AdaptiveRule`): the gain 0.5
and the probe level were each chosen once on the lander, pooled over its four pilots (`GAIN`,
`PROBE_ALPHA`: the data behind them), alpha_min / alpha_max = 0 / 1 leave the rule unclipped, and the
grid step is the public CSA code's 30-level evaluation grid. `AdaptiveRule.constant(c)`
(alpha_min == alpha_max == c) skips the probe and is exactly `CSACopilot` at alpha min(c, alpha).
`evaluate.adaptive_rule` (`AdaptiveRule.from_settings`) overrides constants to study the rule.
`error_reference` makes the gain relative to the student: a student whose probe error on the expert's own actions
(`csa.probe_error`, measured at each validation of distillation) is e runs gain * error_reference / e (`effective_gain`),
i.e. sigma_hat is read in units of the student's own error. It is on in the method's rule (`ERROR_REFERENCE`), because a
student's error is the task's scale of sigma_hat: a student that records none (distilled before its checkpoints kept it)
runs the gain unscaled, with a warning. `error_reference=0` is the unscaled rule.

Cost: one probe call plus one call at the chosen level per act (`nfe` = 2; the rule's constant form:
1; CSA-dagger: the forward model once per act, its intent shared by both calls, and once more for the restored action
when the rule restores, `extra_calls`; with `AdaptiveRule.probe_intent` off, its probe is the plain student's, the
alpha it picks csa-adaptive's, and the forward model runs once, for the denoised action). Rows whose level is 0 get
a_u back with no second call; rows are grouped by level (<= 30 distinct levels), so a batch of B
rows still costs each row exactly one student evaluation after the probe.
"""

from __future__ import annotations

import math
import os
import warnings
from dataclasses import asdict, dataclass, fields
from typing import Any, Mapping, NamedTuple

import torch
from torch import Tensor

from csa_lightning.copilots import CSA_ADAPTIVE, CSA_DAGGER_ADAPTIVE
from csa_lightning.copilots.base import Copilot
from csa_lightning.copilots.csa import CSACopilot
from csa_lightning.diffusion import edm

# The probe level: sigma(0.4) ~ 0.97 ~ 2 sigma_data (c_skip ~ 0.21), large enough to pull a flawed action
# onto the expert's, small enough to stay near a_u's own mode. Chosen once, on lander states the expert
# visits, pooled over the four pilots (`bench/adaptive_alpha.py --probe-check`, an older demo student): of
# probes 0.3 / 0.4 / 0.5 / 0.69 (0.69: the public code's evaluation level, sigma ~ 11.5), 0.4's sigma_hat
# tracks the true deviation ||a_u - a_expert|| / sqrt(A) best (pooled correlation 0.85 vs 0.82 / 0.83 /
# 0.80) with est / true 0.86-1.17 per pilot at gain 1. No success rate was used; never re-tuned per task.
PROBE_ALPHA = 0.4
# The level CSA denoises from is gain * sigma_hat. Gain 1 would be the estimator read literally; it
# over-assists (sigma_hat also holds the student's own error, ~0.1 on expert actions, and the slow
# pilot's bias is not noise). Chosen once, pooled over the lander's four pilots on the 2 x 30 selection
# episodes (never the reported ones), cap 1, an older demo student (`bench/adaptive_alpha.py
# --gain-check`): pooled success 94.6 / 95.0 / 95.0 / 94.6 / 88.8 / 72.9 % at gain 0.25 / 0.35 / 0.5 /
# 0.7 / 1 / 1.4, a plateau over 0.25-0.7; 0.5 is its middle. Kept for every task and pilot.
GAIN = 0.5
# The per-row alpha is rounded to the public CSA code's 30-level grid (alpha = t / 29, reference
# facts: "30-level grid, level index 9"): <= 30 distinct levels per batch, so CSACopilot's per-alpha
# constants stay cached (its LRU holds 32) and rows at one level share one graph call.
GRID_LEVELS = 30
# The probe error the gain was chosen at: the lander demo student's (on which GAIN was chosen) median sigma_hat on 3,000
# of its dataset rows' expert actions (its checkpoint, measured on its validation rows, records 0.0673: gain 0.474 there).
# A student of probe error e runs GAIN * ERROR_REFERENCE / e, so that one constant carries the rule to other tasks'
# students (whose errors are 2-3x lower on the ManiSkill tasks). Chosen once, never per task: at the paper's protocol
# (10 x 30 reported episodes, the same episodes for both) on the peg's and charger's students, it beat the unscaled
# rule in 10 of 14 (task, pilot, variant) cells, with 3 within noise and 1 below (README, "Three students of one
# session"); 0 turns it off (the unscaled rule, the method's until 2026-12-22).
ERROR_REFERENCE = 0.0638
# Magnitude restoration (`restore_magnitude`): a user action that points where the probe points (cosine >= RESTORE_COS)
# but is shorter is read as a timid action, not a noisy one, and lengthened onto the probe's magnitude, at most
# RESTORE_MAX times (1: off). The slow pilot's flaw is a bias along the expert's own direction (README, "Two weak spots":
# a fix has to raise the slowed action's magnitude, not add a smaller shift), which the noise estimate alone reads as
# noise and answers with more assistance. Both constants were set a priori, not on success rates: 0.9 (about 25
# degrees) is a cosine that a uniformly random 7-D action (the noisy pilot's on ManiSkill) reaches to a given direction
# with probability below 0.3 % (12-16 % in the lander's 2-D), and 5 restores the slowest pilot of our configs (eps 0.78,
# factor 0.22) to within 10 %. On since 2026-12-22 (third session), after the paper's protocol (10 x 30 reported
# episodes, the same episodes with and without it; README, "The slow pilot's bias, restored"): the slow pilot went from
# 0.3 to 98.0 % (peg, csa-adaptive), 0.7 to 90.7 % (peg, dagger), 92.7 to 96.7 / 96.0 to 98.0 % (lander), and no other
# (task, pilot, variant) cell moved beyond noise; charger slow 0 to 28.7 % (csa-adaptive; dagger still 0), its other
# pilots within 2.4 points of the rule without it (another run, unpaired). `restore_max=1` is the rule without it.
RESTORE_COS = 0.9
RESTORE_MAX = 5.0
# A restored row whose restoration explains its displacement from the probe (`explained_by_restoration`: the restored
# action at most RESTORE_EXPLAINED times as far from the probe as a_u was) is taken as the timid expert action it looks
# like and returned as restored, with no second call; the other rows are denoised as before. 0: off (every restored row
# denoised at the alpha of its remaining displacement, the method's rule until 2026-12-23). Why: on the charger's slow
# pilot (30 traced episodes each, csa-adaptive, the table's student) restoration alone succeeds in 100 % of them (report
# seed 0 and selection seed 0), restoration then denoising at the rule's alpha (0.14-0.21) in 30 % and 10 %. 0.5 (the
# displacement left at most half the first) was set before any run, and so was the rule for adopting it: no (task,
# pilot, variant) cell significantly worse. At the paper's protocol (10 x 30 reported episodes, paired on the same
# episodes as the rule without it; README, "The restored action, not denoised") charger slow went from 28.7 to 92.7 %
# (csa-adaptive) and 0 to 6.3 % (dagger), charger laggy +1.7 (csa-adaptive), and the other 21 cells moved within noise.
RESTORE_EXPLAINED = 0.5
# CSA-dagger's probe reads a_u's own intent (1, the method's rule) or the state alone (0: the plain student's probe, the
# one csa-adaptive runs, so that both variants choose the same alpha and differ only in the call at the chosen level). The
# intent of a flawed action is flawed: on the charger's slow pilot (30 traced episodes, report seed 0, the table's
# student) the dagger probe of a slowed action points away from it (median cosine 0.55, 18 % of steps restored, the
# gripper flipped on 22 % of steps, 0 % success), where the plain probe is aligned with it (median cosine 0.995, 99 %
# restored, 0.8 % flipped, 33 % success). At the paper's protocol (10 x 30 reported episodes, paired on the same episodes
# as the method's rule; README, "CSA-dagger's probe without the intent"), 0 lifts charger slow from 0 to 21.7 %, peg slow
# +7.7 and peg noised +3.0 points, and costs lander noisy -3.0 [-5.3, -0.7]; the other 8 cells are within noise. The rule
# set before those runs (switch only if no cell is significantly worse) keeps 1, the method's; 0 stays to study.
# Again with restore_explained (2026-12-23): 0 lifts dagger charger slow from 6.3 to 84.3 % and costs lander slow -1.3
# [-2.7, -0.3], so the method still keeps 1.
PROBE_INTENT = True


@dataclass(frozen=True)
class AdaptiveRule:
    """The per-row alpha rule's constants, fixed once per method (module docstring: where each comes from)."""

    probe_alpha: float = PROBE_ALPHA
    gain: float = GAIN
    alpha_min: float = 0.0
    alpha_max: float = 1.0
    grid_levels: int = GRID_LEVELS
    # the probe error the gain is relative to (`ERROR_REFERENCE`, `effective_gain`); 0: the unscaled rule
    error_reference: float = ERROR_REFERENCE
    # magnitude restoration (`RESTORE_COS`, `restore_magnitude`): the largest lengthening of an aligned action; 1: off
    restore_max: float = RESTORE_MAX
    restore_cos: float = RESTORE_COS
    # a restored row returned as restored (no second call) when restoration explains its displacement (`RESTORE_EXPLAINED`)
    restore_explained: float = RESTORE_EXPLAINED
    # CSA-dagger's probe under a_u's intent (True) or the plain student's probe (False, `PROBE_INTENT`); CSA ignores it
    probe_intent: bool = PROBE_INTENT

    def __post_init__(self) -> None:
        if not isinstance(self.probe_intent, bool):  # the command line's probe_intent=0 / =1 arrive as numbers
            if not (isinstance(self.probe_intent, (int, float)) and self.probe_intent in (0, 1)):
                raise ValueError(f"AdaptiveRule.probe_intent must be 0 or 1 (false / true), got {self.probe_intent!r}")
            object.__setattr__(self, "probe_intent", bool(self.probe_intent))
        for name in ("probe_alpha", "alpha_min", "alpha_max"):
            value = getattr(self, name)
            if not (isinstance(value, (int, float)) and not isinstance(value, bool) and 0.0 <= value <= 1.0):
                raise ValueError(f"AdaptiveRule.{name} must be a number in [0, 1], got {value!r}")
        if self.alpha_min > self.alpha_max:
            raise ValueError(f"AdaptiveRule.alpha_min ({self.alpha_min}) must not exceed alpha_max ({self.alpha_max})")
        if isinstance(self.gain, bool) or not isinstance(self.gain, (int, float)) or not (math.isfinite(self.gain) and self.gain >= 0.0):
            raise ValueError(f"AdaptiveRule.gain must be a finite number >= 0, got {self.gain!r}")
        if isinstance(self.error_reference, bool) or not isinstance(self.error_reference, (int, float)) or not (
                math.isfinite(self.error_reference) and self.error_reference >= 0.0):
            raise ValueError(f"AdaptiveRule.error_reference must be a finite number >= 0 (0: off), got {self.error_reference!r}")
        if isinstance(self.restore_max, bool) or not isinstance(self.restore_max, (int, float)) or not (
                math.isfinite(self.restore_max) and self.restore_max >= 1.0):
            raise ValueError(f"AdaptiveRule.restore_max must be a finite number >= 1 (1: off), got {self.restore_max!r}")
        if isinstance(self.restore_cos, bool) or not isinstance(self.restore_cos, (int, float)) or not 0.0 < self.restore_cos <= 1.0:
            raise ValueError(f"AdaptiveRule.restore_cos must be a number in (0, 1], got {self.restore_cos!r}")
        if isinstance(self.restore_explained, bool) or not isinstance(self.restore_explained, (int, float)) or not (
                0.0 <= self.restore_explained < 1.0):
            raise ValueError(f"AdaptiveRule.restore_explained must be a number in [0, 1) (0: off), got {self.restore_explained!r}")
        if isinstance(self.grid_levels, bool) or not isinstance(self.grid_levels, int) or not 2 <= self.grid_levels <= 30:
            raise ValueError(f"AdaptiveRule.grid_levels must be an integer in [2, 30] (CSACopilot caches 32 alphas: "
                             f"the levels, the probe and the cap), got {self.grid_levels!r}")
        if not self.is_constant and self.probe_alpha == 0.0:
            raise ValueError("AdaptiveRule.probe_alpha must be > 0: at alpha 0 the probe returns a_u and measures nothing")
        if self.error_reference > 0 and self.probe_alpha != PROBE_ALPHA and not self.is_constant:
            raise ValueError(f"AdaptiveRule.error_reference needs probe_alpha {PROBE_ALPHA}: students record their probe error at "
                             f"that level only (csa.probe_error), got probe_alpha {self.probe_alpha}; to study another probe "
                             "level, set error_reference=0 (the unscaled rule) as well")

    @classmethod
    def from_settings(cls, settings: "Mapping[str, Any] | None") -> "AdaptiveRule":
        """The method's rule with a config's overrides (`evaluate.adaptive_rule`, e.g. {alpha_min: 0.1});
        an unknown name is an error that lists the known ones."""
        settings = dict(settings or {})
        known = [f.name for f in fields(cls)]
        unknown = sorted(set(settings) - set(known))
        if unknown:
            raise ValueError(f"adaptive_rule: unknown constant(s) {unknown}; known: {known}")
        return cls(**settings)

    @classmethod
    def parse_overrides(cls, text: str | None) -> dict[str, float] | None:
        """The command-line form of the overrides, "alpha_min=0.1,gain=0.5" -> {"alpha_min": 0.1, "gain": 0.5}
        (`evaluate`, `play` and `export --adaptive_rule`; grid_levels an integer); None for none. A malformed item
        is a ValueError; `from_settings` then checks the names and the rule its ranges."""
        if not text:
            return None
        out: dict[str, float] = {}
        for item in text.split(","):
            name, sep, number = (part.strip() for part in item.partition("="))
            if not sep or not name or not number:
                raise ValueError(f"adaptive_rule takes NAME=V[,NAME=V...], e.g. alpha_min=0.1; got {text!r}")
            try:
                out[name] = int(number) if name == "grid_levels" and number.isdigit() else float(number)
            except ValueError:
                raise ValueError(f"adaptive_rule: {name}={number!r} is not a number") from None
        return out

    def to_dict(self) -> dict[str, float]:
        return asdict(self)

    @classmethod
    def constant(cls, alpha: float) -> "AdaptiveRule":
        """The rule that always picks `alpha`: the fixed CSA copilot (no probe call)."""
        return cls(alpha_min=alpha, alpha_max=alpha)

    @property
    def is_constant(self) -> bool:
        return self.alpha_min == self.alpha_max


def effective_gain(rule: AdaptiveRule, probe_error: float | None, name: str) -> float:
    """The gain a copilot runs: `rule.gain`, or with `error_reference` the gain scaled to this student's probe error.
    A student that records no probe error runs `rule.gain` unscaled, with a warning that says how to scale it; a
    recorded error that is not a finite positive number is an error."""
    if rule.error_reference == 0.0 or rule.is_constant:
        return rule.gain
    if probe_error is None:
        warnings.warn(f"{name}: this student records no probe error (csa.probe_error, measured at each validation of "
                      f"distillation; older checkpoints lack it), so the rule's gain {rule.gain} runs unscaled by error_reference "
                      f"{rule.error_reference}: re-distil the student or pass probe_error= to scale it, or set adaptive_rule "
                      "error_reference=0 to silence this", UserWarning, stacklevel=3)
        return rule.gain
    if not (math.isfinite(probe_error) and probe_error > 0):
        raise ValueError(f"{name}: the rule's error_reference needs a finite positive probe error (csa.probe_error), got "
                         f"{probe_error!r}: re-distil the student, pass probe_error=, or set adaptive_rule error_reference=0")
    return rule.gain * rule.error_reference / probe_error


def recorded_probe_error(path: str | os.PathLike, probe_alpha: float) -> float | None:
    """The student's probe error as its checkpoint recorded it at `probe_alpha` (None: not recorded there): the plain
    (csa-adaptive) probe's, the task's scale, for both variants. The dagger probe's own is lower by what the intent
    adds (lander, 3,000 dataset rows: 0.054 against 0.064), and scaling by it would move the dagger rule off the one
    tuned on the lander."""
    from csa_lightning.modules.base import load_checkpoint

    return probe_error_at(load_checkpoint(path, "consistency_student")["csa"].get("probe_error"), probe_alpha)


def probe_error_at(record: Mapping[str, Any] | None, probe_alpha: float) -> float | None:
    """The scale of a probe-error record (`csa.probe_error`, `ConsistencyStudent.measured_probe_error`): its plain
    (csa-adaptive) entry if it was measured at `probe_alpha`, else None."""
    record = record or {}
    return record.get(CSA_ADAPTIVE) if record.get("probe_alpha") == probe_alpha else None


def restore_magnitude(user_action: Tensor, probe: Tensor, rule: AdaptiveRule) -> Tensor:
    """k [B] >= 1: how much to lengthen each user action (raw units) so that it reaches the probe along its own direction.

    k = <a_u, a_p> / ||a_u||^2 (the least-squares scale of a_u onto a_p), clamped to [1, restore_max], where the two
    point the same way (cos(a_u, a_p) >= restore_cos); 1 elsewhere (and for a zero action). A slowed action c * a_e
    (the slow pilot) gets ~ 1 / c; a noisy one, pointing elsewhere, keeps its length and is left to the noise rule."""
    dot = (user_action * probe).sum(-1)
    user_sq = (user_action * user_action).sum(-1)
    aligned = (dot >= rule.restore_cos * torch.sqrt(user_sq * (probe * probe).sum(-1))) & (user_sq > 0)
    k = (dot / user_sq.clamp_min(torch.finfo(user_action.dtype).tiny)).clamp(1.0, rule.restore_max)
    return torch.where(aligned, k, torch.ones_like(k))


def explained_by_restoration(user_action: Tensor, restored: Tensor, probe: Tensor, rule: AdaptiveRule) -> Tensor:
    """[B] bool: rows that restoration explains, ||restored - a_p|| <= restore_explained * ||a_u - a_p|| (raw units) with
    restored != a_u: the rows the rule returns as restored (alpha 0) when `restore_explained` is on (> 0)."""
    changed = (restored != user_action).any(-1)
    if not bool(changed.any()):  # no row lengthened (the usual batch of a pilot that is not slow): nothing to measure
        return changed
    before = (user_action - probe).norm(dim=-1)
    return changed & ((restored - probe).norm(dim=-1) <= rule.restore_explained * before)


def sigma_to_alpha(sigma: Tensor, sigma_min: float, sigma_max: float, rho: float) -> Tensor:
    """The inverse of `edm.alpha_to_sigma` (paper eq. A.1 with i / (T - 1) = 1 - alpha), elementwise:
    alpha = (sigma^(1/rho) - sigma_min^(1/rho)) / (sigma_max^(1/rho) - sigma_min^(1/rho)), sigma clamped
    to [sigma_min, sigma_max] first so that alpha lies in [0, 1]."""
    lo, hi = sigma_min ** (1.0 / rho), sigma_max ** (1.0 / rho)
    return (sigma.clamp(sigma_min, sigma_max) ** (1.0 / rho) - lo) / (hi - lo)


def noise_level(user_action: Tensor, probe_action: Tensor) -> Tensor:
    """sigma_hat [B]: the RMS per-dimension displacement ||a_u - a_p||_2 / sqrt(A) (normalised units):
    for a_u = a_0 + sigma z with z ~ N(0, I_A) and a_p ~ a_0 its expectation is ~ sigma."""
    return (user_action - probe_action).norm(dim=-1) / math.sqrt(user_action.shape[-1])


def rule_alpha(sigma_hat: Tensor, rule: AdaptiveRule, cap: float, sigma_min: float, sigma_max: float, rho: float,
               gain: float | None = None) -> Tensor:
    """alpha [B] (float64) = min(cap, clip(round_T(sigma_to_alpha(gain * sigma_hat)), alpha_min, alpha_max)), in [0, 1],
    round_T rounding to the nearest level t / (T - 1) of a T = grid_levels grid (the paper's alpha = t / T);
    `gain`: the copilot's `effective_gain` (default: the rule's own)."""
    # The reference form of the rule; the copilot runs the same map as `alpha_levels` + `level_alpha`.
    alpha = sigma_to_alpha((rule.gain if gain is None else gain) * sigma_hat.double(), sigma_min, sigma_max, rho)
    alpha = torch.round(alpha * (rule.grid_levels - 1)) / (rule.grid_levels - 1)
    return alpha.clamp(rule.alpha_min, rule.alpha_max).clamp(0.0, min(cap, 1.0))


def alpha_levels(rule: AdaptiveRule, sigma_min: float, sigma_max: float, rho: float, gain: float | None = None) -> tuple[Tensor, Tensor]:
    """(thresholds [K - 1] float32, levels [K] float64): `rule_alpha` precomputed as a lookup, once per copilot.

    sigma_to_alpha is increasing, so rounding gain * sigma_hat's alpha to the grid is finding sigma_hat's
    bucket among the sigmas of the grid's midpoints, divided by the gain: one `bucketize` per call instead
    of ~10 elementwise ops (what dominates at batch 1). Gain 0: every sigma_hat falls in the first bucket.
    `gain`: the copilot's `effective_gain` (default: the rule's own)."""
    gain = rule.gain if gain is None else gain
    grid = torch.arange(rule.grid_levels, dtype=torch.float64) / (rule.grid_levels - 1)
    mids = ((grid[1:] + grid[:-1]) / 2).tolist()
    sigmas = [edm.alpha_to_sigma(m, sigma_min, sigma_max, rho) for m in mids]
    thresholds = torch.tensor([x / gain if gain > 0 else math.inf for x in sigmas], dtype=torch.float32)
    return thresholds, grid.clamp(rule.alpha_min, rule.alpha_max)


def level_alpha(sigma_hat: Tensor, thresholds: Tensor, levels: Tensor, cap: float) -> Tensor:
    """alpha [B] (float64) of each row: its bucket's level, at most `cap` (the `alpha` of `act`)."""
    alpha = levels[torch.bucketize(sigma_hat, thresholds)]
    return alpha.clamp(max=cap) if cap < 1.0 else alpha


class AlphaChoice(NamedTuple):
    """What the rule chose for a batch: alpha [B] (float64), sigma_hat [B] and the probe's action [B, A]
    (both None for a constant rule, which makes no probe call); `restored` [B, A]: the user actions after
    `restore_magnitude`, what CSA then denoises (None when the rule does not restore)."""

    alpha: Tensor
    sigma_hat: Tensor | None
    probe: Tensor | None
    restored: Tensor | None = None


class AdaptiveCSACopilot(Copilot):
    """CSA (or CSA-dagger) with a per-row alpha from `AdaptiveRule`; `act`'s alpha is an upper bound.

    Wraps a `CSACopilot` and calls its `_act` (already-validated float32 tensors), so the inputs are
    validated once, by `Copilot.act`. `last_choice` is the `AlphaChoice` of the latest call (for plots / logs).
    """

    def __init__(self, csa: CSACopilot, rule: AdaptiveRule | None = None, probe_error: float | None = None) -> None:
        self.csa = csa
        self.rule = rule if rule is not None else AdaptiveRule()
        self.state_dim, self.action_dim, self.device = csa.state_dim, csa.action_dim, csa.device
        self.name = CSA_DAGGER_ADAPTIVE if csa.dagger else CSA_ADAPTIVE
        self.probe_error = probe_error
        self.effective_gain = effective_gain(self.rule, probe_error, self.name)
        # the copilot the probe runs: CSA-dagger itself (under a_u's intent), or with probe_intent off its plain student
        self._probe_csa = csa if not csa.dagger or self.rule.probe_intent else csa.with_dagger(False)
        self.last_choice: AlphaChoice | None = None
        self._thresholds, self._levels = (t.to(self.device) for t in alpha_levels(self.rule, csa.sigma_min, csa.sigma_max, csa.rho,
                                                                                    self.effective_gain))
        n = csa.normalizer  # sigma_hat in raw units: the normaliser's per-dim scale 2 / span, and 1 / sqrt(A)
        self._scale = (2.0 / (n.action_max - n.action_min).clamp_min(1e-6) / math.sqrt(self.action_dim)).to(self.device)

    @classmethod
    def from_checkpoint(cls, path: str | os.PathLike, dagger: bool = False, device: str | torch.device = "cpu",
                        rule: AdaptiveRule | None = None, scripted: bool = True) -> "AdaptiveCSACopilot":
        """From a ConsistencyStudent checkpoint alone, as `CSACopilot.from_checkpoint` (its probe error, `csa.probe_error`,
        included: what a rule with `error_reference` needs)."""
        csa = CSACopilot.from_checkpoint(path, dagger=dagger, device=device, scripted=scripted)
        return cls(csa, rule, recorded_probe_error(path, (rule or AdaptiveRule()).probe_alpha))

    def choose_alpha(self, state: Tensor, user_action: Tensor, cap: float, intent: Tensor | None = None) -> AlphaChoice:
        """The per-row alpha for validated float32 [B, S], [B, A] tensors (one probe call; none for a constant rule).
        `intent`: CSA-dagger's `csa.intent(state, user_action)` when the caller has it (else computed here)."""
        rule = self.rule
        if rule.is_constant:
            alpha = torch.full((user_action.shape[0],), min(rule.alpha_min, cap), dtype=torch.float64, device=user_action.device)
            return AlphaChoice(alpha, None, None)
        probe_csa = self._probe_csa
        if intent is None:
            intent = probe_csa.intent(state, user_action)
        probe = probe_csa.act_given_intent(state, user_action, rule.probe_alpha, intent if probe_csa.dagger else None)
        restored = None
        if rule.restore_max > 1.0:  # a timid action lengthened first, its remaining displacement read as noise
            n = self.csa.normalizer
            restored = torch.maximum(torch.minimum(user_action * restore_magnitude(user_action, probe, rule)[:, None], n.action_max),
                                     n.action_min)
        sigma_hat = (((user_action if restored is None else restored) - probe) * self._scale).norm(dim=-1)  # `noise_level`, normalised
        alpha = level_alpha(sigma_hat, self._thresholds, self._levels, cap)
        if restored is not None and rule.restore_explained > 0.0:  # a timid action, explained: returned as restored
            alpha = alpha.masked_fill(explained_by_restoration(user_action, restored, probe, rule), 0.0)
        return AlphaChoice(alpha, sigma_hat, probe, restored)

    def _act(self, state: Tensor, user_action: Tensor, alpha: float) -> Tensor:
        # CSA-dagger: the forward model once per act, shared by the probe and the chosen level's call
        probe_intent = self._probe_csa.dagger and not self.rule.is_constant
        intent = self.csa.intent(state, user_action) if probe_intent else None
        choice = self.last_choice = self.choose_alpha(state, user_action, alpha, intent)
        alphas, probe = choice.alpha, choice.probe
        if choice.restored is not None:  # CSA denoises the restored action; the probe (of a_u) is not its output, and
            user_action, probe = choice.restored, None  # CSA-dagger reads the restored action's intent (as the export's graph)
        levels = alphas.tolist() if alphas.shape[0] == 1 else torch.unique(alphas).tolist()  # sorted: same calls, same order
        if self.csa.dagger and not self.rule.is_constant and (choice.restored is not None or not probe_intent) and levels[-1] > 0:
            intent, probe = self.csa.intent(state, user_action), None  # the denoised action's own intent; a plain probe is not its output
        if len(levels) == 1:  # batch 1, or every row at one level: one call, no scatter
            return self._at(state, user_action, levels[0], probe, intent)
        out = user_action.clone()
        for level in levels:
            rows = alphas == level
            out[rows] = self._at(state[rows], user_action[rows], level, probe[rows] if probe is not None else None,
                                 intent[rows] if intent is not None else None)
        return out

    def _at(self, state: Tensor, user_action: Tensor, alpha: float, probe: Tensor | None, intent: Tensor | None) -> Tensor:
        """CSA at one alpha; alpha 0 is a copy of a_u (as `Copilot.act`: never the caller's own array), the probe level
        reuses the probe."""
        if alpha == 0.0:
            return user_action.clone()
        if probe is not None and alpha == self.rule.probe_alpha:
            return probe
        return self.csa.act_given_intent(state, user_action, alpha, intent)

    def table(self) -> dict[str, Any]:
        """The rule as the torch-free runtime applies it (`csa_lightning.runtime.adaptive.AdaptiveTable`, the
        export's `csa.adaptive`): this copilot's own lookup and scale, so that the runtime recomputes nothing."""
        return {"rule": self.rule.to_dict(), "probe_error": self.probe_error, "effective_gain": self.effective_gain,
                "probe_alpha": self.rule.probe_alpha, "thresholds": self._thresholds.tolist(),
                "levels": self._levels.tolist(), "scale": self._scale.tolist(),
                "action_min": self.csa.normalizer.action_min.tolist(), "action_max": self.csa.normalizer.action_max.tolist()}

    def sigma(self, alpha: float) -> float:
        """The noise level CSA denoises from at `alpha` (the student's schedule): the cap's, or a chosen level's."""
        return self.csa.sigma(alpha)

    def nfe(self, alpha: float) -> int:
        """Student calls per act (at most): the probe and the call at the chosen level; 1 for a constant rule."""
        if alpha == 0 or (self.rule.is_constant and min(self.rule.alpha_min, alpha) == 0):
            return 0
        return 1 if self.rule.is_constant else 2

    def extra_calls(self, alpha: float) -> int:
        """CSA-dagger's forward model: once per act, shared by the probe and the chosen level's call, and once more for
        the restored action's intent when the rule restores (`restore_max` > 1); with `probe_intent` off, once (the
        denoised action's intent: the probe is the plain student's)."""
        if not (self.csa.dagger and self.nfe(alpha) > 0):
            return 0
        return 2 if self.nfe(alpha) == 2 and self.rule.restore_max > 1.0 and self.rule.probe_intent else 1


__all__ = ["ERROR_REFERENCE", "GAIN", "GRID_LEVELS", "effective_gain", "probe_error_at", "recorded_probe_error", "PROBE_ALPHA", "AdaptiveCSACopilot", "AdaptiveRule", "AlphaChoice", "alpha_levels", "level_alpha",
           "noise_level", "restore_magnitude", "rule_alpha", "sigma_to_alpha", "RESTORE_COS", "RESTORE_MAX", "PROBE_INTENT",
           "RESTORE_EXPLAINED", "explained_by_restoration"]
