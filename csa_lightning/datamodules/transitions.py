"""TransitionDataModule: shuffled batches of expert (s, a, s_n) from a TensorDict memory-map.

The dataset (written by `csa_lightning.datamodules.collection`) stays on disk as a memory-map; each
batch is one fancy-indexed read (`__getitems__`), not B per-item calls. Train / val are split by
episode so validation measures generalisation to unseen episodes. Dimensions, action bounds and
normaliser statistics are known right after construction, so the CLI links them into the modules.
With `slowed_state_fraction` > 0 the training batches (never the validation ones) also show the
states a slower operator reaches (`csa_lightning.datamodules.slowed_states`).
"""

from __future__ import annotations

from functools import cached_property, partial
from pathlib import Path
from typing import Any, Callable

import lightning as L
import torch
from tensordict import TensorDict
from torch.utils.data import DataLoader, Dataset

from csa_lightning.datamodules.collection import read_metadata
from csa_lightning.datamodules.integrity import load_dataset
from csa_lightning.datamodules.slowed_states import KNOWN_GRIPPERS, check_fraction, resolve_velocity_dims, slow_down
from csa_lightning.envs import env_spec
from csa_lightning.nets import compute_stats
from csa_lightning.seeds import derived_seed
from csa_lightning.tasks import Task

Batch = dict[str, torch.Tensor]


class TransitionDataset(Dataset):
    """Rows `indices` of a transition TensorDict; a list of indices fetches a whole batch at once.
    `transform` (e.g. the training loader's slowed states) maps each fetched batch."""

    def __init__(self, data: TensorDict, indices: torch.Tensor, transform: Callable[[Batch], Batch] | None = None) -> None:
        self.data, self.indices, self.transform = data, indices, transform

    def __len__(self) -> int:
        return len(self.indices)

    def __getitems__(self, items: list[int]) -> dict[str, torch.Tensor]:
        rows = self.indices[torch.as_tensor(items, dtype=torch.long)]
        batch = self.data[rows]
        out = {"observation": batch["observation"], "action": batch["action"], "next_observation": batch["next", "observation"]}
        return self.transform(out) if self.transform is not None else out

    def __getitem__(self, item: int) -> dict[str, torch.Tensor]:
        return {k: v[0] for k, v in self.__getitems__([item]).items()}


def _identity(batch: Any) -> Any:
    return batch


