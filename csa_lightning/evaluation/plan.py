"""What an evaluation runs, as plain values: the task, checkpoints, seeds and the output folder.

`evaluate` receives an `EvaluationPlan`, never the pipeline, so a plan can be built by a user's
script, by `python -m csa_lightning evaluate`, or shipped to a worker process unchanged.

Seeds are *blocks* of the seed streams in `csa_lightning.seeds`: reported seed j is block j of the
"report" stream and selection seed j is block j of the "selection" stream of the pipeline seed, so
the episodes that choose alpha are never the episodes that are reported, and neither are ever
training (collection or callback) episodes.
"""

from __future__ import annotations

from dataclasses import asdict, dataclass, field
from typing import Any, Mapping, Sequence

from csa_lightning.copilots import OWN_ALPHAS
from csa_lightning.evaluation.copilots import canonical_names
from csa_lightning.seeds import BLOCK, MAX_BLOCKS
from csa_lightning.tasks import Task
from csa_lightning.validation import check_alpha

# The paper's protocol (sec. 4.3): 10 seeds x 30 episodes reported; alpha chosen on other seeds.
PAPER_SEEDS, PAPER_EPISODES, SELECTION_SEEDS = 10, 30, 2
NONE = "none"
PLAN_KEYS = {"pilots", "pilot_names", "copilots", "alphas", "seeds", "episodes_per_seed", "selection_seeds",
             "env_kwargs", "out_dir", "checkpoints", "device", "teacher_steps", "progress", "workers", "full_sweep", "pilot_kwargs", "resume",
             "copilot_alphas", "adaptive_rule"}


@dataclass(frozen=True)
class EvaluationPlan:
    """One evaluation. `seeds` / `selection_seeds` are block indices of the report / selection streams."""

    task: Task
    out_dir: str
    pipeline_seed: int = 0
    pilots: Mapping[str, float] = field(default_factory=dict)  # name -> flaw eps; default task.eps
    # name -> options of a pilot that needs more than eps, e.g. {"recorded": {"sessions": [<play session>, ...]}}
    pilot_kwargs: Mapping[str, Mapping[str, Any]] = field(default_factory=dict)
    copilots: Sequence[str] = ("none", "csa", "csa-dagger")
    alphas: Sequence[float] = ()  # default task.alphas
    # copilot -> its own alpha grid instead of `alphas` (default: copilots.OWN_ALPHAS, e.g. csa-adaptive at 1.0)
    copilot_alphas: Mapping[str, Sequence[float]] = field(default_factory=dict)
    # overrides of the adaptive copilots' constants (`AdaptiveRule` fields, e.g. {alpha_min: 0.1}); empty: the
    # method's own, fixed once (copilots/adaptive_rule.py). For studying the rule: tuning it per task is what it avoids
    adaptive_rule: Mapping[str, float] = field(default_factory=dict)
    seeds: Sequence[int] = tuple(range(PAPER_SEEDS))
    selection_seeds: Sequence[int] = tuple(range(SELECTION_SEEDS))
    episodes_per_seed: int = PAPER_EPISODES
    checkpoints: Mapping[str, str] = field(default_factory=dict)  # stage -> checkpoint path
    full_sweep: bool = False  # also report every alpha on the reported seeds (the alpha-sweep figure)
    resume: bool = True  # reuse finished units kept in <out_dir>/units (evaluation/unit_store.py)
    workers: int = 1  # processes for the work units (`evaluate --workers`, default there: the cores)
    device: str = "cpu"
    teacher_steps: int = 18  # EDM's Heun steps for the teacher copilot (Karras et al. 2022: 18)
    latency_repeats: int = 200
    latency_warmup: int = 20

    def __post_init__(self) -> None:
        pilots = dict(self.pilots) or dict(self.task.eps)
        object.__setattr__(self, "pilots", {str(k): float(v) for k, v in pilots.items()})
        object.__setattr__(self, "pilot_kwargs", _pilot_kwargs(self.pilot_kwargs))
        object.__setattr__(self, "alphas", tuple(sorted({_alpha(a) for a in (self.alphas or self.task.alphas)})))
        object.__setattr__(self, "copilots", tuple(self.copilots))
        object.__setattr__(self, "copilot_alphas", _copilot_alphas(self.copilot_alphas))
        object.__setattr__(self, "adaptive_rule", _adaptive_rule(self.adaptive_rule))
        object.__setattr__(self, "seeds", tuple(int(s) for s in self.seeds))
        object.__setattr__(self, "selection_seeds", tuple(int(s) for s in self.selection_seeds))
        object.__setattr__(self, "checkpoints", {str(k): str(v) for k, v in dict(self.checkpoints).items()})
        validate(self)

    def alphas_for(self, copilot: str) -> tuple[float, ...]:
        """The alphas `copilot` is evaluated at: 0 for the bare surrogate; `copilot_alphas`, then the
        copilot's own grid (`copilots.OWN_ALPHAS`), then the plan's `alphas`."""
        if copilot == NONE:
            return (0.0,)
        if copilot in self.copilot_alphas:
            return tuple(self.copilot_alphas[copilot])
        return OWN_ALPHAS.get(copilot, tuple(self.alphas))

    def to_dict(self) -> dict[str, Any]:
        d = asdict(self)
        d["task"] = self.task.to_dict()
        return d


