"""What every transition-model LightningModule shares: the normaliser, the optimiser, checkpoint I/O,
and `renamed_argument` (the one home of the deprecated-name shims of the 0.1 -> 0.2 renames)."""

from __future__ import annotations

import os
import warnings
from typing import Any, Mapping, TypeVar

import lightning as L
import torch
from torch import Tensor

from csa_lightning.nets import Normalizer, compute_stats

CHECKPOINT_FORMAT = 1


def load_checkpoint(path: str | os.PathLike, kind: str | None = None) -> dict[str, Any]:
    """torch.load(weights_only=True) with errors that say what to do."""
    path = os.fspath(path)
    if not os.path.isfile(path):
        hint = f" Train the {kind} stage first (see conf/lander.yaml)." if kind else ""
        raise FileNotFoundError(f"checkpoint not found: {path!r}.{hint}")
    checkpoint = torch.load(path, map_location="cpu", weights_only=True)
    info = checkpoint.get("csa")
    if info is None:
        raise ValueError(f"{path!r} is not a csa_lightning checkpoint (no 'csa' entry)")
    if kind is not None and info.get("kind") != kind:
        raise ValueError(f"{path!r} holds a {info.get('kind')!r} model, expected a {kind!r} checkpoint")
    return checkpoint


T = TypeVar("T")


def renamed_argument(value: T, legacy_value: T | None, legacy: str, name: str) -> T:
    """`legacy=` is the 0.1 name of `name=`: still accepted (configs, saved hyperparameters, callers)
    for one release, with a DeprecationWarning; it wins over `name=` when given."""
    if legacy_value is None:
        return value
    warnings.warn(f"{legacy}= is deprecated and will be removed in the next release: use {name}=", DeprecationWarning, stacklevel=3)
    return legacy_value


def substate(state_dict: Mapping[str, Tensor], prefix: str) -> dict[str, Tensor]:
    return {k[len(prefix):]: v for k, v in state_dict.items() if k.startswith(prefix)}


class TransitionModule(L.LightningModule):
    """Base for the teacher, forward model and student: batches are dicts with
    ``observation`` [B, S], ``action`` [B, A], ``next_observation`` [B, S] (raw units)."""

    checkpoint_kind: str = "transition"

    def __init__(self, state_dim: int, action_dim: int, normalizer_stats: Mapping[str, Any] | None) -> None:
        super().__init__()
        if state_dim <= 0 or action_dim <= 0:
            raise ValueError(f"state_dim and action_dim must be positive, got {state_dim}, {action_dim}")
        self.state_dim, self.action_dim = state_dim, action_dim
        self.normalizer = Normalizer(state_dim, action_dim, normalizer_stats)

    # --- set-up -------------------------------------------------------------------------------
    def on_fit_start(self) -> None:
        """Fit the normaliser from the training data if nobody passed statistics (plain-Trainer use)."""
        if bool(self.normalizer.fitted):
            return
        loader = self.trainer.fit_loop._data_source.dataloader()
        batches = [b for _, b in zip(range(64), loader)]
        if not batches:
            raise RuntimeError("cannot fit the normaliser: the training dataloader is empty")
        cat = {k: torch.cat([b[k] for b in batches]).to(self.device) for k in ("observation", "action", "next_observation")}
        self.check_batch(cat)
        self.normalizer.load_stats(compute_stats(cat["observation"], cat["action"], cat["next_observation"]))
        # every rank must use the same statistics
        for name in self.normalizer.stats():
            buf = getattr(self.normalizer, name)
            buf.copy_(self.trainer.strategy.broadcast(buf, src=0))

    def check_batch(self, batch: Mapping[str, Tensor]) -> None:
        for key, dim in (("observation", self.state_dim), ("action", self.action_dim), ("next_observation", self.state_dim)):
            if key not in batch:
                raise KeyError(f"batch is missing {key!r}; expected keys observation, action, next_observation")
            if batch[key].shape[-1] != dim:
                raise ValueError(
                    f"batch[{key!r}] has last dimension {batch[key].shape[-1]} but the model was built for {dim}: "
                    "the dataset does not match the model's state_dim / action_dim"
                )

    # --- optimisation -------------------------------------------------------------------------
    def configure_optimizers(self) -> Any:
        params = [p for p in self.parameters() if p.requires_grad]
        optimizer = torch.optim.RAdam(params, lr=self.hparams.lr, weight_decay=self.hparams.weight_decay)
        total = self.trainer.estimated_stepping_batches
        if not self.hparams.cosine_schedule or total is None or total == float("inf"):
            return optimizer
        scheduler = torch.optim.lr_scheduler.CosineAnnealingLR(optimizer, T_max=max(1, int(total)), eta_min=self.hparams.lr * 0.05)
        return {"optimizer": optimizer, "lr_scheduler": {"scheduler": scheduler, "interval": "step"}}

    # --- checkpoints --------------------------------------------------------------------------
    def csa_metadata(self) -> dict[str, Any]:
        """Primitives describing how to rebuild this model without its training config."""
        return {"format": CHECKPOINT_FORMAT, "kind": self.checkpoint_kind, "state_dim": self.state_dim, "action_dim": self.action_dim}

    def on_save_checkpoint(self, checkpoint: dict[str, Any]) -> None:
        checkpoint["csa"] = self.csa_metadata()
