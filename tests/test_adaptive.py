"""Adaptive CSA (copilots/adaptive.py): alpha per row in [0, 1], deterministic, CSA itself under a
constant rule, and usable by `evaluate` under its registered names."""

from __future__ import annotations

import json
import subprocess
import sys

import numpy as np
import pytest
import torch

from csa_lightning.copilots import COPILOT_NAMES, CSA_ADAPTIVE, CSA_DAGGER_ADAPTIVE, CSACopilot, canonical_copilot_name
from csa_lightning.copilots.adaptive import (AdaptiveCSACopilot, alpha_levels, explained_by_restoration, level_alpha, noise_level,
                                            restore_magnitude, rule_alpha, sigma_to_alpha)
from csa_lightning.copilots.adaptive_rule import ERROR_REFERENCE, GAIN, PLAIN_GAIN_MAX, PROBE_ALPHA, AdaptiveRule
from csa_lightning.runtime.adaptive import AdaptiveTable, adaptive_act
from csa_lightning.diffusion import edm
from csa_lightning.envs import env_spec
from csa_lightning.evaluation.copilots import build_copilots
from csa_lightning.evaluation.plan import EvaluationPlan
from csa_lightning.evaluation.protocol import evaluate
from csa_lightning.tasks import Task
from helpers import tiny_checkpoints

torch.set_num_threads(1)
SCHEDULE = (edm.SIGMA_MIN, edm.SIGMA_MAX, edm.RHO)
NO_RESTORE = AdaptiveRule(restore_max=1.0)  # the rule without magnitude restoration


@pytest.fixture(scope="module")
def ckpts(tmp_path_factory):
    return tiny_checkpoints(tmp_path_factory.mktemp("ckpt"), state_dim=8, action_dim=2)  # the lander's dims


@pytest.fixture(scope="module")
def csa(ckpts):
    return {d: CSACopilot.from_checkpoint(ckpts["student"], dagger=d) for d in (False, True)}


def batch(n=64, seed=0, scale=1.0):
    rng = np.random.default_rng(seed)
    s = rng.normal(size=(n, 8)).astype(np.float32)
    a = (scale * rng.uniform(-1, 1, size=(n, 2))).astype(np.float32)
    return s, a


def test_sigma_to_alpha_inverts_alpha_to_sigma():
    alphas = np.linspace(0, 1, 11)
    sigmas = torch.tensor([edm.alpha_to_sigma(a) for a in alphas], dtype=torch.float64)
    np.testing.assert_allclose(sigma_to_alpha(sigmas, *SCHEDULE).numpy(), alphas, atol=1e-12)
    assert sigma_to_alpha(torch.tensor([0.0, 1e9], dtype=torch.float64), *SCHEDULE).tolist() == [0.0, 1.0]


@pytest.mark.parametrize("cap", [0.0, 0.3, 1.0])
@pytest.mark.parametrize("rule", [AdaptiveRule(), AdaptiveRule(gain=2.0, alpha_min=0.1, alpha_max=0.6), AdaptiveRule(grid_levels=4),
                                  AdaptiveRule(assist_min=0.2), AdaptiveRule(assist_min=0.5, alpha_max=0.6)])
def test_rule_alpha_stays_in_the_unit_interval_under_the_cap_and_grows_with_the_noise(cap, rule):
    sigma_hat = torch.tensor([0.0, 1e-4, 0.05, 0.3, 0.8, 2.0, 1e3, 1e30])
    for alpha in (rule_alpha(sigma_hat, rule, cap, *SCHEDULE), level_alpha(sigma_hat, *alpha_levels(rule, *SCHEDULE), cap)):
        assert alpha.dtype == torch.float64 and ((alpha >= 0) & (alpha <= cap)).all()
        assert ((alpha >= min(rule.alpha_min, cap)) & (alpha <= rule.alpha_max)).all()
        assert (alpha.diff() >= 0).all()  # a noisier action is never assisted less
        if cap == 1.0 and rule == AdaptiveRule():
            assert alpha[0] == 0.0 and alpha[-1] == 1.0


@pytest.mark.parametrize("rule", [AdaptiveRule(), AdaptiveRule(gain=2.0, alpha_min=0.1, alpha_max=0.6), AdaptiveRule(grid_levels=4),
                                  AdaptiveRule(assist_min=0.2), AdaptiveRule(assist_min=0.5, alpha_max=0.6)])
def test_the_lookup_the_copilot_runs_is_the_reference_rule(rule):
    sigma_hat = torch.cat([torch.rand(5000) * 3, torch.rand(5000).pow(8) * 0.1])
    for cap in (1.0, 0.31):
        np.testing.assert_allclose(level_alpha(sigma_hat, *alpha_levels(rule, *SCHEDULE), cap).numpy(),
                                   rule_alpha(sigma_hat, rule, cap, *SCHEDULE).numpy(), atol=1e-12)


def test_gain_zero_always_picks_alpha_min():
    rule = AdaptiveRule(gain=0.0, alpha_min=0.2)
    assert level_alpha(torch.tensor([0.0, 5.0]), *alpha_levels(rule, *SCHEDULE), 1.0).tolist() == [0.2, 0.2]


def test_assist_min_raises_the_assisted_rows_only():
    """The floor lifts every level above 0 to assist_min and leaves an expert-like row (level 0) unassisted,
    where alpha_min would assist it too; below the floor's level the rule is unchanged."""
    sigma_hat = torch.cat([torch.tensor([0.0]), torch.rand(5000) * 3, torch.rand(5000).pow(8) * 0.1])
    plain, floored = (rule_alpha(sigma_hat, AdaptiveRule(assist_min=m), 1.0, *SCHEDULE) for m in (0.0, 0.2))
    assert floored[0] == 0.0 and (floored[plain == 0] == 0).all()
    assert torch.equal(floored[plain > 0], plain[plain > 0].clamp(min=0.2))
    assert (plain > 0).any() and (plain[plain > 0] < 0.2).any() and (plain >= 0.2).any()  # the sample crosses the floor
    assert rule_alpha(sigma_hat[:1], AdaptiveRule(alpha_min=0.2), 1.0, *SCHEDULE).item() == 0.2


def test_noise_level_is_the_rms_displacement():
    a, p = torch.tensor([[0.3, -0.4]]), torch.zeros(1, 2)
    assert noise_level(a, p).item() == pytest.approx(0.5 / np.sqrt(2))


@pytest.mark.parametrize("dagger", [False, True])
def test_chosen_alpha_is_in_the_unit_interval_below_the_cap_and_deterministic(csa, dagger):
    copilot = AdaptiveCSACopilot(csa[dagger])
    s, a = batch()
    s[:4] *= 1e3  # far outside the data: the alpha must still be a valid one
    for cap in (1.0, 0.35):
        out = copilot.act(s, a, cap)
        first = copilot.last_choice.alpha.clone()
        assert first.shape == (64,) and ((first >= 0) & (first <= cap)).all()
        np.testing.assert_array_equal(copilot.act(s, a, cap), out)
        assert torch.equal(copilot.last_choice.alpha, first)
        choice = copilot.choose_alpha(torch.from_numpy(s), torch.from_numpy(a), cap)
        assert torch.equal(choice.alpha, first) and choice.probe is not None and (choice.sigma_hat >= 0).all()


@pytest.mark.parametrize("dagger", [False, True])
def test_each_row_is_csa_at_its_own_alpha(csa, dagger):
    copilot = AdaptiveCSACopilot(csa[dagger], NO_RESTORE)  # the restoring rule's rows: test_a_restoring_rule_denoises_...
    s, a = batch(32, seed=1)
    out = copilot.act(s, a, 1.0)
    for i, alpha in enumerate(copilot.last_choice.alpha.tolist()):
        expected = csa[dagger].act(s[i], a[i], alpha)
        np.testing.assert_allclose(out[i], expected, atol=1e-6, err_msg=f"row {i}, alpha {alpha}")


