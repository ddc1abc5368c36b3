"""The noise schedule as plain floats (no torch): what torch-free code (the ONNX runtime) shares with
`edm`. Karras et al. 2022 eq. 5 / the paper's eq. A.1, read continuously in alpha = t / T."""

from __future__ import annotations


def alpha_to_sigma(alpha: float, sigma_min: float, sigma_max: float, rho: float) -> float:
    """The Karras level at alpha (0 -> sigma_min, 1 -> sigma_max); alpha is assumed already checked."""
    lo, hi = sigma_min ** (1.0 / rho), sigma_max ** (1.0 / rho)
    # eq. A.1 with i / (T - 1) = 1 - alpha (index 0 is sigma_max)
    return float((hi + (1.0 - alpha) * (lo - hi)) ** rho)
