"""Diffusion maths shared by every model: EDM (teacher, student, copilot) and DDPM (baseline).

Import the submodules (`from csa_lightning.diffusion import edm`); `schedule` is torch-free, so this
package imports nothing eagerly (the ONNX runtime uses `schedule` without torch). The old package
level names (`csa_lightning.diffusion.karras_sigmas`, ...) resolve lazily to `edm`'s.
"""

from __future__ import annotations

from typing import Any

_EDM_NAMES = ("SIGMA_DATA", "SIGMA_MAX", "SIGMA_MIN", "RHO", "alpha_to_sigma", "consistency_scalings", "edm_scalings",
              "heun_nfe", "heun_sample", "heun_step", "karras_sigmas", "noise_conditioning")


def __getattr__(name: str) -> Any:
    if name in _EDM_NAMES:
        from csa_lightning.diffusion import edm

        return getattr(edm, name)
    raise AttributeError(f"module {__name__!r} has no attribute {name!r}")


__all__ = list(_EDM_NAMES)
