"""Small builders shared by the tests: tiny datasets and tiny trained checkpoints."""

from __future__ import annotations

from pathlib import Path

import lightning as L
import torch

from csa_lightning.modules import ConsistencyStudent, EDMTeacher, ForwardModel


class RandomTransitions(L.LightningDataModule):
    """Any batch of state / action / next-state tensors: what a user's own DataModule yields."""

    def __init__(self, state_dim: int = 4, action_dim: int = 2, n: int = 2048, batch_size: int = 256) -> None:
        super().__init__()
        g = torch.Generator().manual_seed(0)
        self.s = torch.randn(n, state_dim, generator=g)
        self.a = torch.tanh(self.s[:, :action_dim] + 0.1 * torch.randn(n, action_dim, generator=g))
        self.sn = self.s + 0.1 * torch.cat([self.a, torch.zeros(n, state_dim - action_dim)], 1)
        self.batch_size = batch_size

    def train_dataloader(self):
        data = [dict(observation=s, action=a, next_observation=sn) for s, a, sn in zip(self.s, self.a, self.sn)]
        return torch.utils.data.DataLoader(data, batch_size=self.batch_size, shuffle=True)


def quick_trainer(steps: int) -> L.Trainer:
    return L.Trainer(max_steps=steps, logger=False, enable_checkpointing=False, enable_progress_bar=False, enable_model_summary=False)


def tiny_checkpoints(root: Path, state_dim: int = 4, action_dim: int = 2, steps: int = 20) -> dict[str, str]:
    """Teacher, forward model and student checkpoints trained for a few steps on random data."""
    data = RandomTransitions(state_dim, action_dim)
    paths = {k: str(root / f"{k}.ckpt") for k in ("teacher", "forward", "student")}
    teacher = EDMTeacher(state_dim, action_dim, hidden_dim=32)
    trainer = quick_trainer(steps)
    trainer.fit(teacher, data)
    trainer.save_checkpoint(paths["teacher"])
    forward = ForwardModel(state_dim, action_dim, hidden_dim=32)
    trainer = quick_trainer(steps)
    trainer.fit(forward, data)
    trainer.save_checkpoint(paths["forward"])
    student = ConsistencyStudent(paths["teacher"], paths["forward"])
    trainer = quick_trainer(steps)
    trainer.fit(student, data)
    trainer.save_checkpoint(paths["student"])
    return paths