@pytest.mark.parametrize("dagger", [False, True])
@pytest.mark.parametrize("constant", [0.2, 0.45, 1.0])
def test_a_constant_rule_is_the_fixed_csa_copilot(csa, dagger, constant):
    copilot = AdaptiveCSACopilot(csa[dagger], AdaptiveRule.constant(constant))
    s, a = batch(16, seed=2)
    np.testing.assert_array_equal(copilot.act(s, a, 1.0), csa[dagger].act(s, a, constant))
    np.testing.assert_array_equal(copilot.act(s, a, 0.3), csa[dagger].act(s, a, min(constant, 0.3)))  # alpha caps it
    ts, ta = torch.from_numpy(s), torch.from_numpy(a)
    assert torch.equal(copilot.act(ts, ta, 1.0), csa[dagger].act(ts, ta, constant))
    assert copilot.nfe(1.0) == 1 and copilot.extra_calls(1.0) == int(dagger)


def test_nfe_counts_the_probe_and_the_assisting_call(csa):
    plain, dagger = AdaptiveCSACopilot(csa[False]), AdaptiveCSACopilot(csa[True])
    assert (plain.nfe(0.0), plain.nfe(0.5), plain.extra_calls(0.5)) == (0, 2, 0)
    assert (dagger.nfe(0.5), dagger.extra_calls(0.5), dagger.extra_calls(0.0)) == (2, 2, 0)  # the restored action's intent too
    assert AdaptiveCSACopilot(csa[True], NO_RESTORE).extra_calls(0.5) == 1  # the forward model once per act
    assert (plain.name, dagger.name) == (CSA_ADAPTIVE, CSA_DAGGER_ADAPTIVE)
    s, a = batch(3)
    np.testing.assert_array_equal(plain.act(s, a, 0.0), a)  # alpha 0: the user's action, as every copilot


@pytest.mark.parametrize("scripted", [True, False])
def test_a_given_intent_is_the_intent_the_call_would_compute(ckpts, scripted):
    """CSA-dagger at any alpha with the intent computed once beforehand is CSA-dagger, bit for bit."""
    dagger = CSACopilot.from_checkpoint(ckpts["student"], dagger=True, scripted=scripted)
    s, a = (torch.from_numpy(x) for x in batch(16, seed=3))
    intent = dagger.intent(s, a)
    assert intent.shape == (16, 8) and CSACopilot.from_checkpoint(ckpts["student"]).intent(s, a) is None
    for alpha in (0.1, 0.4, 1.0):
        assert torch.equal(dagger.act_given_intent(s, a, alpha, intent), dagger._act(s, a, alpha))
        assert torch.equal(dagger.act_given_intent(s[:1], a[:1], alpha, dagger.intent(s[:1], a[:1])), dagger._act(s[:1], a[:1], alpha))
        # rows of a batch's intent: the same up to the matrix kernels' batch-size rounding
        torch.testing.assert_close(dagger.act_given_intent(s[:5], a[:5], alpha, intent[:5]), dagger._act(s[:5], a[:5], alpha), atol=1e-6, rtol=0)


@pytest.mark.parametrize("rule, intents", [(AdaptiveRule(restore_max=1.0), 1), (AdaptiveRule(), 2), (AdaptiveRule(probe_intent=False), 1),
                                           (AdaptiveRule(restore_max=1.0, probe_intent=False), 1), (AdaptiveRule(probe_lengthen=False), 2)])
def test_the_dagger_adaptive_copilot_runs_the_forward_model_once_per_act(csa, monkeypatch, rule, intents):
    """Once for the probe and the chosen level's call; once more, for the restored action, when the rule restores."""
    inner = csa[True].with_dagger(True)
    copilot = AdaptiveCSACopilot(inner, rule)
    s, a = batch(32, seed=4)
    copilot.act(s[:4], np.full_like(a[:4], 1e-3), 1.0)
    a[:4] = 0.05 * copilot.last_choice.probe.numpy()  # timid actions along the probe, for the rule to lengthen
    reference = copilot.act(s[:1], a[:1], 1.0)
    calls = {"intent": 0, "act": 0}
    intent, act = inner.intent, inner._act
    monkeypatch.setattr(inner, "intent", lambda *x: calls.__setitem__("intent", calls["intent"] + 1) or intent(*x))
    monkeypatch.setattr(inner, "_act", lambda *x: calls.__setitem__("act", calls["act"] + 1) or act(*x))  # would rerun it
    out = copilot.act(s, a, 1.0)
    choice = copilot.last_choice
    assert calls == {"intent": intents, "act": 0} and len(torch.unique(choice.alpha)) > 1
    assert copilot.extra_calls(1.0) == intents
    if intents == 2:  # the second call is the lengthened rows' intent: this batch has some
        assert (choice.restored != torch.from_numpy(a)).any()
    np.testing.assert_array_equal(copilot.act(s[:1], a[:1], 1.0), reference)  # batch 1: the same bits as before
    denoised = a if choice.restored is None else choice.restored.numpy()  # what CSA-dagger denoises, with its own intent
    for i, alpha in enumerate(choice.alpha.tolist()):  # and every row is CSA-dagger at its alpha
        np.testing.assert_allclose(out[i], csa[True].act(s[i], denoised[i], alpha), atol=1e-6)


def test_an_act_that_lengthens_no_row_runs_the_forward_model_once(csa, monkeypatch):
    """The restored action's intent is computed only when a row was lengthened: otherwise it is a_u's, already known
    (the probe under a_u's own intent, probe_lengthen=0: with the lengthened probe the output's intent is never the probe's)."""
    inner = csa[True].with_dagger(True)
    copilot = AdaptiveCSACopilot(inner, AdaptiveRule(probe_lengthen=False))
    s, a = batch(64, seed=5)
    copilot.act(s, a, 1.0)
    kept = ~(copilot.last_choice.restored != torch.from_numpy(a)).any(-1).numpy()  # the rows restoration leaves alone
    s, a = s[kept], a[kept]
    assert len(a) > 8
    reference = [copilot.act(s[i:i + 1], a[i:i + 1], 1.0) for i in range(4)]
    calls = {"intent": 0}
    intent = inner.intent
    monkeypatch.setattr(inner, "intent", lambda *x: calls.__setitem__("intent", calls["intent"] + 1) or intent(*x))
    out = copilot.act(s, a, 1.0)
    assert calls["intent"] == 1 and torch.equal(copilot.last_choice.restored, torch.from_numpy(a))
    for i, alpha in enumerate(copilot.last_choice.alpha.tolist()):  # every row is still CSA-dagger at its alpha
        np.testing.assert_allclose(out[i], csa[True].act(s[i], a[i], alpha), atol=1e-6)
    with monkeypatch.context() as m:  # batch 1: the same bits as an act that recomputes the intent
        m.setattr(torch, "equal", lambda *x: False)
        for i in range(4):
            np.testing.assert_array_equal(copilot.act(s[i:i + 1], a[i:i + 1], 1.0), reference[i])


