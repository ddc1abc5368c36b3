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
   a level above 0 first raised to `assist_min` (off in the method: `ASSIST_MIN`),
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

The constants are fixed once for the method, never per task or pilot (`AdaptiveRule`, in `copilots/adaptive_rule.py`
with the data behind each): the gain 0.5
and the probe level were each chosen once on the lander, pooled over its four pilots (`GAIN`,
`PROBE_ALPHA`), alpha_min / alpha_max = 0 / 1 leave the rule unclipped, and the
grid step is the public CSA code's 30-level evaluation grid. `AdaptiveRule.constant(c)`
(alpha_min == alpha_max == c) skips the probe and is exactly `CSACopilot` at alpha min(c, alpha).
`evaluate.adaptive_rule` (`AdaptiveRule.from_settings`) overrides constants to study the rule.
`error_reference` makes the gain relative to the student: a student whose probe error on the expert's own actions
(`csa.probe_error`, measured at each validation of distillation) is e runs gain * error_reference / e (`effective_gain`),
i.e. sigma_hat is read in units of the student's own error. It is on in the method's rule (`ERROR_REFERENCE`), because a
student's error is the task's scale of sigma_hat: a student that records none (distilled before its checkpoints kept it)
runs the gain unscaled, with a warning. `error_reference=0` is the unscaled rule. csa-adaptive runs at most gain
`plain_gain_max` (1: never a level above the noise it measures, since the plain student reads no intent and would put
the state's mode in the pilot's place); CSA-dagger, which keeps a_u's intent, is not bounded (`PLAIN_GAIN_MAX`).

With the error memory (`AdaptiveRule.error_memory`, off in the method: `ERROR_MEMORY`), sigma_hat^2 first loses the
student's own squared error at the state, estimated from time alone (`ErrorMemory`: the lag-1 product of an episode's
consecutive displacements, since a pilot's noise is drawn afresh each step and the student's error moves with the state;
its one home is the torch-free runtime's, which the export applies too).
With the fresh-noise floor (`AdaptiveRule.fresh_floor`, off in the method: `FRESH_FLOOR`), an assisted row whose
displacement is mostly noise drawn afresh at that step (a second memory's persistent part e2 at most `fresh_ratio` times
sigma_hat^2, `runtime.adaptive.fresh_noise`) is assisted at that floor at least; sigma_hat itself is not changed.
With either, the copilot keeps each episode's last displacement: `reset(num_episodes)` at the start of each batch of episodes,
and `act(..., rows=)` when acting on some of them; its output is deterministic for a given history since the reset.

