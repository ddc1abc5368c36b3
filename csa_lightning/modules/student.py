"""The consistency student: one network call from a user action to an expert-like action.

Consistency distillation (Song et al. 2023, Alg. 2; paper sec. 3.1): draw a grid level n,
a^{t_n} = a + sigma_n z, take ONE Heun step of the frozen teacher to the next lower level to get
a^{t_{n+1}} on the same PF-ODE trajectory, and pull f_theta(a^{t_n}) towards f_target(a^{t_{n+1}}),
where f_target is an EMA of the student (no gradient). Boundary scalings make f(x, sigma_min) = x.
"""

from __future__ import annotations

import math
from typing import TYPE_CHECKING, Any, Mapping, Sequence

import torch
from torch import Tensor
from torch.optim.swa_utils import AveragedModel, get_ema_multi_avg_fn

from csa_lightning.diffusion import edm
from csa_lightning.modules.base import TransitionModule, renamed_argument
from csa_lightning.modules.forward_model import ForwardModel
from csa_lightning.modules.teacher import EDMTeacher, build_denoiser, check_state_only_weight, denoiser_inputs, intent_mask

if TYPE_CHECKING:
    from csa_lightning.copilots.csa import CSACopilot

TARGET_EMA_SCHEDULES = ("fixed", "exp_decay")


def target_ema_decay(base: float, schedule: str, step: int, total_steps: int) -> float:
    """The target network's EMA decay mu at optimiser step `step` of `total_steps`.

    "fixed": mu = base at every step (Song et al. 2023, CD: 0.95). "exp_decay": the public CSA code's
    mu = base * exp(-step / total_steps) (0.999 there): the target averages over ~1 / (1 - mu) steps,
    ~1000 at first, and follows the student closely at the end (mu = base / e ~ 0.37)."""
    if schedule not in TARGET_EMA_SCHEDULES:
        raise ValueError(f"target_ema_schedule must be one of {TARGET_EMA_SCHEDULES}, got {schedule!r}")
    if schedule == "fixed":
        return base
    if total_steps <= 0:
        raise ValueError(f"target_ema_schedule='exp_decay' needs a finite run (total_steps > 0), got {total_steps}")
    return base * math.exp(-min(step, total_steps) / total_steps)


