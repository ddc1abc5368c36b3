"""Library versions recorded in datasets, evaluation results and benchmarks (reproducibility)."""

from __future__ import annotations

import platform
from importlib import metadata

PACKAGES = ("torch", "lightning", "torchrl", "tensordict", "gymnasium", "numpy", "mani-skill", "sapien")


def library_versions() -> dict[str, str]:
    versions = {"python": platform.python_version()}
    for name in PACKAGES:
        try:
            versions[name] = metadata.version(name)
        except metadata.PackageNotFoundError:
            versions[name] = "not installed"
    return versions
