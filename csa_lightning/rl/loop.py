"""The one run shell of the RL trainers: resume, checkpoints, evaluate-and-export, cadences, stop.

An algorithm (`csa_lightning.rl.sac`, `csa_lightning.rl.ppo`) builds its networks, loss and
optimiser, hands the stateful parts to `Run.track` and the actor to `Run.policy`, and gives
`Run.train` an ``update(batch)`` that learns from one collector batch. What a long CPU job needs
around that lives here, once, so both algorithms resume, log and export alike:

* resume: ``out_dir/last.pt`` restores the tracked state, the counters (env steps, updates,
  episodes), the evaluation history and the best result; the training env continues its
  ``"rl_train"`` episode stream and the torch seed moves on with the env steps. The replay buffer is
  not saved: a resumed off-policy run refills it before it updates again.
* checkpoints every `checkpoint_every` env steps and at the end, atomically (`csa_lightning.atomic`);
  a kill at any instant leaves the previous ``last.pt`` whole. Evaluations and exports happen
  between checkpoints, so a resumed run takes its best result from ``expert.pt`` when that file is
  newer and better than the checkpoint's: a kill never lets a worse actor overwrite the best one.
* ``out_dir`` is checked writable before any env is built; checkpoints are read weights-only
  (`csa_lightning.artefacts.read_checkpoint`).
* evaluate-and-export every `eval_every` env steps and at the end: the deterministic actor on the
  ``"rl_eval"`` episodes; ``expert_last.pt`` always, ``expert.pt`` when its success is the best so far
  (both in the `csa_lightning.experts.learned` format), ``eval_history.jsonl``, ``summary.json``.
* TensorBoard (``out_dir/tb``) every `log_every` env steps: ``charts/*`` (episode return, success
  rate, env steps/s, updates/s, episodes) and ``losses/*`` (TorchRL's loss keys less ``loss_``;
  SAC's ``alpha`` value, its entropy temperature, as ``temperature``).
* a wall-clock budget (`max_wall_seconds`): checkpoint, evaluate, export and stop in time.
"""

from __future__ import annotations

import dataclasses
import json
import math
import os
import time
from collections import deque
from typing import Any, Callable

import numpy as np
import torch
from tensordict import TensorDictBase
from torchrl.envs import EnvBase

from csa_lightning.artefacts import read_checkpoint
from csa_lightning.atomic import atomic_torch_save, atomic_write_json, atomic_write_text, ensure_writable
from csa_lightning.experts.learned import expert_module, export_expert
from csa_lightning.rl.envs import evaluate_expert, seed_training_env

LOSS_NAMES = {"alpha": "temperature"}  # TorchRL key -> our log name where ours differs
Update = Callable[[TensorDictBase], "TensorDictBase | None"]


@dataclasses.dataclass(frozen=True)
class RunSettings:
    """The shell's keywords, taken by every trainer (counts are env steps; 0 turns a cadence off).

    The three cadences have no default here: each algorithm sets its own (`sac.CADENCE`,
    `ppo.CADENCE`), sized to its batches.
    """

    eval_every: int  # evaluations between the one at the end
    checkpoint_every: int  # ``last.pt`` between the one at the end
    log_every: int  # TensorBoard scalars and a progress line
    eval_episodes: int = 300  # seeded "rl_eval" episodes per evaluation (the README's lander numbers)
    eval_num_envs: int = 300  # envs per evaluation batch (ManiSkill on CPU: keep it small, e.g. 10)
    resume: bool = True  # continue from ``out_dir/last.pt`` when it exists
    num_threads: int = 1  # torch intra-op threads (the shared 2-core CPU)
    max_wall_seconds: float | None = None  # stop (checkpoint, evaluate, export) after this long

    @classmethod
    def names(cls) -> set[str]:
        return {f.name for f in dataclasses.fields(cls)}

    @classmethod
    def parse(cls, cadence: dict[str, int], settings: dict[str, Any]) -> RunSettings:
        """The trainer's extra keywords over its cadence; an unknown key is an error naming the valid ones."""
        unknown = sorted(set(settings) - cls.names())
        if unknown:
            raise ValueError(f"unknown keyword(s) {unknown}; the run shell takes {sorted(cls.names())}")
        return cls(**{**cadence, **settings})