@pytest.mark.parametrize("kwargs, match", [
    ({"probe_alpha": 1.5}, "probe_alpha must be a number in"),
    ({"alpha_min": 0.6, "alpha_max": 0.5}, "alpha_min .* must not exceed alpha_max"),
    ({"gain": -1.0}, "gain must be a finite number"),
    ({"gain": float("nan")}, "gain must be a finite number"),
    ({"grid_levels": 1}, "grid_levels must be an integer in"),
    ({"probe_alpha": 0.0}, "probe_alpha must be > 0"),
    ({"restore_max": 0.5}, "restore_max must be a finite number >= 1"),
    ({"restore_max": float("inf")}, "restore_max must be a finite number >= 1"),
    ({"restore_cos": 0.0}, "restore_cos must be a number in"),
    ({"probe_intent": 0.5}, "probe_intent must be 0 or 1"),
    ({"probe_intent": "no"}, "probe_intent must be 0 or 1"),
    ({"probe_lengthen": 2}, "probe_lengthen must be 0 or 1"),
    ({"probe_lengthen_room": 0.5}, "probe_lengthen_room must be a finite number >= 1"),
    ({"assist_min": 1.5}, "assist_min must be a number in"),
    ({"assist_min": 0.5, "alpha_max": 0.4}, "assist_min .* must not exceed alpha_max"),
    ({"fresh_floor": -0.1}, "fresh_floor must be a number in"),
    ({"fresh_floor": 0.5, "alpha_max": 0.4}, "fresh_floor .* must not exceed alpha_max"),
    ({"fresh_ratio": -1.0}, "fresh_ratio must be a finite number >= 0"),
    ({"fresh_ratio": float("inf")}, "fresh_ratio must be a finite number >= 0"),
    ({"fresh_memory": 1.0}, r"fresh_memory must be a number in \[0, 1\)"),
])
def test_rule_constants_are_checked_once_with_what_to_fix(kwargs, match):
    with pytest.raises(ValueError, match=match):
        AdaptiveRule(**kwargs)


def test_names_are_registered_and_built_from_a_student_checkpoint(ckpts):
    for name in (CSA_ADAPTIVE, CSA_DAGGER_ADAPTIVE):
        assert name in COPILOT_NAMES and canonical_copilot_name(name) == name
    built = build_copilots((CSA_ADAPTIVE, CSA_DAGGER_ADAPTIVE), {"student": ckpts["student"]}, env_spec("lander"))
    assert isinstance(built[CSA_ADAPTIVE], AdaptiveCSACopilot) and not built[CSA_ADAPTIVE].csa.dagger
    assert built[CSA_DAGGER_ADAPTIVE].csa.dagger


def test_adaptive_copilot_runs_in_evaluate(tmp_path, ckpts):
    plan = EvaluationPlan(
        task=Task("lander", {"max_episode_steps": 40}, "heuristic"), out_dir=str(tmp_path), pilots={"noisy": 0.3},
        copilots=("none", "csa", CSA_ADAPTIVE), alphas=(0.3, 1.0), seeds=(0,), selection_seeds=(1,),
        episodes_per_seed=2, checkpoints={"student": ckpts["student"]}, latency_repeats=2, latency_warmup=1,
    )
    rows = evaluate(plan, progress=False)
    adaptive = [r for r in rows if r["copilot"] == CSA_ADAPTIVE]
    assert len(adaptive) == 1 and adaptive[0]["nfe"] == 2 and adaptive[0]["latency_ms_mean"] > 0
    report = json.loads((tmp_path / "results.json").read_text())
    assert report["copilots"][CSA_ADAPTIVE]["class"] == "AdaptiveCSACopilot"
    assert CSA_ADAPTIVE in report["best_alpha"]["noisy"]


def test_an_evaluation_runs_the_rule_it_is_given_and_keys_its_units_on_it(tmp_path, ckpts):
    """`evaluate.adaptive_rule` reaches the adaptive copilots: a constant rule is CSA at that alpha, episode
    for episode; results.json records the rule; changing it reruns the adaptive units and keeps the others."""
    from csa_lightning.evaluation import protocol
    from csa_lightning.evaluation.unit_store import UnitStore

    def plan(rule):
        return EvaluationPlan(
            task=Task("lander", {"max_episode_steps": 40}, "heuristic"), out_dir=str(tmp_path), pilots={"noisy": 0.3},
            copilots=("none", "csa", CSA_ADAPTIVE), alphas=(0.3,), seeds=(0,), selection_seeds=(), episodes_per_seed=3,
            checkpoints={"student": ckpts["student"]}, adaptive_rule=rule, latency_repeats=2, latency_warmup=1)

    constant = plan({"alpha_min": 0.3, "alpha_max": 0.3})
    rows = {r["copilot"]: r for r in evaluate(constant, progress=False)}
    assert rows[CSA_ADAPTIVE]["action_deviation_mean"] > 0
    for key in ("action_deviation_mean", "success_episodes", "crash_episodes", "length_mean"):
        assert rows[CSA_ADAPTIVE][key] == rows["csa"][key]
    report = json.loads((tmp_path / "results.json").read_text())
    assert report["copilots"][CSA_ADAPTIVE]["rule"] == {**AdaptiveRule().to_dict(), "alpha_min": 0.3, "alpha_max": 0.3}
    assert f"{CSA_ADAPTIVE}: alpha per step by the rule probe_alpha 0.4" in (tmp_path / "results.md").read_text()

    ran = []
    real = protocol.UnitRunner.run
    def counting(self, unit):
        ran.append(unit.copilot)
        return real(self, unit)
    other = plan({"alpha_min": 0.1})
    with pytest.MonkeyPatch.context() as m:
        m.setattr(protocol.UnitRunner, "run", counting)
        evaluate(other, progress=False)
    assert ran == [CSA_ADAPTIVE]
    unit = protocol.Unit("noisy", "csa", 0.3, "report", 0)
    assert UnitStore(other).key(unit) == UnitStore(constant).key(unit)


@pytest.mark.parametrize("rule, match", [
    ({"gian": 0.5}, r"unknown constant\(s\) \['gian'\]; known: \['probe_alpha', 'gain'"),
    ({"alpha_min": 1.5}, "alpha_min must be a number in"),
    (0.5, "adaptive_rule must map AdaptiveRule constants"),
])
def test_a_bad_adaptive_rule_is_refused_when_the_plan_is_made(rule, match):
    with pytest.raises(ValueError, match=match):
        EvaluationPlan(task=Task("lander", {}, "heuristic"), out_dir="unused", adaptive_rule=rule)


def test_the_rule_is_set_from_a_config_or_the_command_line():
    from csa_lightning.cli import _adaptive_rule
    from csa_lightning.evaluation.plan import plan_from_settings

    assert _adaptive_rule("alpha_min=0.1,grid_levels=10") == {"alpha_min": 0.1, "grid_levels": 10}
    with pytest.raises(SystemExit, match="NAME=V"):
        _adaptive_rule("alpha_min")
    task = Task("lander", {}, "heuristic")
    assert plan_from_settings(task, 0, {}, {"out_dir": "x", "adaptive_rule": {"gain": 0.7}}).adaptive_rule == {"gain": 0.7}
    with pytest.raises(SystemExit, match="conf.yaml: evaluate: adaptive_rule: unknown"):
        plan_from_settings(task, 0, {}, {"out_dir": "x", "adaptive_rule": {"gian": 0.7}}, where="conf.yaml: evaluate")


