"""Copilots behind one interface: `act(state, user_action, alpha)`."""

from csa_lightning.copilots.base import Copilot, NoCopilot
from csa_lightning.copilots.csa import CSACopilot
from csa_lightning.copilots.ddpm import DDPMCopilot
from csa_lightning.copilots.teacher import TeacherCopilot

__all__ = ["CSACopilot", "Copilot", "DDPMCopilot", "NoCopilot", "TeacherCopilot"]
