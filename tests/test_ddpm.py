"""The DDPM baseline: schedule, q(x_k | x_0), partial diffusion, NFE accounting, training + checkpoint."""

from __future__ import annotations

import math

import lightning as L
import numpy as np
import pytest
import torch
from torch.utils.data import DataLoader, Dataset

from csa_lightning.copilots.ddpm import DDPMCopilot
from csa_lightning.copilots.teacher import TeacherCopilot
from csa_lightning.diffusion import ddpm, edm
from csa_lightning.modules.ddpm import DDPMBaseline, build_eps_net
from csa_lightning.modules.forward_model import build_forward_predictor
from csa_lightning.modules.teacher import build_denoiser
from csa_lightning.nets import Normalizer

torch.set_num_threads(1)
S, A = 8, 2


def count_calls(module: torch.nn.Module) -> list:
    calls: list = []
    module.register_forward_hook(lambda mod, args, out: calls.append(args))
    return calls


# --- schedule and q(x_k | x_0) ----------------------------------------------------------------
def test_sigmoid_schedule_endpoints_and_cumprod():
    sched = ddpm.make_schedule()  # predecessor defaults: K 50, beta 1e-4 .. 0.26, sigmoid
    assert sched.num_steps == 50 and sched.betas.shape == (50,) and sched.alphas_cumprod.shape == (51,)
    sig = lambda v: 1.0 / (1.0 + math.exp(-v))  # noqa: E731
    assert sched.beta(1) == pytest.approx(sig(-6.0) * (0.26 - 1e-4) + 1e-4, rel=1e-12)
    assert sched.beta(50) == pytest.approx(sig(6.0) * (0.26 - 1e-4) + 1e-4, rel=1e-12)
    assert bool((sched.betas[1:] > sched.betas[:-1]).all())
    assert float(sched.alphas_cumprod[0]) == 1.0
    for k in (1, 2, 19, 24, 50):
        assert float(sched.alphas_cumprod[k]) == pytest.approx(float(torch.prod(1.0 - sched.betas[:k])), rel=1e-12)
    assert bool((sched.alphas_cumprod[1:] < sched.alphas_cumprod[:-1]).all())
    assert 0.0 < float(sched.alphas_cumprod[-1]) < 1e-3  # level K is nearly pure noise
    assert sched.reverse_coefficients(24) == pytest.approx(
        (1 / math.sqrt(1 - sched.beta(24)), sched.beta(24) / math.sqrt(1 - float(sched.alphas_cumprod[24])), math.sqrt(sched.beta(24)))
    )
    with pytest.raises(ValueError):
        ddpm.make_betas(10, 0.3, 0.2)


def test_forward_steps_matches_predecessor():
    assert ddpm.forward_steps(0.4, 50) == 19  # predecessor: gamma 0.4 -> k = 19
    assert ddpm.forward_steps(24 / 49, 50) == 24  # paper's lander NFE (no round-down to 23)
    assert ddpm.forward_steps(0.5, 50) == 24
    assert ddpm.forward_steps(0.0, 50) == 0 and ddpm.forward_steps(1.0, 50) == 49
    with pytest.raises(ValueError):
        ddpm.forward_steps(1.5, 50)


def test_q_sample_level_zero_returns_input_exactly():
    sched = ddpm.make_schedule()
    x0, noise = torch.randn(5, S + A), torch.randn(5, S + A)
    assert torch.equal(ddpm.q_sample(x0, 0, noise, sched), x0)
    assert torch.equal(ddpm.q_sample(x0, torch.zeros(5, dtype=torch.long), noise, sched), x0)
    # and partial diffusion at k = 0 takes no model call and returns the action part unchanged
    calls = []
    out = ddpm.partial_diffusion(lambda x, t: calls.append(1) or torch.zeros_like(x), x0, slice(0, S), 0, sched)
    assert torch.equal(out, x0[:, S:]) and not calls


