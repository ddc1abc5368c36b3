"""EDM / consistency-model maths, in one place (Karras et al. 2022; Song et al. 2023).

Pure functions of tensors: the teacher, the student, the copilot and the tests all use these,
so a change of schedule or scaling happens here once. Defaults are the paper's (appendix
"EDM Details": sigma_min 0.002, sigma_max 80, sigma_data 0.5, rho 7).
"""

from __future__ import annotations

from typing import Callable

import torch
from torch import Tensor

from csa_lightning.diffusion import schedule

SIGMA_MIN = 0.002
SIGMA_MAX = 80.0
SIGMA_DATA = 0.5
RHO = 7.0

Denoiser = Callable[[Tensor, Tensor], Tensor]  # D(x, sigma[B]) -> x0 estimate


def karras_sigmas(
    num_levels: int,
    sigma_min: float = SIGMA_MIN,
    sigma_max: float = SIGMA_MAX,
    rho: float = RHO,
    dtype: torch.dtype = torch.float64,
) -> Tensor:
    """Paper eq. A.1: sigma_i for i = 0..T-1, decreasing; i = 0 is sigma_max, i = T-1 is sigma_min."""
    if num_levels < 2:
        raise ValueError(f"a Karras grid needs at least 2 levels, got num_levels={num_levels}")
    i = torch.arange(num_levels, dtype=torch.float64)
    lo, hi = sigma_min ** (1.0 / rho), sigma_max ** (1.0 / rho)
    return ((hi + i / (num_levels - 1) * (lo - hi)) ** rho).to(dtype)


def edm_scalings(sigma: Tensor, sigma_data: float = SIGMA_DATA) -> tuple[Tensor, Tensor, Tensor]:
    """Paper eq. A.2: (c_skip, c_out, c_in) of the EDM preconditioning."""
    var = sigma**2 + sigma_data**2
    return sigma_data**2 / var, sigma * sigma_data / var.sqrt(), 1.0 / var.sqrt()


def consistency_scalings(
    sigma: Tensor, sigma_min: float = SIGMA_MIN, sigma_data: float = SIGMA_DATA
) -> tuple[Tensor, Tensor, Tensor]:
    """Boundary-condition scalings (Song et al. 2023, app. C): c_skip(sigma_min) = 1, c_out(sigma_min) = 0,
    so the student satisfies f(x, sigma_min) = x exactly. c_in is EDM's."""
    shifted = sigma - sigma_min
    c_skip = sigma_data**2 / (shifted**2 + sigma_data**2)
    c_out = shifted * sigma_data / (sigma**2 + sigma_data**2).sqrt()
    c_in = 1.0 / (sigma**2 + sigma_data**2).sqrt()
    return c_skip, c_out, c_in


def noise_conditioning(sigma: Tensor) -> Tensor:
    """EDM's c_noise = log(sigma) / 4: the scalar the network sees in place of sigma."""
    return sigma.log() / 4.0


def append_dims(x: Tensor, target_ndim: int) -> Tensor:
    return x.reshape(x.shape + (1,) * (target_ndim - x.ndim))


def heun_step(denoiser: Denoiser, x: Tensor, sigma: Tensor, sigma_next: Tensor) -> Tensor:
    """One step of EDM's 2nd-order Heun solver for the PF ODE dx/dsigma = (x - D(x, sigma)) / sigma.

    `sigma` and `sigma_next` are per-sample [B] tensors. When sigma_next == 0 it is a single Euler
    step (EDM Algorithm 1), which lands exactly on D(x, sigma).
    """
    s, s_next = append_dims(sigma, x.ndim), append_dims(sigma_next, x.ndim)
    d = (x - denoiser(x, sigma)) / s
    x_euler = x + (s_next - s) * d
    if bool((sigma_next == 0).all()):
        return x_euler
    d_next = (x_euler - denoiser(x_euler, sigma_next)) / s_next.clamp_min(1e-12)
    x_heun = x + (s_next - s) * 0.5 * (d + d_next)
    return torch.where(s_next > 0, x_heun, x_euler)


def heun_sample(denoiser: Denoiser, x: Tensor, sigmas: Tensor) -> Tensor:
    """Integrate the PF ODE from sigmas[0] down through sigmas[-1] (append 0 to end on the data).

    Starting at an intermediate sigma (partial ODE, as the teacher copilot does) is just a shorter
    `sigmas`. NFE = 2 * (len(sigmas) - 1) - 1 when the last level is 0.
    """
    for sigma, sigma_next in zip(sigmas[:-1], sigmas[1:]):
        batch = x.new_full((x.shape[0],), float(sigma))
        batch_next = x.new_full((x.shape[0],), float(sigma_next))
        x = heun_step(denoiser, x, batch, batch_next)
    return x


def heun_nfe(num_sigmas: int, ends_at_zero: bool = True) -> int:
    """Denoiser calls of `heun_sample` over a grid of num_sigmas values."""
    steps = num_sigmas - 1
    return 2 * steps - 1 if ends_at_zero and steps > 0 else 2 * steps


def alpha_to_sigma(
    alpha: float,
    sigma_min: float = SIGMA_MIN,
    sigma_max: float = SIGMA_MAX,
    rho: float = RHO,
) -> float:
    """Assistance strength -> noise level at which the user action is taken to lie.

    The paper defines alpha = t / T on a T-level Karras grid indexed from the clean end, so the
    user action is a sample at sigma^t with t = alpha (T - 1) levels above sigma_min: alpha = 0 is
    sigma_min (f(x, sigma_min) = x, no assistance) and alpha = 1 is sigma_max (the action is pure
    noise and the copilot samples the expert's distribution). Between grid points the same Karras
    formula is used continuously, so any alpha in [0, 1] is valid. The public CSA code's setting
    (level 9 of a 30-level grid counted from sigma_max, sigma ~ 11.5) is alpha = 20/29 ~ 0.69.
    """
    if not 0.0 <= alpha <= 1.0:
        raise ValueError(f"alpha must be in [0, 1], got {alpha}")
    return schedule.alpha_to_sigma(alpha, sigma_min, sigma_max, rho)