def test_the_rollout_callback_rolls_the_adaptive_copilots_without_changing_its_score(ckpts):
    """`RolloutCallback(adaptive=True)`: both adaptive forms of the live weights at their own cap; a constant
    rule reproduces the fixed CSA rows exactly, and the checkpoint score is fixed CSA's either way."""
    from types import SimpleNamespace

    from csa_lightning.callbacks import RolloutCallback
    from csa_lightning.callbacks.rollout import SCORE

    module = SimpleNamespace(forward_model=object(),
                             as_copilot=lambda dagger=False: CSACopilot.from_checkpoint(ckpts["student"], dagger=dagger, scripted=False))
    trainer = SimpleNamespace(datamodule=SimpleNamespace(metadata={"env": "lander", "expert": "heuristic"}))
    common = dict(pilots={"noisy": 0.3}, alphas=[0.3], episodes=3, env_kwargs={"max_episode_steps": 60}, video=False, seed=5)
    runs = {}
    for label, kwargs in (("off", {}), ("method", {"adaptive": True}), ("constant", {"adaptive": True, "adaptive_rule": {"alpha_min": 0.3, "alpha_max": 0.3}})):
        cb = RolloutCallback(**common, **kwargs)
        cb.setup(trainer, None, "fit")
        runs[label] = cb.run(module)
    off, method, constant = runs["off"], runs["method"], runs["constant"]
    assert not any("adaptive" in k for k in off)
    assert method[SCORE] == off[SCORE] == constant[SCORE]
    for variant in ("csa", "csa-dagger"):
        for key in ("success", "crash", "action_deviation"):
            assert f"rollout/noisy/{variant}-adaptive/{key}" in method
            assert constant[f"rollout/noisy/{variant}-adaptive/{key}"] == off[f"rollout/noisy/{variant}/alpha_0.3/{key}"]
    with pytest.raises(ValueError, match="adaptive is false"):
        RolloutCallback(adaptive_rule={"gain": 1.0})
    with pytest.raises(ValueError, match="unknown constant"):
        RolloutCallback(adaptive=True, adaptive_rule={"gian": 1.0})


def test_the_rollout_callback_scales_the_gain_by_the_live_students_probe_error(ckpts):
    """With `error_reference`, the callback runs the gain that the student's probe error of this validation gives
    (`measured_probe_error`): error_reference = 2e on a student of error e runs gain 2 x 0.5 = 1, exactly the rule
    `gain=1`; a student that measures no probe error is an error that says what to fix."""
    from types import SimpleNamespace

    from csa_lightning.callbacks import RolloutCallback

    copilot = lambda dagger=False: CSACopilot.from_checkpoint(ckpts["student"], dagger=dagger, scripted=False)  # noqa: E731
    error = 0.05
    measured = SimpleNamespace(forward_model=object(), as_copilot=copilot,
                               measured_probe_error=lambda: {"probe_alpha": PROBE_ALPHA, "csa-adaptive": error})
    trainer = SimpleNamespace(datamodule=SimpleNamespace(metadata={"env": "lander", "expert": "heuristic"}))
    common = dict(pilots={"noisy": 0.3}, alphas=[0.3], episodes=3, env_kwargs={"max_episode_steps": 60}, video=False, seed=5,
                  adaptive=True)

    def run(module, rule):
        cb = RolloutCallback(**common, adaptive_rule=rule)
        cb.setup(trainer, None, "fit")
        return cb.run(module)

    scaled = run(measured, {"error_reference": 2 * error})
    doubled = run(measured, {"gain": 2 * AdaptiveRule().gain, "error_reference": 0.0})
    method = run(measured, {"error_reference": 0.0})  # the gain as it is
    keys = [k for k in doubled if "-adaptive/" in k]
    assert keys and all(scaled[k] == doubled[k] for k in keys)
    assert any(method[k] != doubled[k] for k in keys if k.endswith("action_deviation"))  # the gain changed the actions
    with pytest.warns(UserWarning, match="records no probe error.*re-distil the student"):
        unscaled = run(SimpleNamespace(forward_model=object(), as_copilot=copilot), {"error_reference": error})
    assert all(unscaled[k] == method[k] for k in keys)  # the rule's gain, unscaled


def test_distillation_records_the_probes_error_on_the_experts_actions(tmp_path, ckpts):
    """Each validation measures the adaptive probe on the data's own (expert) actions; the checkpoint keeps the
    medians, and they are what the copilot built from that checkpoint measures on the same rows."""
    import lightning as L

    from csa_lightning.modules import ConsistencyStudent
    from helpers import RandomTransitions

    class WithValidation(RandomTransitions):
        def val_dataloader(self):
            rows = [dict(observation=s, action=a, next_observation=sn) for s, a, sn in zip(self.s[:512], self.a[:512], self.sn[:512])]
            return torch.utils.data.DataLoader(rows, batch_size=self.batch_size)

    data = WithValidation(8, 2)
    student = ConsistencyStudent(ckpts["teacher"], ckpts["forward"])
    assert student.csa_metadata()["probe_error"] is None  # no validation yet
    trainer = L.Trainer(max_steps=16, logger=False, enable_checkpointing=False, enable_progress_bar=False, enable_model_summary=False,
                        num_sanity_val_steps=0)  # 8 batches an epoch: the last validation sees the final weights
    trainer.fit(student, data)
    path = tmp_path / "student.ckpt"
    trainer.save_checkpoint(path)
    recorded = torch.load(path, weights_only=True)["csa"]["probe_error"]
    assert recorded["probe_alpha"] == AdaptiveRule().probe_alpha and recorded["rows"] == 512
    for name, dagger in (("csa-adaptive", False), ("csa-dagger-adaptive", True)):
        copilot = AdaptiveCSACopilot.from_checkpoint(path, dagger=dagger, scripted=False)
        sigma_hat = copilot.choose_alpha(data.s[:512], data.a[:512], 1.0).sigma_hat
        assert recorded[name] == pytest.approx(float(sigma_hat.median()), rel=1e-5) and recorded[name] > 0
        # the method's rule reads it: both variants scale the gain by the plain probe's error, the task's scale
        assert copilot.effective_gain == pytest.approx(GAIN * ERROR_REFERENCE / recorded["csa-adaptive"])


def test_csa_adaptive_runs_at_most_plain_gain_max_and_the_dagger_variant_is_not_bounded(csa):
    """A student of a quarter of the reference error would run 4x the gain: csa-adaptive stops at plain_gain_max (the
    estimate read literally), CSA-dagger does not; 0 lifts the bound, and a gain below it is left as it is."""
    e = ERROR_REFERENCE / 4
    assert 4 * GAIN > PLAIN_GAIN_MAX == AdaptiveRule().plain_gain_max > GAIN
    plain, dagger = (AdaptiveCSACopilot(csa[d], probe_error=e) for d in (False, True))
    assert plain.effective_gain == PLAIN_GAIN_MAX and dagger.effective_gain == pytest.approx(4 * GAIN)
    assert AdaptiveCSACopilot(csa[False], AdaptiveRule(plain_gain_max=0.0), probe_error=e).effective_gain == pytest.approx(4 * GAIN)
    assert AdaptiveCSACopilot(csa[False], probe_error=ERROR_REFERENCE).effective_gain == pytest.approx(GAIN)  # below the bound
    bounded = AdaptiveCSACopilot(csa[False], AdaptiveRule(error_reference=0.0, gain=PLAIN_GAIN_MAX))  # the same thresholds
    s, a = batch(256, seed=6)
    torch.testing.assert_close(plain.act(s, a, 1.0), bounded.act(s, a, 1.0))
    assert torch.equal(plain.last_choice.alpha, bounded.last_choice.alpha) and plain.table()["effective_gain"] == PLAIN_GAIN_MAX
    # probe_intent off: the dagger variant reads csa-adaptive's probe but denoises under the intent, so it keeps its gain
    plain_probe = AdaptiveCSACopilot(csa[True], AdaptiveRule(probe_intent=False), probe_error=e)
    unbounded = AdaptiveCSACopilot(csa[False], AdaptiveRule(plain_gain_max=0.0), probe_error=e)
    plain_probe.act(s, a, 1.0), unbounded.act(s, a, 1.0)
    assert torch.equal(plain_probe.last_choice.alpha, unbounded.last_choice.alpha)
    for bad in (-1.0, float("nan"), float("inf"), True):
        with pytest.raises(ValueError, match="plain_gain_max must be a finite number >= 0"):
            AdaptiveRule(plain_gain_max=bad)


