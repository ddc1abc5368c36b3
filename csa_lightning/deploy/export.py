"""`python -m csa_lightning export`: a student checkpoint as one ONNX graph for the torch-free runtime.

    python -m csa_lightning export --checkpoint runs/lander/student.ckpt [--dagger] --format onnx --out copilot.onnx
    python -m csa_lightning export --checkpoint runs/lander/student.ckpt --alpha 0.69   # one alpha, faster

The graph is `csa_lightning.copilots.folded.FoldedCSA.forward`: the normaliser, the consistency
preconditioning, the student and (CSA-dagger) the forward model, the same algebra as the torch
path's frozen graph. Inputs: state [B, S] and user_action [B, A] (float32, raw units, any B) and
sigma [1]; output: action [B, A], clipped to the env's bounds.

Why sigma is an input (not alpha, not an embedded alpha table): one graph serves every alpha in
[0, 1] exactly, as the torch path does (a table would restrict alpha to a grid or interpolate, and
break parity between grid points); sigma(alpha) is three floats of arithmetic whose parameters
(sigma_min, sigma_max, rho) are in the metadata, which `csa_lightning.runtime.OnnxCopilot` applies;
and the runtime handles alpha = 0 (the identity, no clipping) before the graph is reached.
The price: the graph recomputes what depends on sigma alone (c_skip, c_out, c_in, the time embedding;
~30 of its ~55 nodes) at every call. `--alpha A` exports instead a graph for that one alpha, with those
constants computed at export (inputs state and user_action only; ~24 nodes: act() ~1.4x faster at batch 1,
bench/latency.py); the runtime then refuses any other alpha but 0.

`--adaptive` (`csa-adaptive`, with `--dagger` `csa-dagger-adaptive`; `--adaptive_rule NAME=V,...` overrides
its constants as `evaluate` does) exports the same sigma-input graph plus the rule's table
(`csa.adaptive`: `AdaptiveCSACopilot.table`, the probe level, sigma_hat's bucket thresholds and levels,
the action scale), which `OnnxCopilot` applies in numpy (`csa_lightning.runtime.adaptive`): the probe call,
then one call per chosen level, the `alpha` of `act` being the cap, as in torch. For csa-dagger-adaptive with the
plain probe (`--adaptive_rule probe_intent=0`) the graph has a fourth input, intent_gate [1] (`FoldedCSA.step_gated`:
1 CSA-dagger, 0 the plain student), so that one graph serves both calls; it computes the forward model in both. With the
lengthened probe (the method's rule, `AdaptiveRule.probe_lengthen`) the fourth input is intent_action [B, A], the action
whose intent CSA-dagger reads (`IntentOf`: user_action for its calls at the chosen level, user_action lengthened for the
probe); `--adaptive_rule probe_lengthen=0` exports the three-input graph.

Metadata (ONNX metadata_props, keys `csa.*`, JSON values): format, copilot name, state / action dims,
action bounds (null: unbounded), the normaliser statistics (the data's range), the sigma schedule,
the SHA-256 of the training config (hyper-parameters and checkpoint metadata) and of the checkpoint
file, library versions, and the export check: the exported graph against the torch copilot's eager
path on inputs drawn from the normaliser's range (`--atol`, default 1e-5; the file is not written if
it fails); for `--adaptive` also the runtime's rule against the torch adaptive copilot (`check_adaptive`).
"""

from __future__ import annotations

import argparse
import contextlib
import hashlib
import io
import json
import logging
import math
import os
import warnings
from pathlib import Path
from typing import Any, Mapping, Sequence

import numpy as np
import torch

from csa_lightning.artefacts import file_sha256
from csa_lightning.atomic import atomic_write_bytes
from csa_lightning.copilots.adaptive import AdaptiveCSACopilot
from csa_lightning.copilots.adaptive_rule import AdaptiveRule, recorded_probe_error
from csa_lightning.copilots.csa import CSACopilot
from csa_lightning.modules.base import load_checkpoint
from csa_lightning.runtime.adaptive import AdaptiveTable, RuleMemory, adaptive_act
from csa_lightning.runtime.onnx_copilot import ADAPTIVE_FORMAT, FORMAT, INTENT_ACTION, INTENT_GATE, METADATA_PREFIX
from csa_lightning.versions import library_versions

