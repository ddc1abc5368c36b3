"""The EDM teacher: a conditional denoiser of expert actions given the state (and intent).

D(a^t; sigma, s, d) with the intent d = (s_n - s)/||s_n - s|| optional (paper sec. 3.1: cond1 = s,
cond2 = d). Trained on the mixture L = (1 - gamma) L_joint + gamma L_cond of paper eq. 3, where
L_joint sees the state and the intent and L_cond the state alone; gamma is `state_only_weight`
(public code: a deterministic mixture, gamma 0.5), with the learned uncertainty weighting
exp(-u(sigma)) * mse + u(sigma).
"""

from __future__ import annotations

from typing import Any, Mapping, Sequence

import torch
from torch import Tensor
from torch.optim.swa_utils import AveragedModel, get_ema_multi_avg_fn

from csa_lightning.diffusion import edm
from csa_lightning.modules.base import TransitionModule, load_checkpoint, renamed_argument, substate
from csa_lightning.nets import ConditionalDenoiserMLP, LossWeightNet, Normalizer, Preconditioned

# noise-level buckets for the per-bucket teacher loss (log-spaced over the EDM range)
SIGMA_BUCKETS = (0.01, 0.1, 1.0, 10.0)


def bucket_names() -> list[str]:
    edges = (edm.SIGMA_MIN,) + SIGMA_BUCKETS + (edm.SIGMA_MAX,)
    return [f"{lo:g}-{hi:g}" for lo, hi in zip(edges[:-1], edges[1:])]


