"""Command-line argument helpers shared by the entry point, the pipeline and the stage CLI."""

from __future__ import annotations

from typing import Sequence


def config_path(args: Sequence[str] | None) -> str | None:
    """The value of `--config` / `-c` / `--config=...` in `args`, None if absent."""
    args = list(args or [])
    for i, a in enumerate(args):
        if a in ("--config", "-c") and i + 1 < len(args):
            return args[i + 1]
        if a.startswith("--config="):
            return a.split("=", 1)[1]
    return None