FORMATS = ("onnx",)
DEFAULT_ATOL = 1e-5  # issue 12: max |onnx - torch| <= 1e-5 over the data's range
CHECK_ALPHAS = (0.1, 0.5, 20 / 29, 1.0)  # 20/29: the public CSA code's level 9 of 30 (edm.alpha_to_sigma)
CHECK_SAMPLES = 2048
# the adaptive check's caps: the rule alone (evaluation's default, copilots.OWN_ALPHAS) and a cap that binds
ADAPTIVE_CHECK_CAPS = (1.0, 0.3)
# Rows whose sigma_hat lies within float32 rounding of a bucket threshold may take the neighbouring level in
# onnxruntime and in torch (both right, the probe differing by ~1e-7); at most this share may, or the check fails.
MAX_LEVEL_DISAGREEMENT = 1e-3
STATE_SPREAD = 3.0  # states drawn within mean +- 3 std of the training data
EXPORT_BATCH = 2  # example batch for tracing: not 1, which torch.export would specialise
DEPLOY_PACKAGES = ("onnx", "onnxruntime", "onnxscript")
INPUT_NAMES, OUTPUT_NAMES = ("state", "user_action", "sigma"), ("action",)


def sample_inputs(stats: Mapping[str, Sequence[float]], n: int, seed: int = 0) -> tuple[np.ndarray, np.ndarray]:
    """n (state, user action) pairs from the data's range: states uniform in mean +- 3 std, actions
    uniform in [action_min, action_max] (the min-max range the normaliser maps to [-1, 1])."""
    rng = np.random.default_rng(seed)
    mean, std = np.asarray(stats["state_mean"]), np.asarray(stats["state_std"])
    a_min, a_max = np.asarray(stats["action_min"]), np.asarray(stats["action_max"])
    state = mean + STATE_SPREAD * std * rng.uniform(-1, 1, (n, mean.size))
    action = a_min + (a_max - a_min) * rng.uniform(0, 1, (n, a_min.size))
    return state.astype(np.float32), action.astype(np.float32)


def _json(value: Any) -> str:
    """JSON that every parser reads: non-finite floats (unbounded action limits) become null."""
    def clean(v: Any) -> Any:
        if isinstance(v, float) and not math.isfinite(v):
            return None
        if isinstance(v, dict):
            return {str(k): clean(x) for k, x in v.items()}
        if isinstance(v, (list, tuple)):
            return [clean(x) for x in v]
        return v
    return json.dumps(clean(value), sort_keys=True, default=str, allow_nan=False)


def config_sha256(checkpoint: Mapping[str, Any]) -> str:
    """SHA-256 of the training config: the Lightning hyper-parameters and the `csa` checkpoint metadata."""
    config = {"hyper_parameters": dict(checkpoint.get("hyper_parameters", {})), "csa": checkpoint["csa"]}
    return hashlib.sha256(_json(config).encode()).hexdigest()


def load_copilot(checkpoint_path: str | os.PathLike, dagger: bool) -> tuple[CSACopilot, dict[str, Any]]:
    """The eager CSA / CSA-dagger copilot of a student checkpoint, and the raw checkpoint (for its config)."""
    path = os.fspath(checkpoint_path)
    checkpoint = load_checkpoint(path, "consistency_student")
    if dagger and checkpoint["csa"].get("forward") is None:
        raise ValueError(
            f"{path!r} was distilled without a forward model, so it has no CSA-dagger to export: drop --dagger "
            "(plain CSA), or distil the student with forward_checkpoint set (conf/stages/student.yaml)"
        )
    return CSACopilot.from_checkpoint(path, dagger=dagger, device="cpu", scripted=False), checkpoint