def test_q_sample_matches_closed_form_and_sequential_noising():
    sched = ddpm.make_schedule()
    x0, noise = torch.randn(4, S + A, dtype=torch.float64), torch.randn(4, S + A, dtype=torch.float64)
    for k in (1, 10, 24, 50):
        ab = float(sched.alphas_cumprod[k])
        torch.testing.assert_close(ddpm.q_sample(x0, k, noise, sched), math.sqrt(ab) * x0 + math.sqrt(1 - ab) * noise)
    ks = torch.tensor([0, 1, 24, 50])
    batched = ddpm.q_sample(x0, ks, noise, sched)
    for i, k in enumerate(ks.tolist()):
        torch.testing.assert_close(batched[i], ddpm.q_sample(x0[i : i + 1], k, noise[i : i + 1], sched)[0])
    # q(x_k | x_0) in closed form == k single noising steps x_i = sqrt(1 - beta_i) x_{i-1} + sqrt(beta_i) z
    g = torch.Generator().manual_seed(0)
    n, k = 200_000, 19
    start = torch.full((n, 1), 0.7, dtype=torch.float64)
    x = start.clone()
    for i in range(1, k + 1):
        x = math.sqrt(1 - sched.beta(i)) * x + math.sqrt(sched.beta(i)) * torch.randn(x.shape, generator=g, dtype=torch.float64)
    closed = ddpm.q_sample(start, k, torch.randn(start.shape, generator=g, dtype=torch.float64), sched)
    ab = float(sched.alphas_cumprod[k])
    for sample in (x, closed):
        assert float(sample.mean()) == pytest.approx(0.7 * math.sqrt(ab), abs=5e-3)
        assert float(sample.var()) == pytest.approx(1 - ab, abs=5e-3)


def test_reverse_step_formula_and_state_replacement():
    sched = ddpm.make_schedule()
    x = torch.randn(3, S + A)
    eps = torch.randn(3, S + A)
    seen = []

    def model(x_in, t):
        seen.append(t.clone())
        return eps

    out = ddpm.reverse_step(model, x, 24, sched, add_noise=False)
    b, ab = sched.beta(24), float(sched.alphas_cumprod[24])
    torch.testing.assert_close(out, (x - b / math.sqrt(1 - ab) * eps) / math.sqrt(1 - b))
    assert torch.equal(seen[0], torch.full((3,), 23))  # the network sees the 0-based step index k - 1
    # fresh noise comes from the generator: same seed -> same sample
    g1, g2 = torch.Generator().manual_seed(3), torch.Generator().manual_seed(3)
    torch.testing.assert_close(ddpm.reverse_step(model, x, 5, sched, g1), ddpm.reverse_step(model, x, 5, sched, g2))
    # partial diffusion: the state columns the model sees are always the true state; k calls, levels k..1
    state_in, steps = [], []

    def recording(x_in, t):
        state_in.append(x_in[:, :S].clone())
        steps.append(int(t[0]))
        return torch.zeros_like(x_in)

    x0 = torch.randn(3, S + A)
    out = ddpm.partial_diffusion(recording, x0, slice(0, S), 7, sched, torch.Generator().manual_seed(0))
    assert out.shape == (3, A)
    assert steps == [6, 5, 4, 3, 2, 1, 0]
    assert all(torch.equal(s, x0[:, :S]) for s in state_in)


# --- NFE accounting ---------------------------------------------------------------------------
def small_ddpm_copilot(seed: int = 0, num_steps: int = 50) -> DDPMCopilot:
    cfg = {"state_dim": S, "action_dim": A, "num_steps": num_steps, "beta_schedule": "sigmoid", "beta_min": 1e-4, "beta_max": 0.26, "hidden_dim": 16, "num_layers": 3}
    return DDPMCopilot(build_eps_net(cfg), Normalizer(S, A), ddpm.make_schedule(num_steps), seed=seed)


def test_ddpm_copilot_nfe_equals_network_calls():
    copilot = small_ddpm_copilot()
    calls = count_calls(copilot.net)
    s, a = np.random.randn(4, S).astype(np.float32), np.random.uniform(-1, 1, (4, A)).astype(np.float32)
    for alpha in (0.0, 0.01, 0.1, 0.4, 24 / 49, 1.0):
        calls.clear()
        out = copilot.act(s, a, alpha)
        assert out.shape == a.shape and np.isfinite(out).all()
        assert len(calls) == copilot.nfe(alpha) == ddpm.forward_steps(alpha, 50)
    assert copilot.nfe(24 / 49) == 24 and copilot.nfe(0.4) == 19
    np.testing.assert_array_equal(copilot.act(s, a, 0.0), a)  # alpha 0: the user's action
    # reseeding makes its fresh noise reproducible
    copilot.reseed(5)
    first = copilot.act(s, a, 0.4)
    copilot.reseed(5)
    np.testing.assert_array_equal(copilot.act(s, a, 0.4), first)
    assert not np.array_equal(copilot.act(s, a, 0.4), first)


