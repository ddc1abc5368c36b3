"""Two bit-identical speed-ups of ManiSkill 3's CPU step; on by default, one switch for both.

On ``physx_cpu`` a ManiSkill step is hundreds of torch ops on tensors of one row (pose algebra in
the ``pd_ee_delta_pose`` controller, ``evaluate()``, the grasp test), so it costs what torch's
per-op dispatch costs, not arithmetic. Profiled on a peg episode (cProfile, noisy pilot), ManiSkill's
``rotation_conversions.quaternion_raw_multiply`` alone took a quarter of the time: it is called ~37
times per step and makes 30 ops of one element each.

* `quaternion_raw_multiply` below makes the same 16 products and 12 sums in 8 ops (all 16 products
  in one multiply, the signs as an exact multiplication by +-1, then three sums in the original
  left-to-right order), so every output is rounded exactly as ManiSkill's (IEEE: ``x - y`` is
  ``x + (-y)``, ``-(a * b)`` is ``a * (-b)``). `enable` puts it in ManiSkill's module, where the
  library's own callers (``quaternion_multiply``, ``quaternion_apply``, hence ``Pose.__mul__``)
  look it up; `disabled` restores the original.
* `step_context` runs the env's construction, resets and steps under ``torch.inference_mode()``,
  which skips the autograd bookkeeping of every op; no value changes.

Measured by `bench/maniskill_episode_cost.py` (with and without ``--no-speedups``); trajectories
stay bit-identical (tests/test_maniskill.py).
"""

from __future__ import annotations

import contextlib
import functools
import importlib
import threading
from typing import Any, Callable, Iterator

import torch

_LOCK = threading.Lock()
_STATE: dict[str, Any] = {"enabled": True, "original": None}

# out[i] = sum_j sign[i, j] * a[j] * b[_B_INDEX[i, j]] (real part first), terms in ManiSkill's order
_B_INDEX = torch.tensor([[0, 1, 2, 3], [1, 0, 3, 2], [2, 3, 0, 1], [3, 2, 1, 0]])
_SIGN = torch.tensor([[1.0, -1.0, -1.0, -1.0], [1.0, 1.0, 1.0, -1.0], [1.0, -1.0, 1.0, 1.0], [1.0, 1.0, -1.0, 1.0]])


def quaternion_raw_multiply(a: torch.Tensor, b: torch.Tensor) -> torch.Tensor:
    """Hamilton product of quaternions (..., 4), real part first, broadcasting like ManiSkill's.

    Bit-identical to ``mani_skill.utils.geometry.rotation_conversions.quaternion_raw_multiply``:
    the same products, the same signs and the same summation order, in 8 ops instead of 30."""
    index, sign = _tables(b.device, b.dtype)
    terms = a.unsqueeze(-2) * (b[..., index] * sign)
    t0, t1, t2, t3 = terms.unbind(-1)
    return t0 + t1 + t2 + t3


@functools.lru_cache(maxsize=None)
def _tables(device: torch.device, dtype: torch.dtype) -> tuple[torch.Tensor, torch.Tensor]:
    with torch.inference_mode(False):
        return _B_INDEX.to(device), _SIGN.to(device, dtype)


def _conversions() -> Any:
    # importlib: `import mani_skill.utils.geometry...` before mani_skill.envs fails on a circular import
    importlib.import_module("mani_skill.envs")
    return importlib.import_module("mani_skill.utils.geometry.rotation_conversions")


def _set_product(product: Callable[..., torch.Tensor] | None) -> None:
    module = _conversions()
    if _STATE["original"] is None:
        _STATE["original"] = module.quaternion_raw_multiply
    module.quaternion_raw_multiply = product or _STATE["original"]


def enable() -> None:
    """Install the speed-ups unless `disabled` is active (idempotent; the env calls it)."""
    with _LOCK:
        if _STATE["enabled"]:
            _set_product(quaternion_raw_multiply)


def step_context() -> contextlib.AbstractContextManager:
    """What the env wraps its ManiSkill calls in: inference mode while the speed-ups are on."""
    return torch.inference_mode(_STATE["enabled"])


@contextlib.contextmanager
def disabled() -> Iterator[None]:
    """ManiSkill exactly as shipped inside the block (for benchmarks and equivalence tests).

    Build the env inside the block too: tensors made under inference mode cannot be updated
    in place outside it."""
    with _LOCK:
        previous = _STATE["enabled"]
        _STATE["enabled"] = False
        _set_product(None)
    try:
        yield
    finally:
        with _LOCK:
            _STATE["enabled"] = previous
            if previous:
                _set_product(quaternion_raw_multiply)
