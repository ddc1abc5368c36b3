"""The 0.1 -> 0.2 renames: canonical copilot names with their aliases, and old checkpoints, hyperparameters,
keyword arguments and stage configs that still load."""

import inspect
import warnings
from pathlib import Path

import numpy as np
import pytest
import torch
import yaml

from csa_lightning.copilots import COPILOT_ALIASES, COPILOT_NAMES, AdaptiveCSACopilot, CSACopilot, DDPMCopilot, NoCopilot, TeacherCopilot, canonical_copilot_name
from csa_lightning.modules import ConsistencyStudent, DDPMBaseline, EDMTeacher, ForwardModel
from helpers import tiny_checkpoints

ROOT = Path(__file__).resolve().parents[1]
LEGACY_KEYS = {"state_embed.": "cond1_embed.", "intent_embed.": "cond2_embed."}


@pytest.fixture(scope="module")
def ckpts(tmp_path_factory):
    return tiny_checkpoints(tmp_path_factory.mktemp("ckpt"))


def as_legacy(path: str, out: Path, **renamed_hparams: str) -> str:
    """A checkpoint as 0.1 wrote it: cond1_embed / cond2_embed keys, the old hyperparameter names."""
    checkpoint = torch.load(path, weights_only=True)
    state = {}
    for key, value in checkpoint["state_dict"].items():
        for new, old in LEGACY_KEYS.items():
            key = key.replace("." + new, "." + old)
        state[key] = value
    checkpoint["state_dict"] = state
    for new, old in renamed_hparams.items():
        checkpoint["hyper_parameters"][old] = checkpoint["hyper_parameters"].pop(new)
    torch.save(checkpoint, out)
    return str(out)


def test_canonical_names_and_aliases():
    assert "csa-dagger" in COPILOT_NAMES and "edm-teacher-dagger" in COPILOT_NAMES
    for name in COPILOT_NAMES:
        assert canonical_copilot_name(name) == name
    with pytest.warns(DeprecationWarning, match="'csa-joint' is deprecated"):
        assert canonical_copilot_name("csa-joint") == "csa-dagger"
    with pytest.warns(DeprecationWarning):
        assert canonical_copilot_name("edm-teacher-joint") == "edm-teacher-dagger"
    assert set(COPILOT_ALIASES.values()) <= set(COPILOT_NAMES)
    with pytest.raises(ValueError, match="unknown copilot 'csa-jiont'; known"):
        canonical_copilot_name("csa-jiont")


def test_every_copilot_reports_a_canonical_name(ckpts):
    names = {CSACopilot.from_checkpoint(ckpts["student"], dagger=d).name for d in (False, True)}
    names |= {TeacherCopilot.from_checkpoint(ckpts["teacher"], ckpts["forward"], dagger=d).name for d in (False, True)}
    names |= {NoCopilot(4, 2).name, DDPMCopilot.name}
    names |= {AdaptiveCSACopilot.from_checkpoint(ckpts["student"], dagger=d).name for d in (False, True)}
    assert names == set(COPILOT_NAMES)


def test_legacy_checkpoints_load_and_act_identically(ckpts, tmp_path):
    legacy = as_legacy(ckpts["student"], tmp_path / "student_legacy.ckpt", state_only_weight="cond_mixture_gamma")
    rng = np.random.default_rng(0)
    s, a = rng.normal(size=(5, 4)).astype(np.float32), rng.uniform(-1, 1, size=(5, 2)).astype(np.float32)
    for dagger in (False, True):
        new, old = CSACopilot.from_checkpoint(ckpts["student"], dagger=dagger), CSACopilot.from_checkpoint(legacy, dagger=dagger)
        np.testing.assert_array_equal(new.act(s, a, 0.4), old.act(s, a, 0.4))
    legacy_teacher = as_legacy(ckpts["teacher"], tmp_path / "teacher_legacy.ckpt", state_only_weight="cond_mixture_gamma")
    old_denoiser, _, _ = EDMTeacher.denoiser_from_checkpoint(legacy_teacher)
    new_denoiser, _, _ = EDMTeacher.denoiser_from_checkpoint(ckpts["teacher"])
    for (k1, v1), (k2, v2) in zip(old_denoiser.state_dict().items(), new_denoiser.state_dict().items()):
        assert k1 == k2 and torch.equal(v1, v2)


