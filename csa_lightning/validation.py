"""The `act(state, user_action, alpha)` contract on numpy arrays, torch-free: one home for every check.

`csa_lightning.copilots.base.Copilot` (torch) and `csa_lightning.runtime.OnnxCopilot` (numpy +
onnxruntime) both call these functions, so a copilot and its exported graph accept and reject the
same inputs with the same messages. This module imports numpy only (the runtime must run where
torch is not installed); the torch-tensor path of `Copilot` reuses its shape and error messages.

Guarantees of `guarded_act` (the numpy path of every copilot):
* alpha is a real number in [0, 1] (not a bool, a string or NaN): TypeError / ValueError otherwise;
* inputs are numeric arrays (dtype kind f / i / u: an object, string or bool array is a TypeError,
  never converted, so no element's `__float__` runs); they are cast to float32 first and checked for NaN / inf after the cast, so a float64 value beyond
  float32's range (1e39) is caught as such instead of turning into inf inside the network;
* alpha = 0 returns a copy of `user_action` (no network call, no clipping);
* the returned action is finite: a non-finite output (e.g. from a finite but absurd state such as 1e30,
  which overflows the network) raises a ValueError naming the offending input rows. Nothing is clipped
  silently; the output has the shape of `user_action` and its float dtype (float32 for integer input).
"""

from __future__ import annotations

import math
import numbers
from typing import Any, Callable

import numpy as np

FLOAT32_MAX = float(np.finfo(np.float32).max)

SMALL = 64  # arrays up to this size are checked element by element in Python (see `all_finite`)

# (state [B, S] float32, user_action [B, A] float32, alpha in (0, 1]) -> action [B, A]
ArrayAct = Callable[[np.ndarray, np.ndarray, float], np.ndarray]


def check_alpha(alpha: Any) -> float:
    """alpha as a float in [0, 1]; TypeError for bools, strings and other non-reals, ValueError for NaN / out of range."""
    if type(alpha) is not float:  # the hot path (a plain float) skips the isinstance checks
        if isinstance(alpha, (bool, np.bool_)) or not isinstance(alpha, numbers.Real):
            raise TypeError(f"alpha must be a real number in [0, 1], got {type(alpha).__name__} {alpha!r}")
        alpha = float(alpha)
    if not 0.0 <= alpha <= 1.0:  # also False for NaN
        raise ValueError(f"alpha must be in [0, 1], got {alpha}")
    return alpha


def all_finite(arr: np.ndarray) -> bool:
    """No NaN / inf. A batch-1 control step has ~10 values: a Python loop over them costs ~0.3 us where
    `np.isfinite(x).all()` costs 1 us warm and ~5 us right after a network call (measured in `act`)."""
    if arr.size <= SMALL:
        return all(map(math.isfinite, arr.ravel().tolist()))
    return bool(np.isfinite(arr).all())


def shape_error(what: str, dim: int, shape: tuple[int, ...]) -> ValueError:
    return ValueError(f"{what} must have shape [{dim}] or [batch, {dim}], got {tuple(shape)}")


def batch_size_error(state_batch: int, action_batch: int) -> ValueError:
    return ValueError(f"state has batch size {state_batch} but user_action has {action_batch}")


def type_error(user_action: Any, accepted: str) -> TypeError:
    return TypeError(f"user_action must be {accepted}, got {type(user_action).__name__}")


def as_batch(x: Any, dim: int, what: str) -> np.ndarray:
    """x as a float32 [B, dim] array (a view when it already is one): cast first, then checked for NaN / inf."""
    arr = x if isinstance(x, np.ndarray) else np.asarray(x)
    original = arr
    if arr.ndim == 1:
        arr = arr.reshape(1, -1)
    if arr.ndim != 2 or arr.shape[1] != dim:
        raise shape_error(what, dim, original.shape)
    if arr.dtype.kind not in "fiu":  # object / string / bool arrays: never converted (an object's __float__ is code)
        raise TypeError(f"{what} must be a numeric array, got dtype {arr.dtype}")
    if arr.dtype != np.float32:
        with np.errstate(over="ignore", invalid="ignore"):  # overflow is reported below, with the row
            arr = arr.astype(np.float32)
    if not all_finite(arr):
        raise_non_finite_input(what, original.reshape(arr.shape), arr)
    return arr if arr.flags.c_contiguous else np.ascontiguousarray(arr)


