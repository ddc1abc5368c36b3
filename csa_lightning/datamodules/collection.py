"""Expert data collection with rejection sampling (paper sec. 4.2): keep successful episodes only.

A TorchRL `Collector` rolls the expert (a TensorDictModule) in a `TorchRLBatchedEnv`; finished
episodes are kept when they succeeded, until `num_transitions` transitions are kept. The dataset is a
TensorDict memory-map written to `<path>.tmp-*` and renamed to `<path>` only when complete, with
`metadata.json` beside the tensors. A second call with the same settings reuses it once its
tensors pass the integrity check (`integrity.load_dataset`); a damaged one is collected again (the
same settings and seed give the same dataset). Arguments are checked before any work
(`check_collect_args`): a config's `num_transitions: twenty` is a clear error, not a crash later.
"""

from __future__ import annotations

import json
import logging
import os
import time
from pathlib import Path
from typing import Any

import numpy as np
import torch
from tensordict import TensorDict
from tqdm.auto import tqdm

from csa_lightning.envs import env_spec, make_batched_env
from csa_lightning.envs.torchrl_env import TorchRLBatchedEnv
from csa_lightning.experts import make_expert
from csa_lightning.atomic import atomic_directory, ensure_writable, recover_directory
from csa_lightning.datamodules.integrity import DatasetError, load_dataset
from csa_lightning.seeds import describe
from csa_lightning.versions import library_versions

log = logging.getLogger(__name__)
METADATA = "metadata.json"
DATASET_FORMAT = 1


# metadata.json fields every reader relies on, and what each must be
REQUIRED_METADATA = {"env": str, "state_dim": int, "action_dim": int, "num_transitions": int, "action_low": list, "action_high": list}


def read_metadata(path: str | os.PathLike) -> dict[str, Any] | None:
    """The dataset's metadata.json, None if there is none; a corrupt one is a clear DatasetError."""
    meta = Path(path) / METADATA
    if not meta.is_file():
        return None
    try:
        content = json.loads(meta.read_text())
    except (OSError, ValueError) as err:  # ValueError: JSONDecodeError and UnicodeDecodeError
        raise DatasetError(f"{meta} is not valid JSON ({err}): the dataset is damaged; collect it again with --overwrite") from None
    if not isinstance(content, dict):
        raise DatasetError(f"{meta} does not hold a JSON object: the dataset is damaged; collect it again with --overwrite")
    wrong = [f"{k} ({t.__name__})" for k, t in REQUIRED_METADATA.items()
             if not isinstance(content.get(k), t) or isinstance(content.get(k), bool)]
    if wrong:
        raise DatasetError(f"{meta} lacks or mistypes {', '.join(wrong)}: the dataset is damaged; collect it again with --overwrite")
    return content


def check_collect_args(num_transitions: Any = 1, num_envs: Any = 1, seed: Any = 0, frames_per_env: Any = 1,
                       max_episodes: Any = None, env: Any = "lander", expert: Any = "heuristic",
                       env_kwargs: Any = None, expert_kwargs: Any = None, where: str = "collect") -> None:
    """ValueError naming the argument, unless every collection argument has its type and range."""
    def integer(name: str, value: Any, low: int | None) -> None:
        if isinstance(value, bool) or not isinstance(value, (int, np.integer)):
            raise ValueError(f"{where}: {name} must be an integer, got {value!r} ({type(value).__name__})")
        if low is not None and value < low:
            raise ValueError(f"{where}: {name} must be >= {low}, got {value}")

    integer("num_transitions", num_transitions, 1)
    integer("num_envs", num_envs, 1)
    integer("frames_per_env", frames_per_env, 1)
    integer("seed", seed, None)
    if max_episodes is not None:
        integer("max_episodes", max_episodes, 1)
    for name, value in (("env", env), ("expert", expert)):
        if not isinstance(value, str) or not value:
            raise ValueError(f"{where}: {name} must be a name (a string), got {value!r}")
    for name, value in (("env_kwargs", env_kwargs), ("expert_kwargs", expert_kwargs)):
        if value is not None and not isinstance(value, dict):
            raise ValueError(f"{where}: {name} must be a mapping, got {value!r}")