class FixedAlpha(torch.nn.Module):
    """`FoldedCSA.step` with the constants of one alpha as buffers: (state, user_action) -> action."""

    def __init__(self, copilot: CSACopilot, alpha: float) -> None:
        super().__init__()
        self.folded = copilot.folded()
        for i, value in enumerate(copilot.step_constants(alpha)):
            self.register_buffer(f"constant_{i}", value.detach().clone())
        self.count = i + 1

    def forward(self, state: torch.Tensor, user_action: torch.Tensor) -> torch.Tensor:
        return self.folded.step(state, user_action, *(getattr(self, f"constant_{i}") for i in range(self.count)))


class _DaggerProbeGraph(torch.nn.Module):
    """A CSA-dagger graph with a fourth input for the adaptive rule's probe (`probe_input`)."""

    def __init__(self, copilot: CSACopilot) -> None:
        super().__init__()
        if not copilot.dagger:
            raise ValueError("only a CSA-dagger graph reads an intent (to gate, or from another action)")
        self.folded = copilot.folded()


class Gated(_DaggerProbeGraph):
    """`FoldedCSA.step_gated` with its sigma's constants: (state, user_action, sigma, intent_gate) -> action (CSA-dagger)."""

    def forward(self, state: torch.Tensor, user_action: torch.Tensor, sigma: torch.Tensor, intent_gate: torch.Tensor) -> torch.Tensor:
        return self.folded.step_gated(state, user_action, intent_gate, *self.folded.constants(sigma))


class IntentOf(_DaggerProbeGraph):
    """`FoldedCSA.step_given` under the intent of another action, with its sigma's constants:
    (state, user_action, sigma, intent_action) -> action (CSA-dagger; intent_action = user_action is `FoldedCSA.forward`)."""

    def forward(self, state: torch.Tensor, user_action: torch.Tensor, sigma: torch.Tensor, intent_action: torch.Tensor) -> torch.Tensor:
        return self.folded.step_given(state, user_action, self.folded.intent(state, intent_action), *self.folded.constants(sigma))


def probe_input(copilot: CSACopilot, rule: AdaptiveRule | None) -> str | None:
    """The graph's fourth input an adaptive CSA-dagger rule needs for its probe: intent_gate (the plain probe,
    `probe_intent` off), intent_action (the lengthened probe, `probe_lengthen`), or None (three inputs)."""
    if rule is None or not copilot.dagger:
        return None
    return INTENT_GATE if not rule.probe_intent else INTENT_ACTION if rule.lengthens_probe else None


def to_onnx(copilot: CSACopilot, opset: int | None = None, alpha: float | None = None, probe: str | None = None) -> Any:
    """`FoldedCSA.forward` (sigma an input), with `probe` (`probe_input`) `Gated` or `IntentOf` (CSA-dagger's, a fourth
    input) or, with `alpha`, `FixedAlpha` as an onnx.ModelProto with a dynamic batch dimension."""
    state = torch.zeros(EXPORT_BATCH, copilot.state_dim)
    action = torch.zeros(EXPORT_BATCH, copilot.action_dim)
    batch = torch.export.Dim("batch")
    sigma = torch.full((1,), copilot.sigma(0.5))
    if probe == INTENT_GATE:
        module, args, names = Gated(copilot).eval(), (state, action, sigma, torch.ones(1)), (*INPUT_NAMES, INTENT_GATE)
    elif probe == INTENT_ACTION:
        module, args, names = IntentOf(copilot).eval(), (state, action, sigma, action.clone()), (*INPUT_NAMES, INTENT_ACTION)
    elif alpha is None:
        module, args, names = copilot.folded(), (state, action, sigma), INPUT_NAMES
    else:
        module, args, names = FixedAlpha(copilot, alpha).eval(), (state, action), INPUT_NAMES[:2]
    dynamic = {"state": {0: batch}, "user_action": {0: batch}, "sigma": None, INTENT_GATE: None, INTENT_ACTION: {0: batch}}
    exporter_log = logging.getLogger("torch.onnx")
    level = exporter_log.level
    exporter_log.setLevel(logging.ERROR)  # notes on optional ops (torchvision) are not the user's concern
    try:
        with warnings.catch_warnings(), torch.no_grad(), contextlib.redirect_stdout(io.StringIO()):  # its progress lines
            warnings.simplefilter("ignore")
            program = torch.onnx.export(
                module, args, None, input_names=list(names), output_names=list(OUTPUT_NAMES),
                dynamic_shapes={k: dynamic[k] for k in names}, opset_version=opset, dynamo=True, verbose=False, optimize=True,
            )
    finally:
        exporter_log.setLevel(level)
    return program.model_proto


