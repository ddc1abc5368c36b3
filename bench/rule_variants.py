"""Study the adaptive rule's alpha per row: the method's probe and sigma_hat, another alpha (issue 14).

Each variant replaces only the alpha that csa-adaptive (or, with --dagger, csa-dagger-adaptive) picks per row, and runs the
evaluation protocol's own work units (`UnitRunner`: the same environment, pilot and episode seeds as `evaluate`), so two
variants are paired on the same episodes. Used for docs/issue14.md, "The bulk, not the tail". For example:

    python bench/rule_variants.py --config conf/charger_long.yaml --pilots noised --split report --blocks 0..9 \
        --variants 'rule;max=0.2;fixed=0.2;sel=0.5' --out rule_variants.jsonl

A variant is "B/T" (bulk part / tail part; "X" means X/X). Bulk: sigma_hat <= --tail; tail: above. Parts:
  rule        the rule's alpha
  <c>         a constant alpha c
  g=<gain>    the rule's map at another effective gain
  max=<a>     max(rule, a)                     (a floor: `AdaptiveRule.assist_min` = a)
  med[=<g>]   max(rule, map(running median of the episode's sigma_hat, gain g or the copilot's))  (a pilot floor)
  medonly     map(running median sigma_hat)
  sel=<r>[:a] max(rule, a or 0.2) where the error memory's e2 <= r * sigma_hat^2, else the rule
              (sel=0.5 is the package's `--adaptive_rule fresh_floor=0.2`, episode for episode)
  pin=<r>[:a] a or 0.2 where the error memory's e2 <= r * sigma_hat^2 (as sel=, the rows above a lowered too), else the rule
  fixed=<a>   (whole variant) the plan's fixed copilot (csa / csa-dagger) at alpha a, on the same units
  with:<overrides>  (whole variant) the package's adaptive copilot under `--adaptive_rule <overrides>`
              (e.g. with:error_memory=0.5,fresh_floor=0.2), on the same units
Rows the rule sets to 0 keep 0. Prints one JSON line per (variant, pilot), paired against the first variant
(`paired_difference_ci`); --out appends the lines with their per-episode successes.
"""
from __future__ import annotations

import argparse
import json
import time

import numpy as np
import torch

from csa_lightning.copilots.adaptive import AdaptiveCSACopilot, AlphaChoice, alpha_levels, level_alpha
from csa_lightning.copilots.adaptive_rule import AdaptiveRule
from csa_lightning.evaluation.protocol import Unit, UnitRunner
from csa_lightning.evaluation.stats import paired_difference_ci
from csa_lightning.pipeline import Pipeline
from csa_lightning.runtime.adaptive import ErrorMemory, fresh_floor, fresh_noise

SELECTOR_MEMORY = 0.5  # the error memory's weight for `sel=` (the study value of `--adaptive_rule error_memory=0.5`)


class RuleVariant(AdaptiveCSACopilot):
    """csa-adaptive whose `choose_alpha` keeps the rule's probe and sigma_hat and returns the variant's alpha."""

    variant = "rule"
    tail = 0.110
    alpha_sum, alpha_n = 0.0, 0

    def reset(self, num_rows: int) -> None:
        super().reset(num_rows)
        self._hist = [[] for _ in range(num_rows)]
        self._mem = ErrorMemory(SELECTOR_MEMORY)  # the error memory's e2, read as a selector only (sigma_hat untouched)
        self._mem.reset(num_rows, self.action_dim)

    def _map(self, sigma: torch.Tensor, gain: float | None) -> torch.Tensor:
        gain = self.effective_gain if gain is None else gain
        lookups = self.__dict__.setdefault("_lookups", {})
        if gain not in lookups:  # once per gain, as the copilot's own lookup
            csa = self.csa
            lookups[gain] = alpha_levels(self.rule, csa.sigma_min, csa.sigma_max, csa.rho, gain)
        return level_alpha(sigma.float(), *lookups[gain], 1.0)

    def _part(self, part: str, base: torch.Tensor, sigma: torch.Tensor, med: torch.Tensor) -> torch.Tensor:
        if part.startswith(("sel=", "pin=")):  # where the memory's e2 is at most r * sigma_hat^2 (mostly fresh noise):
            r, _, a = part[4:].partition(":")  # sel= floors those rows at a (0.2), pin= sets them to a (lowering some)
            fresh = fresh_noise(sigma.cpu().numpy(), self._e2.numpy(), float(r))
            level = float(a or 0.2)
            if part.startswith("sel="):  # the package's own floor (`runtime.adaptive.fresh_floor`); the cap comes after
                return torch.from_numpy(fresh_floor(base.cpu().numpy(), fresh, level, 1.0)).to(base)
            return torch.where(torch.from_numpy(fresh), torch.full_like(base, level), base)
        if part == "rule":
            return base
        if part.startswith("g="):
            return self._map(sigma, float(part[2:]))
        if part.startswith("max="):
            return base.clamp(min=float(part[4:]))
        if part == "medonly":
            return self._map(med, None)
        if part.startswith("med"):
            gain = float(part[4:]) if part.startswith("med=") else None
            return torch.maximum(base, self._map(med, gain))
        return torch.full_like(base, float(part))

    def choose_alpha(self, state, user_action, cap, intent=None) -> AlphaChoice:
        choice = super().choose_alpha(state, user_action, cap, intent)
        sigma, base = choice.sigma_hat, choice.alpha
        if any(p in self.variant for p in ("sel=", "pin=")):  # the memory follows every step (a variant holds for a whole unit)
            ua = user_action if choice.restored is None else choice.restored
            disp = ((ua - choice.probe) * self._scale).cpu().numpy()
            self._e2 = torch.from_numpy(self._mem.update(disp, user_action.cpu().numpy(), self._episode_rows)).double()
        med = sigma
        if "med" in self.variant:  # each episode's running median sigma_hat
            rows = self._episode_rows if self._episode_rows is not None else np.arange(len(sigma))
            med = torch.empty_like(sigma)
            for i, r in enumerate(np.asarray(rows).tolist()):
                self._hist[r].append(float(sigma[i]))
                med[i] = float(np.median(self._hist[r]))
        bulk_part, _, tail_part = self.variant.partition("/")
        tail_part = tail_part or bulk_part
        bulk = self._part(bulk_part, base, sigma, med)
        tail = self._part(tail_part, base, sigma, med)
        alpha = torch.where(sigma <= self.tail, bulk, tail).to(base.dtype)
        alpha = alpha.masked_fill(base == 0, 0.0).clamp(max=cap)
        self.alpha_sum += float(alpha.sum()); self.alpha_n += alpha.numel()
        return AlphaChoice(alpha, sigma, choice.probe, choice.restored)


