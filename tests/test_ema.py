"""EMAs of weights (issue 14's EMA levers): the student's target network follows the schedule it was
given, and a teacher trained with an EMA hands its averaged weights, not the last ones, to the student."""

import math

import lightning as L
import pytest
import torch

from csa_lightning.modules import ConsistencyStudent, EDMTeacher, ForwardModel
from csa_lightning.modules.student import target_ema_decay
from tests.helpers import RandomTransitions, quick_trainer


def test_fixed_schedule_is_constant_and_exp_decay_falls_from_base_to_base_over_e():
    assert [target_ema_decay(0.95, "fixed", s, 100) for s in (0, 50, 100)] == [0.95] * 3
    decays = [target_ema_decay(0.999, "exp_decay", s, 100) for s in range(0, 101)]
    assert decays[0] == 0.999 and decays[-1] == pytest.approx(0.999 / math.e)
    assert all(a > b for a, b in zip(decays, decays[1:]))
    assert target_ema_decay(0.999, "exp_decay", 150, 100) == decays[-1]  # past the end: stays at the last value


def test_bad_schedule_names_and_runs_without_an_end_are_refused(tmp_path):
    with pytest.raises(ValueError, match="exp_decay"):
        target_ema_decay(0.9, "cosine", 0, 10)
    with pytest.raises(ValueError, match="finite run"):
        target_ema_decay(0.9, "exp_decay", 0, 0)
    teacher = EDMTeacher(4, 2, hidden_dim=16)
    path = str(tmp_path / "teacher.ckpt")
    trainer = quick_trainer(1)
    trainer.fit(teacher, RandomTransitions())
    trainer.save_checkpoint(path)
    with pytest.raises(ValueError, match="target_ema_schedule"):
        ConsistencyStudent(path, target_ema_schedule="cosine")
    with pytest.raises(ValueError, match="target_ema must be in"):
        ConsistencyStudent(path, target_ema=1.0)


class RecordStudent(L.Callback):
    """The student's weights after each optimiser step, before the module updates its target."""

    def __init__(self) -> None:
        self.steps: list[tuple[int, list[torch.Tensor]]] = []

    def on_train_batch_end(self, trainer, module, outputs, batch, batch_idx):
        self.steps.append((module.global_step, [p.detach().clone() for p in module.student.parameters()]))


def test_exp_decay_target_is_the_scheduled_average_of_the_students_weights(tmp_path):
    torch.manual_seed(0)
    data = RandomTransitions()
    paths = {k: str(tmp_path / f"{k}.ckpt") for k in ("teacher", "forward")}
    for key, module in (("teacher", EDMTeacher(4, 2, hidden_dim=16)), ("forward", ForwardModel(4, 2, hidden_dim=16))):
        trainer = quick_trainer(2)
        trainer.fit(module, data)
        trainer.save_checkpoint(paths[key])
    student = ConsistencyStudent(paths["teacher"], paths["forward"], target_ema=0.9, target_ema_schedule="exp_decay", lr=1e-2)
    record = RecordStudent()
    steps = 6
    L.Trainer(max_steps=steps, logger=False, enable_checkpointing=False, enable_progress_bar=False,
              enable_model_summary=False, callbacks=[record]).fit(student, data)
    assert [s for s, _ in record.steps] == list(range(1, steps + 1))
    expected = [p.clone() for p in record.steps[0][1]]  # AveragedModel copies the first weights it sees
    for step, weights in record.steps[1:]:
        mu = 0.9 * math.exp(-step / steps)
        expected = [mu * e + (1 - mu) * w for e, w in zip(expected, weights)]
    target = list(student.target.module.parameters())
    for got, want in zip(target, expected):
        torch.testing.assert_close(got, want, rtol=1e-5, atol=1e-6)
    assert not all(torch.allclose(t, w) for t, w in zip(target, record.steps[-1][1]))  # an average, not the last weights


def test_teacher_with_an_ema_deploys_the_averaged_weights_and_without_one_the_trained_ones(tmp_path):
    torch.manual_seed(0)
    data = RandomTransitions()
    loaded = {}
    for decay in (0.0, 0.9):
        teacher = EDMTeacher(4, 2, hidden_dim=16, ema_decay=decay, lr=1e-2)
        trainer = quick_trainer(6)
        trainer.fit(teacher, data)
        path = str(tmp_path / f"teacher_{decay}.ckpt")
        trainer.save_checkpoint(path)
        denoiser, _, meta = EDMTeacher.denoiser_from_checkpoint(path)
        loaded[decay] = (teacher, denoiser, meta)
    teacher, denoiser, meta = loaded[0.0]
    assert meta["teacher_weights"] == "online" and teacher.deployed() is teacher.denoiser
    for got, want in zip(denoiser.state_dict().values(), teacher.denoiser.state_dict().values()):
        torch.testing.assert_close(got, want, rtol=0, atol=0)
    teacher, denoiser, meta = loaded[0.9]
    assert meta["teacher_weights"] == "ema" and teacher.deployed() is teacher.denoiser_ema.module
    assert int(teacher.denoiser_ema.n_averaged) == 6
    for got, want in zip(denoiser.state_dict().values(), teacher.denoiser_ema.module.state_dict().values()):
        torch.testing.assert_close(got, want, rtol=0, atol=0)
    online = dict(teacher.denoiser.named_parameters())
    assert any(not torch.allclose(p, online[k]) for k, p in denoiser.named_parameters())  # not the last weights
    student = ConsistencyStudent(str(tmp_path / "teacher_0.9.ckpt"))  # distils, and starts from, the EMA
    for got, want in zip(student.student.net.state_dict().values(), teacher.denoiser_ema.module.net.state_dict().values()):
        torch.testing.assert_close(got, want, rtol=0, atol=0)
    with pytest.raises(ValueError, match="ema_decay must be in"):
        EDMTeacher(4, 2, ema_decay=1.0)
