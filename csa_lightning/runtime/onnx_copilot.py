"""`OnnxCopilot`: an exported CSA / CSA-dagger graph behind the `Copilot.act` contract, numpy + onnxruntime only.

The graph (`csa_lightning.deploy.export`) holds the normaliser, the consistency preconditioning, the
student and, for CSA-dagger, the forward model; its inputs are state [B, S], user_action [B, A] and
sigma [1], and its metadata (ONNX metadata_props, keys `csa.*`) the dims, the action bounds and the
Karras schedule that maps alpha to sigma. Input checks, the alpha = 0 identity and the output check
are `csa_lightning.validation.guarded_act`, the very code `Copilot.act` runs on numpy inputs.
A graph exported with `--adaptive` carries the adaptive rule's table (`csa.adaptive`): `act` then
picks each row's alpha (`csa_lightning.runtime.adaptive`), the `alpha` given being its cap.
"""

from __future__ import annotations

import json
import math
import os
import threading
from typing import Any, Mapping, Sequence

import numpy as np

from csa_lightning import validation
from csa_lightning.diffusion.schedule import alpha_to_sigma  # the torch-free home of edm.alpha_to_sigma's formula
from csa_lightning.runtime.adaptive import AdaptiveTable, RuleMemory, adaptive_act

METADATA_PREFIX = "csa."
FORMAT = 1  # csa.format written by csa_lightning.deploy.export for a fixed-alpha copilot (CSA, CSA-dagger)
# an adaptive export: a runtime that knew only format 1 would run its graph as plain CSA at the cap, so it must refuse it
ADAPTIVE_FORMAT = 2
READABLE_FORMATS = (FORMAT, ADAPTIVE_FORMAT)
INTENT_GATE = "intent_gate"  # the 4th input of a plain-probe csa-dagger-adaptive graph (`FoldedCSA.step_gated`)
# the 4th input of a lengthened-probe csa-dagger-adaptive graph: the action whose intent CSA-dagger reads (`AdaptiveRule.probe_lengthen`)
INTENT_ACTION = "intent_action"
DEFAULT_THREADS = 1  # batch-1 control: a thread pool costs more than it saves on a 256-wide MLP (bench/latency.py)


def parse_metadata(props: Mapping[str, str], source: str = "the model") -> dict[str, Any]:
    """The `csa.*` metadata_props as Python values (JSON-decoded), checked for the format this runtime reads."""
    meta = {k[len(METADATA_PREFIX):]: json.loads(v) for k, v in props.items() if k.startswith(METADATA_PREFIX)}
    if "format" not in meta:
        raise ValueError(f"{source} has no csa.* metadata: export it with `python -m csa_lightning export --checkpoint <student.ckpt>`")
    if meta["format"] not in READABLE_FORMATS or (meta["format"] == ADAPTIVE_FORMAT) != (meta.get("adaptive") is not None):
        raise ValueError(f"{source} has csa.format {meta['format']} (adaptive table: {meta.get('adaptive') is not None}), this runtime "
                         f"reads formats {list(READABLE_FORMATS)} (format {ADAPTIVE_FORMAT}: an adaptive export): re-export it with this csa_lightning")
    return meta


def _onnxruntime() -> Any:
    try:
        import onnxruntime
    except ImportError:  # pragma: no cover - depends on the install
        raise ImportError("csa_lightning.runtime needs onnxruntime: pip install 'csa_lightning[deploy]'") from None
    return onnxruntime


def read_metadata(path: str | os.PathLike) -> dict[str, Any]:
    """The exported copilot's metadata (dims, bounds, schedule, config hash, versions), without running it."""
    return OnnxCopilot(path).metadata


