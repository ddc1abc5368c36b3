"""Issue 12: the ONNX export and the torch-free runtime agree with the torch copilot (parity over the data's
range, the same input checks and messages, never a non-finite action), and the lean torch path."""

import json
import subprocess
import sys
import threading
from pathlib import Path

import numpy as np
import pytest
import torch

from csa_lightning import CSACopilot
from csa_lightning.cli import run_subcommand
from csa_lightning.deploy.export import main as export_main
from csa_lightning.deploy.export import sample_inputs
from csa_lightning.diffusion import edm
from csa_lightning.runtime import OnnxCopilot, alpha_to_sigma
from helpers import tiny_checkpoints

ROOT = Path(__file__).resolve().parents[1]
ALPHAS = [0.01, 0.1, 0.25, 0.4, 0.5, 0.6, 20 / 29, 0.8, 0.9, 1.0]
PARITY_SAMPLES = 10_000
ATOL = 1e-5
FIXED_ALPHA = 20 / 29  # the public CSA code's setting


@pytest.fixture(scope="module")
def exported(tmp_path_factory):
    root = tmp_path_factory.mktemp("export")
    ckpts = tiny_checkpoints(root)
    paths = {"csa": str(root / "csa.onnx"), "csa-dagger": str(root / "csa-dagger.onnx")}
    run_subcommand("export", ["--checkpoint", ckpts["student"], "--format", "onnx", "--out", paths["csa"]])  # the CLI's route
    export_main(["--checkpoint", ckpts["student"], "--dagger", "--out", paths["csa-dagger"]])
    export_main(["--checkpoint", ckpts["student"], "--dagger", "--alpha", str(FIXED_ALPHA), "--out", str(root / "fixed.onnx")])
    return ckpts, paths | {"fixed": str(root / "fixed.onnx")}


def torch_copilot(ckpts, name: str, scripted: bool = True) -> CSACopilot:
    return CSACopilot.from_checkpoint(ckpts["student"], dagger=name == "csa-dagger", scripted=scripted)


@pytest.mark.parametrize("name", ["csa", "csa-dagger"])
def test_onnx_matches_torch_over_the_data_range(exported, name):
    ckpts, paths = exported
    runtime = OnnxCopilot(paths[name])
    scripted, eager = torch_copilot(ckpts, name), torch_copilot(ckpts, name, scripted=False)
    state, action = sample_inputs(scripted.normalizer.stats(), PARITY_SAMPLES, seed=1)
    for alpha in ALPHAS:
        out = runtime.act(state, action, alpha)
        assert out.shape == action.shape and out.dtype == np.float32
        for reference in (scripted, eager):
            err = float(np.abs(out - reference.act(state, action, alpha)).max())
            assert err <= ATOL, f"{name} alpha={alpha:.3f}: max |onnx - torch| = {err:.3g} (scripted={reference.scripted})"


def test_fixed_alpha_export_matches_torch_and_refuses_other_alphas(exported):
    ckpts, paths = exported
    runtime = OnnxCopilot(paths["fixed"])
    assert runtime.fixed_alpha == FIXED_ALPHA and runtime.name == "csa-dagger"
    assert [i.name for i in runtime.session.get_inputs()] == ["state", "user_action"]
    torch_dagger = torch_copilot(ckpts, "csa-dagger")
    state, action = sample_inputs(torch_dagger.normalizer.stats(), PARITY_SAMPLES, seed=4)
    assert float(np.abs(runtime.act(state, action, FIXED_ALPHA) - torch_dagger.act(state, action, FIXED_ALPHA)).max()) <= ATOL
    np.testing.assert_allclose(runtime.act(state[0], action[0], FIXED_ALPHA), torch_dagger.act(state[0], action[0], FIXED_ALPHA), atol=ATOL)
    np.testing.assert_array_equal(runtime.act(state, action, 0.0), action)  # alpha = 0 is the identity, as ever
    with pytest.raises(ValueError, match=r"exported for alpha=0.689655 only \(export --alpha\), got alpha=0.5: re-export it without --alpha"):
        runtime.act(state, action, 0.5)
    with pytest.raises(SystemExit, match=r"alpha must be in \(0, 1\] for a fixed-alpha export"):
        export_main(["--checkpoint", ckpts["student"], "--alpha", "0", "--out", paths["fixed"] + ".x"])


