"""Roll the surrogate pilots with the copilot being trained, over an alpha sweep, and log it.

Runs on rank zero at every validation (the trainer's `check_val_every_n_epoch` sets how often, so
the checkpoint monitor always sees a fresh score); the score used to pick the best
checkpoint (`charts/rollout_success`: mean over pilots of the success at each pilot's best alpha,
for CSA) is broadcast so that every rank's ModelCheckpoint sees it.

Videos (`video`, default on where the env renders on a CPU: the lander; off on ManiSkill, where
nothing renders without a GPU): every `video_every`-th validation logs one rendered episode per
pilot and alpha, flown with CSA (CSA-dagger if only that runs), with the pilot's and the copilot's
action arrows, to TensorBoard (`video/<pilot>/<variant>/alpha_<a>`; an animated GIF, or a frame
strip for loggers without a file writer). The episode is the callback stream's first.

`adaptive=True` also rolls each variant's adaptive form (`csa-adaptive`, `csa-dagger-adaptive`: alpha
chosen per step by `AdaptiveRule`, `adaptive_rule` overriding its constants, at its own cap
`copilots.OWN_ALPHAS`, i.e. the rule alone) on the same episodes and logs
`rollout/<pilot>/<variant>-adaptive/{success,crash,action_deviation}`; the checkpoint score
stays fixed CSA's, so turning it on never changes which checkpoint is kept.
"""

from __future__ import annotations

import os
from typing import Any, Mapping, Sequence

import lightning as L
import numpy as np
import torch
from lightning.pytorch.callbacks import Callback

from csa_lightning.copilots import CSA, CSA_DAGGER, OWN_ALPHAS
from csa_lightning.envs import make_batched_env
from csa_lightning.evaluation.rollout import rollout
from csa_lightning.experts import make_expert
from csa_lightning.pilots import make_pilot
from csa_lightning.seeds import derived_seed, episode_seeds
from csa_lightning.tasks import Task

SCORE = "charts/rollout_success"
VIDEO_ENVS = frozenset({"lander"})  # envs whose frames render on a CPU (gymnasium's pygame renderer)


