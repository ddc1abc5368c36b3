"""Forward model s_n = Phi(s, a): gives CSA-dagger its intent condition at inference.

At deployment the next state is unknown, so the intent d = direction(s, Phi(s, a_user)) (paper sec. 3.2).
What matters is therefore the direction of the predicted change, reported as a cosine.
"""

from __future__ import annotations

from typing import Any, Mapping, Sequence

from torch import Tensor, nn

from csa_lightning.modules.base import TransitionModule, load_checkpoint
from csa_lightning.nets import ForwardDynamicsMLP, Normalizer


class ForwardPredictor(nn.Module):
    """Phi in raw units, with its normaliser: the deployable part of the ForwardModel module."""

    def __init__(self, net: ForwardDynamicsMLP, normalizer: Normalizer) -> None:
        super().__init__()
        self.net, self.normalizer = net, normalizer

    def forward(self, state: Tensor, action: Tensor) -> Tensor:
        n = self.normalizer
        delta = n.unnormalize_delta(self.net(n.normalize_state(state), n.normalize_action(action)))
        return state + delta


class ForwardModel(TransitionModule):
    checkpoint_kind = "forward_model"
    hparams_metrics = ("val/loss", "val/direction_cosine")

    def __init__(
        self,
        state_dim: int,
        action_dim: int,
        normalizer_stats: Mapping[str, Any] | None = None,
        hidden_dim: int = 256,  # same width as the denoiser (public CSA code)
        num_layers: int = 3,
        lr: float = 1e-3,
        weight_decay: float = 0.0,
        cosine_schedule: bool = True,
        action_low: Sequence[float] | None = None,  # the env's action bounds, which the copilot clips to; default: those in
        action_high: Sequence[float] | None = None,  # normalizer_stats (the CLI links the dataset's), else datamodule.action_bounds
    ) -> None:
        super().__init__(state_dim, action_dim, normalizer_stats, action_low, action_high)
        self.save_hyperparameters()
        self.net = ForwardDynamicsMLP(state_dim, action_dim, hidden_dim, num_layers)

    def predictor(self) -> ForwardPredictor:
        return ForwardPredictor(self.net, self.normalizer)

    def step_metrics(self, batch: Mapping[str, Tensor]) -> dict[str, Tensor]:
        self.check_batch(batch)
        n = self.normalizer
        s, a, s_next = batch["observation"], batch["action"], batch["next_observation"]
        pred_delta = self.net(n.normalize_state(s), n.normalize_action(a))
        loss = (pred_delta - n.normalize_delta(s_next - s)).pow(2).mean()
        predicted = s + n.unnormalize_delta(pred_delta)
        cosine = (n.direction(s, predicted) * n.direction(s, s_next)).sum(-1)
        return {"loss": loss, "state_mse": (predicted - s_next).pow(2).mean(), "direction_cosine": cosine.mean()}

    def training_step(self, batch: Mapping[str, Tensor], batch_idx: int) -> Tensor:
        m = self.step_metrics(batch)
        bs = batch["action"].shape[0]
        self.log_dict({"losses/forward": m["loss"], "charts/forward_direction_cosine": m["direction_cosine"]}, batch_size=bs)
        self.log("loss", m["loss"], prog_bar=True, logger=False, batch_size=bs)
        return m["loss"]

    def validation_step(self, batch: Mapping[str, Tensor], batch_idx: int) -> None:
        m = self.step_metrics(batch)
        bs = batch["action"].shape[0]
        self.log("val/loss", m["loss"], prog_bar=True, batch_size=bs, sync_dist=True)
        self.log("val/state_mse", m["state_mse"], batch_size=bs, sync_dist=True)
        self.log("val/direction_cosine", m["direction_cosine"], prog_bar=True, batch_size=bs, sync_dist=True)

    def csa_metadata(self) -> dict[str, Any]:
        meta = super().csa_metadata()
        meta["forward"] = forward_config(self.hparams)
        return meta

    @classmethod
    def predictor_from_checkpoint(cls, path: str) -> tuple[ForwardPredictor, dict[str, Any]]:
        """Phi and its architecture config, rebuilt from a checkpoint alone."""
        checkpoint = load_checkpoint(path, cls.checkpoint_kind)
        config = checkpoint["csa"]["forward"]
        return build_forward_predictor(config, checkpoint["state_dict"]), config


def forward_config(hp: Mapping[str, Any]) -> dict[str, Any]:
    return {k: hp[k] for k in ("state_dim", "action_dim", "hidden_dim", "num_layers")}


def build_forward_predictor(config: Mapping[str, Any], state_dict: Mapping[str, Tensor] | None = None) -> ForwardPredictor:
    """Rebuild Phi from its config; `state_dict` holds keys ``net.*`` and ``normalizer.*``."""
    predictor = ForwardPredictor(
        ForwardDynamicsMLP(config["state_dim"], config["action_dim"], config["hidden_dim"], config["num_layers"]),
        Normalizer(config["state_dim"], config["action_dim"]),
    )
    if state_dict is not None:
        predictor.load_state_dict({k: v for k, v in state_dict.items() if k.startswith(("net.", "normalizer."))})
    return predictor
