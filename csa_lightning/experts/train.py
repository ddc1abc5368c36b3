"""Entry point for training RL experts (SAC, PPO): ``train_expert(algorithm, **kwargs)``.

The keyword arguments are those of `csa_lightning.experts.sac.train_sac` (or
`csa_lightning.experts.ppo.train_ppo`); in the project config they live under ``train_expert:``::

    train_expert:
      algorithm: sac
      env: lander
      out_dir: runs/lander/expert_sac
      total_frames: 2000000

Run directly (jsonargparse.CLI; a ``--config`` file here holds the keys at the top level)::

    python -m csa_lightning.experts.train --help
    python -m csa_lightning.experts.train --algorithm sac --out_dir runs/x --total_frames 300000
"""

from __future__ import annotations

from typing import Any

ALGORITHMS = ("sac", "ppo")


def _trainer(algorithm: str):
    if algorithm == "sac":
        from csa_lightning.experts.sac import train_sac

        return train_sac
    if algorithm == "ppo":
        from csa_lightning.experts.ppo import train_ppo

        return train_ppo
    raise ValueError(f"unknown algorithm {algorithm!r}; known: {list(ALGORITHMS)}")


def check_settings(settings: dict[str, Any]) -> None:
    """Raise ValueError naming any key that the chosen trainer does not take."""
    import inspect

    algorithm = settings.get("algorithm", "sac")
    known = set(inspect.signature(_trainer(algorithm)).parameters)
    unknown = sorted(set(settings) - known - {"algorithm"})
    if unknown:
        raise ValueError(f"unknown key(s) {unknown} for algorithm {algorithm!r}; valid: {sorted(known)}")


def train_expert(algorithm: str = "sac", **kwargs: Any) -> dict[str, Any]:
    """Train an RL expert and export it as ``<out_dir>/expert.pt``.

    Args:
        algorithm: "sac" (`csa_lightning.experts.sac.train_sac`) or "ppo"
            (`csa_lightning.experts.ppo.train_ppo`).
        **kwargs: the chosen trainer's keyword arguments (env, out_dir, total_frames, seed,
            hyperparameters, resume, eval_episodes, ...).

    Returns:
        The trainer's summary dict (env steps, best / final evaluation, file paths).
    """
    return _trainer(algorithm)(**kwargs)


def main() -> None:
    """``python -m csa_lightning.experts.train``: parse the command line and train."""
    import json

    from jsonargparse import CLI

    summary = CLI(train_expert, as_positional=False)
    print(json.dumps({k: v for k, v in summary.items() if k != "history"}, indent=2, default=str))


if __name__ == "__main__":
    main()