def test_batch_one_io_binding_agrees_with_batched_run(exported):
    ckpts, paths = exported
    runtime = OnnxCopilot(paths["csa-dagger"])
    state, action = sample_inputs(torch_copilot(ckpts, "csa").normalizer.stats(), 8, seed=2)
    batched = runtime.act(state, action, 0.6)
    rows = np.stack([runtime.act(s, a, 0.6) for s, a in zip(state, action)])
    np.testing.assert_allclose(rows, batched, atol=1e-6)  # other kernels at batch 1: rounding only
    first = runtime.act(state[0], action[0], 0.6)
    runtime.act(state[1], action[1], 0.6)  # the preallocated output buffer is reused: results must be copies
    np.testing.assert_array_equal(first, rows[0])


def test_concurrent_calls_are_safe(exported):
    ckpts, paths = exported
    runtime = OnnxCopilot(paths["csa"])
    state, action = sample_inputs(torch_copilot(ckpts, "csa").normalizer.stats(), 64, seed=3)
    expected = np.stack([runtime.act(s, a, 0.5) for s, a in zip(state, action)])
    results = np.zeros_like(expected)

    def work(rows):
        for _ in range(20):
            for i in rows:
                results[i] = runtime.act(state[i], action[i], 0.5)

    threads = [threading.Thread(target=work, args=(range(k, 64, 4),)) for k in range(4)]
    for t in threads:
        t.start()
    for t in threads:
        t.join()
    np.testing.assert_array_equal(results, expected)


def bad_inputs():
    s, a = np.zeros((3, 4), np.float32), np.zeros((3, 2), np.float32)
    nan_action = a.copy()
    nan_action[1, 0] = np.nan
    inf_state = s.copy()
    inf_state[2, 3] = np.inf
    huge = np.zeros(4)
    huge[1] = 1e39  # finite in float64, inf in float32
    return {
        "nan user_action": (s, nan_action, 0.5),
        "inf state": (inf_state, a, 0.5),
        "float64 beyond float32": (huge, np.zeros(2), 0.5),
        "huge user_action": (np.zeros(4, np.float32), np.array([0.0, -1e39]), 0.5),
        "state shape": (np.zeros((3, 5), np.float32), a, 0.5),
        "user_action shape": (s, np.zeros((3, 3), np.float32), 0.5),
        "state 3-d": (np.zeros((3, 1, 4), np.float32), a, 0.5),
        "batch sizes": (s[:2], a, 0.5),
        "alpha above 1": (s, a, 1.5),
        "alpha below 0": (s, a, -0.1),
        "alpha nan": (s, a, float("nan")),
        "alpha bool": (s, a, True),
        "alpha numpy bool": (s, a, np.bool_(False)),
        "alpha str": (s, a, "0.3"),
        "alpha None": (s, a, None),
    }


@pytest.mark.parametrize("case", list(bad_inputs()))
def test_runtime_rejects_what_the_copilot_rejects_with_the_same_message(exported, case):
    ckpts, paths = exported
    args = bad_inputs()[case]
    with pytest.raises((TypeError, ValueError)) as torch_error:
        torch_copilot(ckpts, "csa").act(*args)
    with pytest.raises((TypeError, ValueError)) as onnx_error:
        OnnxCopilot(paths["csa"]).act(*args)
    assert type(onnx_error.value) is type(torch_error.value)
    assert str(onnx_error.value) == str(torch_error.value)


def test_runtime_wants_numpy_user_actions(exported):
    with pytest.raises(TypeError, match="user_action must be a numpy array, got list"):
        OnnxCopilot(exported[1]["csa"]).act(np.zeros(4, np.float32), [0.0, 0.0], 0.5)


def test_runtime_never_returns_a_non_finite_action(exported, monkeypatch):
    runtime = OnnxCopilot(exported[1]["csa-dagger"])
    for value in (1e10, 1e20, 1e30, 3e38):  # finite, far outside the data: a finite action or a ValueError
        s = np.zeros((2, 4), np.float32)
        s[1, 2] = value
        try:
            out = runtime.act(s, np.full((2, 2), 0.5, np.float32), 0.7)
        except ValueError as err:
            assert "non-finite action" in str(err) and "row 1" in str(err)
        else:
            assert np.isfinite(out).all()
    # a graph that does produce NaN (as torch's does at 1e30) is caught, with the rows named, on both paths
    nan_out = lambda names, feeds: [np.full(feeds["user_action"].shape, np.nan, np.float32)]  # noqa: E731
    monkeypatch.setattr(runtime.session, "run", nan_out, raising=False)
    with pytest.raises(ValueError, match=r"the csa-dagger copilot produced a non-finite action at alpha=0.5 from finite inputs \(rows \[0, 1, 2\]"):
        runtime.act(np.zeros((3, 4), np.float32), np.zeros((3, 2), np.float32), 0.5)
    runtime._binding = None  # batch 1 through `run` too
    with pytest.raises(ValueError, match="non-finite action"):
        runtime.act(np.zeros(4, np.float32), np.zeros(2, np.float32), 0.5)


