"""The DDPM baseline of the paper's Table 1: the predecessor's partial-diffusion copilot.

"To the Noise and Back" (Yoneda et al., RSS 2023; public code ``diffusha``) diffuses
x = [copilot state, action] jointly with an epsilon-prediction MLP whose every hidden layer is
scaled by a learned per-step embedding, and conditions on the state by replacement. Here x is
built from the *normalised* state and action (the module's Normalizer, like every other model in
this package); the maths lives in `csa_lightning.diffusion.ddpm`.
"""

from __future__ import annotations

from typing import Any, Mapping, Sequence

import torch
import torch.nn.functional as F
from torch import Tensor, nn

from csa_lightning.diffusion import ddpm
from csa_lightning.modules.base import TransitionModule, load_checkpoint, renamed_argument, substate
from csa_lightning.nets import Normalizer


class StepConditionalLinear(nn.Module):
    """Linear layer whose output is scaled elementwise by a learned embedding of the step index
    (predecessor's ``ConditionalLinear``; embedding initialised U(0, 1))."""

    def __init__(self, num_in: int, num_out: int, num_steps: int) -> None:
        super().__init__()
        self.lin = nn.Linear(num_in, num_out)
        self.embed = nn.Embedding(num_steps, num_out)
        nn.init.uniform_(self.embed.weight, 0.0, 1.0)

    def forward(self, x: Tensor, step: Tensor) -> Tensor:
        return self.embed(step) * self.lin(x)


class EpsilonMLP(nn.Module):
    """eps(x_k, k - 1): `num_layers` StepConditionalLinear + softplus, then a plain Linear back to x's size
    (predecessor's ``ConditionalModel``: 3 hidden layers of 128)."""

    def __init__(self, input_dim: int, num_steps: int, hidden_dim: int = 128, num_layers: int = 3) -> None:
        super().__init__()
        self.input_dim, self.num_steps = input_dim, num_steps
        widths = [input_dim] + [hidden_dim] * num_layers
        self.layers = nn.ModuleList(StepConditionalLinear(i, o, num_steps) for i, o in zip(widths[:-1], widths[1:]))
        self.out = nn.Linear(hidden_dim, input_dim)

    def forward(self, x: Tensor, step: Tensor) -> Tensor:
        for layer in self.layers:
            x = F.softplus(layer(x, step))
        return self.out(x)