def test_error_reference_scales_the_gain_to_the_students_probe_error(csa):
    """gain * error_reference / e: a student whose probe error is the reference runs the rule as it is, one with half
    of it runs twice the gain; without a probe error the copilot runs the gain unscaled and says what to do."""
    csa = csa[False]
    s, a = batch(256, seed=3)
    unscaled = AdaptiveRule(error_reference=0.0)
    plain = AdaptiveCSACopilot(csa, unscaled)
    doubled = AdaptiveCSACopilot(csa, AdaptiveRule(gain=2 * unscaled.gain, error_reference=0.0))
    at_reference = AdaptiveCSACopilot(csa, AdaptiveRule(error_reference=0.05), probe_error=0.05)
    half = AdaptiveCSACopilot(csa, AdaptiveRule(error_reference=0.05), probe_error=0.025)
    assert at_reference.effective_gain == pytest.approx(plain.effective_gain) and half.effective_gain == pytest.approx(doubled.effective_gain)
    for left, right in ((at_reference, plain), (half, doubled)):
        torch.testing.assert_close(left.act(s, a, 1.0), right.act(s, a, 1.0))
        assert torch.equal(left.last_choice.alpha, right.last_choice.alpha)
    assert half.table()["effective_gain"] == pytest.approx(2 * AdaptiveRule().gain) and half.table()["probe_error"] == 0.025
    with pytest.warns(UserWarning, match="records no probe error.*re-distil the student"):
        assert AdaptiveCSACopilot(csa, AdaptiveRule(error_reference=0.05)).effective_gain == unscaled.gain
    for bad in (0.0, -0.1, float("nan"), float("inf")):
        with pytest.raises(ValueError, match="needs a finite positive probe error"):
            AdaptiveCSACopilot(csa, AdaptiveRule(error_reference=0.05), probe_error=bad)
    # the method's rule scales: a student of half the reference error runs twice the method's gain
    assert AdaptiveRule().error_reference == ERROR_REFERENCE > 0
    assert AdaptiveCSACopilot(csa, probe_error=ERROR_REFERENCE / 2).effective_gain == pytest.approx(2 * GAIN)
    with pytest.raises(ValueError, match="error_reference must be a finite number >= 0"):
        AdaptiveRule(error_reference=-1.0)
    assert AdaptiveCSACopilot(csa, AdaptiveRule(alpha_min=0.3, alpha_max=0.3,
                                                error_reference=0.05)).effective_gain == AdaptiveRule().gain  # a constant rule needs no probe


RESTORING = AdaptiveRule(restore_max=5.0)


def test_restoration_lengthens_only_an_aligned_shorter_action_and_at_most_restore_max():
    probe = torch.tensor([[0.4, -0.8], [0.4, -0.8], [0.4, -0.8], [0.4, -0.8], [0.4, -0.8], [0.4, -0.8]])
    user = torch.tensor([[0.1, -0.2],     # a quarter of the probe: k = 4
                         [0.04, -0.08],   # a tenth: k capped at 5
                         [0.8, 0.4],      # orthogonal: untouched
                         [0.8, -1.6],     # longer than the probe: never shortened
                         [0.0, 0.0],      # nothing to lengthen
                         [0.3, -0.3]])    # cos 0.95 to the probe: lengthened along its own direction
    k = restore_magnitude(user, probe, RESTORING)
    expected_last = float((user[5] * probe[5]).sum() / (user[5] * user[5]).sum())
    np.testing.assert_allclose(k.numpy(), [4.0, 5.0, 1.0, 1.0, 1.0, expected_last], rtol=1e-6)
    assert torch.equal(restore_magnitude(user, probe, AdaptiveRule(restore_max=5.0, restore_cos=0.99)),
                       torch.tensor([4.0, 5.0, 1.0, 1.0, 1.0, 1.0]))  # cos 0.95 is below a 0.99 threshold


@pytest.mark.parametrize("dagger", [False, True])
def test_a_restoring_rule_denoises_the_restored_action_at_each_rows_alpha(csa, dagger):
    copilot = AdaptiveCSACopilot(csa[dagger], RESTORING)
    s, a = batch(32, seed=4)
    out = copilot.act(s, a, 1.0)
    choice = copilot.last_choice
    restored = choice.restored.numpy()
    n = csa[dagger].normalizer
    assert (restored >= n.action_min.numpy() - 1e-7).all() and (restored <= n.action_max.numpy() + 1e-7).all()
    assert ((choice.alpha >= 0) & (choice.alpha <= 1)).all()
    for i, alpha in enumerate(choice.alpha.tolist()):  # CSA itself, on the restored action
        np.testing.assert_allclose(out[i], csa[dagger].act(s[i], restored[i], alpha), atol=1e-6, err_msg=f"row {i}")
    np.testing.assert_array_equal(copilot.act(s, a, 1.0), out)  # deterministic
    k = restore_magnitude(torch.from_numpy(a), choice.probe, RESTORING)  # the restored action is a_u lengthened by k
    np.testing.assert_allclose(restored, np.clip(a * k.numpy()[:, None], n.action_min.numpy(), n.action_max.numpy()), atol=1e-7)
    assert AdaptiveCSACopilot(csa[dagger]).choose_alpha(torch.from_numpy(s), torch.from_numpy(a), 1.0).restored is not None  # on by default
    off = AdaptiveCSACopilot(csa[dagger], AdaptiveRule(restore_max=1.0))
    assert off.choose_alpha(torch.from_numpy(s), torch.from_numpy(a), 1.0).restored is None


def test_the_runtime_restores_as_the_torch_rule_does(csa):
    copilot = AdaptiveCSACopilot(csa[False], RESTORING)
    table = AdaptiveTable.from_metadata(json.loads(json.dumps(copilot.table())), copilot.action_dim)
    s, a = batch(256, seed=5, scale=0.3)
    rng = np.random.default_rng(6)
    probe = a / rng.uniform(0.2, 1.0, size=(256, 1)).astype(np.float32)  # aligned: each a slowed copy of its probe ...
    probe[128:] += rng.normal(0, 0.3, size=(128, 2)).astype(np.float32)  # ... or, for half the rows, not quite
    n = copilot.csa.normalizer
    k = restore_magnitude(torch.from_numpy(a), torch.from_numpy(probe), RESTORING)
    expected = torch.maximum(torch.minimum(torch.from_numpy(a) * k[:, None], n.action_max), n.action_min).numpy()
    assert (k[:128] > 1).all() and (k[128:] == 1).any()
    np.testing.assert_allclose(table.restore(a, probe), expected, atol=1e-6)
    copilot.act(s, a, 1.0)  # and over the student's own probe, the chosen alphas agree
    choice = copilot.last_choice
    restored = table.restore(a, choice.probe.numpy())
    np.testing.assert_allclose(restored, choice.restored.numpy(), atol=1e-6)
    assert (table.choose(restored, choice.probe.numpy(), 1.0) == choice.alpha.numpy()).mean() > 0.99
    off = AdaptiveTable.from_metadata(json.loads(json.dumps(AdaptiveCSACopilot(csa[False], AdaptiveRule(restore_max=1.0)).table())),
                                      copilot.action_dim)
    assert table.restores and not off.restores