def plain_config(values: dict[str, Any]) -> dict[str, Any]:
    """The JSON-like part of a trainer's arguments (recorded in checkpoints and expert files)."""

    def plain(v: Any) -> Any:
        if dataclasses.is_dataclass(v) and not isinstance(v, type):
            return plain(dataclasses.asdict(v))
        if isinstance(v, dict):
            return {str(k): x for k, x in ((k, plain(x)) for k, x in v.items()) if x is not _DROP}
        if isinstance(v, (list, tuple)):
            return [plain(x) for x in v]
        return v if v is None or isinstance(v, (str, int, float, bool)) else _DROP  # callables, objects

    return plain(values)


_DROP = object()


def trainer_config(arguments: dict[str, Any]) -> dict[str, Any]:
    """`plain_config` of a trainer's ``locals()``, its ``**settings`` flattened in like a config's keys."""
    settings = dict(arguments.get("settings") or {})
    return plain_config({**{k: v for k, v in arguments.items() if k != "settings"}, **settings})


def episode_ends(batch: TensorDictBase) -> tuple[list[float], list[float]]:
    """(returns, successes) of the episodes that ended in a collector batch (success: 0.0 / 1.0)."""
    done = batch["next", "done"].reshape(-1)
    if not done.any():
        return [], []
    returns = batch["next", "episode_reward"].reshape(-1)[done].tolist()
    has_success = ("next", "success") in batch.keys(include_nested=True)
    return returns, batch["next", "success"].reshape(-1)[done].float().tolist() if has_success else []


def total_loss(loss_td: TensorDictBase) -> torch.Tensor:
    """Sum of a TorchRL loss module's ``loss_*`` entries (the objective its docs prescribe)."""
    return sum(v for k, v in loss_td.items() if k.startswith("loss_"))


class _Window:
    """What happened since the last log line (rates are per window, not since the start)."""

    def __init__(self) -> None:
        self.frames = self.updates = 0
        self.collect_s = self.train_s = 0.0
        self.losses: list[TensorDictBase] = []

    def loss_means(self) -> dict[str, float]:
        if not self.losses:
            return {}
        return {k: float(torch.cat([td[k].reshape(-1) for td in self.losses]).float().mean()) for k in self.losses[0].keys()}


