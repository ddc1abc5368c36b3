"""LightningModules, one per training stage; each is usable with a plain `lightning.Trainer`."""

from csa_lightning.modules.ddpm import DDPMBaseline
from csa_lightning.modules.forward_model import ForwardModel, ForwardPredictor
from csa_lightning.modules.student import ConsistencyStudent
from csa_lightning.modules.teacher import EDMTeacher

__all__ = ["ConsistencyStudent", "DDPMBaseline", "EDMTeacher", "ForwardModel", "ForwardPredictor"]