def test_restoration_explains_a_slowed_action_not_a_noisy_one():
    probe = torch.tensor([[0.4, -0.8]] * 4)
    user = torch.tensor([[0.1, -0.2],     # a slowed copy: restored onto the probe, nothing left
                         [0.45, -0.7],    # aligned, nearly as long, off the probe's line: restoration explains little
                         [0.8, 0.4],      # orthogonal: not restored, so not explained
                         [0.4, -0.8]])    # the probe itself: k = 1, nothing restored
    restored = user * restore_magnitude(user, probe, RESTORING)[:, None]
    assert explained_by_restoration(user, restored, probe, AdaptiveRule(restore_explained=0.5)).tolist() == [True, False, False, False]
    assert explained_by_restoration(user, restored, probe, AdaptiveRule(restore_explained=0.99)).tolist() == [True, True, False, False]
    assert AdaptiveRule().restore_explained == 0.5  # the method's rule (RESTORE_EXPLAINED)
    for bad in (1.0, -0.1, True, "0.5"):
        with pytest.raises(ValueError, match="restore_explained must be a number in"):
            AdaptiveRule(restore_explained=bad)


def slowed_copies(copilot: AdaptiveCSACopilot, s: np.ndarray, factor: float, iterations: int = 12) -> np.ndarray:
    """User actions that are `factor` times their own probe (a fixed point: the probe moves little with a_u)."""
    state, a = torch.from_numpy(s), torch.full((s.shape[0], copilot.action_dim), 0.1)
    for _ in range(iterations):
        a = factor * copilot.choose_alpha(state, a, 1.0).probe
    return a.numpy()


@pytest.mark.parametrize("dagger", [False, True])
def test_an_explained_row_is_returned_as_restored_and_the_others_denoised_as_before(csa, dagger):
    # a large gain (the tiny student's actions are ~1e-3 long), so that the rule without it denoises the timid rows too
    rule = AdaptiveRule(gain=1000.0, error_reference=0.0, plain_gain_max=0.0, restore_max=5.0, restore_explained=0.5)
    copilot = AdaptiveCSACopilot(csa[dagger], rule)
    before = AdaptiveCSACopilot(csa[dagger], AdaptiveRule(gain=1000.0, error_reference=0.0, plain_gain_max=0.0, restore_max=5.0, restore_explained=0.0))
    s, a = batch(64, seed=8)
    rng = np.random.default_rng(9)  # half timid (with a little noise, which the rule without it would denoise), half random
    timid = slowed_copies(copilot, s[:32], 0.3)
    a[:32] = timid + 0.05 * np.linalg.norm(timid, axis=1, keepdims=True) * rng.normal(size=(32, 2)).astype(np.float32)
    out = copilot.act(s, a, 1.0)
    choice = copilot.last_choice
    explained = explained_by_restoration(torch.from_numpy(a), choice.restored, choice.probe, rule).numpy()
    assert explained[:32].mean() > 0.9 and not explained[32:].all()
    assert (before.choose_alpha(torch.from_numpy(s), torch.from_numpy(a), 1.0).alpha.numpy()[explained] > 0).mean() > 0.5
    np.testing.assert_array_equal(out[explained], choice.restored.numpy()[explained])  # no second call: the restored action
    assert (choice.alpha.numpy()[explained] == 0).all() and ((choice.alpha >= 0) & (choice.alpha <= 1)).all()
    np.testing.assert_allclose(out[~explained], before.act(s, a, 1.0)[~explained], atol=1e-6)  # the rest: the rule without it
    np.testing.assert_array_equal(copilot.act(s, a, 1.0), out)  # deterministic
    table = AdaptiveTable.from_metadata(json.loads(json.dumps(copilot.table())), copilot.action_dim)  # the runtime agrees
    probe = choice.probe.numpy()
    restored = table.restore(a, probe)
    assert (table.choose(restored, probe, 1.0, original=a) == choice.alpha.numpy()).mean() > 0.99
    assert (table.choose(restored, probe, 1.0)[explained] > 0).mean() > 0.5  # without the original action: the rule without it
    runtime_out, runtime_alpha = adaptive_act(lambda st, ua, level: csa[dagger].act(st, ua, level), table, s, a, 1.0)
    same = runtime_alpha == choice.alpha.numpy()  # the runtime's whole act, over the torch graph: the same rows, the same actions
    assert same.mean() > 0.99 and (runtime_alpha[explained] == 0).all()
    np.testing.assert_allclose(runtime_out[same], out[same], atol=1e-5)


@pytest.mark.parametrize("restore_max", [1.0, 5.0])
def test_without_the_probes_intent_the_dagger_variant_picks_csa_adaptives_alpha(csa, restore_max):
    """probe_intent off: the plain student's probe, so both variants choose alike; CSA-dagger then denoises at that alpha."""
    rule = AdaptiveRule(restore_max=restore_max, probe_intent=False)
    plain, dagger = AdaptiveCSACopilot(csa[False], rule), AdaptiveCSACopilot(csa[True], rule)
    s, a = batch(48, seed=7, scale=0.5)
    plain.act(s, a, 1.0)
    out = dagger.act(s, a, 1.0)
    mine, theirs = dagger.last_choice, plain.last_choice
    assert torch.equal(mine.alpha, theirs.alpha) and torch.equal(mine.probe, theirs.probe) and len(torch.unique(mine.alpha)) > 1
    assert (mine.restored is None) == (restore_max == 1.0) and (mine.restored is None or torch.equal(mine.restored, theirs.restored))
    denoised = a if mine.restored is None else mine.restored.numpy()
    for i, alpha in enumerate(mine.alpha.tolist()):  # CSA-dagger on the (restored) action, under that action's own intent
        np.testing.assert_allclose(out[i], csa[True].act(s[i], denoised[i], alpha), atol=1e-6, err_msg=f"row {i}")
    with_intent = AdaptiveCSACopilot(csa[True], AdaptiveRule(restore_max=restore_max))
    with_intent.act(s, a, 1.0)
    assert not torch.equal(with_intent.last_choice.probe, mine.probe)  # the method's rule: the probe reads a_u's intent
    assert AdaptiveRule.from_settings(AdaptiveRule.parse_overrides("probe_intent=0")).probe_intent is False


