"""On a few 2-D points the teacher learns the closed-form optimal denoiser (paper app., EDM app.)
and the one-step student flashes a perturbed point back to its nearest point."""

import lightning as L
import pytest
import torch

from csa_lightning.modules import ConsistencyStudent, EDMTeacher

POINTS = torch.tensor([[-0.8, -0.8], [0.8, 0.8], [0.8, -0.8]])


class PointsData(L.LightningDataModule):
    """Any tensors of state / action / next state will do: the state is constant here."""

    def __init__(self, n: int = 8192, batch_size: int = 256) -> None:
        super().__init__()
        g = torch.Generator().manual_seed(0)
        self.action = POINTS[torch.randint(0, len(POINTS), (n,), generator=g)]
        self.state = torch.zeros(n, 2)
        self.next_state = self.state + 0.01 * torch.randn(n, 2, generator=g)
        self.batch_size = batch_size

    def train_dataloader(self):
        tensors = dict(observation=self.state, action=self.action, next_observation=self.next_state)

        class Batched(torch.utils.data.Dataset):  # one fancy-indexed read per batch
            def __len__(self):
                return len(tensors["action"])

            def __getitems__(self, idx):
                return {k: v[idx] for k, v in tensors.items()}

        return torch.utils.data.DataLoader(Batched(), batch_size=self.batch_size, shuffle=True, collate_fn=lambda b: b)


def optimal_denoiser(x: torch.Tensor, sigma: float, points: torch.Tensor) -> torch.Tensor:
    """Paper app. eq.: softmax-weighted mean of the data points."""
    logits = -((x[:, None] - points[None]) ** 2).sum(-1) / (2 * sigma**2)
    return torch.softmax(logits, dim=1) @ points


@pytest.fixture(scope="module")
def trained(tmp_path_factory):
    torch.manual_seed(0)
    root = tmp_path_factory.mktemp("toy")
    teacher = EDMTeacher(state_dim=2, action_dim=2, hidden_dim=128, lr=2e-3, cosine_schedule=False)
    trainer = L.Trainer(max_steps=1200, logger=False, enable_checkpointing=False, enable_progress_bar=False, enable_model_summary=False)
    trainer.fit(teacher, PointsData())
    path = str(root / "teacher.ckpt")
    trainer.save_checkpoint(path)
    student = ConsistencyStudent(teacher_checkpoint=path, lr=1e-3, cosine_schedule=False)
    trainer = L.Trainer(max_steps=1500, logger=False, enable_checkpointing=False, enable_progress_bar=False, enable_model_summary=False)
    trainer.fit(student, PointsData())
    return teacher.eval(), student.eval()


@pytest.mark.parametrize("sigma", [0.2, 0.5, 1.0])
def test_teacher_approaches_the_closed_form_optimum(trained, sigma):
    teacher, _ = trained
    n = teacher.normalizer
    points = n.normalize_action(POINTS)
    g = torch.Generator().manual_seed(1)
    x = points[torch.arange(30) % 3] + sigma * torch.randn(30, 2, generator=g)
    with torch.no_grad():
        denoised = teacher.denoiser(x, torch.full((30,), sigma), torch.zeros(30, 2))
    err = (denoised - optimal_denoiser(x, sigma, points)).norm(dim=-1)
    scale = (x - optimal_denoiser(x, sigma, points)).norm(dim=-1)  # what the identity would get wrong
    assert err.mean() < 0.15, f"mean error {err.mean():.3f} at sigma={sigma}"
    assert err.mean() < 0.25 * scale.mean()  # far closer to the optimum than doing nothing


def test_student_maps_perturbed_point_to_nearest_point_in_one_step(trained):
    _, student = trained
    copilot = student.as_copilot(dagger=False)
    g = torch.Generator().manual_seed(2)
    target = POINTS[torch.arange(30) % 3]
    user = target + 0.15 * torch.randn(30, 2, generator=g)
    state = torch.zeros(30, 2)
    out = copilot.act(state, user, alpha=0.5)  # sigma ~ 1.2 in normalised action units
    nearest = POINTS[torch.cdist(user, POINTS).argmin(1)]
    dist_to_nearest = (out - nearest).norm(dim=-1)
    assert (dist_to_nearest < 0.2).float().mean() >= 0.9, dist_to_nearest
    assert dist_to_nearest.mean() < (user - nearest).norm(dim=-1).mean()  # it moved towards the data
    assert copilot.nfe(0.5) == 1