def parse_blocks(text: str) -> list[int]:
    """"0,1" -> [0, 1]; "0..9" -> [0, ..., 9] (inclusive)."""
    first, sep, last = text.partition("..")
    return list(range(int(first), int(last) + 1)) if sep else [int(b) for b in text.split(",")]


def main() -> None:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--config", required=True, help="pipeline config whose student (and plan) to use")
    p.add_argument("--variants", default="rule", help="';'-separated variants (module docstring); the first is the control")
    p.add_argument("--pilots", default="", help="comma-separated pilots (default: the plan's)")
    p.add_argument("--split", default="selection", choices=("selection", "report"))
    p.add_argument("--blocks", default="0,1", help="seed blocks of the split: 0,1 or a range 0..9")
    p.add_argument("--tail", type=float, default=0.110, help="sigma_hat above which a row is in the tail (B/T variants)")
    p.add_argument("--dagger", action="store_true", help="csa-dagger-adaptive instead of csa-adaptive")
    p.add_argument("--out", default="", help="append JSON lines, with per-episode successes, to this file")
    a = p.parse_args()
    torch.set_num_threads(1)
    blocks = parse_blocks(a.blocks)
    plan = Pipeline(a.config).evaluation_plan({"workers": 1})
    copilot = RuleVariant.from_checkpoint(plan.checkpoints["student"], dagger=a.dagger, rule=AdaptiveRule())
    copilot.tail = a.tail
    name, fixed_name = ("csa-dagger-adaptive", "csa-dagger") if a.dagger else ("csa-adaptive", "csa")
    # the fixed copilot is the one the adaptive copilot wraps (`fixed=`): one runner, one environment for both
    runner = UnitRunner(plan, {name: copilot, fixed_name: copilot.csa})
    others: dict[str, tuple[AdaptiveCSACopilot, UnitRunner]] = {}  # `with:` variants: the package's copilot, its own runner
    pilots = a.pilots.split(",") if a.pilots else list(plan.pilots)
    variants = a.variants.split(";")
    results: dict[tuple[str, str], list[list[float]]] = {}
    for variant in variants:
        copilot.variant = variant
        for pilot in pilots:
            t0, succ, dev = time.time(), [], []
            copilot.alpha_sum, copilot.alpha_n = 0.0, 0
            for b in blocks:
                if variant.startswith("with:"):
                    if variant not in others:
                        rule = AdaptiveRule.from_settings(AdaptiveRule.parse_overrides(variant[5:]))
                        other = AdaptiveCSACopilot.from_checkpoint(plan.checkpoints["student"], dagger=a.dagger, rule=rule)
                        others[variant] = (other, UnitRunner(plan, {name: other}))
                    r = others[variant][1].run(Unit(pilot, name, 1.0, a.split, b))
                elif variant.startswith("fixed="):
                    r = runner.run(Unit(pilot, fixed_name, float(variant[6:]), a.split, b))
                else:
                    r = runner.run(Unit(pilot, name, 1.0, a.split, b))
                succ.append(r.success.astype(float).tolist())
                dev.append(float(r.action_deviation.mean()))
            results[(variant, pilot)] = succ
            row = {"variant": variant, "pilot": pilot, "dagger": a.dagger, "split": a.split, "blocks": blocks,
                   "effective_gain": copilot.effective_gain, "success": float(np.mean(succ)) * 100,
                   "deviation": float(np.mean(dev)), "alpha_mean": copilot.alpha_sum / copilot.alpha_n if copilot.alpha_n else None, "seconds": round(time.time() - t0, 1), "per_episode": succ}
            if variant != variants[0] and (variants[0], pilot) in results:
                row["vs_" + variants[0]] = paired_difference_ci(succ, results[(variants[0], pilot)])
            print(json.dumps({k: v for k, v in row.items() if k != "per_episode"}), flush=True)
            if a.out:
                with open(a.out, "a") as f:
                    f.write(json.dumps(row) + "\n")
    runner.close()
    for _, other_runner in others.values():
        other_runner.close()


if __name__ == "__main__":
    main()