class TransitionDataModule(L.LightningDataModule):
    def __init__(
        self,
        path: str,
        env: str | None = "lander",  # checked against the dataset's metadata (dims and bounds)
        batch_size: int = 4096,  # public CSA code
        val_fraction: float = 0.05,
        seed: int = 0,
        num_workers: int = 0,  # 2-core machines: loading in the main process is fastest
        env_kwargs: dict[str, Any] | None = None,  # default: those the dataset was collected with
        expert: str | None = None,  # default: the expert that collected the dataset
        expert_kwargs: dict[str, Any] | None = None,
        pilot_eps: dict[str, float] | None = None,  # the task's surrogate eps (the pipeline's evaluate.pilots)
        slowed_state_fraction: float = 0.0,  # share of training states slowed down (datamodules/slowed_states.py); 0: the data as collected
        velocity_dims: list[int] | None = None,  # which state entries are velocities (default: the env's known ones)
        slowed_gripper: bool = True,  # slowed states also hold the fingers at the slowed open command (envs in KNOWN_GRIPPERS)
    ) -> None:
        super().__init__()
        self.save_hyperparameters()
        self.path = Path(path)
        meta = read_metadata(self.path)
        if meta is None:
            raise FileNotFoundError(
                f"no dataset at {str(self.path)!r} (no metadata.json). Collect it first: "
                "`python -m csa_lightning collect --config <your pipeline config>`"
            )
        self.metadata = meta
        if env is not None:
            spec = env_spec(env, **(env_kwargs or {}))
            for key in ("state_dim", "action_dim"):
                if meta[key] != getattr(spec, key):
                    raise ValueError(
                        f"the dataset at {str(self.path)!r} has {key}={meta[key]} (env {meta['env']!r}) but env {env!r} "
                        f"has {key}={getattr(spec, key)}: collect a dataset for {env!r} or point data.path at one"
                    )
        if not 0.0 <= val_fraction < 1.0:
            raise ValueError(f"val_fraction must be in [0, 1), got {val_fraction}")
        self.slowed_state_fraction = check_fraction(slowed_state_fraction)
        self.velocity_dims = (
            resolve_velocity_dims(env or meta["env"], velocity_dims, int(meta["state_dim"])) if self.slowed_state_fraction > 0 else None
        )

    # --- facts linked into the modules --------------------------------------------------------
    @property
    def task(self) -> Task:
        """The task this data is for: the given env / expert (the pipeline passes its task record),
        else what the dataset's metadata records. The rollout callback reads it from here."""
        meta, hp = self.metadata, self.hparams
        env = hp.env or meta["env"]
        same_env = env == meta.get("env")
        env_kwargs = hp.env_kwargs if hp.env_kwargs is not None else (meta.get("env_kwargs") or {} if same_env else {})
        expert = hp.expert or (meta.get("expert") if same_env else None)
        if expert is None:
            raise ValueError(f"the dataset at {str(self.path)!r} is for env {meta.get('env')!r}: set data.expert for env {env!r}")
        same_expert = same_env and expert == meta.get("expert")
        expert_kwargs = hp.expert_kwargs if hp.expert_kwargs is not None else (meta.get("expert_kwargs") or {} if same_expert else {})
        return Task(env=env, env_kwargs=env_kwargs, expert=expert, expert_kwargs=expert_kwargs, eps=hp.pilot_eps)

    @property
    def state_dim(self) -> int:
        return int(self.metadata["state_dim"])

    @property
    def action_dim(self) -> int:
        return int(self.metadata["action_dim"])

    @property
    def action_bounds(self) -> tuple[list[float], list[float]]:
        return list(self.metadata["action_low"]), list(self.metadata["action_high"])

    @cached_property
    def data(self) -> TensorDict:
        """The checked tensors (no unpickling; sizes, rows, dims and finiteness, `integrity.load_dataset`)."""
        return load_dataset(self.path, self.metadata)

    @cached_property
    def split(self) -> tuple[torch.Tensor, torch.Tensor]:
        episodes = self.data["episode"].as_tensor() if hasattr(self.data["episode"], "as_tensor") else self.data["episode"]
        episodes = torch.as_tensor(episodes)
        ids = torch.unique(episodes)
        generator = torch.Generator().manual_seed(self.hparams.seed)
        ids = ids[torch.randperm(len(ids), generator=generator)]
        n_val = int(round(len(ids) * self.hparams.val_fraction))
        if self.hparams.val_fraction > 0:
            n_val = min(max(n_val, 1), len(ids) - 1)
        val_mask = torch.isin(episodes, ids[:n_val])
        return (~val_mask).nonzero().flatten(), val_mask.nonzero().flatten()

    @cached_property
    def normalizer_stats(self) -> dict[str, list[float]]:
        train = self.data[self.split[0]]
        low, high = self.action_bounds
        return compute_stats(train["observation"], train["action"], train["next", "observation"], low, high)

    # --- loaders ------------------------------------------------------------------------------
    def _loader(self, indices: torch.Tensor, shuffle: bool, transform: Callable[[Batch], Batch] | None = None) -> DataLoader:
        batch_size = min(self.hparams.batch_size, len(indices))
        return DataLoader(
            TransitionDataset(self.data, indices, transform),
            batch_size=batch_size,
            shuffle=shuffle,
            drop_last=shuffle,
            collate_fn=_identity,
            num_workers=self.hparams.num_workers,
            persistent_workers=self.hparams.num_workers > 0,
        )

    def train_dataloader(self) -> DataLoader:
        return self._loader(self.split[0], shuffle=True, transform=self._slowed_states())

    def _slowed_states(self) -> Callable[[Batch], Batch] | None:
        """The training batches' slowed states (validation sees the data as collected); their own
        generator, so that the shuffle and the models draw what they draw without them."""
        if self.velocity_dims is None:
            return None
        generator = torch.Generator().manual_seed(derived_seed("slowed_states", self.hparams.seed))
        gripper = KNOWN_GRIPPERS.get(self.hparams.env or self.metadata["env"]) if self.hparams.slowed_gripper else None
        return partial(slow_down, dims=self.velocity_dims, fraction=self.slowed_state_fraction, generator=generator, gripper=gripper)

    def val_dataloader(self) -> DataLoader:
        if len(self.split[1]) == 0:
            return []
        return self._loader(self.split[1], shuffle=False)
