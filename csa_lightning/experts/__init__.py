"""Experts (privileged policies that see the goal) behind a (name, env) -> factory registry."""

from __future__ import annotations

from typing import Any, Callable

from tensordict.nn import TensorDictModule

from csa_lightning.experts.lander_heuristic import LanderHeuristic, make_lander_heuristic_expert

_EXPERTS: dict[tuple[str, str], Callable[..., TensorDictModule]] = {
    ("heuristic", "lander"): make_lander_heuristic_expert,
}


def register_expert(name: str, env_name: str, factory: Callable[..., TensorDictModule]) -> None:
    _EXPERTS[(name, env_name)] = factory


def _learned_expert(env_name: str) -> Callable[..., TensorDictModule]:
    """A trained RL expert checkpoint (`train-expert`), loaded lazily: `make_expert("sac", env, path=...)`."""

    def load(path: str | None = None, **kwargs: Any) -> TensorDictModule:
        if path is None:
            raise ValueError(
                f"a learned expert for {env_name!r} needs its checkpoint: pass expert_kwargs: {{path: <out_dir>/expert.pt}} "
                "(train one with `python -m csa_lightning train-expert --config ...`)"
            )
        from csa_lightning.experts.learned import load_learned_expert

        return load_learned_expert(path, env_name, **kwargs)

    return load


register_expert("sac", "lander", _learned_expert("lander"))
register_expert("ppo", "lander", _learned_expert("lander"))


def _scripted_maniskill(task: str) -> Callable[..., TensorDictModule]:
    """ManiSkill's closed-loop scripted experts (privileged state), imported only when used."""

    def make(**kwargs: Any) -> TensorDictModule:
        from csa_lightning.experts.maniskill_scripted import make_maniskill_scripted_expert

        return make_maniskill_scripted_expert(task, **kwargs)

    return make


for _task in ("peg", "charger"):
    register_expert("scripted", _task, _scripted_maniskill(_task))
    register_expert("sac", _task, _learned_expert(_task))
    register_expert("ppo", _task, _learned_expert(_task))


def available_experts() -> list[tuple[str, str]]:
    return sorted(_EXPERTS)


def make_expert(name: str, env_name: str, **kwargs: Any) -> TensorDictModule:
    """Build expert `name` for task `env_name` (in_keys observation, goal; out_key action)."""
    try:
        factory = _EXPERTS[(name, env_name)]
    except KeyError:
        options = ", ".join(f"{n!r} for {e!r}" for n, e in available_experts())
        raise ValueError(f"no expert {name!r} for env {env_name!r}; available: {options}") from None
    return factory(**kwargs)


__all__ = ["LanderHeuristic", "available_experts", "make_expert", "make_lander_heuristic_expert", "register_expert"]