class ConsistencyStudent(TransitionModule):
    checkpoint_kind = "consistency_student"
    hparams_metrics = ("charts/rollout_success", "val/loss")

    def __init__(
        self,
        teacher_checkpoint: str,
        forward_checkpoint: str | None = None,  # needed for CSA-dagger (dagger=True) at inference
        num_levels: int = 40,  # Song et al. 2023 CD (ImageNet/LSUN): N = 40; public CSA code 80 (slower to propagate)
        target_ema: float = 0.95,  # Song et al. 2023 CD: mu = 0.95; public CSA code 0.999 (needs far longer training)
        target_ema_schedule: str = "fixed",  # "fixed" (Song et al. 2023); "exp_decay": the public code's mu * exp(-step / total)
        loss_weighting: str = "edm",  # public code: 1/sigma^2 + 4 = EDM's lambda(sigma) with sigma_data 0.5
        state_only_weight: float = 0.5,  # paper eq. 3's gamma, as the teacher
        deploy_weights: str = "target",  # which weights the copilot uses: the EMA target or the online student
        lr: float = 3e-4,  # public code: RAdam 3e-4
        weight_decay: float = 0.0,
        cosine_schedule: bool = True,
        state_dim: int | None = None,  # checked against the teacher when given (linked from the data)
        action_dim: int | None = None,
        normalizer_stats: Mapping[str, Any] | None = None,  # ignored: the student uses the teacher's scaling
        action_low: Sequence[float] | None = None,  # the env's action bounds; default: the teacher's
        action_high: Sequence[float] | None = None,
        cond_mixture_gamma: float | None = None,  # deprecated 0.1 name of state_only_weight (old configs / checkpoints)
    ) -> None:
        teacher, normalizer, meta = EDMTeacher.denoiser_from_checkpoint(teacher_checkpoint)
        for name, given in (("state_dim", state_dim), ("action_dim", action_dim)):
            if given is not None and given != meta[name]:
                raise ValueError(
                    f"the teacher checkpoint {teacher_checkpoint!r} has {name}={meta[name]} but the data has {given}: "
                    "train the teacher on this dataset"
                )
        super().__init__(meta["state_dim"], meta["action_dim"], normalizer.stats(), action_low, action_high)
        if loss_weighting not in ("edm", "uniform"):
            raise ValueError(f"loss_weighting must be 'edm' or 'uniform', got {loss_weighting!r}")
        if not 0.0 <= target_ema < 1.0:
            raise ValueError(f"target_ema must be in [0, 1), got {target_ema}")
        target_ema_decay(target_ema, target_ema_schedule, 0, 1)  # checks the schedule's name
        if deploy_weights not in ("target", "online"):
            raise ValueError(f"deploy_weights must be 'target' or 'online', got {deploy_weights!r}")
        state_only_weight = renamed_argument(state_only_weight, cond_mixture_gamma, "cond_mixture_gamma", "state_only_weight")
        check_state_only_weight(state_only_weight)
        self.save_hyperparameters(ignore=["normalizer_stats", "cond_mixture_gamma"])
        self.denoiser_config = dict(meta["denoiser"])
        self.teacher = teacher.requires_grad_(False).eval()
        self.student = build_denoiser(self.denoiser_config, boundary_condition=True)
        self.student.net.load_state_dict(teacher.net.state_dict())  # paper: initialised from the teacher
        self.target = AveragedModel(self.student, multi_avg_fn=get_ema_multi_avg_fn(target_ema), use_buffers=True)
        self.target.requires_grad_(False)
        self.forward_config = None
        self.forward_model = None
        if forward_checkpoint:
            self.forward_model, self.forward_config = ForwardModel.predictor_from_checkpoint(forward_checkpoint)
            self.forward_model.requires_grad_(False).eval()
            if self.forward_config["state_dim"] != self.state_dim or self.forward_config["action_dim"] != self.action_dim:
                raise ValueError(
                    f"forward model {forward_checkpoint!r} has dims {self.forward_config} but the teacher has "
                    f"state_dim={self.state_dim}, action_dim={self.action_dim}: train both on the same dataset"
                )
        self.probe_error: dict[str, Any] | None = None  # the adaptive probe on the data's expert actions (on_validation_epoch_end)
        grid = edm.karras_sigmas(num_levels, meta["denoiser"]["sigma_min"], meta["denoiser"]["sigma_max"], meta["denoiser"]["rho"])
        self.register_buffer("grid", grid.float(), persistent=False)

    def train(self, mode: bool = True) -> "ConsistencyStudent":
        super().train(mode)
        self.teacher.eval()  # frozen: never in training mode
        if self.forward_model is not None:
            self.forward_model.eval()
        return self

    def weight(self, sigma: Tensor) -> Tensor:
        if self.hparams.loss_weighting == "uniform":
            return torch.ones_like(sigma)
        sd = self.denoiser_config["sigma_data"]
        return (sigma**2 + sd**2) / (sigma * sd) ** 2

    def distillation_loss(self, action: Tensor, state: Tensor, intent: Tensor | None, index: Tensor, noise: Tensor, mask: Tensor | None) -> Tensor:
        """Per-sample consistency loss between adjacent grid levels n (noisier) and n + 1."""
        sigma, sigma_next = self.grid[index], self.grid[index + 1]  # grid is decreasing: next is less noisy
        x = action + edm.append_dims(sigma, action.ndim) * noise
        with torch.no_grad():
            x_next = edm.heun_step(lambda y, s: self.teacher(y, s, state, intent, mask), x, sigma, sigma_next)
            target = self.target(x_next, sigma_next, state, intent, mask)
        prediction = self.student(x, sigma, state, intent, mask)
        return self.weight(sigma) * (prediction - target).pow(2).mean(-1)

    def intent_mask(self, n: int) -> Tensor:
        """As the teacher (`modules.teacher.intent_mask`, paper eq. 3)."""
        return intent_mask(n, self.hparams.state_only_weight, self.device)

    def conditions(self, batch: Mapping[str, Tensor]) -> tuple[Tensor, Tensor, Tensor]:
        """(normalised action, normalised state, intent) from a raw batch."""
        self.check_batch(batch)
        return denoiser_inputs(self.normalizer, batch)

    def training_step(self, batch: Mapping[str, Tensor], batch_idx: int) -> Tensor:
        action, state, intent = self.conditions(batch)
        bs = action.shape[0]
        index = torch.randint(0, self.hparams.num_levels - 1, (bs,), device=self.device)
        mask = self.intent_mask(bs)
        per_sample = self.distillation_loss(action, state, intent, index, torch.randn_like(action), mask)
        loss = per_sample.mean()
        logs = {"losses/distillation": loss}  # _joint: rows with the intent (L_joint), _cond: state only (L_cond)
        if mask.any():
            logs["losses/distillation_joint"] = per_sample[mask].mean()
        if (~mask).any():
            logs["losses/distillation_cond"] = per_sample[~mask].mean()
        self.log_dict(logs, batch_size=bs)
        self.log("loss", loss, prog_bar=True, logger=False, batch_size=bs)
        return loss

    def on_train_batch_end(self, outputs: Any, batch: Any, batch_idx: int) -> None:
        # after the optimiser step: every DDP rank holds the same student, so the same target
        if self.hparams.target_ema_schedule != "fixed":
            total = self.trainer.estimated_stepping_batches  # inf without max_steps / max_epochs: refused
            decay = target_ema_decay(self.hparams.target_ema, self.hparams.target_ema_schedule, self.global_step, int(total) if math.isfinite(total) else 0)
            self.target.multi_avg_fn = get_ema_multi_avg_fn(decay)
            self.log("charts/target_ema", decay, batch_size=1)
        self.target.update_parameters(self.student)

    def validation_step(self, batch: Mapping[str, Tensor], batch_idx: int) -> None:
        """One-step denoising error against the expert action, and agreement with the teacher's ODE."""
        action, state, intent = self.conditions(batch)
        bs = action.shape[0]
        generator = torch.Generator(device=self.device).manual_seed(batch_idx)
        noise = torch.randn(action.shape, generator=generator, device=self.device)
        deployed = self.deployed()
        for alpha in (0.3, 0.5, 0.7, 1.0):
            sigma = action.new_full((bs,), edm.alpha_to_sigma(alpha, self.denoiser_config["sigma_min"], self.denoiser_config["sigma_max"], self.denoiser_config["rho"]))
            one_step = deployed(action + edm.append_dims(sigma, 2) * noise, sigma, state, intent)
            self.log(f"val/one_step_mse_alpha_{alpha:g}", (one_step - action).pow(2).mean(), batch_size=bs, sync_dist=True)
        index = torch.randint(0, self.hparams.num_levels - 1, (bs,), generator=generator, device=self.device)
        loss = self.distillation_loss(action, state, intent, index, noise, self.intent_mask(bs)).mean()
        self.log("val/loss", loss, prog_bar=True, batch_size=bs, sync_dist=True)
        for name, sigma_hat in self.probe_displacements(batch).items():
            self._probe_rows.setdefault(name, []).append(sigma_hat)

    def probe_displacements(self, batch: Mapping[str, Tensor]) -> dict[str, Tensor]:
        """copilot name -> sigma_hat [B] of the adaptive copilots' probe on the expert's own actions (the data's):
        the displacement the rule reads as noise when there is none (`copilots.adaptive.noise_level`)."""
        from csa_lightning.copilots.adaptive import AdaptiveCSACopilot
        from csa_lightning.copilots.adaptive_rule import AdaptiveRule

        out = {}
        for dagger in (False, True) if self.forward_model is not None else (False,):  # sigma_hat: the probe alone, no gain
            adaptive = AdaptiveCSACopilot(self.as_copilot(dagger), AdaptiveRule(error_reference=0.0, restore_max=1.0))
            with torch.no_grad():
                out[adaptive.name] = adaptive.choose_alpha(batch["observation"].float(), batch["action"].float(), 1.0).sigma_hat
        return out

    def on_validation_epoch_start(self) -> None:
        self._probe_rows: dict[str, list[Tensor]] = {}

    def measured_probe_error(self) -> dict[str, Any] | None:
        """The probe's median displacement on this validation's expert actions so far, per adaptive copilot, with the
        probe level it holds for (None before any validation row): what `csa.probe_error` keeps, and what the rollout
        callback's adaptive copilots read in the same validation."""
        rows = {name: torch.cat(values) for name, values in getattr(self, "_probe_rows", {}).items() if values}
        if not rows:
            return None
        from csa_lightning.copilots.adaptive_rule import PROBE_ALPHA

        return {"probe_alpha": PROBE_ALPHA, "rows": int(next(iter(rows.values())).numel()), **{k: float(v.median()) for k, v in rows.items()}}

    def on_validation_epoch_end(self) -> None:
        """Log the probe error (`val/probe_error_<copilot>`) and keep it for the checkpoint (`csa.probe_error`)."""
        measured = self.measured_probe_error()
        if measured is None or self.trainer.sanity_checking:
            return
        errors = {k: v for k, v in measured.items() if k not in ("probe_alpha", "rows")}  # one per copilot
        if not all(math.isfinite(v) for v in errors.values()):
            raise FloatingPointError(f"the adaptive probe's error on the validation rows is not finite ({measured}): the student's "
                                     "outputs are not finite; check the losses (val/loss) and lower the learning rate")
        self.probe_error = measured  # this rank's validation rows (under DDP each rank measures its own shard)
        for name, value in errors.items():
            self.log(f"val/probe_error_{name}", value, batch_size=measured["rows"])

    def deployed(self) -> torch.nn.Module:
        return self.target.module if self.hparams.deploy_weights == "target" else self.student

    def as_copilot(self, dagger: bool = False, *, joint: bool | None = None) -> "CSACopilot":
        """The copilot with the current weights (shared, not copied, so eager: `scripted=False`): what the
        rollout callback evaluates. dagger=True is CSA-dagger (`joint=` is its deprecated 0.1 name)."""
        from csa_lightning.copilots.csa import CSACopilot

        dagger = renamed_argument(dagger, joint, "joint", "dagger")
        d = self.denoiser_config
        return CSACopilot(self.deployed(), self.normalizer, d["sigma_min"], d["sigma_max"], d["rho"], self.forward_model, dagger, self.device)

    def csa_metadata(self) -> dict[str, Any]:
        meta = super().csa_metadata()
        meta["denoiser"] = self.denoiser_config
        meta["forward"] = self.forward_config
        meta["deploy_weights"] = self.hparams.deploy_weights
        meta["probe_error"] = self.probe_error  # None until a validation has run
        return meta

