"""The copilot API: act() shapes and types, alpha semantics, checkpoint self-containment, bad input."""

import numpy as np
import pytest
import torch

from csa_lightning import CSACopilot
from csa_lightning.modules import EDMTeacher
from helpers import RandomTransitions, quick_trainer, tiny_checkpoints


@pytest.fixture(scope="module")
def ckpts(tmp_path_factory):
    return tiny_checkpoints(tmp_path_factory.mktemp("ckpt"))


def test_checkpoints_load_weights_only_and_are_self_contained(ckpts):
    for path in ckpts.values():
        checkpoint = torch.load(path, weights_only=True)
        assert checkpoint["csa"]["state_dim"] == 4 and checkpoint["csa"]["action_dim"] == 2
    state = torch.load(ckpts["student"], weights_only=True)["state_dict"]
    for key in ("normalizer.state_mean", "normalizer.action_low", "normalizer.action_high", "target.module.net.out.2.weight", "forward_model.net.net.0.weight"):
        assert key in state, key


def test_act_numpy_and_torch_single_and_batch(ckpts):
    copilot = CSACopilot.from_checkpoint(ckpts["student"])
    rng = np.random.default_rng(0)
    s, a = rng.normal(size=(5, 4)).astype(np.float32), rng.uniform(-1, 1, size=(5, 2)).astype(np.float32)
    out = copilot.act(s, a, 0.5)
    assert isinstance(out, np.ndarray) and out.shape == (5, 2) and out.dtype == np.float32
    single = copilot.act(s[0], a[0], 0.5)
    assert single.shape == (2,)
    np.testing.assert_allclose(single, out[0], atol=1e-5)
    out_t = copilot.act(torch.from_numpy(s), torch.from_numpy(a), 0.5)
    assert isinstance(out_t, torch.Tensor) and out_t.shape == (5, 2)
    np.testing.assert_allclose(out_t.numpy(), out, atol=1e-6)


def test_alpha_zero_is_identity_and_output_is_within_bounds(ckpts):
    for dagger in (False, True):
        copilot = CSACopilot.from_checkpoint(ckpts["student"], dagger=dagger)
        a = torch.tensor([[0.3, -0.9], [5.0, -5.0]])
        s = torch.randn(2, 4)
        assert torch.equal(copilot.act(s, a, 0.0), a)
        out = copilot.act(s, a, 1.0)
        low, high = copilot.normalizer.action_low, copilot.normalizer.action_high
        assert torch.all(out >= low) and torch.all(out <= high)
        assert copilot.nfe(0.7) == 1 and copilot.extra_calls(0.7) == int(dagger)


def test_bad_inputs_raise_clear_errors(ckpts):
    copilot = CSACopilot.from_checkpoint(ckpts["student"])
    s, a = np.zeros((3, 4), np.float32), np.zeros((3, 2), np.float32)
    bad = a.copy()
    bad[1, 0] = np.nan
    with pytest.raises(ValueError, match="NaN"):
        copilot.act(s, bad, 0.5)
    with pytest.raises(ValueError, match=r"user_action must have shape \[2\]"):
        copilot.act(s, np.zeros((3, 3), np.float32), 0.5)
    with pytest.raises(ValueError, match="state must have shape"):
        copilot.act(np.zeros((3, 5), np.float32), a, 0.5)
    with pytest.raises(ValueError, match="batch size"):
        copilot.act(s[:2], a, 0.5)
    with pytest.raises(ValueError, match="alpha"):
        copilot.act(s, a, 1.5)


def test_missing_or_wrong_checkpoint_errors(ckpts, tmp_path):
    with pytest.raises(FileNotFoundError, match="checkpoint not found"):
        CSACopilot.from_checkpoint(tmp_path / "nope.ckpt")
    with pytest.raises(ValueError, match="expected a 'consistency_student'"):
        CSACopilot.from_checkpoint(ckpts["teacher"])
    from csa_lightning.modules import ConsistencyStudent

    with pytest.raises(FileNotFoundError, match="Train the edm_teacher stage first"):
        ConsistencyStudent(teacher_checkpoint=str(tmp_path / "missing.ckpt"))


def test_teacher_trains_with_a_plain_trainer_and_users_datamodule(tmp_path):
    """Reuse: no CLI, no project config, the normaliser is fitted from the user's data."""
    data = RandomTransitions(state_dim=6, action_dim=3)
    teacher = EDMTeacher(state_dim=6, action_dim=3, hidden_dim=32)
    assert not bool(teacher.normalizer.fitted)
    trainer = quick_trainer(30)
    trainer.fit(teacher, data)
    assert trainer.global_step == 30 and bool(teacher.normalizer.fitted)
    torch.testing.assert_close(teacher.normalizer.state_mean, data.s.mean(0), atol=0.1, rtol=0)
    path = tmp_path / "t.ckpt"
    trainer.save_checkpoint(path)
    denoiser, normalizer, meta = EDMTeacher.denoiser_from_checkpoint(str(path))
    assert meta["denoiser"]["state_dim"] == 6 and bool(normalizer.fitted)


def test_batch_with_wrong_dims_is_rejected():
    teacher = EDMTeacher(state_dim=4, action_dim=2, hidden_dim=16)
    batch = dict(observation=torch.zeros(8, 5), action=torch.zeros(8, 2), next_observation=torch.zeros(8, 5))
    with pytest.raises(ValueError, match="state_dim / action_dim"):
        teacher.check_batch(batch)
