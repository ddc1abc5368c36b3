"""Any `BatchedEnv` as a TorchRL `EnvBase`, so TorchRL collectors can drive every task.

Episode seeds are drawn in order from one named stream of `csa_lightning.seeds` (``"collection"``
for expert data, ``"rl_train"`` for RL training), so no two consumers ever replay each other's
episodes; a resumed run continues its stream with `seed_episodes(seed, first_episode)`. Outcome flags
(`success`, `crash`, `timeout`) are part of the observation spec so they reach the collected data.
"""

from __future__ import annotations

from typing import Any

import numpy as np
import torch
from tensordict import TensorDict, TensorDictBase
from torchrl.data import Bounded, Categorical, Composite, Unbounded
from torchrl.envs import EnvBase

from csa_lightning.envs.base import BatchedEnv
from csa_lightning.seeds import episode_seeds

OUTCOME_KEYS = ("success", "crash", "timeout")


class TorchRLBatchedEnv(EnvBase):
    """`env` behind TorchRL's env API; episode k of its life gets episode k of `stream` for `seed`."""

    def __init__(self, env: BatchedEnv, seed: int = 0, stream: str = "collection") -> None:
        super().__init__(batch_size=torch.Size([env.num_envs]), device="cpu")
        self.env = env
        self.spec_info = env.spec
        self.stream = stream
        b, sp = env.num_envs, env.spec
        self.seed_episodes(seed)
        self._obs_keys: list[str] | None = None
        # only to discover the observation keys and sizes: the seeds the first reset will take
        probe = env.reset(episode_seeds(stream, self._pipeline_seed, b, first=self._next_episode))
        self._obs_keys = list(probe.keys())
        obs_specs: dict[str, Any] = {
            k: Unbounded(shape=(b, v.shape[-1]), dtype=torch.float32) for k, v in probe.items()
        }
        obs_specs.update({k: Categorical(2, shape=(b, 1), dtype=torch.bool) for k in OUTCOME_KEYS})
        obs_specs["episode_seed"] = Unbounded(shape=(b, 1), dtype=torch.int64)
        self.observation_spec = Composite(obs_specs, shape=(b,))
        self.action_spec = Bounded(
            low=torch.tensor(sp.action_low, dtype=torch.float32).expand(b, sp.action_dim),
            high=torch.tensor(sp.action_high, dtype=torch.float32).expand(b, sp.action_dim),
            shape=(b, sp.action_dim),
            dtype=torch.float32,
        )
        self.reward_spec = Unbounded(shape=(b, 1), dtype=torch.float32)
        self._episode_seeds = np.zeros(b, dtype=np.int64)

    def seed_episodes(self, seed: int, first_episode: int = 0) -> None:
        """Draw the next episodes from episode `first_episode` of this env's stream for pipeline seed
        `seed` on (a resumed run passes the episodes it already used, so none is replayed)."""
        try:  # checks the seed and that the stream has an episode left (seeds.py owns the layout)
            episode_seeds(self.stream, seed, 1, first=first_episode)
        except (TypeError, ValueError) as err:
            raise ValueError(f"episode seeds must stay in [0, 2**32) (csa_lightning/seeds.py): {err}") from None
        self._pipeline_seed, self._next_episode = int(seed), int(first_episode)

    def _take_seeds(self, n: int) -> list[int]:
        seeds = episode_seeds(self.stream, self._pipeline_seed, n, first=self._next_episode)
        self._next_episode += n
        return seeds

    def _pack(self, obs: dict[str, np.ndarray], info: dict[str, np.ndarray] | None) -> TensorDict:
        b = self.env.num_envs
        out = {k: torch.as_tensor(obs[k], dtype=torch.float32) for k in self._obs_keys}
        for k in OUTCOME_KEYS:
            flag = info[k] if info is not None else np.zeros(b, dtype=bool)
            out[k] = torch.as_tensor(np.asarray(flag, dtype=bool)).reshape(b, 1)
        out["episode_seed"] = torch.as_tensor(self._episode_seeds.copy()).reshape(b, 1)
        return TensorDict(out, batch_size=[b])

    def _reset(self, tensordict: TensorDictBase | None = None, **kwargs: Any) -> TensorDictBase:
        b = self.env.num_envs
        mask = None
        if tensordict is not None and "_reset" in tensordict.keys():
            mask = tensordict["_reset"].reshape(b).cpu().numpy().astype(bool)
        if mask is None or mask.all():
            seeds = self._take_seeds(b)
            obs = self.env.reset(seeds)
            self._episode_seeds[:] = seeds
        else:
            idx = np.flatnonzero(mask)
            seeds = self._take_seeds(len(idx))
            obs = self.env.reset(seeds, indices=idx.tolist())
            self._episode_seeds[idx] = seeds
        td = self._pack(obs, None)
        td.set("done", torch.zeros(b, 1, dtype=torch.bool))
        td.set("terminated", torch.zeros(b, 1, dtype=torch.bool))
        td.set("truncated", torch.zeros(b, 1, dtype=torch.bool))
        return td

    def _step(self, tensordict: TensorDictBase) -> TensorDictBase:
        b = self.env.num_envs
        obs, reward, done, info = self.env.step(tensordict["action"].cpu().numpy())
        td = self._pack(obs, info)
        done_t = torch.as_tensor(np.asarray(done, dtype=bool)).reshape(b, 1)
        timeout = torch.as_tensor(np.asarray(info["timeout"], dtype=bool)).reshape(b, 1)
        td.set("reward", torch.as_tensor(reward, dtype=torch.float32).reshape(b, 1))
        td.set("done", done_t)
        td.set("terminated", done_t & ~timeout)
        td.set("truncated", timeout)
        return td

    def _set_seed(self, seed: int | None) -> None:
        if seed is not None:
            self.seed_episodes(int(seed))