def test_alpha_zero_returns_the_user_action_unclipped(exported):
    runtime = OnnxCopilot(exported[1]["csa"])
    a = np.array([[0.3, -0.9], [5.0, -5.0]], np.float32)
    out = runtime.act(np.zeros((2, 4), np.float32), a, 0)
    np.testing.assert_array_equal(out, a)
    assert out is not a
    one = runtime.act(np.zeros(4), np.array([0.1, 0.2]), 0.4)
    assert one.shape == (2,) and one.dtype == np.float64  # the user action's shape and float dtype, as Copilot.act


def test_metadata_describes_the_model(exported):
    ckpts, paths = exported
    checkpoint = torch.load(ckpts["student"], weights_only=True)
    d = checkpoint["csa"]["denoiser"]
    for name, path in paths.items():
        m = OnnxCopilot(path).metadata
        assert m["copilot"] == name.replace("fixed", "csa-dagger") and m["dagger"] == (name != "csa")
        assert (m["state_dim"], m["action_dim"]) == (4, 2)
        assert len(m["action_low"]) == len(m["action_high"]) == 2
        assert set(m["normalizer"]) >= {"state_mean", "state_std", "action_min", "action_max"}
        assert (m["sigma"]["sigma_min"], m["sigma"]["sigma_max"], m["sigma"]["rho"]) == (d["sigma_min"], d["sigma_max"], d["rho"])
        assert len(m["config_sha256"]) == 64 and len(m["checkpoint_sha256"]) == 64
        assert m["versions"]["torch"].startswith("2.") and m["versions"]["onnxruntime"] != "not installed"
        assert m["export_check"]["max_abs_error"] <= ATOL and m["opset"] >= 17
    hashes = {OnnxCopilot(p).metadata["config_sha256"] for p in paths.values()}
    assert len(hashes) == 1  # one training config, three graphs
    assert OnnxCopilot(paths["csa"]).metadata["alpha"] is None and OnnxCopilot(paths["fixed"]).metadata["alpha"] == FIXED_ALPHA


def test_runtime_sigma_is_the_torch_sigma():
    for alpha in np.linspace(0, 1, 101):
        torch_sigma = edm.alpha_to_sigma(float(alpha), edm.SIGMA_MIN, edm.SIGMA_MAX, edm.RHO)
        assert alpha_to_sigma(float(alpha), edm.SIGMA_MIN, edm.SIGMA_MAX, edm.RHO) == pytest.approx(torch_sigma, rel=1e-12)


def test_dagger_export_needs_a_forward_model(exported, tmp_path):
    checkpoint = torch.load(exported[0]["student"], weights_only=True)
    checkpoint["csa"]["forward"] = None
    checkpoint["state_dict"] = {k: v for k, v in checkpoint["state_dict"].items() if not k.startswith("forward_model.")}
    path = tmp_path / "no_forward.ckpt"
    torch.save(checkpoint, path)
    with pytest.raises(SystemExit, match="distilled without a forward model.*drop --dagger"):
        export_main(["--checkpoint", str(path), "--dagger", "--out", str(tmp_path / "x.onnx")])
    assert not (tmp_path / "x.onnx").exists()
    with pytest.warns(DeprecationWarning, match="--joint is deprecated"), pytest.raises(SystemExit, match="without a forward model"):
        export_main(["--checkpoint", str(path), "--joint", "--out", str(tmp_path / "x.onnx")])


def test_export_errors_name_what_to_fix(exported, tmp_path):
    with pytest.raises(SystemExit, match="checkpoint not found"):
        export_main(["--checkpoint", str(tmp_path / "missing.ckpt")])
    with pytest.raises(SystemExit, match="expected a 'consistency_student'"):
        export_main(["--checkpoint", exported[0]["teacher"], "--out", str(tmp_path / "t.onnx")])
    with pytest.raises(SystemExit, match="opset >= 17"):
        export_main(["--checkpoint", exported[0]["student"], "--opset", "13"])
    with pytest.raises(FileNotFoundError, match="python -m csa_lightning export"):
        OnnxCopilot(tmp_path / "missing.onnx")


