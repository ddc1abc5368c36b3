"""LightningCLI for one training stage: the datamodule's dims and statistics are linked into the model."""

from __future__ import annotations

from typing import Sequence

from lightning.pytorch.cli import LightningCLI

from csa_lightning.datamodules import TransitionDataModule


class CSALightningCLI(LightningCLI):
    def __init__(self, **kwargs) -> None:
        kwargs.setdefault("datamodule_class", TransitionDataModule)
        kwargs.setdefault("subclass_mode_model", True)
        kwargs.setdefault("save_config_kwargs", {"overwrite": True})
        super().__init__(**kwargs)

    def add_arguments_to_parser(self, parser) -> None:
        # known only once the dataset is opened: apply_on="instantiate"
        parser.link_arguments("data.state_dim", "model.init_args.state_dim", apply_on="instantiate")
        parser.link_arguments("data.action_dim", "model.init_args.action_dim", apply_on="instantiate")
        parser.link_arguments("data.normalizer_stats", "model.init_args.normalizer_stats", apply_on="instantiate")


def run_lightning_cli(args: Sequence[str]) -> CSALightningCLI:
    """Run LightningCLI in-process; returns the CLI object (its .trainer, .model, .datamodule)."""
    return CSALightningCLI(args=list(args))
