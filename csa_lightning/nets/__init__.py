"""Plain torch networks and the normaliser; the LightningModules in `modules/` own them."""

from csa_lightning.nets.denoiser import (
    ConditionalDenoiserMLP,
    ForwardDynamicsMLP,
    LossWeightNet,
    Preconditioned,
    SinusoidalEmbedding,
)
from csa_lightning.nets.normalizer import Normalizer, compute_stats

__all__ = [
    "ConditionalDenoiserMLP",
    "ForwardDynamicsMLP",
    "LossWeightNet",
    "Normalizer",
    "Preconditioned",
    "SinusoidalEmbedding",
    "compute_stats",
]