CSA-dagger's probe reads the intent of a_u lengthened restore_max times (`AdaptiveRule.probe_lengthen`), on the rows with
room to grow (`probe_lengthen_room`; a_u's own intent on the others): a slowed action's own intent is slowed too, and a
probe under it falls short of the expert's action.

Cost: one probe call plus one call at the chosen level per act (`nfe` = 2; the rule's constant form:
1; CSA-dagger: the forward model once per act, its intent shared by both calls, and once more when a row is lengthened,
for the probe (`probe_lengthen`) or by restoration, since the chosen level's call then reads the intent of the action it
denoises, `extra_calls`; with `AdaptiveRule.probe_intent` off, its probe is the plain student's,
the alpha it picks csa-adaptive's but for csa-adaptive's gain bound, and the forward model runs once, for the denoised
action). Rows whose level is 0 get
a_u back with no second call; rows are grouped by level (<= 30 distinct levels), so a batch of B
rows still costs each row exactly one student evaluation after the probe.
"""

from __future__ import annotations

import math
import os
from typing import Any, NamedTuple

import torch
from torch import Tensor

from csa_lightning.copilots import CSA_ADAPTIVE, CSA_DAGGER_ADAPTIVE
from csa_lightning.copilots.adaptive_rule import AdaptiveRule, effective_gain, recorded_probe_error
from csa_lightning.copilots.base import Copilot
from csa_lightning.copilots.csa import CSACopilot
from csa_lightning.diffusion import edm
from csa_lightning.runtime.adaptive import RuleMemory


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
    """alpha [B] (float64) = min(cap, clip(floor(round_T(sigma_to_alpha(gain * sigma_hat))), alpha_min, alpha_max)), in
    [0, 1], round_T rounding to the nearest level t / (T - 1) of a T = grid_levels grid (the paper's alpha = t / T) and
    floor raising a level above 0 to `assist_min`;
    `gain`: the copilot's `effective_gain` (default: the rule's own)."""
    # The reference form of the rule; the copilot runs the same map as `alpha_levels` + `level_alpha`.
    alpha = sigma_to_alpha((rule.gain if gain is None else gain) * sigma_hat.double(), sigma_min, sigma_max, rho)
    alpha = torch.round(alpha * (rule.grid_levels - 1)) / (rule.grid_levels - 1)
    return clip_level(alpha, rule).clamp(0.0, min(cap, 1.0))


def clip_level(level: Tensor, rule: AdaptiveRule) -> Tensor:
    """A grid level as the rule assists at it: a level above 0 raised to `assist_min`, then clipped to [alpha_min,
    alpha_max]; shared by the reference form (`rule_alpha`) and the lookup (`alpha_levels`)."""
    return torch.where(level > 0, level.clamp(min=rule.assist_min), level).clamp(rule.alpha_min, rule.alpha_max)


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
    return thresholds, clip_level(grid, rule)


def level_alpha(sigma_hat: Tensor, thresholds: Tensor, levels: Tensor, cap: float) -> Tensor:
    """alpha [B] (float64) of each row: its bucket's level, at most `cap` (the `alpha` of `act`)."""
    alpha = levels[torch.bucketize(sigma_hat, thresholds)]
    return alpha.clamp(max=cap) if cap < 1.0 else alpha


class AlphaChoice(NamedTuple):
    """What the rule chose for a batch: alpha [B] (float64), sigma_hat [B] (the noise level alpha was read from: with the
    error memory, the student's own error taken out) and the probe's action [B, A]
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
        self._lengthens_probe = csa.dagger and self.rule.lengthens_probe  # CSA-dagger's probe under a lengthened a_u's intent
        self.last_choice: AlphaChoice | None = None
        self.memory = RuleMemory(self.rule.to_dict()) if self.rule.remembers else None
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
            restored = self._within_range(user_action * restore_magnitude(user_action, probe, rule)[:, None])
        displacement = ((user_action if restored is None else restored) - probe) * self._scale
        sigma_hat, fresh = displacement.norm(dim=-1), None  # `noise_level`, normalised
        if self.memory is not None:  # the error memory's sigma_hat (the student's own error out), the fresh-noise rows
            adjusted, fresh = self.memory.read(sigma_hat.cpu().numpy(), displacement.cpu().numpy(), user_action.cpu().numpy(),
                                               self._episode_rows)
            sigma_hat = torch.from_numpy(adjusted).to(sigma_hat)
        alpha = level_alpha(sigma_hat, self._thresholds, self._levels, cap)
        if fresh is not None:  # the fresh-noise floor (`AdaptiveRule.fresh_floor`), on the assisted rows: the runtime's own
            alpha = torch.from_numpy(self.memory.lift(alpha.cpu().numpy(), fresh, cap)).to(alpha.device)
        if restored is not None and rule.restore_explained > 0.0:  # a timid action, explained: returned as restored
            alpha = alpha.masked_fill(explained_by_restoration(user_action, restored, probe, rule), 0.0)
        return AlphaChoice(alpha, sigma_hat, probe, restored)

    def reset(self, num_rows: int) -> None:
        """New episodes in rows 0 .. num_rows - 1: the error memory (`AdaptiveRule.error_memory`) forgets; without it, nothing."""
        if self.memory is not None:
            self.memory.reset(num_rows, self.action_dim)

    def _act(self, state: Tensor, user_action: Tensor, alpha: float) -> Tensor:
        # CSA-dagger: the probe's intent is the lengthened a_u's (`probe_lengthen`, the method's), and the chosen level's
        # call then reads its own action's; a_u's when no row is lengthened, shared by both calls when no row is restored
        probe_intent = self._probe_csa.dagger and not self.rule.is_constant
        probed = self.probe_intent_action(user_action) if self._lengthens_probe else user_action  # implies probe_intent
        # no row with room to grow (the usual batch of a pilot whose actions are full length): the probe read a_u's own intent
        lengthened_probe = probed is not user_action and not torch.equal(probed, user_action)
        intent = self.csa.intent(state, probed) if probe_intent else None
        choice = self.last_choice = self.choose_alpha(state, user_action, alpha, intent)
        alphas, probe = choice.alpha, choice.probe
        # no row lengthened (the usual batch of a pilot that is not slow): a_u is what CSA denoises, its intent and probe stand
        lengthened = choice.restored is not None and not torch.equal(choice.restored, user_action)
        if lengthened:  # CSA denoises the restored action; the probe (of a_u) is not its output, and
            user_action, probe = choice.restored, None  # CSA-dagger reads the restored action's intent (as the export's graph)
        levels = alphas.tolist() if alphas.shape[0] == 1 else torch.unique(alphas).tolist()  # sorted: same calls, same order
        if self.csa.dagger and not self.rule.is_constant and (lengthened or lengthened_probe or not probe_intent) and levels[-1] > 0:
            intent, probe = self.csa.intent(state, user_action), None  # the denoised action's own intent; a plain probe is not its output
        if len(levels) == 1:  # batch 1, or every row at one level: one call, no scatter
            return self._at(state, user_action, levels[0], probe, intent)
        out = user_action.clone()
        for level in levels:
            rows = alphas == level
            out[rows] = self._at(state[rows], user_action[rows], level, probe[rows] if probe is not None else None,
                                 intent[rows] if intent is not None else None)
        return out

    def probe_intent_action(self, user_action: Tensor) -> Tensor:
        """The action whose intent CSA-dagger's lengthened probe reads (`AdaptiveRule.probe_lengthen`): a_u times
        restore_max, within the data's action range (the bounds restoration lengthens within), on the rows with room to
        grow (`probe_lengthen_room` times a_u within that range); a_u itself on the others."""
        room, n = self.rule.probe_lengthen_room, self.csa.normalizer
        rows = None  # room 1: every row (the form before the room test)
        if room != 1.0:
            roomy = user_action * room
            rows = ((roomy <= n.action_max) & (roomy >= n.action_min)).all(-1, keepdim=True)
            if not bool(rows.any()):  # no row with room (the usual act of a full-length pilot): a_u itself, nothing to clamp
                return user_action
        lengthened = self._within_range(user_action * self.rule.restore_max)
        return lengthened if rows is None else torch.where(rows, lengthened, user_action)

    def _within_range(self, action: Tensor) -> Tensor:
        """`action` clamped to the data's action range (the normaliser's), where every lengthened action stays."""
        n = self.csa.normalizer
        return torch.maximum(torch.minimum(action, n.action_max), n.action_min)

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
        """CSA-dagger's forward model, at most: once per act, shared by the probe and the chosen level's call, and once
        more when the rule restores (`restore_max` > 1) and a row was lengthened, for the probe (`probe_lengthen`, on
        the rows with room to grow) or by restoration: the chosen level's call then reads the intent of the action it
        denoises; with `probe_intent` off, once (the denoised action's intent: the probe is the plain student's)."""
        if not (self.csa.dagger and self.nfe(alpha) > 0):
            return 0
        return 2 if self.nfe(alpha) == 2 and self.rule.restore_max > 1.0 and self.rule.probe_intent else 1


__all__ = ["AdaptiveCSACopilot", "AlphaChoice", "alpha_levels", "clip_level", "explained_by_restoration", "level_alpha", "noise_level",
           "restore_magnitude", "rule_alpha", "sigma_to_alpha"]