class RolloutCallback(Callback):
    def __init__(
        self,
        env: str | None = None,  # default: the datamodule's task (the pipeline's task record)
        expert: str | None = None,  # default: the datamodule's task
        pilots: Mapping[str, float] | None = None,  # name -> flaw eps; default: the task's (pilots.DEFAULT_EPS[env])
        alphas: Sequence[float] | None = None,  # default: the task's (pilots.DEFAULT_ALPHAS[env])
        episodes: int = 20,
        dagger: Sequence[bool] = (False, True),  # plain CSA and CSA-dagger (the forward model's intent)
        seed: int | None = None,  # default: the pipeline seed (seed_everything, PL_GLOBAL_SEED)
        env_kwargs: dict[str, Any] | None = None,
        expert_kwargs: dict[str, Any] | None = None,
        video: bool | None = None,  # default: on for envs that render on a CPU (VIDEO_ENVS: the lander), off elsewhere
        video_every: int = 1,  # every validation (the demo student validates twice in 2000 steps)
        video_max_steps: int = 400,  # 8 s at 50 FPS: the heuristic lands in ~250-400 steps; a hovering copilot is cut there
        video_stride: int = 2,  # render every 2nd step: 25 FPS, real time, half the encoding
        video_scale: float = 0.5,  # 300 x 200 frames: ~0.3 MB per GIF in the event file
        adaptive: bool = False,  # also roll the adaptive copilots (one more rollout per pilot and variant; off: the demo's time)
        adaptive_rule: Mapping[str, float] | None = None,  # overrides of AdaptiveRule's constants (none: the method's)
    ) -> None:
        super().__init__()
        self.env_name, self.expert_name = env, expert
        self.pilots = dict(pilots) if pilots is not None else None
        self.alphas = [float(a) for a in alphas] if alphas is not None else None
        self.episodes = episodes
        self.dagger = list(dagger)
        self.seed = seed
        self.env_kwargs = dict(env_kwargs) if env_kwargs is not None else None
        self.expert_kwargs = dict(expert_kwargs) if expert_kwargs is not None else None
        self._env = None
        self._expert = None
        self._surrogate: dict[str, dict[str, float]] = {}
        if video_every < 1 or video_max_steps < 1 or video_stride < 1 or not 0.0 < video_scale <= 1.0:
            raise ValueError("RolloutCallback: video_every, video_max_steps and video_stride must be >= 1 and video_scale in (0, 1]")
        self.video, self.video_every, self.video_max_steps = video, int(video_every), int(video_max_steps)
        self.video_stride, self.video_scale = int(video_stride), float(video_scale)
        self._video_env = None
        self._validations = 0
        if adaptive_rule and not adaptive:
            raise ValueError("RolloutCallback.adaptive_rule is set but adaptive is false: set adaptive: true, or drop adaptive_rule")
        self.adaptive = bool(adaptive)
        self.adaptive_rule = _rule(adaptive_rule) if self.adaptive else None  # checked now, not at the first validation

    def setup(self, trainer: L.Trainer, pl_module: L.LightningModule, stage: str) -> None:
        """Fill what the config left out from the datamodule's task record (the pipeline's task)."""
        task = self._task(trainer)
        self.env_name = self.env_name or task.env
        self.expert_name = self.expert_name or task.expert
        same_env, same_expert = task.env == self.env_name, task.expert == self.expert_name and task.env == self.env_name
        if self.env_kwargs is None:
            self.env_kwargs = dict(task.env_kwargs) if same_env else {}
        if self.expert_kwargs is None:
            self.expert_kwargs = dict(task.expert_kwargs) if same_expert else {}
        defaults = Task(env=self.env_name)
        if self.pilots is None:  # the task's default eps (pilots.DEFAULT_EPS), else the task record's (a user's task)
            self.pilots = dict(defaults.eps) or (dict(task.eps) if same_env else {})
            if not self.pilots:
                raise ValueError(f"no default pilot eps for env {self.env_name!r}: set RolloutCallback.pilots or evaluate.pilots")
        if self.alphas is None:
            self.alphas = list(defaults.alphas)
        if not self.alphas or not all(0.0 < a <= 1.0 for a in self.alphas):
            raise ValueError(f"RolloutCallback.alphas must be a non-empty list in (0, 1], got {self.alphas}")
        if self.video is None:
            self.video = self.env_name in VIDEO_ENVS
        elif self.video and self.env_name not in VIDEO_ENVS:
            raise ValueError(f"RolloutCallback.video: {self.env_name!r} does not render on a CPU; videos work on {sorted(VIDEO_ENVS)}")

    def _task(self, trainer: L.Trainer) -> Task:
        """The datamodule's task record; a datamodule with only a dataset `metadata` dict (env,
        expert) also works; otherwise `env` and `expert` must be set on the callback."""
        datamodule = getattr(trainer, "datamodule", None)
        task = getattr(datamodule, "task", None)
        if isinstance(task, Task):
            return task
        meta = getattr(datamodule, "metadata", None) or {}
        env, expert = self.env_name or meta.get("env"), self.expert_name or meta.get("expert")
        if env is None or expert is None:
            raise ValueError("RolloutCallback needs env and expert: set them, or train on a TransitionDataModule dataset")
        same = meta.get("env") == env
        return Task(env=env, env_kwargs=(meta.get("env_kwargs") or {}) if same else {}, expert=expert,
                    expert_kwargs=(meta.get("expert_kwargs") or {}) if same and meta.get("expert") == expert else {})

    @property
    def pipeline_seed(self) -> int:
        """The seed this callback's stream follows: its own `seed`, else seed_everything's."""
        return int(self.seed) if self.seed is not None else int(os.environ.get("PL_GLOBAL_SEED", 0))

    @property
    def episode_seeds(self) -> list[int]:
        """The "callback" stream of the pipeline seed: never a collection or evaluation episode."""
        return episode_seeds("callback", self.pipeline_seed, self.episodes)

    def pilot_seed(self, pilot_name: str) -> int:
        return derived_seed("pilot", "callback", self.pipeline_seed, pilot_name)

    def _setup(self) -> None:
        if self._env is None:
            self._env = make_batched_env(self.env_name, self.episodes, **(self.env_kwargs or {}))
            self._expert = make_expert(self.expert_name, self.env_name, **(self.expert_kwargs or {}))

    def run(self, pl_module: L.LightningModule) -> dict[str, float]:
        """All rollouts for the current weights; returns flat metrics (also usable outside training)."""
        self._setup()
        env, spec = self._env, self._env.spec
        seeds = self.episode_seeds
        metrics: dict[str, float] = {}
        best_per_pilot = []
        curves: dict[str, dict[str, list[float]]] = {}
        probe_error = self._probe_error(pl_module) if self.adaptive else None  # once: the same weights for every pilot
        for pilot_name, eps in self.pilots.items():
            pilot = make_pilot(pilot_name, self._expert, eps, spec.action_low, spec.action_high)
            if pilot_name not in self._surrogate:
                self._surrogate[pilot_name] = rollout(env, pilot, None, 0.0, seeds, pilot_seed=self.pilot_seed(pilot_name)).summary()
            for key in ("success", "crash"):
                metrics[f"rollout/{pilot_name}/surrogate/{key}"] = self._surrogate[pilot_name][key]
            for dagger in self.dagger:
                if dagger and getattr(pl_module, "forward_model", None) is None:
                    continue
                variant = CSA_DAGGER if dagger else CSA
                copilot = pl_module.as_copilot(dagger=dagger)
                successes = []
                for alpha in self.alphas:
                    summary = rollout(env, pilot, copilot, alpha, seeds, pilot_seed=self.pilot_seed(pilot_name)).summary()
                    for key in ("success", "crash", "action_deviation"):
                        metrics[f"rollout/{pilot_name}/{variant}/alpha_{alpha:g}/{key}"] = summary[key]
                    successes.append(summary["success"])
                curves.setdefault(pilot_name, {})[variant] = successes
                metrics[f"rollout/{pilot_name}/{variant}/best_success"] = max(successes)
                if self.adaptive:
                    metrics.update(self._adaptive_metrics(env, pilot, pilot_name, copilot, seeds, probe_error))
                if not dagger:
                    best_per_pilot.append(max(successes))
        metrics[SCORE] = float(np.mean(best_per_pilot)) if best_per_pilot else 0.0
        self._curves = curves
        return metrics

    def _probe_error(self, pl_module: L.LightningModule) -> float | None:
        """The live student's probe error, measured in this validation (`ConsistencyStudent.measured_probe_error`)."""
        from csa_lightning.copilots.adaptive_rule import probe_error_at

        measure = getattr(pl_module, "measured_probe_error", None)
        return probe_error_at(measure() if callable(measure) else None, self.adaptive_rule.probe_alpha)

    def _adaptive_metrics(self, env, pilot, pilot_name: str, copilot, seeds: list[int], probe_error: float | None) -> dict[str, float]:
        """The adaptive form of `copilot` (the live weights) at its own cap, on the same episodes."""
        from csa_lightning.copilots.adaptive import AdaptiveCSACopilot

        adaptive = AdaptiveCSACopilot(copilot, self.adaptive_rule, probe_error)
        summary = rollout(env, pilot, adaptive, max(OWN_ALPHAS[adaptive.name]), seeds, pilot_seed=self.pilot_seed(pilot_name)).summary()
        return {f"rollout/{pilot_name}/{adaptive.name}/{k}": summary[k] for k in ("success", "crash", "action_deviation")}

    def on_validation_epoch_end(self, trainer: L.Trainer, pl_module: L.LightningModule) -> None:
        if trainer.sanity_checking:
            return
        score = torch.zeros(1, device=pl_module.device)
        if trainer.is_global_zero:
            was_training = pl_module.training
            pl_module.eval()
            metrics = self.run(pl_module)
            pl_module.train(was_training)
            score[0] = metrics[SCORE]
            for logger in trainer.loggers:
                logger.log_metrics({k: v for k, v in metrics.items() if k != SCORE}, step=trainer.global_step)
            self._log_figure(trainer)
            self._validations += 1
            if self.video and (self._validations - 1) % self.video_every == 0:
                self.log_videos(trainer, pl_module)
        score = trainer.strategy.broadcast(score, src=0)
        pl_module.log(SCORE, float(score[0]), prog_bar=True, rank_zero_only=False, sync_dist=False)

    def _log_figure(self, trainer: L.Trainer) -> None:
        experiment = getattr(trainer.logger, "experiment", None)
        if experiment is None or not hasattr(experiment, "add_figure"):
            return
        import matplotlib

        matplotlib.use("Agg")
        import matplotlib.pyplot as plt

        fig, axes = plt.subplots(1, len(self._curves), figsize=(3.2 * len(self._curves), 3), squeeze=False)
        for ax, (pilot_name, variants) in zip(axes[0], self._curves.items()):
            for variant, ys in variants.items():
                ax.plot(self.alphas, ys, marker="o", label=variant)
            ax.axhline(self._surrogate[pilot_name]["success"], color="gray", ls="--", label="surrogate")
            ax.set_title(f"{pilot_name} (eps={self.pilots[pilot_name]:g})")
            ax.set_xlabel("alpha")
            ax.set_ylim(-2, 102)
        axes[0][0].set_ylabel("success %")
        axes[0][0].legend(fontsize=7)
        fig.tight_layout()
        experiment.add_figure("charts/success_vs_alpha", fig, global_step=trainer.global_step)
        plt.close(fig)

    def log_videos(self, trainer: L.Trainer, pl_module: L.LightningModule) -> int:
        """One rendered episode per pilot and alpha (CSA, else CSA-dagger) to TensorBoard; the count logged."""
        experiment = getattr(trainer.logger, "experiment", None)
        if experiment is None:
            return 0
        from csa_lightning.human.video import log_video, rollout_frames

        self._setup()
        if self._video_env is None:
            self._video_env = make_batched_env(self.env_name, 1, render_mode="rgb_array", **(self.env_kwargs or {}))
        dagger = next((d for d in self.dagger if not d or getattr(pl_module, "forward_model", None) is not None), None)
        if dagger is None:
            return 0
        was_training = pl_module.training
        pl_module.eval()
        copilot, variant, spec, logged = pl_module.as_copilot(dagger=dagger), CSA_DAGGER if dagger else CSA, self._video_env.spec, 0
        fps = 50.0 / self.video_stride  # the lander's 50 FPS (gymnasium lunar_lander.FPS)
        for pilot_name, eps in self.pilots.items():
            pilot = make_pilot(pilot_name, self._expert, eps, spec.action_low, spec.action_high)
            for alpha in self.alphas:
                frames, outcome = rollout_frames(self._video_env, pilot, copilot, alpha, self.episode_seeds[0],
                                                 derived_seed("pilot", "callback-video", self.pipeline_seed, pilot_name),
                                                 self.video_max_steps, self.video_stride, self.video_scale,
                                                 f"{pilot_name} (eps {eps:g}) + {variant}, alpha {alpha:g}")
                log_video(experiment, f"video/{pilot_name}/{variant}/alpha_{alpha:g}", frames, trainer.global_step, fps)
                logged += 1
        pl_module.train(was_training)
        return logged



def _rule(overrides: Mapping[str, float] | None):
    from csa_lightning.copilots.adaptive_rule import AdaptiveRule

    return AdaptiveRule.from_settings(overrides)