def collect(
    path: str,
    env: str = "lander",
    expert: str = "heuristic",
    num_transitions: int = 200_000,  # paper sec. 4.2: 200K transitions per simulated task
    num_envs: int = 16,
    seed: int = 0,
    frames_per_env: int = 200,
    max_episodes: int | None = None,
    env_kwargs: dict[str, Any] | None = None,
    expert_kwargs: dict[str, Any] | None = None,
    overwrite: bool = False,
    progress: bool = True,
) -> Path:
    """Collect (or reuse) a successful-episodes-only dataset at `path`; returns the path."""
    check_collect_args(num_transitions, num_envs, seed, frames_per_env, max_episodes, env, expert, env_kwargs, expert_kwargs)
    env_kwargs, expert_kwargs = dict(env_kwargs or {}), dict(expert_kwargs or {})
    request = {"env": env, "expert": expert, "num_transitions": num_transitions, "seed": seed,
               "env_kwargs": env_kwargs, "expert_kwargs": expert_kwargs}
    target = Path(path)
    recover_directory(target)  # a kill during a previous swap: put the old dataset back
    existing = None if overwrite else read_metadata(target)  # overwrite: even a damaged metadata.json
    if existing is not None:
        previous = {k: existing.get(k) for k in request}
        if previous == request:
            try:
                load_dataset(target, existing)
            except DatasetError as err:  # the same settings and seed collect the same dataset again
                log.warning("%s: collecting it again", err)
            else:
                log.info("reusing the dataset at %s (%d transitions)", target, existing["num_transitions"])
                return target
        else:
            raise FileExistsError(
                f"{target} holds a dataset collected with different settings:\n  on disk: {previous}\n  asked:   {request}\n"
                "choose another data path, or pass overwrite=True (--overwrite true) to replace it"
            )
    elif target.exists() and not overwrite:
        raise FileExistsError(f"{target} exists but has no {METADATA}: it is not a complete dataset; remove it or pass overwrite")

    ensure_writable(target.parent, "dataset folder")  # before the collection, not after it
    torch.manual_seed(seed)
    spec = env_spec(env, **env_kwargs)
    policy = make_expert(expert, env, **expert_kwargs)
    batched = make_batched_env(env, num_envs, **env_kwargs)
    torchrl_env = TorchRLBatchedEnv(batched, seed=seed)
    collector = Collector(torchrl_env, policy, frames_per_batch=num_envs * frames_per_env, total_frames=-1)

    episodes = SuccessfulEpisodes(num_envs, num_transitions)
    start = time.perf_counter()
    bar = tqdm(total=num_transitions, desc=f"collect {env}/{expert}", unit="tr", disable=not progress, dynamic_ncols=True)
    try:
        for batch in collector:
            batch = batch.reshape(num_envs, -1) if batch.ndim == 1 else batch
            before = episodes.kept
            episodes.add(_fields(batch), done=batch["next", "done"].numpy()[..., 0], success=batch["next", "success"].numpy()[..., 0])
            bar.update(episodes.kept - before)
            bar.set_postfix(episodes=episodes.tried, success=f"{100.0 * episodes.succeeded / max(episodes.tried, 1):.0f}%")
            if episodes.full:
                break
            if max_episodes is not None and episodes.tried >= max_episodes:
                raise RuntimeError(f"only {episodes.kept} of {num_transitions} transitions after {episodes.tried} episodes: is the expert succeeding?")
            if episodes.tried >= 50 and episodes.succeeded == 0:
                raise RuntimeError(f"the {expert!r} expert failed all of its first {episodes.tried} episodes on {env!r}: check the expert")
    finally:
        bar.close()
        collector.shutdown()
        batched.close()
    elapsed = time.perf_counter() - start
    data, kept, tried, succeeded = episodes.tensordict(), episodes.kept, episodes.tried, episodes.succeeded
    metadata = {
        **request,
        "format": DATASET_FORMAT,
        "env_spec": spec.to_dict(),
        "state_dim": spec.state_dim,
        "action_dim": spec.action_dim,
        "action_low": list(spec.action_low),
        "action_high": list(spec.action_high),
        "num_transitions": kept,
        "episode_seeds": describe("collection", seed, np.unique(data["episode_seed"].numpy()).tolist()),
        "episodes_tried": tried,
        "episodes_kept": succeeded,
        "expert_success_rate": succeeded / max(tried, 1),
        "collection_seconds": elapsed,
        "transitions_per_second_kept": kept / max(elapsed, 1e-9),
        "library_versions": library_versions(),
    }
    with atomic_directory(target) as tmp:  # the old dataset survives until the new one is complete
        data.memmap(str(tmp / "tensors"))
        (tmp / METADATA).write_text(json.dumps(metadata, indent=2))
    log.info("collected %d transitions from %d/%d successful episodes in %.1fs -> %s", kept, succeeded, tried, elapsed, target)
    return target


