"""Library versions recorded in datasets, evaluation results and benchmarks (reproducibility)."""

from __future__ import annotations

import platform
from importlib import metadata

PACKAGES = ("torch", "lightning", "torchrl", "tensordict", "gymnasium", "numpy", "mani-skill", "sapien")


def library_versions(extra: tuple[str, ...] = ()) -> dict[str, str]:
    """Python's and each package's version ("not installed" when absent); `extra` adds packages."""
    versions = {"python": platform.python_version()}
    for name in PACKAGES + tuple(extra):
        try:
            versions[name] = metadata.version(name)
        except metadata.PackageNotFoundError:
            versions[name] = "not installed"
    return versions


def device_info(device_name: str) -> dict[str, object]:
    """What a timing was measured on: the torch device, its description and torch's thread count."""
    import os

    import torch

    info: dict[str, object] = {"name": device_name, "torch_num_threads": torch.get_num_threads()}
    if device_name.startswith("cuda") and torch.cuda.is_available():
        info["description"] = torch.cuda.get_device_name(torch.device(device_name))
    else:
        info["description"] = f"{platform.machine()} CPU ({os.cpu_count()} cores, {platform.processor() or platform.system()})"
    return info
