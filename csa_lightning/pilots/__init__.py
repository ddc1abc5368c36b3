"""Surrogate pilots: corrupted experts that stand in for a human (paper sec. 4.3; predecessor code).

One interface for callbacks, evaluation and scripts: `reset(num_envs, seed)` then
`act(obs) -> action` on a batch of observation dicts (numpy), with its own seeded generator.
  * noisy  : with probability eps a uniform random action, else the expert's.
  * laggy  : with probability eps repeat the pilot's previous action, else a fresh expert action.
  * noised : expert action + N(0, eps^2), clipped to the action bounds.
  * slow   : (1 - eps) * expert action.
  * recorded : a person's recorded play sessions, replayed by nearest neighbour over (state, goal)
               (pilots/recorded.py; needs ``sessions``, eps unused).
"""

from __future__ import annotations

import inspect
from typing import Any, Mapping, Sequence

import numpy as np
import torch
from tensordict import TensorDict
from tensordict.nn import TensorDictModule

PILOT_NAMES = ("noisy", "laggy", "noised", "slow")

# The paper's flaw eps (app. table "Surrogate Flaw Parameters"), chosen for the paper's experts.
PAPER_EPS: dict[str, dict[str, float]] = {
    "lander": {"laggy": 0.85, "noisy": 0.30, "noised": 0.45, "slow": 0.47},
    "peg": {"laggy": 0.80, "noisy": 0.15, "noised": 0.20, "slow": 0.65},
    "charger": {"laggy": 0.60, "noisy": 0.15, "noised": 0.10, "slow": 0.40},
}
# What this framework uses by default with its own experts: the paper's eps on the lander (our
# heuristic's bare surrogates land close to the paper's), calibrated values on the ManiSkill tasks,
# whose scripted experts are far more noise-sensitive (see `calibrate` and the task configs).
DEFAULT_EPS: dict[str, dict[str, float]] = {task: dict(eps) for task, eps in PAPER_EPS.items()}
# Calibrated for our scripted experts (csa_lightning/experts/maniskill_scripted.py): each bare
# surrogate's success lands where the paper's does (peg 20-40 %, charger 17-32 %). Measured with the
# episode / pilot seeds of `csa_lightning.evaluation.calibrate.calibrate(env, "scripted", [pilot],
# eps_grid, episodes=20, seed=0, ...)` (== `python -m csa_lightning calibrate --config conf/<task>.yaml`
# at those grid points), physx_cpu, 200 / 300-step limits; success % at each eps (20 episodes):
#   peg  noisy  0.05: 90, 0.10: 35, 0.20: 0       noised 0.02: 100, 0.05: 75, 0.08: 30, 0.10: 10
#        laggy  0.50: 70, 0.60: 30, 0.70: 5       slow   0.65: 55, 0.68: 30, 0.70: 20, 0.85: 0
#   and with episodes=60 (the config's threshold 30 %: the first eps below it), because at the paper's
#   protocol noisy 0.10 and slow 0.68 landed 53 / 45 %, above the paper's range:
#        noisy  0.10: 45, 0.125: 25, 0.15: 15, 0.20: 3    slow  0.68: 35, 0.70: 32, 0.72: 18, 0.75: 3
DEFAULT_EPS["peg"] = {"laggy": 0.60, "noisy": 0.125, "noised": 0.08, "slow": 0.72}
#   charger  noisy  0.05: 55, 0.10: 30, 0.20: 5   noised 0.03: 95, 0.04: 60, 0.045: 35, 0.0475: 40, 0.05: 15, 0.10: 0
#            laggy  0.50: 70, 0.60: 45, 0.65: 35, 0.66: 40, 0.68: 10, 0.70: 15, 0.85: 0
#            slow   0.70: 100, 0.75: 85, 0.77: 50, 0.78: 35, 0.79: 15, 0.80: 0
#   and with episodes=40 near the choice: noised 0.0475: 38, 0.05: 28; laggy 0.65: 35, 0.67: 20,
#   0.68: 10; slow 0.78: 25
DEFAULT_EPS["charger"] = {"laggy": 0.67, "noisy": 0.10, "noised": 0.05, "slow": 0.78}

# The alphas the training-time rollouts sweep (RolloutCallback's default) per task. The lander's
# actions tolerate sigma(0.4) ~ 1 (its best alphas are 0.2-0.4, README); the ManiSkill tasks are
# millimetre-precise and the 20K-transition peg run lost its success at alpha 0.4 (action deviation
# ~0.9 of the unit range), so their grid sits lower (sigma(0.1) ~ 0.017, sigma(0.3) ~ 0.32).
DEFAULT_ALPHAS: dict[str, tuple[float, ...]] = {
    "lander": (0.2, 0.3, 0.4),
    "peg": (0.1, 0.2, 0.3),
    "charger": (0.1, 0.2, 0.3),
}


