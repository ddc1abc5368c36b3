"""Torch-free deployment: run an exported copilot (`python -m csa_lightning export`) with numpy and
onnxruntime only (`pip install csa_lightning[deploy]`; torch need not be installed).

    from csa_lightning.runtime import OnnxCopilot
    copilot = OnnxCopilot("copilot.onnx")
    action = copilot.act(state, user_action, alpha)   # the `Copilot.act` contract, numpy in and out

Importing this package imports neither torch nor onnxruntime (onnxruntime is loaded by the
first `OnnxCopilot`), so it is cheap to import and works as a dependency of torch-free code.
"""

from __future__ import annotations

from csa_lightning.runtime.onnx_copilot import METADATA_PREFIX, OnnxCopilot, alpha_to_sigma, read_metadata

__all__ = ["METADATA_PREFIX", "OnnxCopilot", "alpha_to_sigma", "read_metadata"]