def test_the_runtime_imports_no_torch(exported, exported_adaptive):
    code = (
        "import sys\n"
        "import numpy as np\n"
        "import csa_lightning.runtime as runtime\n"
        "assert 'torch' not in sys.modules and 'onnxruntime' not in sys.modules, 'import'\n"
        f"for path in ({exported[1]['csa-dagger']!r}, {exported_adaptive[1]['csa-dagger-adaptive']!r}):\n"
        "    c = runtime.OnnxCopilot(path)\n"
        "    out = c.act(np.zeros((3, 4), np.float32), np.full((3, 2), 0.7, np.float32), 0.5)\n"
        "    assert np.isfinite(out).all()\n"
        "leaked = sorted(m for m in sys.modules if m == 'torch' or m.startswith(('torch.', 'lightning')))\n"
        "assert not leaked, leaked\n"
        "print('ok')\n"
    )
    done = subprocess.run([sys.executable, "-c", code], cwd=ROOT, capture_output=True, text=True, timeout=120)
    assert done.returncode == 0 and done.stdout.strip() == "ok", done.stderr


def test_lean_torch_path_is_one_graph_call(exported, monkeypatch):
    """Numpy in: `act` is validation.guarded_act around the frozen graph; no tensor checks, no autograd guard."""
    copilot = torch_copilot(exported[0], "csa")
    s, a = np.zeros(4, np.float32), np.full(2, 0.2, np.float32)
    expected = copilot.act(s, a, 0.5)

    def forbidden(*args, **kwargs):
        raise AssertionError("the numpy path must not take the tensor path")

    monkeypatch.setattr(CSACopilot, "_as_batch", forbidden)
    monkeypatch.setattr(CSACopilot, "_act", forbidden)
    monkeypatch.setattr(CSACopilot, "_eager", forbidden)
    np.testing.assert_array_equal(copilot.act(s, a, 0.5), expected)
    assert len(copilot._sigmas) == 1  # the per-alpha constants were computed once


def test_export_writes_valid_onnx_with_metadata_props(exported):
    onnx = pytest.importorskip("onnx")
    model = onnx.load(exported[1]["csa"])
    onnx.checker.check_model(model)
    props = {p.key: p.value for p in model.metadata_props}
    assert {"csa.format", "csa.state_dim", "csa.action_low", "csa.sigma", "csa.config_sha256", "csa.versions"} <= set(props)
    assert json.loads(props["csa.state_dim"]) == 4
    assert [i.name for i in model.graph.input] == ["state", "user_action", "sigma"]


# --- the adaptive copilot's export (issue 14) ----------------------------------------------------
ADAPTIVE_CAPS = [1.0, 0.5, 0.2]


@pytest.fixture(scope="module")
def exported_adaptive(exported):
    ckpts, _ = exported
    root = Path(ckpts["student"]).parent
    paths = {"csa-adaptive": str(root / "adaptive.onnx"), "csa-dagger-adaptive": str(root / "dagger-adaptive.onnx"),
             "gain1": str(root / "gain1.onnx"), "no_restore": str(root / "no_restore.onnx"), "plain_probe": str(root / "plain_probe.onnx"),
             "own_intent": str(root / "own_intent.onnx"), "memory": str(root / "memory.onnx"),
             "floor": str(root / "floor.onnx"), "fresh": str(root / "fresh.onnx")}
    run_subcommand("export", ["--checkpoint", ckpts["student"], "--adaptive", "--out", paths["csa-adaptive"]])
    export_main(["--checkpoint", ckpts["student"], "--dagger", "--adaptive", "--out", paths["csa-dagger-adaptive"]])
    export_main(["--checkpoint", ckpts["student"], "--adaptive", "--adaptive_rule", "gain=1", "--out", paths["gain1"]])
    export_main(["--checkpoint", ckpts["student"], "--dagger", "--adaptive", "--adaptive_rule", "restore_max=1", "--out", paths["no_restore"]])
    export_main(["--checkpoint", ckpts["student"], "--dagger", "--adaptive", "--adaptive_rule", "probe_intent=0", "--out", paths["plain_probe"]])
    export_main(["--checkpoint", ckpts["student"], "--dagger", "--adaptive", "--adaptive_rule", "probe_lengthen=0", "--out", paths["own_intent"]])
    export_main(["--checkpoint", ckpts["student"], "--adaptive", "--adaptive_rule", "error_memory=0.5", "--out", paths["memory"]])
    export_main(["--checkpoint", ckpts["student"], "--adaptive", "--adaptive_rule", "assist_min=0.2", "--out", paths["floor"]])
    export_main(["--checkpoint", ckpts["student"], "--adaptive", "--adaptive_rule", "fresh_floor=0.2", "--out", paths["fresh"]])
    return ckpts, paths