def _check_session(model_bytes: bytes) -> Any:
    """An onnxruntime session of the graph being exported, one thread, on the CPU (what the checks run)."""
    import onnxruntime as ort

    options = ort.SessionOptions()
    options.intra_op_num_threads = 1
    return ort.InferenceSession(model_bytes, options, providers=["CPUExecutionProvider"])


def check_export(model_bytes: bytes, copilot: CSACopilot, stats: Mapping[str, Sequence[float]], atol: float,
                 alpha: float | None = None, samples: int = CHECK_SAMPLES, probe: str | None = None) -> dict[str, Any]:
    """max |onnx - torch eager| per alpha (CHECK_ALPHAS, or the one fixed `alpha`) on `samples` inputs from
    the data's range (`probe` `probe_input`'s: an intent_gate graph at 1 against CSA-dagger and at 0 against its plain
    student, keys "<alpha> plain"; an intent_action graph at user_action and at other actions against CSA-dagger under
    their intent, keys "<alpha> other intent"); ValueError above `atol`."""
    session = _check_session(model_bytes)
    state, action = sample_inputs(stats, samples, seed=12)
    other = sample_inputs(stats, samples, seed=14)[1]
    plain = copilot.with_dagger(False) if probe == INTENT_GATE else None

    def under_other_intent(a: float) -> np.ndarray:
        s, u, o = (torch.from_numpy(x) for x in (state, action, other))
        with torch.no_grad():
            return copilot.act_given_intent(s, u, a, copilot.intent(s, o)).numpy()

    references = {INTENT_GATE: (("", {INTENT_GATE: np.ones(1, np.float32)}, copilot.act),
                                (" plain", {INTENT_GATE: np.zeros(1, np.float32)}, plain.act if plain else None)),
                  INTENT_ACTION: (("", {INTENT_ACTION: action}, copilot.act),
                                  (" other intent", {INTENT_ACTION: other}, lambda s, u, a: under_other_intent(a))),
                  None: (("", {}, copilot.act),)}[probe]
    errors = {}
    for a in CHECK_ALPHAS if alpha is None else (alpha,):
        for suffix, extra, reference_act in references:
            reference = reference_act(state, action, a)
            feeds = {"state": state, "user_action": action, **extra}
            if alpha is None:
                feeds["sigma"] = np.array([copilot.sigma(a)], np.float32)
            out = session.run(list(OUTPUT_NAMES), feeds)[0]
            errors[f"{a:.6g}" + suffix] = float(np.abs(out - reference).max())
    worst = max(errors.values())
    if not worst <= atol:
        raise ValueError(f"the exported graph differs from the torch copilot by {worst:.3g} > atol {atol:g} (per alpha: {errors}); not written")
    reference = "CSACopilot " + ("eager (torch, unfolded)" if not copilot.scripted else "scripted (torch)")
    return {"max_abs_error": worst, "per_alpha": errors, "samples": samples, "atol": atol, "reference": reference}