class OnnxCopilot:
    """An exported copilot: `act(state, user_action, alpha)` with `Copilot.act`'s contract on numpy arrays.

    A graph exported with `--alpha A` serves alpha = A (and alpha = 0, the identity) only, and says so
    for any other alpha (`fixed_alpha`).

    `threads` is onnxruntime's intra-op thread count (1: lowest batch-1 latency and no contention with
    the control loop; raise it for large batches). A batch of one row runs through preallocated,
    pre-bound input and output buffers (onnxruntime io_binding), which saves the per-call
    allocation and feed-dict conversion of `InferenceSession.run` (bench/latency.py); other batch
    sizes use `run`. A lock makes those shared buffers safe to call from several threads.
    """

    def __init__(self, path: str | os.PathLike, threads: int = DEFAULT_THREADS, providers: Sequence[str] = ("CPUExecutionProvider",),
                 io_binding: bool = True) -> None:
        if threads < 1:
            raise ValueError(f"threads must be >= 1, got {threads}")
        self.path = os.fspath(path)
        if not os.path.isfile(self.path):
            raise FileNotFoundError(f"exported copilot not found: {self.path!r}; create it with `python -m csa_lightning export`")
        ort = _onnxruntime()
        options = ort.SessionOptions()
        options.intra_op_num_threads = threads
        options.inter_op_num_threads = 1
        options.graph_optimization_level = ort.GraphOptimizationLevel.ORT_ENABLE_ALL
        self.session = ort.InferenceSession(self.path, options, providers=list(providers))
        self.metadata = parse_metadata(self.session.get_modelmeta().custom_metadata_map, repr(self.path))
        m = self.metadata
        self.name: str = m["copilot"]
        self.dagger: bool = bool(m["dagger"])
        self.state_dim: int = int(m["state_dim"])
        self.action_dim: int = int(m["action_dim"])
        schedule = m["sigma"]
        self.sigma_min, self.sigma_max, self.rho = float(schedule["sigma_min"]), float(schedule["sigma_max"]), float(schedule["rho"])
        self.fixed_alpha: float | None = None if m.get("alpha") is None else float(m["alpha"])  # export --alpha
        # export --adaptive: the rule's table; `last_alpha` is the per-row alpha of the latest call (for logs; with several
        # threads, any thread's latest)
        self.adaptive: AdaptiveTable | None = None if m.get("adaptive") is None else AdaptiveTable.from_metadata(
            m["adaptive"], self.action_dim, repr(self.path))
        self.last_alpha: np.ndarray | None = None
        # the rule's memories (`AdaptiveTable.remembers`): each episode's last displacement, forgotten by `reset`
        self.memory: RuleMemory | None = RuleMemory(self.adaptive.rule) if self.adaptive is not None and self.adaptive.remembers else None
        self._episode_rows: Any = None
        # csa-dagger-adaptive with the plain probe (`AdaptiveRule.probe_intent` off): its graph takes intent_gate [1] (1: CSA-dagger,
        # 0: the plain student, `FoldedCSA.step_gated`)
        self.gated = self.adaptive is not None and self.dagger and self.adaptive.plain_probe
        # with the lengthened probe (`AdaptiveRule.probe_lengthen`): intent_action [B, A], the action whose intent it reads
        self.lengthened = self.adaptive is not None and self.dagger and self.adaptive.lengthened_probe
        graph_inputs = {i.name for i in self.session.get_inputs()}
        for needed, name, what in ((self.gated, INTENT_GATE, "plain-probe"), (self.lengthened, INTENT_ACTION, "lengthened-probe")):
            if needed and name not in graph_inputs:
                raise ValueError(f"{self.path!r} has a {what} adaptive rule but no {name} input: re-export it with `export --adaptive`")
        self._probe_call = ((lambda s, a, level: self.call(s, a, level, intent_gate=0.0)) if self.gated else
                            (lambda s, a, level: self.call(s, a, level, intent_action=self.adaptive.probe_intent_action(a)))
                            if self.lengthened else None)
        self._lock = threading.Lock()
        self._binding = self._bind_batch_one() if io_binding else None

    def _bind_batch_one(self) -> Any:
        """io_binding over preallocated [1, S], [1, A], [1] inputs and a [1, A] output."""
        self._state_buf = np.zeros((1, self.state_dim), np.float32)
        self._action_buf = np.zeros((1, self.action_dim), np.float32)
        self._sigma_buf = np.ones(1, np.float32)
        self._gate_buf = np.ones(1, np.float32)
        self._intent_buf = np.zeros((1, self.action_dim), np.float32)
        self._out_buf = np.zeros((1, self.action_dim), np.float32)
        binding = self.session.io_binding()
        inputs = [("state", self._state_buf), ("user_action", self._action_buf), ("sigma", self._sigma_buf)]
        inputs += [(INTENT_GATE, self._gate_buf)] if self.gated else [(INTENT_ACTION, self._intent_buf)] if self.lengthened else []
        for name, buf in inputs[: 2 if self.fixed_alpha is not None else len(inputs)]:
            binding.bind_cpu_input(name, buf)
        binding.bind_output("action", "cpu", 0, np.float32, list(self._out_buf.shape), self._out_buf.ctypes.data)
        return binding

    def sigma(self, alpha: float) -> float:
        return alpha_to_sigma(alpha, self.sigma_min, self.sigma_max, self.rho)

    def reset(self, num_rows: int) -> None:
        """New episodes in rows 0 .. num_rows - 1 (the `Copilot.reset` contract): a rule that remembers forgets."""
        if self.memory is not None:
            self.memory.reset(num_rows, self.action_dim)

    def act(self, state: Any, user_action: np.ndarray, alpha: float, rows: Any = None) -> np.ndarray:
        """Assist a pilot: alpha = 0 returns `user_action` unchanged, alpha = 1 ignores it (`rows`: the episodes of the
        `reset` batch this call's rows belong to, read by a rule that remembers; the `Copilot.act` contract)."""
        self._episode_rows = rows
        return validation.guarded_act(self._run, state, user_action, alpha, self.state_dim, self.action_dim, self.name)

    def _run(self, state: np.ndarray, user_action: np.ndarray, alpha: float) -> np.ndarray:
        """The copilot on validated float32 [B, S], [B, A] (the `validation.ArrayAct` of `act`): one graph call,
        or for an adaptive export the probe and a call per chosen level."""
        if self.adaptive is None:
            return self.call(state, user_action, alpha)
        out, self.last_alpha = adaptive_act(self.call, self.adaptive, state, user_action, alpha, self._probe_call, self.memory,
                                            self._episode_rows)
        return out

    def call(self, state: np.ndarray, user_action: np.ndarray, alpha: float, intent_gate: float = 1.0,
             intent_action: np.ndarray | None = None) -> np.ndarray:
        """One graph call at `alpha` (> 0) on validated float32 [B, S], [B, A]; `intent_gate` 0 runs a gated graph's
        plain student (`gated`); `intent_action` [B, A]: the action whose intent a `lengthened` graph reads (default:
        `user_action`, CSA-dagger)."""
        fixed = self.fixed_alpha is not None
        if fixed and not math.isclose(alpha, self.fixed_alpha, rel_tol=1e-6):
            raise ValueError(
                f"{self.path!r} was exported for alpha={self.fixed_alpha:g} only (export --alpha), got alpha={alpha:g}: "
                "re-export it without --alpha to serve every alpha"
            )
        sigma = self.sigma(alpha)
        if self._binding is not None and state.shape[0] == 1:
            with self._lock:
                self._state_buf[...] = state
                self._action_buf[...] = user_action
                self._sigma_buf[0] = sigma
                self._gate_buf[0] = intent_gate
                if self.lengthened:
                    self._intent_buf[...] = user_action if intent_action is None else intent_action
                self.session.run_with_iobinding(self._binding)
                return self._out_buf.copy()
        feeds = {"state": state, "user_action": user_action}
        if not fixed:
            feeds["sigma"] = np.array([sigma], np.float32)
        if self.gated:
            feeds[INTENT_GATE] = np.array([intent_gate], np.float32)
        if self.lengthened:
            feeds[INTENT_ACTION] = user_action if intent_action is None else intent_action
        return self.session.run(("action",), feeds)[0]

    def nfe(self, alpha: float) -> int:
        """Student calls per `act` (the paper's NFE column): one (at most two, adaptive), none at alpha = 0."""
        if alpha == 0 or (self.adaptive is not None and self.adaptive.constant and min(float(self.adaptive.levels[0]), alpha) == 0):
            return 0
        return 2 if self.adaptive is not None and not self.adaptive.constant else 1

    def extra_calls(self, alpha: float) -> int:
        """Forward-model calls per `act` (CSA-dagger): one per graph call (the graph holds the forward model)."""
        return self.nfe(alpha) if self.dagger else 0

    def __repr__(self) -> str:
        return f"OnnxCopilot({self.path!r}, {self.name}, state_dim={self.state_dim}, action_dim={self.action_dim})"