class Pilot:
    """The clean expert (eps is ignored); subclasses corrupt `expert_action`."""

    name = "expert"

    def __init__(self, expert: TensorDictModule, eps: float, action_low: Sequence[float], action_high: Sequence[float]) -> None:
        if not 0.0 <= eps <= 1.0:
            raise ValueError(f"pilot flaw eps must be in [0, 1], got {eps}")
        self.expert, self.eps = expert, float(eps)
        self.low = np.asarray(action_low, dtype=np.float32)
        self.high = np.asarray(action_high, dtype=np.float32)
        self.rng = np.random.default_rng(0)
        self.previous: np.ndarray | None = None

    def reset(self, num_envs: int, seed: int) -> None:
        self.rng = np.random.default_rng(seed)
        self.previous = None

    @torch.no_grad()
    def expert_action(self, obs: Mapping[str, np.ndarray]) -> np.ndarray:
        batch = obs["observation"].shape[0]
        td = TensorDict({k: torch.as_tensor(v, dtype=torch.float32) for k, v in obs.items()}, batch_size=[batch])
        return self.expert(td)["action"].numpy().astype(np.float32)

    def act(self, obs: Mapping[str, np.ndarray]) -> np.ndarray:
        action = self.corrupt(self.expert_action(obs))
        self.previous = action
        return action

    def corrupt(self, action: np.ndarray) -> np.ndarray:
        return action

    def flip(self, batch: int) -> np.ndarray:
        return self.rng.random(batch) < self.eps


class NoisyPilot(Pilot):
    name = "noisy"

    def corrupt(self, action: np.ndarray) -> np.ndarray:
        random = self.rng.uniform(self.low, self.high, size=action.shape).astype(np.float32)
        return np.where(self.flip(len(action))[:, None], random, action)


class LaggyPilot(Pilot):
    name = "laggy"

    def corrupt(self, action: np.ndarray) -> np.ndarray:
        if self.previous is None or self.previous.shape != action.shape:
            return action
        return np.where(self.flip(len(action))[:, None], self.previous, action)


class NoisedPilot(Pilot):
    name = "noised"

    def corrupt(self, action: np.ndarray) -> np.ndarray:
        noisy = action + self.rng.normal(0.0, self.eps, size=action.shape).astype(np.float32)
        return np.clip(noisy, self.low, self.high)


class SlowPilot(Pilot):
    name = "slow"

    def corrupt(self, action: np.ndarray) -> np.ndarray:
        return (1.0 - self.eps) * action


_PILOTS: dict[str, type[Pilot]] = {"expert": Pilot, "noisy": NoisyPilot, "laggy": LaggyPilot, "noised": NoisedPilot, "slow": SlowPilot}
# Pilots imported on first use (module, class): the recorded pilot reads play sessions (csa_lightning.human).
_LAZY_PILOTS: dict[str, tuple[str, str]] = {"recorded": ("csa_lightning.pilots.recorded", "RecordedPilot")}


def _pilot_class(name: str) -> type[Pilot]:
    if name in _PILOTS:
        return _PILOTS[name]
    if name in _LAZY_PILOTS:
        import importlib

        module, cls = _LAZY_PILOTS[name]
        return getattr(importlib.import_module(module), cls)
    raise ValueError(f"unknown pilot {name!r}; known: {sorted({*_PILOTS, *_LAZY_PILOTS})}")


def make_pilot(name: str, expert: TensorDictModule, eps: float, action_low: Sequence[float], action_high: Sequence[float],
               **kwargs: Any) -> Pilot:
    """Pilot `name`; `kwargs` are the options of pilots that need more than eps (`evaluate.pilot_kwargs`,
    e.g. the recorded pilot's ``sessions``)."""
    cls = _pilot_class(name)
    allowed = set(inspect.signature(cls.__init__).parameters) - {"self", "expert", "eps", "action_low", "action_high"}
    unknown = sorted(set(kwargs) - allowed)
    if unknown:
        raise ValueError(f"pilot {name!r} takes no option(s) {unknown} (pilot_kwargs); its options: {sorted(allowed) or 'none'}")
    return cls(expert, eps, action_low, action_high, **kwargs)


__all__ = ["DEFAULT_ALPHAS", "DEFAULT_EPS", "PAPER_EPS", "PILOT_NAMES", "LaggyPilot", "NoisedPilot", "NoisyPilot", "Pilot", "SlowPilot", "make_pilot"]