def test_legacy_hyperparameters_are_honoured_by_load_from_checkpoint(ckpts, tmp_path):
    checkpoint = torch.load(ckpts["student"], weights_only=True)
    checkpoint["hyper_parameters"]["state_only_weight"] = 0.25
    path = tmp_path / "student_gamma.ckpt"
    torch.save(checkpoint, path)
    legacy = as_legacy(str(path), tmp_path / "student_gamma_legacy.ckpt", state_only_weight="cond_mixture_gamma")
    with pytest.warns(DeprecationWarning, match="cond_mixture_gamma= is deprecated"):
        student = ConsistencyStudent.load_from_checkpoint(legacy, weights_only=True)
    assert student.hparams.state_only_weight == 0.25 and "cond_mixture_gamma" not in student.hparams
    assert int(student.intent_mask(8).sum()) == 6
    with pytest.warns(DeprecationWarning):
        teacher = EDMTeacher(4, 2, hidden_dim=16, cond_mixture_gamma=0.75)
    assert teacher.hparams.state_only_weight == 0.75 and int(teacher.intent_mask(8).sum()) == 2
    with pytest.warns(DeprecationWarning):
        assert DDPMBaseline(4, 2, val_gamma=0.3).hparams.val_forward_ratio == 0.3


def test_legacy_keyword_arguments_still_work(ckpts):
    with pytest.warns(DeprecationWarning, match="joint= is deprecated"):
        copilot = CSACopilot.from_checkpoint(ckpts["student"], joint=True, frozen=False)
    assert copilot.dagger and not copilot.scripted and copilot.name == "csa-dagger"
    with pytest.warns(DeprecationWarning):
        assert TeacherCopilot.from_checkpoint(ckpts["teacher"], ckpts["forward"], joint=True).dagger
    student = ConsistencyStudent(ckpts["teacher"], ckpts["forward"])
    with pytest.warns(DeprecationWarning):
        assert student.as_copilot(joint=True).dagger
    with warnings.catch_warnings():
        warnings.simplefilter("error")  # the new names do not warn
        assert student.as_copilot(dagger=True).dagger and not student.as_copilot().dagger


@pytest.mark.parametrize("stage", ["teacher", "student", "forward", "ddpm"])
def test_stage_configs_name_existing_init_args(stage):
    config = yaml.safe_load((ROOT / "conf" / "stages" / f"{stage}.yaml").read_text())
    classes = {"EDMTeacher": EDMTeacher, "ConsistencyStudent": ConsistencyStudent, "ForwardModel": ForwardModel, "DDPMBaseline": DDPMBaseline}
    cls = classes[config["model"]["class_path"].rsplit(".", 1)[1]]
    params = inspect.signature(cls.__init__).parameters
    for key in config["model"]["init_args"]:
        assert key in params, f"conf/stages/{stage}.yaml sets {key!r}, not an argument of {cls.__name__}"
        assert key not in ("cond_mixture_gamma", "val_gamma"), f"conf/stages/{stage}.yaml uses the deprecated {key!r}"


PIPELINE_CONFIGS = sorted(p.relative_to(ROOT).as_posix() for p in [*ROOT.glob("conf/*.yaml"), *ROOT.glob("conf/smoke/*.yaml")])


@pytest.mark.parametrize("path", PIPELINE_CONFIGS)
def test_pipeline_configs_pass_stages_only_existing_data_and_model_arguments(path):
    """A mistyped `--data.<key>` in a stage's args fails only after the stages before it have trained."""
    from csa_lightning.datamodules import TransitionDataModule

    config = yaml.safe_load((ROOT / path).read_text())
    data_params = inspect.signature(TransitionDataModule.__init__).parameters
    for name, stage in config["stages"].items():
        for arg in stage.get("args", []):
            key = str(arg).lstrip("-").split("=", 1)[0]
            if key.startswith("data."):
                assert key[len("data."):] in data_params, f"{path}: stages.{name} passes --{key}, not a TransitionDataModule argument"
        if "config" in stage:
            assert (ROOT / stage["config"]).is_file(), f"{path}: stages.{name}.config {stage['config']} does not exist"