def test_the_lengthened_probe_reads_the_intent_of_a_u_lengthened_and_the_output_its_own(csa, monkeypatch):
    """probe_lengthen: the probe is CSA-dagger under the intent of clamp(restore_max * a_u) to the data's range on the
    rows with room to grow (probe_lengthen_room * a_u in range), of a_u itself on the others; every row's output is
    still CSA-dagger at its alpha on the (restored) action under that action's own intent, the forward model runs once
    more only on an act whose probe read a lengthened action (a row without room is the rule without the lengthened
    probe, bit for bit), and the constant is a no-op without a_u's intent or without restoration."""
    rule = AdaptiveRule(probe_lengthen=True)
    copilot = AdaptiveCSACopilot(csa[True], rule)
    s, a = batch(48, seed=8, scale=0.5)
    a[:16] *= 2.0  # rows up to the range's bounds: some with no room to double
    out = copilot.act(s, a, 1.0)
    choice = copilot.last_choice
    st, at = torch.from_numpy(s), torch.from_numpy(a)
    n = csa[True].normalizer
    clamped = torch.maximum(torch.minimum(at * rule.restore_max, n.action_max), n.action_min)
    roomy = ((at * rule.probe_lengthen_room <= n.action_max) & (at * rule.probe_lengthen_room >= n.action_min)).all(-1)
    assert 0 < int(roomy.sum()) < len(a) and rule.probe_lengthen_room == 2.0
    lengthened = torch.where(roomy[:, None], clamped, at)
    assert torch.equal(copilot.probe_intent_action(at), lengthened) and not torch.equal(lengthened, at)
    every_row = AdaptiveCSACopilot(csa[True], AdaptiveRule(probe_lengthen=True, probe_lengthen_room=1.0))
    assert torch.equal(every_row.probe_intent_action(at), clamped)  # room 1: every row lengthened (the form of 0b1e4bc)
    expected_probe = csa[True].act_given_intent(st, at, rule.probe_alpha, csa[True].intent(st, lengthened))
    assert torch.equal(choice.probe, expected_probe) and len(torch.unique(choice.alpha)) > 1
    assert AdaptiveRule().lengthens_probe  # the method's rule (PROBE_LENGTHEN)
    own = AdaptiveCSACopilot(csa[True], AdaptiveRule(probe_lengthen=False))
    own.act(s, a, 1.0)
    assert not torch.equal(own.last_choice.probe, choice.probe)  # probe_lengthen=0: the probe reads a_u's own intent
    denoised = a if choice.restored is None else choice.restored.numpy()
    for i, alpha in enumerate(choice.alpha.tolist()):
        np.testing.assert_allclose(out[i], csa[True].act(s[i], denoised[i], alpha), atol=1e-6, err_msg=f"row {i}")
    assert ((choice.alpha >= 0) & (choice.alpha <= 1)).all()
    np.testing.assert_array_equal(copilot.act(s, a, 1.0), out)  # deterministic
    calls = {"intent": 0}
    intent = csa[True].intent
    monkeypatch.setattr(csa[True], "intent", lambda *x: calls.__setitem__("intent", calls["intent"] + 1) or intent(*x))
    denoised_rows = (choice.restored == at).all(-1) & (choice.alpha > 0)  # rows neither restored nor left as is
    for has_room, intents in ((True, 2), (False, 1)):  # the forward model once more only when the probe's action was lengthened
        i = (denoised_rows & (roomy == has_room)).nonzero()[0, 0]
        calls["intent"] = 0
        out_i = copilot.act(s[i:i + 1], a[i:i + 1], 1.0)
        assert calls["intent"] == intents and copilot.extra_calls(1.0) == 2
        if not has_room:  # no room: the probe reads a_u's own intent, so this is the rule without the lengthened probe, bit for bit
            np.testing.assert_array_equal(out_i, own.act(s[i:i + 1], a[i:i + 1], 1.0))
    monkeypatch.undo()
    for off in ({"probe_intent": False}, {"restore_max": 1.0}):  # no probe under a_u's intent, or nothing to lengthen it by
        with_it, without = (AdaptiveCSACopilot(csa[True], AdaptiveRule(**off, probe_lengthen=flag)) for flag in (True, False))
        assert not AdaptiveRule(**off, probe_lengthen=True).lengthens_probe
        np.testing.assert_array_equal(with_it.act(s, a, 1.0), without.act(s, a, 1.0))
    assert AdaptiveCSACopilot(csa[False], rule).act(s, a, 1.0).tolist() == AdaptiveCSACopilot(csa[False]).act(s, a, 1.0).tolist()
    assert AdaptiveRule.from_settings(AdaptiveRule.parse_overrides("probe_lengthen=1")).probe_lengthen is True


def test_the_rule_parses_and_checks_without_torch():
    """The command line, the unit store and the export read the rule where no student runs (`copilots/adaptive_rule.py`):
    parsing and checking an override must not import torch, and a bad one still names the constant."""
    code = ("import sys\n"
            "from csa_lightning.copilots.adaptive_rule import AdaptiveRule\n"
            "rule = AdaptiveRule.from_settings(AdaptiveRule.parse_overrides('restore_explained=0.25,grid_levels=11'))\n"
            "assert (rule.restore_explained, rule.grid_levels) == (0.25, 11), rule\n"
            "try:\n"
            "    AdaptiveRule.from_settings({'restore_explained': 1.0})\n"
            "except ValueError as error:\n"
            "    assert 'restore_explained' in str(error), error\n"
            "else:\n"
            "    raise AssertionError('restore_explained=1 was accepted')\n"
            "print('torch' in sys.modules)\n")
    done = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, check=True)
    assert done.stdout.strip() == "False", done.stdout + done.stderr


MEMORY = AdaptiveRule(error_memory=0.5)  # the rule with the error memory (`ERROR_MEMORY`, off in the method)


@pytest.mark.parametrize("dagger", [False, True])
def test_the_error_memory_starts_each_episode_as_the_rule_without_it_and_is_deterministic_for_a_history(csa, dagger):
    remembering, plain = AdaptiveCSACopilot(csa[dagger], MEMORY), AdaptiveCSACopilot(csa[dagger])
    s, a = batch(16, seed=3)
    remembering.reset(16)
    np.testing.assert_array_equal(remembering.act(s, a, 1.0), plain.act(s, a, 1.0))  # no last displacement yet
    history = [batch(16, seed=k) for k in (4, 5, 6)]
    first = [remembering.act(hs, ha, 1.0) for hs, ha in history]
    remembering.reset(16)
    remembering.act(s, a, 1.0)
    again = [remembering.act(hs, ha, 1.0) for hs, ha in history]
    for x, y in zip(first, again):
        np.testing.assert_array_equal(x, y)


def test_a_persistent_displacement_is_read_as_the_students_error_and_assisted_less(csa):
    """The same displacement step after step is what the student's own error looks like (smooth along an episode), not a
    pilot's noise (drawn afresh each step): the noise left, and so alpha, falls towards 0 and stays in [0, cap]."""
    copilot = AdaptiveCSACopilot(csa[False], AdaptiveRule(error_memory=0.5, restore_max=1.0))
    s, a = batch(32, seed=7, scale=1.0)
    copilot.reset(32)
    alphas, noise = [], []
    for k in range(8):
        copilot.act(s, a + np.float32(1e-4 * k), 1.0)  # never the same action twice (a held one keeps the estimate)
        alphas.append(copilot.last_choice.alpha.clone())
        noise.append(copilot.last_choice.sigma_hat.clone())
    assert alphas[0].max() > 0
    for before, after in zip(noise, noise[1:]):
        assert (after <= before + 1e-6).all()
    assert (alphas[-1] <= alphas[0]).all() and alphas[-1].sum() < alphas[0].sum()
    assert ((alphas[-1] >= 0) & (alphas[-1] <= 1)).all()


def test_a_held_action_keeps_the_memorys_estimate(csa):
    """A held action (a laggy pilot's repeat, a key held down) is the pilot's own persistent displacement, not the
    student's: the estimate stays what it was before the hold, however long it lasts."""
    copilot = AdaptiveCSACopilot(csa[False], AdaptiveRule(error_memory=0.5, restore_max=1.0))
    s, a = batch(32, seed=17)
    copilot.reset(32)
    copilot.act(s, a, 1.0)
    held = a + np.float32(1e-3)
    noise = []
    for _ in range(5):
        copilot.act(s, held, 1.0)
        noise.append(copilot.last_choice.sigma_hat.clone())
    for later in noise[1:]:
        assert torch.equal(later, noise[0])