@pytest.mark.parametrize("name, path, rule", [("csa-adaptive", "csa-adaptive", None), ("csa-dagger-adaptive", "csa-dagger-adaptive", None),
                                              ("csa-dagger-adaptive", "no_restore", {"restore_max": 1.0}),
                                              ("csa-dagger-adaptive", "plain_probe", {"probe_intent": False}),
                                              ("csa-dagger-adaptive", "own_intent", {"probe_lengthen": False}),
                                              ("csa-adaptive", "floor", {"assist_min": 0.2})])
def test_adaptive_onnx_picks_the_torch_copilots_alphas_and_actions(exported_adaptive, name, path, rule):
    from csa_lightning.copilots.adaptive import AdaptiveCSACopilot
    from csa_lightning.copilots.adaptive_rule import AdaptiveRule

    ckpts, paths = exported_adaptive
    runtime = OnnxCopilot(paths[path])
    assert runtime.name == name and runtime.nfe(0.5) == 2 and runtime.nfe(0.0) == 0
    assert runtime.adaptive.restores == (rule != {"restore_max": 1.0})  # the method's rule restores; restore_max=1 does not
    if path == "floor":  # the floor travels as the table's levels: none assisted below it
        assert runtime.adaptive.levels[0] == 0.0 and runtime.adaptive.levels[1:].min() == 0.2
    assert runtime.gated == (path == "plain_probe")  # the plain probe: one graph with an intent_gate input
    assert runtime.lengthened == (path == "csa-dagger-adaptive")  # the method's lengthened probe: a graph with an intent_action input
    dagger = name == "csa-dagger-adaptive"
    state, action = sample_inputs(torch_copilot(ckpts, "csa").normalizer.stats(), PARITY_SAMPLES, seed=5)
    for scripted in (True, False):
        reference = AdaptiveCSACopilot.from_checkpoint(ckpts["student"], dagger=dagger, scripted=scripted,
                                                       rule=AdaptiveRule.from_settings(rule))
        for cap in ADAPTIVE_CAPS:
            out, expected = runtime.act(state, action, cap), reference.act(state, action, cap)
            chosen, torch_alpha = runtime.last_alpha, reference.last_choice.alpha.numpy()
            assert ((chosen >= 0) & (chosen <= cap)).all()
            if cap > (rule or {}).get("assist_min", 0.0):  # at a cap the floor reaches, every assisted row is at the cap
                assert len(np.unique(chosen)) > 1
            same = chosen == torch_alpha
            assert same.mean() >= 0.999, f"{name} cap {cap}: {int((~same).sum())} rows at another level"
            assert float(np.abs(out[same] - expected[same]).max()) <= ATOL
    if runtime.lengthened:  # the runtime lengthens the probe's action on the rows torch does (those with room to grow) only
        theirs = reference.probe_intent_action(torch.from_numpy(action)).numpy()
        np.testing.assert_array_equal(runtime.adaptive.probe_intent_action(action), theirs)
        assert 0 < int((theirs == action).all(-1).sum()) < len(action)
    one = np.stack([runtime.act(s, a, 1.0) for s, a in zip(state[:20], action[:20])])  # batch 1 takes the io_binding path
    np.testing.assert_allclose(one, runtime.act(state[:20], action[:20], 1.0), atol=1e-6)
    np.testing.assert_array_equal(runtime.act(state, action, 0.0), action)