class DDPMBaseline(TransitionModule):
    """Trains the predecessor's epsilon model on expert transitions (batches of raw observation / action)."""

    checkpoint_kind = "ddpm_baseline"

    def __init__(
        self,
        state_dim: int,
        action_dim: int,
        normalizer_stats: Mapping[str, Any] | None = None,
        num_steps: int = ddpm.NUM_STEPS,  # predecessor Args.num_diffusion_steps = 50
        beta_schedule: str = "sigmoid",  # predecessor Args.beta_schedule
        beta_min: float = ddpm.BETA_MIN,  # predecessor Args.beta_min = 1e-4
        beta_max: float = ddpm.BETA_MAX,  # predecessor Args.beta_max = 0.26
        hidden_dim: int = 128,  # predecessor ConditionalModel: 3 hidden layers of 128
        num_layers: int = 3,
        clean_state: bool = True,  # predecessor: DiffusionModel(cond_dim=obs size) leaves the state part of x_k un-noised in training
        state_loss: bool = True,  # predecessor: the mse is over the full epsilon, state columns included (its code flags this)
        symmetric_steps: bool = True,  # predecessor: antithetic step sampling, t and K - 1 - t in each batch
        lr: float = 1e-3,  # predecessor: Adam 1e-3 (batch 4096, 30k steps and grad clip 1.0 belong in the trainer config)
        weight_decay: float = 0.0,  # predecessor: plain Adam
        cosine_schedule: bool = False,  # predecessor: constant learning rate
        val_forward_ratio: float = 0.4,  # predecessor Args.fwd_diff_ratio (its gamma): partial-diffusion check in validation
        action_low: Sequence[float] | None = None,  # the env's action bounds, which the copilot clips to; default: those in
        action_high: Sequence[float] | None = None,  # normalizer_stats (the CLI links the dataset's), else datamodule.action_bounds
        val_gamma: float | None = None,  # deprecated 0.1 name of val_forward_ratio (old configs / checkpoints)
    ) -> None:
        super().__init__(state_dim, action_dim, normalizer_stats, action_low, action_high)
        val_forward_ratio = renamed_argument(val_forward_ratio, val_gamma, "val_gamma", "val_forward_ratio")
        if beta_schedule not in ddpm.BETA_SCHEDULES:
            raise ValueError(f"beta_schedule must be one of {ddpm.BETA_SCHEDULES}, got {beta_schedule!r}")
        if num_steps < 1:
            raise ValueError(f"num_steps must be >= 1, got {num_steps}")
        self.save_hyperparameters(ignore=["val_gamma"])
        self.net = EpsilonMLP(state_dim + action_dim, num_steps, hidden_dim, num_layers)
        self.schedule = ddpm.make_schedule(num_steps, beta_min, beta_max, beta_schedule)

    # --- the model ----------------------------------------------------------------------------
    def state_action(self, batch: Mapping[str, Tensor]) -> Tensor:
        """x0 = [normalised state, normalised action] from a raw batch: the vector DDPM diffuses."""
        self.check_batch(batch)
        n = self.normalizer
        return torch.cat([n.normalize_state(batch["observation"]), n.normalize_action(batch["action"])], dim=-1)

    def sample_steps(self, n: int, generator: torch.Generator | None = None) -> Tensor:
        """0-based step indices t (level t + 1), uniform over 0..K-1."""
        K = self.hparams.num_steps
        if not self.hparams.symmetric_steps:
            return torch.randint(0, K, (n,), device=self.device, generator=generator)
        t = torch.randint(0, K, (n // 2 + 1,), device=self.device, generator=generator)
        return torch.cat([t, K - 1 - t])[:n]

    def noise_loss(self, x0: Tensor, step: Tensor, noise: Tensor) -> Tensor:
        x_k = ddpm.q_sample(x0, step + 1, noise, self.schedule)
        S = self.state_dim
        if self.hparams.clean_state:
            x_k = torch.cat([x0[:, :S], x_k[:, S:]], dim=-1)
        err = (self.net(x_k, step) - noise).pow(2)
        return err.mean() if self.hparams.state_loss else err[:, S:].mean()

    def training_step(self, batch: Mapping[str, Tensor], batch_idx: int) -> Tensor:
        x0 = self.state_action(batch)
        loss = self.noise_loss(x0, self.sample_steps(x0.shape[0]), torch.randn_like(x0))
        bs = x0.shape[0]
        self.log("losses/ddpm", loss, batch_size=bs)
        self.log("loss", loss, prog_bar=True, logger=False, batch_size=bs)
        return loss

    def validation_step(self, batch: Mapping[str, Tensor], batch_idx: int) -> None:
        x0 = self.state_action(batch)
        bs = x0.shape[0]
        generator = torch.Generator(device=self.device).manual_seed(batch_idx)
        noise = torch.randn(x0.shape, generator=generator, device=self.device)
        loss = self.noise_loss(x0, self.sample_steps(bs, generator), noise)
        self.log("val/loss", loss, prog_bar=True, batch_size=bs, sync_dist=True)
        if batch_idx == 0:  # does partial diffusion leave expert actions (roughly) where they are?
            ratio = self.hparams.val_forward_ratio
            k = ddpm.forward_steps(ratio, self.hparams.num_steps)
            out = ddpm.partial_diffusion(self.net, x0, slice(0, self.state_dim), k, self.schedule, generator)
            self.log(f"val/partial_diffusion_mse_forward_ratio_{ratio:g}", (out - x0[:, self.state_dim:]).pow(2).mean(), batch_size=bs, sync_dist=True)

    # --- optimisation -------------------------------------------------------------------------
    def configure_optimizers(self) -> Any:
        hp = self.hparams
        optimizer = torch.optim.Adam(self.net.parameters(), lr=hp.lr, weight_decay=hp.weight_decay)
        total = self.trainer.estimated_stepping_batches
        if not hp.cosine_schedule or total is None or total == float("inf"):
            return optimizer
        scheduler = torch.optim.lr_scheduler.CosineAnnealingLR(optimizer, T_max=max(1, int(total)), eta_min=hp.lr * 0.05)
        return {"optimizer": optimizer, "lr_scheduler": {"scheduler": scheduler, "interval": "step"}}

    # --- checkpoints --------------------------------------------------------------------------
    def csa_metadata(self) -> dict[str, Any]:
        meta = super().csa_metadata()
        meta["ddpm"] = ddpm_config(self.hparams)
        return meta

    @classmethod
    def eps_model_from_checkpoint(cls, path: str) -> tuple[EpsilonMLP, Normalizer, dict[str, Any]]:
        """The epsilon network, its normaliser and its config, rebuilt from a checkpoint alone (weights_only)."""
        checkpoint = load_checkpoint(path, cls.checkpoint_kind)
        config = checkpoint["csa"]["ddpm"]
        net = build_eps_net(config)
        net.load_state_dict(substate(checkpoint["state_dict"], "net."))
        normalizer = Normalizer(config["state_dim"], config["action_dim"])
        normalizer.load_state_dict(substate(checkpoint["state_dict"], "normalizer."))
        return net, normalizer, config


def ddpm_config(hp: Mapping[str, Any]) -> dict[str, Any]:
    keys = ("state_dim", "action_dim", "num_steps", "beta_schedule", "beta_min", "beta_max", "hidden_dim", "num_layers")
    return {k: hp[k] for k in keys}


def build_eps_net(config: Mapping[str, Any]) -> EpsilonMLP:
    return EpsilonMLP(config["state_dim"] + config["action_dim"], config["num_steps"], config["hidden_dim"], config["num_layers"])


def schedule_from_config(config: Mapping[str, Any]) -> ddpm.DDPMSchedule:
    return ddpm.make_schedule(config["num_steps"], config["beta_min"], config["beta_max"], config["beta_schedule"])


__all__ = ["DDPMBaseline", "EpsilonMLP", "StepConditionalLinear", "build_eps_net", "ddpm_config", "schedule_from_config"]
