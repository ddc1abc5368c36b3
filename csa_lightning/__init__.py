"""csa_lightning: Consistency Shared Autonomy (FlashBack, CoRL 2025) on PyTorch Lightning + TorchRL."""

from __future__ import annotations

from typing import Any

__version__ = "0.1.0"
__all__ = ["CSACopilot", "__version__"]


def __getattr__(name: str) -> Any:  # lazy: `import csa_lightning` stays cheap for the CLI's --help
    if name == "CSACopilot":
        from csa_lightning.copilots import CSACopilot

        return CSACopilot
    raise AttributeError(name)
