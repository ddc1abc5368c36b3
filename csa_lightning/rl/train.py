"""Entry point for training RL experts (SAC, PPO): ``train_expert(algorithm, **kwargs)``.

The keyword arguments are those of `csa_lightning.rl.sac.train_sac` (or
`csa_lightning.rl.ppo.train_ppo`) plus the run shell's (`csa_lightning.rl.loop.RunSettings`); in
the project config they live under ``train_expert:`` and ``python -m csa_lightning train-expert
--config conf/<task>.yaml`` runs them::

    train_expert:
      algorithm: sac
      env: lander
      out_dir: runs/lander/expert_sac
      total_frames: 2000000
"""

from __future__ import annotations

import inspect
from typing import Any, Callable

from csa_lightning.rl.loop import RunSettings

ALGORITHMS = ("sac", "ppo")


def _trainer(algorithm: str) -> Callable[..., dict[str, Any]]:
    """Imported on demand: checking a config must not pay for both algorithms' imports."""
    if algorithm == "sac":
        from csa_lightning.rl.sac import train_sac

        return train_sac
    if algorithm == "ppo":
        from csa_lightning.rl.ppo import train_ppo

        return train_ppo
    raise ValueError(f"unknown algorithm {algorithm!r}; known: {list(ALGORITHMS)}")


def valid_keys(algorithm: str) -> set[str]:
    """The keys a ``train_expert:`` section may hold for `algorithm` (its trainer's and the shell's)."""
    params = inspect.signature(_trainer(algorithm)).parameters.values()
    return {p.name for p in params if p.kind is not p.VAR_KEYWORD} | RunSettings.names() | {"algorithm"}


def check_settings(settings: dict[str, Any]) -> None:
    """Raise ValueError naming any key that the chosen trainer does not take (before a long run starts)."""
    algorithm = settings.get("algorithm", "sac")
    known = valid_keys(algorithm)
    unknown = sorted(set(settings) - known)
    if unknown:
        raise ValueError(f"unknown key(s) {unknown} for algorithm {algorithm!r}; valid: {sorted(known - {'algorithm'})}")


def train_expert(algorithm: str = "sac", **kwargs: Any) -> dict[str, Any]:
    """Train an RL expert and export it as ``<out_dir>/expert.pt``.

    Args:
        algorithm: "sac" (`csa_lightning.rl.sac.train_sac`) or "ppo" (`csa_lightning.rl.ppo.train_ppo`).
        **kwargs: the chosen trainer's keyword arguments (env, out_dir, total_frames, seed,
            hyperparameters, and the shell's resume, eval_episodes, max_wall_seconds, ...).

    Returns:
        The trainer's summary dict (env steps, best / final evaluation, file paths).
    """
    return _trainer(algorithm)(**kwargs)


__all__ = ["ALGORITHMS", "check_settings", "train_expert", "valid_keys"]