def check_adaptive(model_bytes: bytes, adaptive: AdaptiveCSACopilot, atol: float, samples: int = CHECK_SAMPLES,
                   probe: str | None = None) -> dict[str, Any]:
    """The runtime's adaptive rule over the exported graph against the torch adaptive copilot (eager), per cap
    (ADAPTIVE_CHECK_CAPS) on `samples` inputs from the data's range: the rows' chosen alphas must agree (but for
    at most MAX_LEVEL_DISAGREEMENT of rows at a bucket's edge) and, where they do, the actions to `atol`."""
    session = _check_session(model_bytes)
    csa = adaptive.csa

    table = AdaptiveTable.from_metadata(json.loads(_json(adaptive.table())), adaptive.action_dim)  # as the file will hold it

    def call(state: np.ndarray, user_action: np.ndarray, alpha: float, gate: float = 1.0, intent_action: np.ndarray | None = None) -> np.ndarray:
        feeds = {"state": state, "user_action": user_action, "sigma": np.array([csa.sigma(alpha)], np.float32)}
        if probe == INTENT_GATE:
            feeds[INTENT_GATE] = np.array([gate], np.float32)
        elif probe == INTENT_ACTION:
            feeds[INTENT_ACTION] = user_action if intent_action is None else intent_action
        return session.run(list(OUTPUT_NAMES), feeds)[0]

    probe_call = {INTENT_GATE: lambda s, a, alpha: call(s, a, alpha, 0.0),
                  INTENT_ACTION: lambda s, a, alpha: call(s, a, alpha, intent_action=table.probe_intent_action(a))}.get(probe)

    state, action = sample_inputs(csa.normalizer.stats(), samples, seed=13)
    # a rule that remembers (the error memory, the fresh-noise floor): each cap's check is the second step of `samples`
    # episodes, the first (another action at the same states) filling both copilots' memories
    first = sample_inputs(csa.normalizer.stats(), samples, seed=15)[1] if table.remembers else None
    memory = RuleMemory(table.rule) if table.remembers else None
    errors, disagree = {}, {}
    for cap in ADAPTIVE_CHECK_CAPS:
        if memory is not None:
            adaptive.reset(samples)
            memory.reset(samples, adaptive.action_dim)
            adaptive.act(state, first, cap)
            adaptive_act(call, table, state, first, cap, probe_call, memory)
        reference = adaptive.act(state, action, cap)
        expected = adaptive.last_choice.alpha.numpy()
        out, chosen = adaptive_act(call, table, state, action, cap, probe_call, memory)
        same = chosen == expected
        disagree[f"{cap:g}"] = int((~same).sum())
        errors[f"{cap:g}"] = float(np.abs(out[same] - reference[same]).max()) if same.any() else 0.0
    worst, share = max(errors.values()), max(disagree.values()) / samples
    if not worst <= atol or share > MAX_LEVEL_DISAGREEMENT:
        raise ValueError(f"the exported adaptive copilot differs from the torch one: max |onnx - torch| {worst:.3g} (atol {atol:g}), "
                         f"rows at another level {disagree} of {samples} (at most {MAX_LEVEL_DISAGREEMENT:g}); not written")
    return {"max_abs_error": worst, "per_cap": errors, "rows_at_another_level": disagree, "samples": samples, "atol": atol,
            "reference": f"AdaptiveCSACopilot over CSACopilot eager ({adaptive.name})"}


def export_metadata(copilot: CSACopilot, opset: int, check: Mapping[str, Any], checkpoint: Mapping[str, Any] | None = None,
                    checkpoint_path: str | None = None, alpha: float | None = None, probe: str | None = None) -> dict[str, Any]:
    """What goes into metadata_props (keys get the `csa.` prefix, values are JSON); the checkpoint
    fields are null for a copilot built in memory (bench/latency.py)."""
    n = copilot.normalizer
    sigma_data = copilot.student.sigma_data
    return {
        "format": FORMAT,
        "copilot": copilot.name,
        "dagger": copilot.dagger,
        "state_dim": copilot.state_dim,
        "action_dim": copilot.action_dim,
        "alpha": alpha,  # null: any alpha (sigma is an input); a number: the only alpha (and 0) this graph serves
        "adaptive": None,  # export --adaptive: the rule's table (AdaptiveCSACopilot.table), which the runtime applies
        "action_low": n.action_low.tolist(),
        "action_high": n.action_high.tolist(),
        "normalizer": n.stats(),
        "sigma": {
            "sigma_min": copilot.sigma_min, "sigma_max": copilot.sigma_max, "rho": copilot.rho, "sigma_data": sigma_data,
            "alpha_to_sigma": "sigma = (sigma_max^(1/rho) + (1 - alpha) (sigma_min^(1/rho) - sigma_max^(1/rho)))^rho",
        },
        "inputs": {
            "state": "float32 [batch, state_dim], raw units", "user_action": "float32 [batch, action_dim], raw units",
            **({"sigma": "float32 [1]: alpha_to_sigma(alpha); alpha = 0 is the identity and must not reach the graph "
                         "(the runtime returns user_action)"} if alpha is None else {}),
            **({INTENT_GATE: "float32 [1]: 1 CSA-dagger, 0 the plain student (the adaptive rule's probe, probe_intent off)"}
               if probe == INTENT_GATE else {}),
            **({INTENT_ACTION: "float32 [batch, action_dim], raw units: the action whose intent CSA-dagger reads (user_action; "
                               "the adaptive rule's probe: user_action lengthened restore_max times, probe_lengthen)"}
               if probe == INTENT_ACTION else {}),
        },
        "outputs": {"action": "float32 [batch, action_dim], clipped to [action_low, action_high]"},
        "config_sha256": config_sha256(checkpoint) if checkpoint is not None else None,
        "checkpoint": os.path.basename(checkpoint_path) if checkpoint_path else None,
        "checkpoint_sha256": file_sha256(checkpoint_path) if checkpoint_path else None,
        "versions": library_versions(DEPLOY_PACKAGES),
        "opset": opset,
        "export_check": dict(check),
    }