def test_teacher_copilot_nfe_equals_denoiser_calls():
    d = {"state_dim": S, "action_dim": A, "hidden_dim": 16, "num_layers": 2, "sigma_min": edm.SIGMA_MIN, "sigma_max": edm.SIGMA_MAX, "sigma_data": edm.SIGMA_DATA, "rho": edm.RHO}
    forward = build_forward_predictor({"state_dim": S, "action_dim": A, "hidden_dim": 16, "num_layers": 2})
    s, a = np.random.randn(3, S).astype(np.float32), np.random.uniform(-1, 1, (3, A)).astype(np.float32)
    for dagger in (False, True):
        copilot = TeacherCopilot(build_denoiser(d, boundary_condition=False), Normalizer(S, A), edm.SIGMA_MIN, edm.SIGMA_MAX, edm.RHO, steps=18, forward_model=forward, dagger=dagger)
        calls, fwd_calls = count_calls(copilot.denoiser), count_calls(copilot.forward_model)
        for alpha in (0.0, 0.05, 0.3, 20 / 29, 1.0):
            calls.clear()
            fwd_calls.clear()
            out = copilot.act(s, a, alpha)
            assert out.shape == a.shape and np.isfinite(out).all()
            assert len(calls) == copilot.nfe(alpha), (dagger, alpha)
            assert len(fwd_calls) == copilot.extra_calls(alpha) == int(dagger and alpha > 0)
            sig = copilot.sigmas(alpha) if alpha > 0 else None
            if sig is not None:
                assert sig[0] == pytest.approx(edm.alpha_to_sigma(alpha)) and sig[-1] == 0.0
                assert copilot.nfe(alpha) == edm.heun_nfe(len(sig)) == 2 * (len(sig) - 1) - 1
        assert copilot.nfe(1.0) == 2 * 18 - 1  # the full 18-level grid


# --- training with a plain Trainer, checkpoint -> copilot -------------------------------------
class Transitions(Dataset):
    def __init__(self, n: int, seed: int) -> None:
        g = torch.Generator().manual_seed(seed)
        self.s = torch.randn(n, S, generator=g)
        self.a = torch.tanh(self.s[:, :A] + 0.1 * torch.randn(n, A, generator=g))
        self.sn = self.s + 0.05 * torch.randn(n, S, generator=g)

    def __len__(self) -> int:
        return len(self.s)

    def __getitem__(self, i):
        return {"observation": self.s[i], "action": self.a[i], "next_observation": self.sn[i]}


class TinyDataModule(L.LightningDataModule):
    action_bounds = ([-1.0] * A, [1.0] * A)  # the env's bounds: a self-fitting normaliser takes them from here

    def train_dataloader(self):
        return DataLoader(Transitions(256, 0), batch_size=64, shuffle=True)

    def val_dataloader(self):
        return DataLoader(Transitions(64, 1), batch_size=64)


def test_ddpm_baseline_trains_and_checkpoint_loads_into_copilot(tmp_path):
    torch.manual_seed(0)
    model = DDPMBaseline(S, A, hidden_dim=32)
    trainer = L.Trainer(
        max_steps=8, accelerator="cpu", devices=1, logger=False, enable_checkpointing=False, enable_progress_bar=False,
        enable_model_summary=False, gradient_clip_val=1.0, limit_val_batches=1, num_sanity_val_steps=0,
    )
    trainer.fit(model, datamodule=TinyDataModule())
    metrics = trainer.callback_metrics
    assert "losses/ddpm" in metrics and torch.isfinite(metrics["losses/ddpm"])
    assert "val/loss" in metrics and torch.isfinite(metrics["val/loss"])
    assert bool(model.normalizer.fitted)
    path = tmp_path / "ddpm.ckpt"
    trainer.save_checkpoint(path)
    raw = torch.load(path, map_location="cpu", weights_only=True)
    assert raw["csa"]["kind"] == "ddpm_baseline" and raw["csa"]["ddpm"]["num_steps"] == 50
    copilot = DDPMCopilot.from_checkpoint(path, seed=1)
    assert (copilot.state_dim, copilot.action_dim, copilot.num_steps) == (S, A, 50)
    torch.testing.assert_close(copilot.normalizer.state_mean, model.normalizer.state_mean)
    batch = Transitions(5, 2)
    out = copilot.act(batch.s.numpy(), batch.a.numpy(), 0.4)
    assert out.shape == (5, A) and np.isfinite(out).all()
    assert (out >= -1).all() and (out <= 1).all()  # clipped to the env's action bounds
    single = copilot.act(batch.s[0], batch.a[0], 0.4)  # one state, torch in -> torch out
    assert isinstance(single, torch.Tensor) and single.shape == (A,)
    with pytest.raises(ValueError, match="holds a 'ddpm_baseline' model"):
        TeacherCopilot.from_checkpoint(path)  # the wrong kind of checkpoint says what it holds
