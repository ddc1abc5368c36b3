"""Diffusion maths shared by every model: EDM (teacher, student, copilot) and DDPM (baseline)."""

from csa_lightning.diffusion.edm import (
    SIGMA_DATA,
    SIGMA_MAX,
    SIGMA_MIN,
    RHO,
    alpha_to_sigma,
    consistency_scalings,
    edm_scalings,
    heun_nfe,
    heun_sample,
    heun_step,
    karras_sigmas,
    noise_conditioning,
)

__all__ = [
    "SIGMA_DATA",
    "SIGMA_MAX",
    "SIGMA_MIN",
    "RHO",
    "alpha_to_sigma",
    "consistency_scalings",
    "edm_scalings",
    "heun_nfe",
    "heun_sample",
    "heun_step",
    "karras_sigmas",
    "noise_conditioning",
]