def export_copilot(copilot: CSACopilot, out: str | os.PathLike, opset: int | None = None, atol: float = DEFAULT_ATOL,
                   checkpoint: Mapping[str, Any] | None = None, checkpoint_path: str | None = None,
                   alpha: float | None = None, rule: AdaptiveRule | None = None, probe_error: float | None = None) -> dict[str, Any]:
    """Export `copilot` (for every alpha, for `alpha` only, or with `rule` as its adaptive form; `probe_error`: the
    student's, for a rule with error_reference), check it against its torch eager path, attach the metadata and write
    `out` atomically (nothing is written if a check fails); returns the metadata."""
    import onnx

    if alpha is not None and not 0.0 < alpha <= 1.0:
        raise ValueError(f"alpha must be in (0, 1] for a fixed-alpha export (alpha = 0 is the identity), got {alpha}")
    if alpha is not None and rule is not None:
        raise ValueError("an adaptive copilot picks alpha per step, so it cannot be exported for one alpha: drop --alpha or --adaptive")
    probe = probe_input(copilot, rule)  # one graph for the probe and the CSA-dagger calls
    model = to_onnx(copilot, opset, alpha, probe)
    check = check_export(model.SerializeToString(), copilot, copilot.normalizer.stats(), atol, alpha, probe=probe)
    adaptive = AdaptiveCSACopilot(copilot, rule, probe_error) if rule is not None else None
    if adaptive is not None:
        check = {**check, "adaptive": check_adaptive(model.SerializeToString(), adaptive, atol, probe=probe)}
    version = next((o.version for o in model.opset_import if o.domain in ("", "ai.onnx")), opset)
    meta = export_metadata(copilot, int(version) if version is not None else -1, check, checkpoint, checkpoint_path, alpha, probe)
    if adaptive is not None:
        meta.update(format=ADAPTIVE_FORMAT, copilot=adaptive.name, adaptive=adaptive.table())
    del model.metadata_props[:]
    for key, value in meta.items():
        entry = model.metadata_props.add()
        entry.key, entry.value = METADATA_PREFIX + key, _json(value)
    inputs = f"state, user_action, sigma{', ' + probe if probe else ''}" if alpha is None else f"state, user_action; alpha = {alpha:g}"
    model.doc_string = f"csa_lightning {meta['copilot']} copilot: ({inputs}) -> action; see metadata csa.*"
    onnx.checker.check_model(model)
    atomic_write_bytes(out, model.SerializeToString())
    return meta