# dataset field -> the collector batch's key (next/done and next/success decide what is kept)
BATCH_KEYS: dict[str, Any] = {"observation": "observation", "action": "action", "next_observation": ("next", "observation"),
                              "goal": "goal", "reward": ("next", "reward"), "episode_seed": "episode_seed"}
_FLOAT_FIELDS = ("observation", "action", "next_observation", "goal", "reward")
_SCALAR_FIELDS = ("reward", "episode_seed")  # [num_envs, T, 1] in the batch, [N] in the dataset


def _fields(batch: TensorDict) -> dict[str, np.ndarray]:
    return {k: batch[key].numpy()[..., 0] if k in _SCALAR_FIELDS else batch[key].numpy() for k, key in BATCH_KEYS.items()}


class SuccessfulEpisodes:
    """Rejection sampling (paper sec. 4.2) over a stream of collector batches: whole successful episodes.

    Each batch holds [num_envs, T] steps; an episode may span batches, so each env's unfinished
    episode is held until its done step, then kept if it succeeded and dropped otherwise. The last
    kept episode is cut so that exactly `num_transitions` are kept. Episodes are numbered in the order
    they were kept (the dataset's ``episode`` field)."""

    def __init__(self, num_envs: int, num_transitions: int) -> None:
        self.num_transitions = num_transitions
        self.kept = self.tried = self.succeeded = 0
        self._keep: dict[str, list[np.ndarray]] = {k: [] for k in (*BATCH_KEYS, "episode")}
        self._open: list[dict[str, list[np.ndarray]]] = [self._empty() for _ in range(num_envs)]

    @staticmethod
    def _empty() -> dict[str, list[np.ndarray]]:
        return {k: [] for k in BATCH_KEYS}

    @property
    def full(self) -> bool:
        return self.kept >= self.num_transitions

    def add(self, fields: dict[str, np.ndarray], done: np.ndarray, success: np.ndarray) -> None:
        """One batch: `fields` maps each of `BATCH_KEYS` to [num_envs, T, ...]; `done` / `success` are [num_envs, T]."""
        for i in range(len(self._open)):
            t0 = 0
            for t_end in [*np.flatnonzero(done[i]), done.shape[1] - 1]:
                if t_end < t0:
                    continue
                for k, parts in self._open[i].items():  # re-read: `_finish` opens a new episode
                    parts.append(fields[k][i, t0:t_end + 1])
                if done[i, t_end] and not self.full:
                    self._finish(i, bool(success[i, t_end]))
                t0 = t_end + 1

    def _finish(self, i: int, succeeded: bool) -> None:
        self.tried += 1
        if succeeded:
            self.succeeded += 1
            episode = {k: np.concatenate(v) for k, v in self._open[i].items()}
            n = min(len(episode["action"]), self.num_transitions - self.kept)
            for k, v in episode.items():
                self._keep[k].append(v[:n])
            self._keep["episode"].append(np.full(n, self.succeeded - 1, dtype=np.int64))
            self.kept += n
        self._open[i] = self._empty()

    def tensordict(self) -> TensorDict:
        """The kept transitions in the dataset's layout (floats as float32, ``next/observation`` nested)."""
        cat = {k: torch.from_numpy(np.concatenate(v)) for k, v in self._keep.items()}
        cat = {k: v.float() if k in _FLOAT_FIELDS else v for k, v in cat.items()}
        nxt = TensorDict({"observation": cat.pop("next_observation")}, batch_size=[self.kept])
        return TensorDict({**cat, "next": nxt}, batch_size=[self.kept])


from torchrl.collectors import Collector  # noqa: E402  (kept last: torchrl import is slow, only collection needs it)
