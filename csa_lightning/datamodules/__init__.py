"""Data: expert collection (TorchRL) and the TransitionDataModule that streams it."""

from csa_lightning.datamodules.collection import collect, read_metadata
from csa_lightning.datamodules.transitions import TransitionDataModule, TransitionDataset

__all__ = ["TransitionDataModule", "TransitionDataset", "collect", "read_metadata"]