def export_onnx(checkpoint_path: str | os.PathLike, out: str | os.PathLike, dagger: bool = False, opset: int | None = None,
                atol: float = DEFAULT_ATOL, alpha: float | None = None, rule: AdaptiveRule | None = None) -> dict[str, Any]:
    """A student checkpoint (CSA, or CSA-dagger with `dagger`; their adaptive forms with `rule`) as an ONNX file;
    returns its metadata."""
    path = os.fspath(checkpoint_path)
    copilot, checkpoint = load_copilot(path, dagger)
    probe_error = recorded_probe_error(path, rule.probe_alpha) if rule is not None else None
    return export_copilot(copilot, out, opset, atol, checkpoint, path, alpha, rule, probe_error)


def default_out(checkpoint: str, dagger: bool, adaptive: bool = False) -> str:
    p = Path(checkpoint)
    return str(p.with_name(p.stem + ("-dagger" if dagger else "") + ("-adaptive" if adaptive else "") + ".onnx"))


def parser() -> argparse.ArgumentParser:
    p = argparse.ArgumentParser(prog="python -m csa_lightning export", description=__doc__.split("\n\n")[0],
                                formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--checkpoint", required=True, help="ConsistencyStudent checkpoint (student.ckpt)")
    p.add_argument("--dagger", action="store_true", help="CSA-dagger: put the checkpoint's forward model in the graph")
    p.add_argument("--joint", action="store_true", help=argparse.SUPPRESS)  # deprecated 0.1 name of --dagger
    p.add_argument("--format", choices=FORMATS, default="onnx")
    p.add_argument("--out", help="output file (default: the checkpoint's name with .onnx, -dagger.onnx for --dagger)")
    p.add_argument("--opset", type=int, default=None, help="ONNX opset (default: torch.onnx's; >= 17 for LayerNormalization)")
    p.add_argument("--alpha", type=float, default=None,
                   help="export for this one alpha in (0, 1] (constants folded in: act() ~1.4x faster at batch 1); default: every alpha")
    p.add_argument("--adaptive", action="store_true", help="the adaptive copilot: its rule's table goes into the metadata, "
                                                            "the runtime picks alpha per row (the alpha of act: its cap)")
    p.add_argument("--adaptive_rule", default=None, metavar="NAME=V,...", help="with --adaptive: overrides of its rule's constants, e.g. gain=1")
    p.add_argument("--atol", type=float, default=DEFAULT_ATOL, help="max |onnx - torch| allowed by the export check (default 1e-5)")
    return p


def main(args: Sequence[str] | None = None) -> None:
    ns = parser().parse_args(None if args is None else list(args))
    if ns.joint:
        warnings.warn("--joint is deprecated and will be removed in the next release: use --dagger", DeprecationWarning, stacklevel=2)
        print("warning: --joint is deprecated, use --dagger")
    dagger = ns.dagger or ns.joint
    if ns.opset is not None and ns.opset < 17:
        raise SystemExit(f"--opset {ns.opset}: the graph uses LayerNormalization, which needs opset >= 17")
    if ns.adaptive_rule and not ns.adaptive:
        raise SystemExit("export: --adaptive_rule is for the adaptive copilot: add --adaptive, or drop --adaptive_rule")
    out = ns.out or default_out(ns.checkpoint, dagger, ns.adaptive)
    try:
        rule = AdaptiveRule.from_settings(AdaptiveRule.parse_overrides(ns.adaptive_rule)) if ns.adaptive else None
        meta = export_onnx(ns.checkpoint, out, dagger=dagger, opset=ns.opset, atol=ns.atol, alpha=ns.alpha, rule=rule)
    except (FileNotFoundError, ValueError) as err:
        raise SystemExit(f"export: {err}") from None
    check = meta["export_check"]
    served = "every alpha" if meta["alpha"] is None else f"alpha {meta['alpha']:g} only"
    if meta.get("adaptive") is not None:
        served = f"alpha chosen per row (the alpha of act: its cap; rule {meta['adaptive']['rule']})"
    print(f"wrote {out}: {meta['copilot']} for {served} (state {meta['state_dim']}, action {meta['action_dim']}, opset {meta['opset']}), "
          f"max |onnx - torch| = {check['max_abs_error']:.2g} over {check['samples']} inputs x {len(check['per_alpha'])} alphas")