@pytest.mark.parametrize("path, rule", [("memory", {"error_memory": 0.5}), ("fresh", {"fresh_floor": 0.2})])
def test_the_exported_memories_follow_each_episode_as_the_torch_copilot_does(exported_adaptive, path, rule):
    """`error_memory`, and the fresh-noise floor's selector (`fresh_floor`): after `reset`, step after step and on a
    shrinking set of live episodes (`rows=`), the runtime picks the torch copilot's alphas and actions; and the memory is
    what moves them (a copilot without it picks others: lower alphas with the error memory, higher with the floor)."""
    from csa_lightning.copilots.adaptive import AdaptiveCSACopilot
    from csa_lightning.copilots.adaptive_rule import AdaptiveRule

    ckpts, paths = exported_adaptive
    runtime, forgetful = OnnxCopilot(paths[path]), OnnxCopilot(paths["csa-adaptive"])
    assert runtime.adaptive.remembers and not forgetful.adaptive.remembers
    reference = AdaptiveCSACopilot.from_checkpoint(ckpts["student"], rule=AdaptiveRule.from_settings(rule))
    stats, n = torch_copilot(ckpts, "csa").normalizer.stats(), PARITY_SAMPLES
    runtime.reset(n)
    reference.reset(n)
    state = sample_inputs(stats, n, seed=20)[0]
    for k in range(4):
        action = sample_inputs(stats, n, seed=21 + k)[1]
        rows = np.arange(n) if k < 2 else np.arange(0, n, 2)  # half the episodes ended
        out = runtime.act(state[rows], action[rows], 1.0, rows=rows)
        expected = reference.act(state[rows], action[rows], 1.0, rows=rows)
        same = runtime.last_alpha == reference.last_choice.alpha.numpy()
        assert same.mean() >= 0.99, f"step {k}: {int((~same).sum())} rows at another level"
        assert float(np.abs(out[same] - expected[same]).max()) <= ATOL
    forgetful.act(state[rows], action[rows], 1.0)
    towards = (runtime.last_alpha <= forgetful.last_alpha + 1e-12) if path == "memory" else (runtime.last_alpha >= forgetful.last_alpha - 1e-12)
    assert (forgetful.last_alpha != runtime.last_alpha).any() and towards.mean() > 0.5


def test_adaptive_export_carries_its_rule(exported_adaptive):
    from csa_lightning.copilots.adaptive import AdaptiveCSACopilot
    from csa_lightning.copilots.adaptive_rule import AdaptiveRule

    ckpts, paths = exported_adaptive
    default, gain1 = OnnxCopilot(paths["csa-adaptive"]).metadata, OnnxCopilot(paths["gain1"]).metadata
    assert default["adaptive"] == AdaptiveCSACopilot.from_checkpoint(ckpts["student"]).table()
    assert default["adaptive"]["rule"] == AdaptiveRule().to_dict() and gain1["adaptive"]["rule"]["gain"] == 1.0
    assert gain1["adaptive"]["thresholds"] != default["adaptive"]["thresholds"]
    check = default["export_check"]["adaptive"]
    assert check["max_abs_error"] <= ATOL and set(check["rows_at_another_level"]) == {"1", "0.3"}
    assert OnnxCopilot(exported_adaptive[1]["csa-adaptive"]).metadata["alpha"] is None
    assert OnnxCopilot(str(Path(paths["csa-adaptive"]).with_name("csa.onnx"))).adaptive is None  # plain exports stay plain


@pytest.mark.parametrize("flags, match", [
    (["--adaptive", "--alpha", "0.5"], "cannot be exported for one alpha"),
    (["--adaptive_rule", "gain=1"], "add --adaptive"),
    (["--adaptive", "--adaptive_rule", "gian=1"], r"unknown constant\(s\) \['gian'\]"),
    (["--adaptive", "--adaptive_rule", "alpha_min=2"], r"alpha_min must be a number in \[0, 1\]"),
])
def test_adaptive_export_refuses_what_cannot_work(exported, tmp_path, flags, match):
    out = tmp_path / "x.onnx"
    with pytest.raises(SystemExit, match=match):
        export_main(["--checkpoint", exported[0]["student"], *flags, "--out", str(out)])
    assert not out.exists()


def with_adaptive_table(source: str, out: Path, edit) -> Path:
    """A copy of an adaptive export at `out` whose csa.adaptive table is `edit(table)`."""
    onnx = pytest.importorskip("onnx")
    model = onnx.load(source)
    for prop in model.metadata_props:
        if prop.key == "csa.adaptive":
            prop.value = json.dumps(edit(json.loads(prop.value)))
    onnx.save(model, out)
    return out