def output_dtype(user_action: np.ndarray) -> np.dtype:
    """Actions come back in the user action's float dtype (float32 for integer actions)."""
    return user_action.dtype if user_action.dtype.kind == "f" else np.dtype(np.float32)


def guarded_act(
    call: ArrayAct, state: Any, user_action: np.ndarray, alpha: Any, state_dim: int, action_dim: int, name: str
) -> np.ndarray:
    """`act` on numpy arrays around `call`, which sees only float32 [B, S], [B, A] finite inputs and alpha in (0, 1]."""
    alpha = check_alpha(alpha)
    if not isinstance(user_action, np.ndarray):
        raise type_error(user_action, "a numpy array")
    s = as_batch(state, state_dim, "state")
    a = as_batch(user_action, action_dim, "user_action")
    if s.shape[0] != a.shape[0]:
        raise batch_size_error(s.shape[0], a.shape[0])
    if alpha == 0.0:  # the inputs are finite (checked above); f(x, sigma_min) = x exactly
        return user_action.copy()
    out = call(s, a, alpha)
    if out.shape != user_action.shape:
        out = out.reshape(user_action.shape)
    dtype = output_dtype(user_action)
    if out.dtype != dtype:
        out = out.astype(dtype)
    if not all_finite(out):
        raise_non_finite_output(name, s, a, alpha, out)
    return out


def short(row: Any) -> str:
    values = np.asarray(row).tolist()
    text = ", ".join(f"{v:.3g}" for v in values[:6])
    return f"[{text}{', ...' if len(values) > 6 else ''}]"


def raise_non_finite_input(what: str, original: np.ndarray, cast: np.ndarray) -> None:
    """NaN / inf in the input, or finite values beyond float32's range (they overflow on the cast)."""
    bad_rows = np.flatnonzero(~np.isfinite(cast).all(-1)).tolist()
    with np.errstate(invalid="ignore"):
        overflow = np.isfinite(original) & ~np.isfinite(cast) if original.dtype.kind in "fiu" else np.zeros(cast.shape, bool)
    if overflow.any():
        row = int(np.flatnonzero(overflow.any(-1))[0])
        raise ValueError(
            f"{what} holds values beyond float32's range (|x| > {FLOAT32_MAX:.3g}; rows {bad_rows[:10]}, "
            f"row {row}: {short(original[row])}); the copilot computes in float32 and does not clip them"
        )
    raise ValueError(f"{what} contains NaN or inf (rows {bad_rows[:10]}); the copilot does not clip non-finite inputs")


def raise_non_finite_output(name: str, state: np.ndarray, user_action: np.ndarray, alpha: float, out: np.ndarray) -> None:
    """The inputs were finite but the output is not: name the rows and the inputs they held."""
    bad = np.flatnonzero(~np.isfinite(out.reshape(state.shape[0], -1)).all(-1)).tolist()
    rows = "; ".join(f"row {i}: state {short(state[i])}, user_action {short(user_action[i])}" for i in bad[:3])
    raise ValueError(
        f"the {name} copilot produced a non-finite action at alpha={alpha:g} from finite inputs "
        f"(rows {bad[:10]}; {rows}): such inputs are far outside the training data (max |state| "
        f"{float(np.abs(state[bad]).max()):.3g}, max |user_action| {float(np.abs(user_action[bad]).max()):.3g}); "
        "the copilot does not clip non-finite outputs"
    )