class Run:
    """One training run in ``out_dir`` (see the module docstring); counters are public."""

    def __init__(
        self,
        algorithm: str,
        checkpoint_format: str,
        env: str,
        out_dir: str,
        total_frames: int,
        seed: int,
        settings: RunSettings,
        config: dict[str, Any],
        eval_env_kwargs: dict[str, Any] | None = None,
    ) -> None:
        from torch.utils.tensorboard import SummaryWriter

        from csa_lightning.envs import available_envs

        self.t_start = time.perf_counter()
        self.algorithm, self.format, self.env, self.out_dir = algorithm, checkpoint_format, env, out_dir
        self.total_frames, self.seed, self.settings, self.config = int(total_frames), int(seed), settings, config
        self.eval_env_kwargs = eval_env_kwargs
        self.can_evaluate = env in available_envs() and settings.eval_episodes > 0
        torch.set_num_threads(int(settings.num_threads))
        ensure_writable(out_dir, f"{algorithm.upper()} output folder")  # before hours of training, not after
        self.last_path = os.path.join(out_dir, "last.pt")
        self.ckpt = self._load() if settings.resume else None
        self._restore_counters(self.ckpt or {})
        if self.ckpt is not None:
            self._reconcile_best()
        self.notes: dict[str, Any] = {}  # algorithm facts for summaries and expert files (e.g. tolerance)
        torch.manual_seed(self.seed + self.env_steps)  # a resumed run does not replay its noise
        np.random.seed(self.seed)
        self._tracked: dict[str, Any] = {}
        self._actor: tuple[Any, dict[str, Any], dict[str, Any]] | None = None
        self._last = dict.fromkeys(("log", "eval", "checkpoint"), self.env_steps)
        self._window, self.collect_s, self.train_s = _Window(), 0.0, 0.0
        self.recent_returns: deque[float] = deque(maxlen=100)
        self.recent_success: deque[float] = deque(maxlen=100)
        self.stopped_early = False
        self.writer = SummaryWriter(os.path.join(out_dir, "tb"))
        if self.ckpt is not None:
            self.print(f"resumed from {self.last_path} at env step {self.env_steps} ({self.updates} updates)")

    # ------------------------------------------------------------------ state
    def _load(self) -> dict[str, Any] | None:
        if not os.path.isfile(self.last_path):
            return None
        ckpt = read_checkpoint(self.last_path, f"{self.algorithm.upper()} training checkpoint")
        if ckpt.get("format") != self.format:
            raise ValueError(
                f"{self.last_path!r} is not a {self.algorithm.upper()} training checkpoint of this version: its format is "
                f"{ckpt.get('format')!r}, expected {self.format!r}; train in a fresh out_dir or pass resume=False"
            )
        return ckpt

    def _restore_counters(self, ckpt: dict[str, Any]) -> None:
        self.env_steps, self.updates, self.episodes = (int(ckpt.get(k, 0)) for k in ("env_steps", "updates", "episodes"))
        self.start_steps, self.start_updates = self.env_steps, self.updates
        self.history: list[dict[str, Any]] = [dict(h) for h in ckpt.get("history", [])]
        self.best: dict[str, Any] = dict(ckpt.get("best", {"success": -1.0}))

    def _reconcile_best(self) -> None:
        """A kill after an export but before the next checkpoint leaves ``expert.pt`` better than
        the checkpoint's best: take its result, so that a worse actor never replaces it."""
        path = os.path.join(self.out_dir, "expert.pt")
        if not os.path.isfile(path):
            return
        try:
            exported = read_checkpoint(path, "expert file").get("meta", {}).get("eval", {})
        except (ValueError, OSError):
            return  # unreadable: the next evaluation writes a fresh one
        success = exported.get("success") if isinstance(exported, dict) else None
        if isinstance(success, (int, float)) and success > self.best.get("success", -1.0):
            self.best = dict(exported)

    def track(self, **stateful: Any) -> None:
        """Checkpoint these (``state_dict`` / ``load_state_dict``); restored now when resuming."""
        for name, obj in stateful.items():
            self._tracked[name] = obj
            if self.ckpt is not None and self.ckpt.get(name) is not None:
                obj.load_state_dict(self.ckpt[name])

    def policy(self, actor: torch.nn.Module, arch: dict[str, Any], obs_spec: dict[str, Any]) -> None:
        """The actor that evaluations run and exports write (architecture names and obs spec)."""
        self._actor = (actor, arch, obs_spec)

    def seed_env(self, train_env: EnvBase) -> None:
        seed_training_env(train_env, self.seed, self.env_steps, self.episodes)

    def note(self, **facts: Any) -> None:
        self.notes.update(facts)

    def save_checkpoint(self) -> None:
        _, arch, obs_spec = self._actor
        state = {name: obj.state_dict() for name, obj in self._tracked.items()}
        counters = {"env_steps": self.env_steps, "updates": self.updates, "episodes": self.episodes}
        atomic_torch_save(self.last_path, {"format": self.format, **state, **counters, "history": self.history,
                                           "best": self.best, "config": self.config, "arch": arch, "obs_spec": obs_spec})

    # ------------------------------------------------------------------ evaluate and export
    def evaluate_and_export(self) -> dict[str, Any] | None:
        """Evaluate the deterministic actor (when the task is registered), export it, log it."""
        actor, arch, obs_spec = self._actor
        meta: dict[str, Any] = {"env_steps": self.env_steps, "updates": self.updates, "config": self.config, **self.notes}
        res = self._evaluate(expert_module(actor, obs_spec)) if self.can_evaluate else None
        if res is not None:
            meta["eval"] = dict(res)
        export_expert(os.path.join(self.out_dir, "expert_last.pt"), actor, arch, obs_spec, self.algorithm, meta)
        if res is None or res["success"] > self.best["success"]:
            self.best = dict(res) if res is not None else self.best
            export_expert(os.path.join(self.out_dir, "expert.pt"), actor, arch, obs_spec, self.algorithm, meta)
        return res

    def _evaluate(self, expert: Any) -> dict[str, Any]:
        t0, s = time.perf_counter(), self.settings
        res = evaluate_expert(expert, self.env, s.eval_episodes, self.seed, s.eval_num_envs, self.eval_env_kwargs)
        res.update(env_steps=self.env_steps, updates=self.updates, eval_seconds=time.perf_counter() - t0,
                   wall_seconds=time.perf_counter() - self.t_start)
        self.history.append(res)
        for key in ("success", "crash", "timeout", "return"):
            self.writer.add_scalar(f"eval/{key}", res[key], self.env_steps)
        self.writer.add_scalar("eval/success_rate", res["success"] / 100.0, self.env_steps)
        atomic_write_text(os.path.join(self.out_dir, "eval_history.jsonl"), "".join(json.dumps(h) + "\n" for h in self.history))
        self.print(f"eval @ {self.env_steps}: success {res['success']:.1f}% crash {res['crash']:.1f}% "
                   f"timeout {res['timeout']:.1f}% return {res['return']:.1f} ({res['eval_seconds']:.1f}s)")
        return res

    # ------------------------------------------------------------------ the loop
    def train(
        self,
        train_env: EnvBase,
        update: Update,
        frames_per_batch: int,
        init_random_frames: int = 0,
        after_batch: Callable[[TensorDictBase], None] | None = None,
    ) -> None:
        """Collect with the policy, `update` after every batch (it returns the stacked loss entries
        of the gradient steps it took, or None), keep the cadences; a fresh run starts with
        `init_random_frames` uniformly random actions."""
        from torchrl.collectors import Collector
        from torchrl.envs.utils import ExplorationType

        remaining = self.total_frames - self.env_steps
        if remaining <= 0:
            self.print(f"{self.last_path} already at {self.env_steps} >= total_frames={self.total_frames}")
            return
        collector = Collector(
            train_env,
            self._actor[0],
            frames_per_batch=int(frames_per_batch),
            total_frames=math.ceil(remaining / frames_per_batch) * int(frames_per_batch),
            init_random_frames=(int(init_random_frames) if self.ckpt is None else 0) or None,
            exploration_type=ExplorationType.RANDOM,
            auto_register_policy_transforms=False,
        )
        t_batch = time.perf_counter()
        for batch in collector:
            self._collected(batch, time.perf_counter() - t_batch)
            t_train = time.perf_counter()
            self._trained(update(batch), time.perf_counter() - t_train)
            if after_batch is not None:
                after_batch(batch)
            if self._keep_cadences():
                self.stopped_early = True
                break
            t_batch = time.perf_counter()
        collector.shutdown()
        self.save_checkpoint()

    def _collected(self, batch: TensorDictBase, seconds: float) -> None:
        n = batch.numel()
        self.env_steps += n
        self._window.frames += n
        self._window.collect_s += seconds
        self.collect_s += seconds
        returns, successes = episode_ends(batch)
        self.episodes += len(returns)
        self.recent_returns.extend(returns)
        self.recent_success.extend(successes)

    def _trained(self, losses: TensorDictBase | None, seconds: float) -> None:
        self._window.train_s += seconds
        self.train_s += seconds
        if losses is not None and losses.numel():
            self.updates += losses.numel()
            self._window.updates += losses.numel()
            self._window.losses.append(losses)

    def _due(self, name: str, every: int) -> bool:
        if every and self.env_steps - self._last[name] >= every:
            self._last[name] = self.env_steps
            return True
        return False

    def _keep_cadences(self) -> bool:
        """Log, evaluate and checkpoint when due; True when the wall-clock budget is spent."""
        s = self.settings
        if self._due("log", s.log_every):
            self.log()
        out_of_time = s.max_wall_seconds is not None and time.perf_counter() - self.t_start >= s.max_wall_seconds
        if self.env_steps < self.total_frames and not out_of_time and self._due("eval", s.eval_every):
            self.evaluate_and_export()
        if self._due("checkpoint", s.checkpoint_every):
            self.save_checkpoint()
        if out_of_time:
            self.print(f"max_wall_seconds={s.max_wall_seconds} reached at env step {self.env_steps}")
        return out_of_time

    # ------------------------------------------------------------------ logging
    def print(self, message: str) -> None:
        print(f"[{self.algorithm}] {message}", flush=True)

    def log(self) -> None:
        w, step = self._window, self.env_steps
        charts = {"env_steps_per_s": w.frames / max(w.collect_s, 1e-9), "episodes": float(self.episodes)}
        if self.recent_returns:
            charts["episode_return"] = float(np.mean(self.recent_returns))
        if self.recent_success:
            charts["success_rate"] = float(np.mean(self.recent_success))
        if w.updates:
            charts["updates_per_s"] = w.updates / max(w.train_s, 1e-9)
        losses = w.loss_means()  # TorchRL's keys: tagged without "loss_", printed as they are
        for key, value in charts.items():
            self.writer.add_scalar(f"charts/{key}", value, step)
        for key, value in losses.items():
            self.writer.add_scalar(f"losses/{LOSS_NAMES.get(key, key.removeprefix('loss_'))}", value, step)
        losses = {LOSS_NAMES.get(k, k): v for k, v in losses.items()}
        shown = {**charts, **losses, **{k: v for k, v in self.notes.items() if isinstance(v, float)}}
        self.print(f"step {step} upd {self.updates} " + " ".join(f"{k} {v:.4g}" for k, v in shown.items()))
        self.writer.flush()
        self._window = _Window()

    # ------------------------------------------------------------------ the end
    def finish(self, train_env: EnvBase) -> dict[str, Any]:
        """Evaluate and export the final actor (unless just done), close, write ``summary.json``."""
        if not self.history or self.history[-1]["env_steps"] != self.env_steps:
            self.evaluate_and_export()
            self.save_checkpoint()
        train_env.close()
        self.writer.close()
        summary = {
            "out_dir": self.out_dir,
            "resumed_from": None if self.ckpt is None else self.start_steps,
            "stopped_early": self.stopped_early,
            "env_steps": self.env_steps,
            "updates": self.updates,
            "episodes": self.episodes,
            "env_steps_per_s": (self.env_steps - self.start_steps) / max(self.collect_s, 1e-9),
            "updates_per_s": (self.updates - self.start_updates) / max(self.train_s, 1e-9),
            "final_eval": self.history[-1] if self.history else None,
            "best_eval": self.best if self.history else None,
            "history": self.history,
            **self.notes,
            "expert_path": os.path.join(self.out_dir, "expert.pt"),
            "checkpoint_path": self.last_path,
            "wall_seconds": time.perf_counter() - self.t_start,
        }
        atomic_write_json(os.path.join(self.out_dir, "summary.json"), summary)
        return summary


__all__ = ["LOSS_NAMES", "Run", "RunSettings", "episode_ends", "plain_config", "total_loss", "trainer_config"]