@pytest.mark.parametrize("edit", [lambda table: {**table, "levels": table["levels"][:-1]},
                                  lambda table: {**table, "rule": {**table["rule"], "restore_explained": 1.5}},
                                  lambda table: {**table, "rule": {**table["rule"], "probe_lengthen_room": 0.5}}])
def test_a_damaged_adaptive_table_is_refused(exported_adaptive, tmp_path, edit):
    path = with_adaptive_table(exported_adaptive[1]["csa-adaptive"], tmp_path / "damaged.onnx", edit)
    with pytest.raises(ValueError, match="inconsistent csa.adaptive table.*export --adaptive"):
        OnnxCopilot(path)


@pytest.mark.parametrize("constant, what, name", [("probe_intent", "plain-probe", "intent_gate"),
                                                ("probe_lengthen", "lengthened-probe", "intent_action")])
def test_a_probe_rule_without_its_graph_input_is_refused(exported_adaptive, tmp_path, constant, what, name):
    """A dagger graph that computes its intent from user_action inside (probe_lengthen=0) cannot run the plain or the
    lengthened probe: the runtime says to re-export."""
    path = with_adaptive_table(exported_adaptive[1]["own_intent"], tmp_path / "no_input.onnx",
                               lambda table: {**table, "rule": {**table["rule"], constant: constant == "probe_lengthen"}})
    with pytest.raises(ValueError, match=f"{what} adaptive rule but no {name} input.*re-export"):
        OnnxCopilot(path)


def test_the_gated_step_is_csa_dagger_at_gate_one_and_the_plain_student_at_zero(exported):
    import torch

    dagger = torch_copilot(exported[0], "csa-dagger")
    folded, plain = dagger.folded(), dagger.with_dagger(False).folded()
    state, action = (torch.from_numpy(x) for x in sample_inputs(dagger.normalizer.stats(), 64, seed=9))
    constants, plain_constants = dagger.step_constants(0.4), dagger.with_dagger(False).step_constants(0.4)
    with torch.no_grad():
        assert torch.equal(folded.step_gated(state, action, torch.ones(1), *constants), folded.step(state, action, *constants))
        torch.testing.assert_close(folded.step_gated(state, action, torch.zeros(1), *constants), plain.step(state, action, *plain_constants),
                                   atol=1e-6, rtol=0)


def test_adaptive_exports_carry_their_own_format_and_constant_rules_skip_the_probe(exported_adaptive, tmp_path):
    """Format 2 (a format-1-only runtime would run the graph as plain CSA at the cap); a constant rule makes no
    probe call, as in torch; level 0 returns a copy, never the caller's array."""
    from csa_lightning.copilots.adaptive import AdaptiveCSACopilot
    from csa_lightning.copilots.adaptive_rule import AdaptiveRule

    ckpts, paths = exported_adaptive
    assert OnnxCopilot(paths["csa-adaptive"]).metadata["format"] == 2 and OnnxCopilot(str(Path(paths["csa-adaptive"]).with_name("csa.onnx"))).metadata["format"] == 1
    constant = str(tmp_path / "constant.onnx")
    export_main(["--checkpoint", ckpts["student"], "--adaptive", "--adaptive_rule", "alpha_min=0.3,alpha_max=0.3", "--out", constant])
    runtime, plain = OnnxCopilot(constant), OnnxCopilot(str(Path(paths["csa-adaptive"]).with_name("csa.onnx")))
    state, action = sample_inputs(torch_copilot(ckpts, "csa").normalizer.stats(), 64, seed=8)
    calls = []
    call = runtime.call
    runtime.call = lambda s, a, alpha: calls.append(alpha) or call(s, a, alpha)
    np.testing.assert_array_equal(runtime.act(state, action, 1.0), plain.act(state, action, 0.3))
    assert calls == [0.3] and runtime.nfe(1.0) == 1 and runtime.nfe(0.0) == 0
    zero = str(tmp_path / "zero.onnx")
    export_main(["--checkpoint", ckpts["student"], "--adaptive", "--adaptive_rule", "gain=0", "--out", zero])  # every row at level 0
    torch_zero = AdaptiveCSACopilot.from_checkpoint(ckpts["student"], rule=AdaptiveRule(gain=0.0))
    for copilot in (OnnxCopilot(zero), torch_zero):
        for s, a in ((state, action), (state[0], action[0])):
            out = copilot.act(s, a, 1.0)
            np.testing.assert_array_equal(out, a)
            assert not np.shares_memory(out, a)