class EDMTeacher(TransitionModule):
    checkpoint_kind = "edm_teacher"

    def __init__(
        self,
        state_dim: int,
        action_dim: int,
        normalizer_stats: Mapping[str, Any] | None = None,
        hidden_dim: int = 256,  # public CSA code
        num_layers: int = 3,  # paper: three-layer MLP with residual conditioning
        sigma_min: float = edm.SIGMA_MIN,  # paper app. "EDM Details" (EDM defaults)
        sigma_max: float = edm.SIGMA_MAX,
        sigma_data: float = edm.SIGMA_DATA,
        rho: float = edm.RHO,
        sigma_sampling: str = "lognormal",  # public code; the paper's text says "grid" (uniform index)
        p_mean: float = -1.2,  # public code / EDM
        p_std: float = 1.6,
        num_levels: int = 80,  # grid size when sigma_sampling == "grid" (public code N = 80)
        state_only_weight: float = 0.5,  # paper eq. 3's gamma: weight of the state-only loss; public code 0.5
        ema_decay: float = 0.0,  # 0: the denoiser as trained; > 0: an EMA of its weights is the teacher (public code, EDM: 0.999)
        lr: float = 3e-4,  # public code: RAdam 3e-4
        weight_decay: float = 0.0,
        cosine_schedule: bool = True,
        val_sigmas: Sequence[float] = (0.01, 0.1, 0.5, 2.0, 10.0),
        val_sample_steps: int = 18,  # EDM's default Heun grid for sample-quality checks
        action_low: Sequence[float] | None = None,  # the env's action bounds, which the copilot clips to; default: those in
        action_high: Sequence[float] | None = None,  # normalizer_stats (the CLI links the dataset's), else datamodule.action_bounds
        cond_mixture_gamma: float | None = None,  # deprecated 0.1 name of state_only_weight (old configs / checkpoints)
    ) -> None:
        super().__init__(state_dim, action_dim, normalizer_stats, action_low, action_high)
        if sigma_sampling not in ("lognormal", "grid"):
            raise ValueError(f"sigma_sampling must be 'lognormal' or 'grid', got {sigma_sampling!r}")
        state_only_weight = renamed_argument(state_only_weight, cond_mixture_gamma, "cond_mixture_gamma", "state_only_weight")
        check_state_only_weight(state_only_weight)
        if not 0.0 <= ema_decay < 1.0:
            raise ValueError(f"ema_decay must be in [0, 1) (0: no EMA; public code 0.999), got {ema_decay}")
        self.save_hyperparameters(ignore=["cond_mixture_gamma"])
        self.denoiser = Preconditioned(
            ConditionalDenoiserMLP(action_dim, state_dim, hidden_dim, num_layers), False, sigma_min, sigma_data
        )
        self.loss_weight = LossWeightNet()
        self.denoiser_ema: AveragedModel | None = None
        if ema_decay > 0:
            self.denoiser_ema = AveragedModel(self.denoiser, multi_avg_fn=get_ema_multi_avg_fn(ema_decay), use_buffers=True)
            self.denoiser_ema.requires_grad_(False)

    def deployed(self) -> Preconditioned:
        """The weights the student distils and the teacher copilot runs: the EMA when there is one."""
        return self.denoiser if self.denoiser_ema is None else self.denoiser_ema.module

    def on_train_batch_end(self, outputs: Any, batch: Any, batch_idx: int) -> None:
        if self.denoiser_ema is not None:  # after the optimiser step, as the student's target network
            self.denoiser_ema.update_parameters(self.denoiser)

    # --- the model ----------------------------------------------------------------------------
    def conditions(self, batch: Mapping[str, Tensor]) -> tuple[Tensor, Tensor, Tensor]:
        """(normalised action, normalised state, intent) from a raw batch."""
        self.check_batch(batch)
        return denoiser_inputs(self.normalizer, batch)

    def sample_sigma(self, n: int) -> Tensor:
        hp = self.hparams
        if hp.sigma_sampling == "lognormal":
            return (torch.randn(n, device=self.device) * hp.p_std + hp.p_mean).exp().clamp(hp.sigma_min, hp.sigma_max)
        grid = edm.karras_sigmas(hp.num_levels, hp.sigma_min, hp.sigma_max, hp.rho, dtype=torch.float32).to(self.device)
        return grid[torch.randint(0, hp.num_levels, (n,), device=self.device)]

    def intent_mask(self, n: int) -> Tensor:
        return intent_mask(n, self.hparams.state_only_weight, self.device)

    def weighted_loss(
        self, action: Tensor, state: Tensor, intent: Tensor | None, sigma: Tensor, noise: Tensor, mask: Tensor | None,
        denoiser: torch.nn.Module | None = None,
    ) -> tuple[Tensor, Tensor]:
        """Per-sample (uncertainty-weighted loss, plain mse) of `denoiser` (default: the one being trained)."""
        denoised = (self.denoiser if denoiser is None else denoiser)(action + edm.append_dims(sigma, action.ndim) * noise, sigma, state, intent, mask)
        mse = (denoised - action).pow(2).mean(-1)
        u = self.loss_weight(sigma)
        return torch.exp(-u) * mse + u, mse

    def training_step(self, batch: Mapping[str, Tensor], batch_idx: int) -> Tensor:
        action, state, intent = self.conditions(batch)
        bs = action.shape[0]
        sigma = self.sample_sigma(bs)
        mask = self.intent_mask(bs)
        per_sample, mse = self.weighted_loss(action, state, intent, sigma, torch.randn_like(action), mask)
        loss = per_sample.mean()
        logs = {"losses/teacher": loss}  # _joint: rows with the intent (L_joint), _cond: state only (L_cond)
        if mask.any():
            logs["losses/teacher_joint"] = per_sample[mask].mean()
        if (~mask).any():
            logs["losses/teacher_cond"] = per_sample[~mask].mean()
        self.log_dict(logs, batch_size=bs)
        self.log("loss", loss, prog_bar=True, logger=False, batch_size=bs)
        self.log_buckets("losses/teacher_mse", sigma, mse.detach())
        return loss

    def log_buckets(self, prefix: str, sigma: Tensor, values: Tensor) -> None:
        edges = torch.tensor(SIGMA_BUCKETS, device=sigma.device)
        index = torch.bucketize(sigma, edges)
        for i, name in enumerate(bucket_names()):
            mask = index == i
            if mask.any():
                self.log(f"{prefix}/sigma_{name}", values[mask].mean(), batch_size=int(mask.sum()))

    # --- validation ---------------------------------------------------------------------------
    def validation_step(self, batch: Mapping[str, Tensor], batch_idx: int) -> None:
        action, state, intent = self.conditions(batch)
        bs = action.shape[0]
        generator = torch.Generator(device=self.device).manual_seed(batch_idx)
        noise = torch.randn(action.shape, generator=generator, device=self.device)
        deployed = self.deployed()  # what the student will distil
        for s in self.hparams.val_sigmas:
            sigma = action.new_full((bs,), float(s))
            _, mse = self.weighted_loss(action, state, intent, sigma, noise, None, deployed)
            self.log(f"val/denoise_mse_sigma_{s:g}", mse.mean(), batch_size=bs, sync_dist=True)
        per_sample, _ = self.weighted_loss(action, state, intent, self.sample_sigma(bs), noise, self.intent_mask(bs), deployed)
        self.log("val/loss", per_sample.mean(), batch_size=bs, prog_bar=True, sync_dist=True)
        if batch_idx == 0:  # multi-step Heun sampling from pure noise: does the teacher reproduce expert actions?
            sigmas = torch.cat([self.grid(self.hparams.val_sample_steps), action.new_zeros(1)])
            start = noise * self.hparams.sigma_max
            for name, given in (("joint", intent), ("cond", None)):  # metric names: the paper's L_joint / L_cond
                sample = edm.heun_sample(lambda x, s: deployed(x, s, state, given), start, sigmas)
                self.log(f"val/heun_sample_mse_{name}", (sample - action).pow(2).mean(), batch_size=bs, sync_dist=True)

    def on_validation_epoch_end(self) -> None:
        with torch.no_grad():  # the learned weighting u(sigma) = log of the expected mse at sigma
            for s in self.hparams.val_sigmas:
                u = self.loss_weight(torch.tensor([float(s)], device=self.device))
                self.log(f"charts/u_sigma_{s:g}", u.squeeze(), sync_dist=True)

    def grid(self, num_levels: int) -> Tensor:
        hp = self.hparams
        return edm.karras_sigmas(num_levels, hp.sigma_min, hp.sigma_max, hp.rho, dtype=torch.float32).to(self.device)

    # --- checkpoints --------------------------------------------------------------------------
    def csa_metadata(self) -> dict[str, Any]:
        meta = super().csa_metadata()
        hp = self.hparams
        meta["denoiser"] = denoiser_config(hp)
        meta["teacher_weights"] = "online" if self.denoiser_ema is None else "ema"
        return meta

    @classmethod
    def denoiser_from_checkpoint(cls, path: str) -> tuple[Preconditioned, Normalizer, dict[str, Any]]:
        """The frozen teacher denoiser and its normaliser, rebuilt from a checkpoint alone."""
        checkpoint = load_checkpoint(path, cls.checkpoint_kind)
        meta = checkpoint["csa"]
        denoiser = build_denoiser(meta["denoiser"], boundary_condition=False)
        prefix = "denoiser_ema.module." if meta.get("teacher_weights") == "ema" else "denoiser."  # before it: online only
        denoiser.load_state_dict(substate(checkpoint["state_dict"], prefix))
        normalizer = Normalizer(meta["state_dim"], meta["action_dim"])
        normalizer.load_state_dict(substate(checkpoint["state_dict"], "normalizer."))
        return denoiser, normalizer, meta


