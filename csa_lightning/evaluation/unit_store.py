"""Finished work units on disk: a killed or widened evaluation reruns only what it has not done.

A unit's outcome is fixed by what it reads (`protocol.py`: its episode seeds, the pilot's and the
copilot's generators), so it can be kept. Each finished unit is written atomically to
``<out_dir>/units/<key>.json``, where the key hashes everything its episodes depend on:

* the task (env, env kwargs, expert), the pipeline seed, episodes per seed, device, teacher steps;
* the unit (pilot, its eps and options, copilot, alpha, split, seed block);
* an adaptive copilot's rule constants (`EvaluationPlan.adaptive_rule` over the method's own);
* the bytes of the checkpoints *that copilot* reads (`copilots.CHECKPOINTS_READ`: adding a DDPM
  leaves the CSA units valid);
* the source of the `csa_lightning` package and the versions of the libraries that step the envs.

A file whose stored key differs, or that does not parse, is ignored and its unit rerun. Units are
only kept for copilots built from checkpoints: copilot objects handed to `evaluate` have no
identity to key them on. `EvaluationPlan.resume=False` (`evaluate --fresh`) ignores the store.
"""

from __future__ import annotations

import hashlib
import json
from functools import lru_cache
from pathlib import Path
from typing import Any, Mapping

import numpy as np

from csa_lightning.artefacts import file_sha256
from csa_lightning.atomic import atomic_write_json
from csa_lightning.copilots import CSA_ADAPTIVE, CSA_DAGGER_ADAPTIVE
from csa_lightning.copilots.adaptive_rule import AdaptiveRule
from csa_lightning.evaluation.copilots import CHECKPOINTS_READ
from csa_lightning.evaluation.rollout import RolloutResult
from csa_lightning.versions import library_versions

FORMAT = 1
ADAPTIVE = (CSA_ADAPTIVE, CSA_DAGGER_ADAPTIVE)  # their units also depend on the rule's constants
_ARRAYS = {"success": bool, "crash": bool, "timeout": bool, "episode_return": np.float64,
           "episode_length": np.int64, "action_deviation": np.float64}


@lru_cache(maxsize=1)
def code_digest() -> str:
    """sha256 over the package's Python source: any code change invalidates every kept unit."""
    root = Path(__file__).resolve().parents[1]
    h = hashlib.sha256()
    for path in sorted(root.rglob("*.py")):
        h.update(str(path.relative_to(root)).encode())
        h.update(path.read_bytes())
    return h.hexdigest()


class UnitStore:
    """Kept unit results of one plan, in ``<out_dir>/units``."""

    def __init__(self, plan: Any) -> None:
        self.folder = Path(plan.out_dir) / "units"
        self.plan = plan
        checkpoints = {}
        for name in plan.copilots:
            for stage in CHECKPOINTS_READ.get(name, ()):
                if stage in plan.checkpoints and stage not in checkpoints:
                    checkpoints[stage] = file_sha256(plan.checkpoints[stage])
        self._checkpoints = checkpoints
        self._rule = AdaptiveRule.from_settings(plan.adaptive_rule).to_dict()  # what the adaptive copilots run
        # the task's eps of every pilot and its default alpha grid are left out: a unit's episodes
        # depend on its own pilot's eps and its own alpha (in `key`), so changing one pilot's eps
        # reruns that pilot's units only
        task = {k: v for k, v in plan.task.to_dict().items() if k not in ("eps", "alphas")}
        self._common = {"format": FORMAT, "task": task, "pipeline_seed": int(plan.pipeline_seed),
                        "episodes_per_seed": int(plan.episodes_per_seed), "device": plan.device,
                        "teacher_steps": int(plan.teacher_steps), "code": code_digest(), "libraries": library_versions()}

    def key(self, unit: Any) -> dict[str, Any]:
        stages = CHECKPOINTS_READ[unit.copilot]
        rule = {"adaptive_rule": self._rule} if unit.copilot in ADAPTIVE else {}
        return {**self._common, **rule, "pilot": unit.pilot, "eps": float(self.plan.pilots[unit.pilot]),
                "pilot_kwargs": self.plan.pilot_kwargs.get(unit.pilot, {}), "copilot": unit.copilot,
                "alpha": float(unit.alpha), "split": unit.split, "seed": int(unit.seed),
                "checkpoints": {s: self._checkpoints[s] for s in stages}}

    def path(self, key: Mapping[str, Any]) -> Path:
        digest = hashlib.sha256(json.dumps(key, sort_keys=True).encode()).hexdigest()[:32]
        return self.folder / f"{digest}.json"

    def get(self, unit: Any) -> RolloutResult | None:
        key = self.key(unit)
        try:
            stored = json.loads(self.path(key).read_text())
            if stored.get("key") != json.loads(json.dumps(key)):
                return None
            return result_from_dict(stored["result"])
        except (OSError, ValueError, KeyError, TypeError):
            return None

    def put(self, unit: Any, result: RolloutResult) -> None:
        key = self.key(unit)
        atomic_write_json(str(self.path(key)), {"key": key, "result": result.to_dict()})


def result_from_dict(d: Mapping[str, Any]) -> RolloutResult:
    """The inverse of `RolloutResult.to_dict` (JSON floats round-trip exactly)."""
    n = len(d["seeds"])
    arrays = {k: np.asarray(d[k], dtype=t) for k, t in _ARRAYS.items()}
    if any(a.shape != (n,) for a in arrays.values()):
        raise ValueError("a kept unit's arrays do not match its seeds")
    return RolloutResult(seeds=[int(s) for s in d["seeds"]], copilot_seconds=float(d["copilot_seconds"]),
                         copilot_calls=int(d["copilot_calls"]), cpu_seconds=float(d.get("cpu_seconds", 0.0)),
                         wall_seconds=float(d.get("wall_seconds", 0.0)), **arrays)


__all__ = ["UnitStore", "code_digest", "result_from_dict"]
