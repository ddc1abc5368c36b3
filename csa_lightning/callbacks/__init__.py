"""Training callbacks: surrogate-pilot rollouts with an alpha sweep."""

from csa_lightning.callbacks.rollout import SCORE, RolloutCallback

__all__ = ["SCORE", "RolloutCallback"]
