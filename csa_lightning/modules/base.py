"""What every transition-model LightningModule shares: the normaliser (and its self-fit), the
optimiser, checkpoint I/O, the hyperparameters in TensorBoard, and `renamed_argument` (the one home
of the deprecated-name shims of the 0.1 -> 0.2 renames)."""

from __future__ import annotations

import os
import warnings
from typing import Any, Iterable, Mapping, Sequence, TypeVar

import lightning as L
import torch
from lightning.pytorch.loggers import TensorBoardLogger
from torch import Tensor

from csa_lightning.artefacts import read_checkpoint
from csa_lightning.nets import Normalizer, compute_stats
from csa_lightning.nets.normalizer import check_action_bounds

CHECKPOINT_FORMAT = 1
# the self-fit reads at most this many training batches (64 x 4096 = 262K rows: a full paper-sized
# dataset; enough for means, stds and ranges of any smaller batch size too)
SELF_FIT_BATCHES = 64


def load_checkpoint(path: str | os.PathLike, kind: str | None = None) -> dict[str, Any]:
    """`artefacts.read_checkpoint` (weights_only: nothing in the file runs) with errors that say what to
    do: FileNotFoundError for a missing file, an ArtefactError (a ValueError) naming the file when it is
    empty, damaged, not a torch checkpoint or not a dict, a ValueError when it is not this package's."""
    path = os.fspath(path)
    if not os.path.isfile(path):
        hint = f" Train the {kind} stage first (see conf/lander.yaml)." if kind else ""
        raise FileNotFoundError(f"checkpoint not found: {path!r}.{hint}")
    checkpoint = read_checkpoint(path, f"{kind} checkpoint" if kind else "checkpoint")
    info = checkpoint.get("csa")
    if not isinstance(info, dict):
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


def hparams_table(model: Mapping[str, Any], data: Mapping[str, Any]) -> dict[str, Any]:
    """Flat scalar hyperparameters (model's, then ``data/...``) for TensorBoard; lists become text and
    the normaliser statistics (hundreds of numbers, in hparams.yaml and the checkpoint) are left out."""
    def scalar(value: Any) -> Any:
        return value if isinstance(value, (bool, int, float, str)) else str(value)

    table = {k: scalar(v) for k, v in model.items() if k != "normalizer_stats"}
    table.update({f"data/{k}": scalar(v) for k, v in data.items()})
    return table


def substate(state_dict: Mapping[str, Tensor], prefix: str) -> dict[str, Tensor]:
    return {k[len(prefix):]: v for k, v in state_dict.items() if k.startswith(prefix)}


class TransitionModule(L.LightningModule):
    """Base for the teacher, forward model and student: batches are dicts with
    ``observation`` [B, S], ``action`` [B, A], ``next_observation`` [B, S] (raw units).

    `normalizer_stats` (what the CLI links from the datamodule) makes the model ready to train; without
    them the normaliser fits itself from the training data when fitting starts. The copilot's clipping
    bounds are `action_low` / `action_high` when given (they win over the statistics' bounds), else a
    datamodule attribute ``action_bounds = (low, high)``; never the data's range (nets/normalizer.py).
    """

    checkpoint_kind: str = "transition"
    # what the TensorBoard HPARAMS tab shows next to the hyperparameters (metrics this stage logs)
    hparams_metrics: tuple[str, ...] = ("val/loss",)

    def __init__(
        self,
        state_dim: int,
        action_dim: int,
        normalizer_stats: Mapping[str, Any] | None,
        action_low: Sequence[float] | None = None,
        action_high: Sequence[float] | None = None,
    ) -> None:
        super().__init__()
        if state_dim <= 0 or action_dim <= 0:
            raise ValueError(f"state_dim and action_dim must be positive, got {state_dim}, {action_dim}")
        self.state_dim, self.action_dim = state_dim, action_dim
        self.action_bounds = check_action_bounds(action_low, action_high, action_dim, f"{type(self).__name__}")
        self.normalizer = Normalizer(state_dim, action_dim, normalizer_stats)
        if normalizer_stats is not None and self.action_bounds is not None:
            self.normalizer.set_action_bounds(*self.action_bounds)

    # --- set-up -------------------------------------------------------------------------------
    def on_fit_start(self) -> None:
        """Fit the normaliser from the datamodule's training data if nobody passed statistics
        (plain-Trainer use), and show the hyperparameters in TensorBoard."""
        datamodule = self.trainer.datamodule
        if not bool(self.normalizer.fitted) and datamodule is not None:
            self.fit_normalizer(datamodule.train_dataloader())
        self.publish_hparams()

    def on_train_start(self) -> None:
        """Loaders passed to `trainer.fit(model, loader)` directly are public only from here on
        (`trainer.train_dataloader`); a sanity validation before it saw the unfitted normaliser."""
        if not bool(self.normalizer.fitted):
            self.fit_normalizer(self.trainer.train_dataloader)

    def self_fit_bounds(self) -> tuple[list[float], list[float]] | tuple[None, None]:
        """The env's action bounds for a self-fit: the init args, else the datamodule's `action_bounds`."""
        if self.action_bounds is not None:
            return self.action_bounds
        given = getattr(self.trainer.datamodule, "action_bounds", None)
        if given is None:
            return None, None  # compute_stats warns: no clipping
        return check_action_bounds(*given, self.action_dim, f"{type(self.trainer.datamodule).__name__}.action_bounds")

    def fit_normalizer(self, loader: Iterable[Mapping[str, Tensor]]) -> None:
        """Statistics from the first `SELF_FIT_BATCHES` batches, the same on every rank."""
        batches = [b for _, b in zip(range(SELF_FIT_BATCHES), loader)]
        if not batches:
            raise RuntimeError("cannot fit the normaliser: the training dataloader is empty")
        cat = {k: torch.cat([b[k] for b in batches]).to(self.device) for k in ("observation", "action", "next_observation")}
        self.check_batch(cat)
        low, high = self.self_fit_bounds()
        self.normalizer.load_stats(compute_stats(cat["observation"], cat["action"], cat["next_observation"], low, high))
        for name in self.normalizer.stats():  # every rank must use the same statistics
            buf = getattr(self.normalizer, name)
            buf.copy_(self.trainer.strategy.broadcast(buf, src=0))

    def publish_hparams(self) -> None:
        """The hyperparameters in TensorBoard: the HPARAMS tab (against `hparams_metrics`) and a text table.

        With ``default_hp_metric: false`` (conf/stages/*.yaml: a constant hp_metric curve is noise)
        Lightning writes them to hparams.yaml only. They are written here without any metric value:
        the tab reads the metrics' own curves."""
        logger = self.logger
        if not isinstance(logger, TensorBoardLogger) or self.trainer.global_rank != 0:
            return
        from torch.utils.tensorboard.summary import hparams

        table = hparams_table(self.hparams, getattr(self.trainer.datamodule, "hparams", None) or {})
        writer = logger.experiment._get_file_writer()  # what Lightning's own log_hyperparams writes through
        for summary in hparams(table, dict.fromkeys(self.hparams_metrics, 0.0)):
            writer.add_summary(summary)
        rows = "\n".join(f"| {k} | {v} |" for k, v in table.items())
        logger.experiment.add_text("hparams", f"| hyperparameter | value |\n|---|---|\n{rows}", 0)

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