def _alpha(a: Any) -> float:
    """An alpha through `validation.check_alpha`: a string ("0.3") or a bool (true) is an error, never 0.3 / 1.0."""
    try:
        return check_alpha(a)
    except (TypeError, ValueError) as err:
        raise type(err)(f"alphas: {err}") from None


def _copilot_alphas(value: Any) -> dict[str, tuple[float, ...]]:
    """copilot name -> a sorted tuple of its alphas (each through `_alpha`)."""
    if not isinstance(value, Mapping):
        raise ValueError(f"copilot_alphas must map copilot names to lists of alphas, e.g. {{csa-adaptive: [1.0]}}, got {value!r}")
    return {str(name): tuple(sorted({_alpha(a) for a in _sequence(f"copilot_alphas.{name}", v)})) for name, v in value.items()}


def _adaptive_rule(value: Any) -> dict[str, float]:
    """The overrides as a plain dict, checked once by `AdaptiveRule` itself (names and ranges)."""
    from csa_lightning.copilots.adaptive_rule import AdaptiveRule

    if not isinstance(value, Mapping):
        raise ValueError(f"adaptive_rule must map AdaptiveRule constants to numbers, e.g. {{alpha_min: 0.1}}, got {value!r}")
    AdaptiveRule.from_settings(value)
    return {str(k): v for k, v in value.items()}


def _evaluated_alphas(value: Any, copilots: Sequence[str]) -> Any:
    """A config's copilot_alphas under the copilots' canonical names (deprecated aliases mapped), without
    the copilots left out (`--copilots`); anything but a mapping goes on to `_copilot_alphas`, which rejects it."""
    if not isinstance(value, Mapping):
        return value
    return {c: a for c, a in zip(canonical_names(tuple(value)), value.values()) if c in copilots}


def _sequence(what: str, value: Any) -> Sequence[Any]:
    if isinstance(value, (str, bytes, Mapping)) or not isinstance(value, Sequence):
        raise TypeError(f"{what} must be a list of numbers in [0, 1], got {value!r}")
    return value


def _blocks(what: str, value: Any) -> tuple[int, ...]:
    """`seeds: 3` means blocks 0, 1, 2; a list names the blocks."""
    if isinstance(value, bool):
        raise ValueError(f"{what} must be a count or a list of seed indices, got {value!r}")
    if isinstance(value, int):
        return tuple(range(value))
    if isinstance(value, (list, tuple)) and all(isinstance(v, int) and not isinstance(v, bool) for v in value):
        return tuple(value)
    raise ValueError(f"{what} must be a count or a list of seed indices, got {value!r}")


def _pilot_kwargs(value: Any) -> dict[str, dict[str, Any]]:
    """pilot name -> a plain dict of its options (JSON-able: the plan travels to worker processes)."""
    if not isinstance(value, Mapping) or not all(isinstance(v, Mapping) for v in value.values()):
        raise ValueError(f"pilot_kwargs must map pilot names to option mappings, e.g. {{recorded: {{sessions: [...]}}}}, got {value!r}")
    return {str(k): dict(v) for k, v in value.items()}


