"""The task record: which env, with which kwargs, which expert, and the pilots' eps and alphas.

Resolved once (from a pipeline config's `data:` and `evaluate:` sections, or from a dataset's
metadata) and passed as a plain value to collection, the training stages' callback, evaluation,
calibration and RL training, so that no stage re-derives a task fact by its own route.
"""

from __future__ import annotations

from dataclasses import dataclass, field
from typing import Any, Callable, Mapping, Sequence

from csa_lightning.envs import EnvSpec, env_spec, make_batched_env, register_gym_env
from csa_lightning.envs.base import BatchedEnv


def _default_eps(env: str) -> dict[str, float]:
    from csa_lightning.pilots import DEFAULT_EPS

    return dict(DEFAULT_EPS.get(env, {}))


def _default_alphas(env: str) -> tuple[float, ...]:
    from csa_lightning.pilots import DEFAULT_ALPHAS

    return tuple(DEFAULT_ALPHAS.get(env, (0.2, 0.3, 0.4)))


@dataclass(frozen=True)
class Task:
    """Everything that identifies a task, as plain values (JSON-able through `to_dict`).

    `eps` maps each surrogate pilot to its flaw eps (default: `pilots.DEFAULT_EPS[env]`), `alphas`
    is the task's assistance grid (default: `pilots.DEFAULT_ALPHAS[env]`).
    """

    env: str = "lander"
    env_kwargs: Mapping[str, Any] = field(default_factory=dict)
    expert: str = "heuristic"
    expert_kwargs: Mapping[str, Any] = field(default_factory=dict)
    eps: Mapping[str, float] | None = None
    alphas: Sequence[float] | None = None

    def __post_init__(self) -> None:
        object.__setattr__(self, "env_kwargs", dict(self.env_kwargs or {}))
        object.__setattr__(self, "expert_kwargs", dict(self.expert_kwargs or {}))
        eps = _default_eps(self.env) if self.eps is None else {str(k): float(v) for k, v in dict(self.eps).items()}
        alphas = _default_alphas(self.env) if self.alphas is None else tuple(float(a) for a in self.alphas)
        object.__setattr__(self, "eps", eps)
        object.__setattr__(self, "alphas", alphas)

    @property
    def spec(self) -> EnvSpec:
        return env_spec(self.env, **self.env_kwargs)

    def make_env(self, num_envs: int) -> BatchedEnv:
        return make_batched_env(self.env, num_envs, **self.env_kwargs)

    def make_expert(self):
        from csa_lightning.experts import make_expert

        return make_expert(self.expert, self.env, **self.expert_kwargs)

    def to_dict(self) -> dict[str, Any]:
        return {
            "env": self.env,
            "env_kwargs": dict(self.env_kwargs),
            "expert": self.expert,
            "expert_kwargs": dict(self.expert_kwargs),
            "eps": dict(self.eps),
            "alphas": list(self.alphas),
        }

    @classmethod
    def from_dict(cls, d: Mapping[str, Any]) -> "Task":
        return cls(**{k: d[k] for k in ("env", "env_kwargs", "expert", "expert_kwargs", "eps", "alphas") if k in d})


def register(
    name: str,
    make_env: Callable[..., Any],
    expert: Any,
    *,
    expert_name: str = "scripted",
    max_episode_steps: int | None = None,
    eps: Mapping[str, float] | None = None,
    alphas: Sequence[float] | None = None,
) -> Task:
    """Register a gymnasium task in this process and return its `Task` record.

    `make_env(**env_kwargs)` returns a gymnasium env meeting `csa_lightning.envs.gym_task`'s contract;
    `expert` is an expert class (built with expert_kwargs), function or module (the contract in
    `csa_lightning.experts`), registered as `expert_name` for this env. `eps` (pilot -> flaw eps) and
    `alphas` become the task's defaults (`pilots.DEFAULT_EPS` / `DEFAULT_ALPHAS`, read by the rollout
    callback and evaluation). The registration lives in this process only: for the CLI and
    evaluation's worker processes name the env and expert by ``module:attribute`` references instead.
    """
    from csa_lightning.experts import expert_factory, register_expert
    from csa_lightning.pilots import DEFAULT_ALPHAS, DEFAULT_EPS, PILOT_NAMES

    if eps is not None:
        unknown = sorted(set(eps) - set(PILOT_NAMES))
        if unknown:
            raise ValueError(f"register({name!r}): unknown pilot(s) {unknown} in eps; pilots: {list(PILOT_NAMES)}")
    if alphas is not None and not (alphas and all(0.0 < float(a) <= 1.0 for a in alphas)):
        raise ValueError(f"register({name!r}): alphas must be a non-empty list in (0, 1], got {alphas!r}")
    register_gym_env(name, make_env, max_episode_steps)
    register_expert(expert_name, name, expert_factory(expert, expert_name))
    if eps is not None:
        DEFAULT_EPS[name] = {str(k): float(v) for k, v in eps.items()}
    if alphas is not None:
        DEFAULT_ALPHAS[name] = tuple(float(a) for a in alphas)
    return Task(env=name, expert=expert_name)


__all__ = ["Task", "register"]
