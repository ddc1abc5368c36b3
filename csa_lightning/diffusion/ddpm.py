"""DDPM maths of the predecessor baseline ("To the Noise and Back", Yoneda et al., RSS 2023).

Pure functions of (model, x, schedule, ...): the DDPMBaseline module, the DDPMCopilot and the
tests use these, so the index convention lives in one place.

Index convention (levels, not array positions)
----------------------------------------------
* A *level* k runs over 0..K. Level 0 is clean data; level k is the data after k noising steps:
  ``x_k = sqrt(abar_k) x_0 + sqrt(1 - abar_k) eps`` with ``abar_k = prod_{i=1..k} (1 - beta_i)``
  and ``abar_0 = 1``, so ``q_sample(x0, 0, noise) == x0`` exactly.
* ``schedule.betas`` has K entries: ``betas[k - 1]`` is beta_k, the variance added going from level
  k - 1 to level k. ``schedule.alphas_cumprod`` has K + 1 entries indexed by level.
* The epsilon network is called as ``eps_model(x_k, k - 1)`` with a 0-based *step index* in
  0..K-1 (the predecessor's ``t`` and the row of its per-step embedding).
* One reverse step goes from level k to level k - 1 (ancestral sampling, fixed variance beta_k,
  fresh noise at every step including the last, as the predecessor's ``p_sample``).

Partial diffusion with forward ratio r (the predecessor's gamma, ``Args.fwd_diff_ratio``; the copilots'
alpha): ``k = forward_steps(r, K) = int((K - 1) r)``;
noise [s, a_u] to level k, reset the state part, run k reverse steps resetting the state part after
every one; NFE = k. The predecessor noised with its 0-based ``alphas_prod[k]`` (our level k + 1) and
then ran k reverse steps from its step k - 1 (our level k), i.e. its start was one beta further
noised than its first reverse step assumes; here the start level and the first reverse step agree.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field
from typing import Callable

import torch
from torch import Tensor

NUM_STEPS = 50  # predecessor: Args.num_diffusion_steps
BETA_MIN = 1e-4  # predecessor: Args.beta_min
BETA_MAX = 0.26  # predecessor: Args.beta_max (its paper sweeps beta_max in [0.01, 0.25])
BETA_SCHEDULES = ("sigmoid", "linear", "quad")  # predecessor's make_beta_schedule options; default sigmoid

EpsModel = Callable[[Tensor, Tensor], Tensor]  # eps_model(x[B, D], step_index[B] long in 0..K-1) -> eps[B, D]


def make_betas(num_steps: int = NUM_STEPS, beta_min: float = BETA_MIN, beta_max: float = BETA_MAX, schedule: str = "sigmoid") -> Tensor:
    """beta_1..beta_K (float64). sigmoid: ``sigmoid(linspace(-6, 6, K)) * (beta_max - beta_min) + beta_min``."""
    if num_steps < 1:
        raise ValueError(f"num_steps must be >= 1, got {num_steps}")
    if not 0.0 < beta_min <= beta_max < 1.0:
        raise ValueError(f"need 0 < beta_min <= beta_max < 1, got beta_min={beta_min}, beta_max={beta_max}")
    if schedule == "sigmoid":
        return torch.sigmoid(torch.linspace(-6.0, 6.0, num_steps, dtype=torch.float64)) * (beta_max - beta_min) + beta_min
    if schedule == "linear":
        return torch.linspace(beta_min, beta_max, num_steps, dtype=torch.float64)
    if schedule == "quad":
        return torch.linspace(beta_min**0.5, beta_max**0.5, num_steps, dtype=torch.float64) ** 2
    raise ValueError(f"unknown beta schedule {schedule!r}; known: {BETA_SCHEDULES}")


@dataclass(frozen=True)
class DDPMSchedule:
    """betas [K] (``betas[k-1]`` = beta_k) and alphas_cumprod [K+1] (by level, ``[0] = 1``), float64.

    The per-step reverse coefficients are precomputed as Python floats so that a reverse step costs
    no indexing or device transfer (it runs 24 times per copilot call at the paper's setting).
    """

    betas: Tensor
    alphas_cumprod: Tensor
    _coef: tuple[tuple[float, float, float], ...] = field(repr=False, compare=False, default=())

    @property
    def num_steps(self) -> int:
        return int(self.betas.shape[0])

    def beta(self, k: int) -> float:
        """beta_k for level k in 1..K."""
        return float(self.betas[k - 1])

    def reverse_coefficients(self, k: int) -> tuple[float, float, float]:
        """(1 / sqrt(alpha_k), beta_k / sqrt(1 - abar_k), sqrt(beta_k)) for the step from level k to k - 1."""
        return self._coef[k - 1]

    def sigma_max(self) -> float:
        """Noise-to-signal ratio at level K, sqrt(1 - abar_K) / sqrt(abar_K) (the predecessor prints it)."""
        ab = float(self.alphas_cumprod[-1])
        return math.sqrt(1.0 - ab) / math.sqrt(ab)


def make_schedule(num_steps: int = NUM_STEPS, beta_min: float = BETA_MIN, beta_max: float = BETA_MAX, schedule: str = "sigmoid") -> DDPMSchedule:
    betas = make_betas(num_steps, beta_min, beta_max, schedule)
    alphas_cumprod = torch.cat([torch.ones(1, dtype=torch.float64), torch.cumprod(1.0 - betas, 0)])
    coef = tuple(
        (1.0 / math.sqrt(1.0 - float(b)), float(b) / math.sqrt(1.0 - float(ab)), math.sqrt(float(b)))
        for b, ab in zip(betas.tolist(), alphas_cumprod[1:].tolist())
    )
    return DDPMSchedule(betas, alphas_cumprod, coef)


def alphas_cumprod(schedule: DDPMSchedule) -> Tensor:
    """abar_k for levels k = 0..K (abar_0 = 1)."""
    return schedule.alphas_cumprod


def forward_steps(forward_ratio: float, num_steps: int = NUM_STEPS) -> int:
    """Predecessor's forward ratio (its gamma) -> level: ``int((K - 1) * forward_ratio)`` (0.4, K 50 -> 19).

    A 1e-9 guard keeps exact ratios such as 24 / 49 from rounding down to 23.
    """
    if not 0.0 <= forward_ratio <= 1.0:
        raise ValueError(f"forward_ratio must be in [0, 1], got {forward_ratio}")
    return int((num_steps - 1) * forward_ratio + 1e-9)


def q_sample(x0: Tensor, k: int | Tensor, noise: Tensor, schedule: DDPMSchedule) -> Tensor:
    """Closed-form q(x_k | x_0) = N(sqrt(abar_k) x_0, (1 - abar_k) I) at level k (int or [B] long).

    Level 0 returns x0 itself (exactly: sqrt(abar_0) = 1, sqrt(1 - abar_0) = 0).
    """
    if isinstance(k, int):
        if not 0 <= k <= schedule.num_steps:
            raise ValueError(f"level k must be in 0..{schedule.num_steps}, got {k}")
        if k == 0:
            return x0.clone()
        ab = float(schedule.alphas_cumprod[k])
        return math.sqrt(ab) * x0 + math.sqrt(1.0 - ab) * noise
    ab = schedule.alphas_cumprod.to(x0.device)[k.long()].to(x0.dtype).reshape((-1,) + (1,) * (x0.ndim - 1))
    return ab.sqrt() * x0 + (1.0 - ab).sqrt() * noise


def reverse_step(
    eps_model: EpsModel,
    x: Tensor,
    k: int,
    schedule: DDPMSchedule,
    generator: torch.Generator | None = None,
    add_noise: bool = True,
) -> Tensor:
    """One ancestral step from level k to k - 1 (DDPM eq. 11, sigma_k^2 = beta_k), fresh noise from `generator`.

    ``x_{k-1} = (x_k - beta_k / sqrt(1 - abar_k) eps(x_k, k - 1)) / sqrt(alpha_k) + sqrt(beta_k) z``.
    One call of `eps_model`. The predecessor adds noise at every step including the last (add_noise=True).
    """
    if not 1 <= k <= schedule.num_steps:
        raise ValueError(f"a reverse step needs a level in 1..{schedule.num_steps}, got {k}")
    inv_sqrt_alpha, eps_factor, sigma = schedule.reverse_coefficients(k)
    step_index = torch.full((x.shape[0],), k - 1, dtype=torch.long, device=x.device)
    eps = eps_model(x, step_index)
    mean = (x - eps_factor * eps) * inv_sqrt_alpha
    if not add_noise:
        return mean
    z = torch.randn(x.shape, generator=generator, device=x.device, dtype=x.dtype)
    return mean + sigma * z


def _complement(state_slice: slice, dim: int) -> slice | list[int]:
    """Columns outside `state_slice`, as a slice when contiguous (cheap, no index tensor)."""
    inside = set(range(*state_slice.indices(dim)))
    rest = [i for i in range(dim) if i not in inside]
    if not rest:
        raise ValueError(f"state_slice {state_slice} covers all {dim} columns: nothing is left to denoise")
    if rest == list(range(rest[0], rest[-1] + 1)):
        return slice(rest[0], rest[-1] + 1)
    return rest


def partial_diffusion(
    eps_model: EpsModel,
    x0: Tensor,
    state_slice: slice,
    k: int,
    schedule: DDPMSchedule,
    generator: torch.Generator | None = None,
    noise_last_step: bool = True,
) -> Tensor:
    """The predecessor's assistance: noise x0 = [s, a_u] to level k, then k reverse steps.

    The state part ``x[:, state_slice]`` is reset to the true state after the forward noising and
    after every reverse step (conditioning by replacement). Returns the *action part*, i.e. every
    column outside `state_slice`, of the final sample. k = 0 returns that part of x0 unchanged.
    NFE = k calls of `eps_model`.
    """
    if x0.ndim != 2:
        raise ValueError(f"x0 must be [batch, dim], got shape {tuple(x0.shape)}")
    keep = _complement(state_slice, x0.shape[1])
    state = x0[:, state_slice]
    if k == 0:
        return x0[:, keep].clone()
    noise = torch.randn(x0.shape, generator=generator, device=x0.device, dtype=x0.dtype)
    x = q_sample(x0, k, noise, schedule)
    x[:, state_slice] = state
    for level in range(k, 0, -1):
        x = reverse_step(eps_model, x, level, schedule, generator, add_noise=noise_last_step or level > 1)
        x[:, state_slice] = state
    return x[:, keep]


__all__ = [
    "BETA_MAX",
    "BETA_MIN",
    "BETA_SCHEDULES",
    "DDPMSchedule",
    "NUM_STEPS",
    "alphas_cumprod",
    "forward_steps",
    "make_betas",
    "make_schedule",
    "partial_diffusion",
    "q_sample",
    "reverse_step",
]