def check_state_only_weight(weight: float) -> None:
    if not 0.0 <= weight <= 1.0:
        raise ValueError(f"state_only_weight (paper eq. 3's gamma) must be in [0, 1], got {weight}")


def intent_mask(batch_size: int, state_only_weight: float, device: torch.device | str | None = None) -> Tensor:
    """Deterministic mixture (paper eq. 3): the first (1 - gamma) rows see the intent (L_joint), the rest
    the state alone (L_cond). Same objective as (1 - gamma) L_joint + gamma L_cond over the full batch,
    at half the compute. Shared by the teacher and the student."""
    return torch.arange(batch_size, device=device) < round((1.0 - state_only_weight) * batch_size)


def denoiser_inputs(normalizer: Normalizer, batch: Mapping[str, Tensor]) -> tuple[Tensor, Tensor, Tensor]:
    """(normalised action, normalised state, intent direction(s, s_n)) of a raw batch."""
    s = batch["observation"]
    return normalizer.normalize_action(batch["action"]), normalizer.normalize_state(s), normalizer.direction(s, batch["next_observation"])


def denoiser_config(hp: Mapping[str, Any]) -> dict[str, Any]:
    keys = ("state_dim", "action_dim", "hidden_dim", "num_layers", "sigma_min", "sigma_max", "sigma_data", "rho")
    return {k: hp[k] for k in keys}


def build_denoiser(config: Mapping[str, Any], boundary_condition: bool) -> Preconditioned:
    net = ConditionalDenoiserMLP(config["action_dim"], config["state_dim"], config["hidden_dim"], config["num_layers"])
    return Preconditioned(net, boundary_condition, config["sigma_min"], config["sigma_data"])


__all__ = ["EDMTeacher", "build_denoiser", "denoiser_config", "denoiser_inputs", "intent_mask"]
