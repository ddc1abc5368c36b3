"""Rollouts and the paper's evaluation protocol."""

from csa_lightning.evaluation.calibrate import calibrate
from csa_lightning.evaluation.plan import EvaluationPlan
from csa_lightning.evaluation.protocol import evaluate
from csa_lightning.evaluation.rollout import RolloutResult, rollout

__all__ = ["EvaluationPlan", "RolloutResult", "calibrate", "evaluate", "rollout"]