def test_white_displacements_keep_the_noise_estimate_of_the_rule_without_memory(csa):
    """A pilot whose noise is fresh each step: the lag-1 products average out, so the memory takes little away."""
    copilot, plain = AdaptiveCSACopilot(csa[False], AdaptiveRule(error_memory=0.5, restore_max=1.0)), AdaptiveCSACopilot(csa[False], NO_RESTORE)
    s, _ = batch(256, seed=8)
    rng = np.random.default_rng(9)
    copilot.reset(256)
    ratios = []
    for _ in range(6):
        a = rng.uniform(-1, 1, size=(256, 2)).astype(np.float32)
        copilot.act(s, a, 1.0)
        plain.act(s, a, 1.0)
        ratios.append(float(copilot.last_choice.sigma_hat.mean() / plain.last_choice.sigma_hat.mean()))
    assert min(ratios) > 0.8 and ratios[0] == 1.0


def test_the_error_memory_follows_each_episode_through_its_rows(csa):
    """Acting on some episodes (`rows=`, a rollout's live ones) remembers each episode's own history: the same as acting on
    every episode and keeping those rows."""
    whole, split = AdaptiveCSACopilot(csa[False], MEMORY), AdaptiveCSACopilot(csa[False], MEMORY)
    steps = [batch(8, seed=k) for k in range(10, 14)]
    whole.reset(8)
    split.reset(8)
    odd, even = np.arange(1, 8, 2), np.arange(0, 8, 2)
    for s, a in steps:
        expected = whole.act(s, a, 1.0)
        np.testing.assert_allclose(split.act(s[odd], a[odd], 1.0, rows=odd), expected[odd], atol=1e-6)
        np.testing.assert_allclose(split.act(s[even], a[even], 1.0, rows=even), expected[even], atol=1e-6)


def test_the_error_memory_asks_for_a_reset_that_fits_the_batch(csa):
    copilot = AdaptiveCSACopilot(csa[False], MEMORY)
    s, a = batch(4, seed=15)
    copilot.act(s, a, 1.0)  # never reset: one stream of episodes in these 4 rows (a control loop)
    with pytest.raises(ValueError, match=r"copilot.reset\(num_episodes\)"):
        copilot.act(*batch(6, seed=16), 1.0)
    with pytest.raises(ValueError, match="rows"):
        copilot.act(s, a, 1.0, rows=[0, 1, 2, 9])
    with pytest.raises(ValueError, match="integer >= 1"):
        copilot.reset(0)
    with pytest.raises(ValueError, match=r"error_memory must be a number in \[0, 1\)"):
        AdaptiveRule(error_memory=1.0)
    constant = AdaptiveCSACopilot(csa[False], AdaptiveRule(error_memory=0.5, alpha_min=0.3, alpha_max=0.3))
    assert constant.memory is None  # a constant rule makes no probe: the fixed copilot, memory or not
    np.testing.assert_array_equal(constant.act(s, a, 1.0), csa[False].act(s, a, 0.3))


def test_the_runtime_refuses_a_table_whose_error_memory_is_out_of_range(csa):
    meta = json.loads(json.dumps(AdaptiveCSACopilot(csa[False], MEMORY).table()))
    assert AdaptiveTable.from_metadata(meta, 2).remembers
    meta["rule"]["error_memory"] = 1.5
    with pytest.raises(ValueError, match="error_memory 1.5"):
        AdaptiveTable.from_metadata(meta, 2)


FRESH = AdaptiveRule(fresh_floor=0.2, restore_max=1.0)  # the fresh-noise floor (`FRESH_FLOOR`, off in the method)


@pytest.mark.parametrize("dagger", [False, True])
def test_the_fresh_floor_lifts_the_assisted_rows_of_fresh_noise_only(csa, dagger):
    """An episode's first step has no persistent part (e2 0): every assisted row is fresh noise and gets the floor at
    least, the unassisted ones keep 0, the others the rule's alpha; a displacement that repeats step after step (not a
    held action) is persistent, and the rule's own alpha comes back. Always in [0, cap]."""
    # gain 1, unscaled: the tiny student's probe moves these actions (~1e-2 and ~1e-1 long) to levels on both sides of 0.2
    unscaled = {"restore_max": 1.0, "gain": 1.0, "error_reference": 0.0}
    floored, plain = (AdaptiveCSACopilot(csa[dagger], AdaptiveRule(fresh_floor=f, **unscaled)) for f in (0.2, 0.0))
    s, a = batch(64, seed=31, scale=0.02)
    a[32:] *= 10
    assert floored.memory is not None and floored.rule.remembers
    firsts = {}
    for cap in (1.0, 0.1):
        floored.reset(64)
        first = firsts[cap] = floored.choose_alpha(torch.from_numpy(s), torch.from_numpy(a), cap).alpha
        rule = plain.choose_alpha(torch.from_numpy(s), torch.from_numpy(a), cap).alpha
        assisted = rule > 0
        assert assisted.any() and (~assisted).any() and (rule[assisted] < min(0.2, cap)).any()  # the sample crosses the floor
        assert torch.equal(first[assisted], rule[assisted].clamp(min=min(0.2, cap))) and (first[~assisted] == 0).all()
        assert ((first >= 0) & (first <= cap)).all()
    floored.reset(64)
    for k in range(8):
        last = floored.choose_alpha(torch.from_numpy(s), torch.from_numpy(a + np.float32(1e-5 * k)), 1.0).alpha
    assert torch.equal(last, plain.choose_alpha(torch.from_numpy(s), torch.from_numpy(a + np.float32(1e-5 * 7)), 1.0).alpha)
    assert not torch.equal(last, firsts[1.0])


def test_the_fresh_floor_is_deterministic_for_a_history_and_off_in_a_constant_rule(csa):
    copilot = AdaptiveCSACopilot(csa[False], FRESH)
    history = [batch(16, seed=k) for k in (40, 41, 42)]
    runs = []
    for _ in range(2):
        copilot.reset(16)
        runs.append([copilot.act(s, a, 1.0) for s, a in history])
    for x, y in zip(*runs):
        np.testing.assert_array_equal(x, y)
    constant = AdaptiveCSACopilot(csa[False], AdaptiveRule(fresh_floor=0.2, alpha_min=0.3, alpha_max=0.3))
    assert constant.memory is None and not constant.rule.remembers
    s, a = history[0]
    np.testing.assert_array_equal(constant.act(s, a, 1.0), csa[False].act(s, a, 0.3))


def test_the_runtime_applies_the_fresh_floor_as_the_torch_copilot_does(csa):
    """The torch-free runtime (`adaptive_act`, over the torch graph here) keeps the same selector memory and floor: the
    same alphas step after step, and a table with a fresh constant out of range is refused."""
    from csa_lightning.runtime.adaptive import RuleMemory

    copilot = AdaptiveCSACopilot(csa[False], AdaptiveRule(fresh_floor=0.2, restore_max=1.0, gain=1.0, error_reference=0.0))
    meta = json.loads(json.dumps(copilot.table()))
    table = AdaptiveTable.from_metadata(meta, 2)
    assert table.remembers
    memory = RuleMemory(table.rule)
    copilot.reset(64)
    memory.reset(64, 2)
    s, a = batch(64, seed=33, scale=0.02)
    a[32:] *= 10
    for k in range(4):
        step = a + np.float32(1e-4 * k) * (k % 2)  # fresh and persistent steps both
        copilot.act(s, step, 1.0)
        _, alpha = adaptive_act(lambda st, ua, level: csa[False].act(st, ua, level), table, s, step, 1.0, memory=memory)
        assert (alpha == copilot.last_choice.alpha.numpy()).mean() > 0.97
    for name, value in (("fresh_floor", 1.5), ("fresh_ratio", -1.0), ("fresh_memory", 1.0)):
        bad = json.loads(json.dumps(meta))
        bad["rule"][name] = value
        with pytest.raises(ValueError, match=f"{name} {value}"):
            AdaptiveTable.from_metadata(bad, 2)