def validate(plan: EvaluationPlan) -> None:
    if not plan.pilots:
        raise ValueError(f"no pilots to evaluate: set evaluate.pilots (no default eps for env {plan.task.env!r})")
    stray = sorted(set(plan.pilot_kwargs) - set(plan.pilots))
    if stray:
        raise ValueError(f"pilot_kwargs names pilot(s) {stray} that are not evaluated ({sorted(plan.pilots)}): "
                         "add them to pilots (with an eps) or drop their pilot_kwargs")
    if not plan.seeds:
        raise ValueError("the evaluation needs at least one reported seed")
    for what, values in (("seeds", plan.seeds), ("selection_seeds", plan.selection_seeds)):
        if len(set(values)) != len(values):
            raise ValueError(f"{what} has duplicates: {list(values)}")
        if any(not 0 <= v < MAX_BLOCKS for v in values):
            raise ValueError(f"{what} must be seed indices in [0, {MAX_BLOCKS}), got {list(values)}")
    if not 1 <= plan.episodes_per_seed <= BLOCK:
        raise ValueError(f"episodes_per_seed must be in 1..{BLOCK} (one block of csa_lightning.seeds), got {plan.episodes_per_seed}")
    for a in plan.alphas:
        if not 0.0 <= a <= 1.0:
            raise ValueError(f"alphas must lie in [0, 1], got {a}")
    for c in plan.copilots:
        if not plan.alphas_for(c):
            raise ValueError(f"the evaluation needs at least one alpha for copilot {c!r}: set alphas (or copilot_alphas.{c})")
    if isinstance(plan.workers, bool) or not isinstance(plan.workers, int) or plan.workers < 1:
        raise ValueError(f"workers must be a positive integer, got {plan.workers!r}")


def plan_from_settings(task: Task, pipeline_seed: int, checkpoints: Mapping[str, str], settings: Mapping[str, Any], where: str = "evaluate") -> EvaluationPlan:
    """An `EvaluationPlan` from a config's `evaluate:` section (plus command-line overrides)."""
    unknown = set(settings) - PLAN_KEYS
    if unknown:
        raise SystemExit(f"{where}: unknown key(s) {sorted(unknown)}; allowed: {sorted(PLAN_KEYS)}")
    pilots = dict(settings.get("pilots") or task.eps)
    if settings.get("pilot_names"):
        missing = [p for p in settings["pilot_names"] if p not in pilots]
        if missing:
            raise SystemExit(f"pilot(s) {missing} have no eps in {where}.pilots ({sorted(pilots)})")
        pilots = {p: pilots[p] for p in settings["pilot_names"]}
    pilot_kwargs = settings.get("pilot_kwargs") or {}
    if settings.get("pilot_names") and isinstance(pilot_kwargs, Mapping):  # the options of pilots left out go with them
        pilot_kwargs = {p: kw for p, kw in pilot_kwargs.items() if p in pilots}
    if settings.get("env_kwargs"):
        task = Task(**{**task.to_dict(), "env_kwargs": settings["env_kwargs"]})
    kwargs: dict[str, Any] = {}
    for key, cast in (("episodes_per_seed", int), ("teacher_steps", int), ("workers", int), ("device", str), ("full_sweep", bool), ("resume", bool)):
        if settings.get(key) is not None:
            kwargs[key] = cast(settings[key])
    copilots = canonical_names(tuple(settings.get("copilots") or ("none", "csa", "csa-dagger")))
    try:
        for key in ("seeds", "selection_seeds"):
            if settings.get(key) is not None:
                kwargs[key] = _blocks(f"{where}.{key}", settings[key])
        return EvaluationPlan(
            task=task,
            out_dir=str(settings["out_dir"]),
            pipeline_seed=int(pipeline_seed),
            pilots=pilots,
            pilot_kwargs=pilot_kwargs,
            copilots=copilots,
            alphas=tuple(_alpha(a) for a in _sequence(f"{where}.alphas", settings.get("alphas") or ())),
            copilot_alphas=_evaluated_alphas(settings.get("copilot_alphas") or {}, copilots),
            adaptive_rule=settings.get("adaptive_rule") or {},
            checkpoints=dict(checkpoints),
            **kwargs,
        )
    except (TypeError, ValueError) as err:
        raise SystemExit(f"{where}: {err}") from None


__all__ = ["EvaluationPlan", "PAPER_EPISODES", "PAPER_SEEDS", "SELECTION_SEEDS", "plan_from_settings", "validate"]
