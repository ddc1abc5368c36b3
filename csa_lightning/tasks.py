"""The task record: which env, with which kwargs, which expert, and the pilots' eps and alphas.

Resolved once (from a pipeline config's `data:` and `evaluate:` sections, or from a dataset's
metadata) and passed as a plain value to collection, the training stages' callback, evaluation,
calibration and RL training, so that no stage re-derives a task fact by its own route.
"""

from __future__ import annotations

from dataclasses import dataclass, field
from typing import Any, Mapping, Sequence

from csa_lightning.envs import EnvSpec, env_spec, make_batched_env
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


__all__ = ["Task"]
