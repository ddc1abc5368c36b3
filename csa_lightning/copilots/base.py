"""The copilot interface: `act(state, user_action, alpha) -> action`, once for every copilot.

Input handling lives here so that every copilot (CSA, CSA-dagger, the EDM teacher, the DDPM
baseline, none) validates the same way: one state or a batch, numpy or torch in, the same kind
and shape out. Subclasses implement `_act` on float32 tensors [B, S], [B, A] in raw units.

Guarantees of `act` (checked here, once):
* alpha is a real number in [0, 1] (not a bool, a string or NaN): TypeError / ValueError otherwise;
* inputs are cast to float32 first and checked for NaN / inf after the cast, so a float64 value beyond
  float32's range (1e39) is caught as such instead of turning into inf inside the network;
* the returned action is finite: a non-finite output (e.g. from a finite but absurd state such as 1e30,
  which overflows the network) raises a ValueError naming the offending input rows. Nothing is
  silently clipped: `Normalizer.clip_action` lets NaN through and this check catches it.
"""

from __future__ import annotations

import math
import numbers
import time
from abc import ABC, abstractmethod
from collections import OrderedDict
from typing import Any, Callable, Generic, Hashable, TypeVar

import numpy as np
import torch
from torch import Tensor

ArrayLike = TypeVar("ArrayLike", np.ndarray, Tensor)
K = TypeVar("K", bound=Hashable)
V = TypeVar("V")

FLOAT32_MAX = float(np.finfo(np.float32).max)


def check_alpha(alpha: Any) -> float:
    """alpha as a float in [0, 1]; TypeError for bools, strings and other non-reals, ValueError for NaN / out of range."""
    if type(alpha) is not float:  # the hot path (a plain float) skips the isinstance checks
        if isinstance(alpha, (bool, np.bool_)) or not isinstance(alpha, numbers.Real):
            raise TypeError(f"alpha must be a real number in [0, 1], got {type(alpha).__name__} {alpha!r}")
        alpha = float(alpha)
    if not 0.0 <= alpha <= 1.0:  # also False for NaN
        raise ValueError(f"alpha must be in [0, 1], got {alpha}")
    return alpha


def all_finite(x: Tensor) -> bool:
    """True if no element is NaN or inf. One reduction and one sync: a non-finite element makes the sum
    non-finite; only a sum that overflows (huge finite values) takes the elementwise check."""
    return math.isfinite(x.sum().item()) or bool(torch.isfinite(x).all())


class LRUCache(Generic[K, V]):
    """At most `maxsize` entries, the least recently used evicted first: per-alpha caches stay bounded
    however many alphas a sweep visits."""

    def __init__(self, maxsize: int = 32) -> None:
        if maxsize < 1:
            raise ValueError(f"maxsize must be >= 1, got {maxsize}")
        self.maxsize = maxsize
        self._entries: OrderedDict[K, V] = OrderedDict()

    def get(self, key: K, make: Callable[[K], V]) -> V:
        entries = self._entries
        if key in entries:
            entries.move_to_end(key)
            return entries[key]
        value = entries[key] = make(key)
        if len(entries) > self.maxsize:
            entries.popitem(last=False)
        return value

    def __len__(self) -> int:
        return len(self._entries)


class Copilot(ABC):
    """Base class: subclasses set `state_dim`, `action_dim`, `device` and implement `_act` and `nfe`."""

    name: str = "copilot"
    state_dim: int
    action_dim: int
    device: torch.device = torch.device("cpu")

    @abstractmethod
    def _act(self, state: Tensor, user_action: Tensor, alpha: float) -> Tensor: ...

    @abstractmethod
    def nfe(self, alpha: float) -> int:
        """Denoiser network calls per `act` at this alpha (the paper's NFE column)."""

    def extra_calls(self, alpha: float) -> int:
        """Other network calls per `act` (the forward model of CSA-dagger)."""
        return 0

    @torch.no_grad()
    def act(self, state: ArrayLike, user_action: ArrayLike, alpha: float) -> ArrayLike:
        """Assist a pilot: alpha = 0 returns `user_action` unchanged, alpha = 1 ignores it."""
        alpha = check_alpha(alpha)
        is_numpy = isinstance(user_action, np.ndarray)
        if not is_numpy and not isinstance(user_action, Tensor):
            raise TypeError(f"user_action must be a numpy array or a torch tensor, got {type(user_action).__name__}")
        s = self._as_batch(state, self.state_dim, "state")
        a = self._as_batch(user_action, self.action_dim, "user_action")
        if s.shape[0] != a.shape[0]:
            raise ValueError(f"state has batch size {s.shape[0]} but user_action has {a.shape[0]}")
        if alpha == 0.0:  # the inputs are finite (checked above)
            return user_action.copy() if is_numpy else a.reshape(tuple(user_action.shape)).to(device=user_action.device, dtype=_float_dtype(user_action))
        out = self._act(s, a, alpha)
        if out.shape != user_action.shape:
            out = out.reshape(tuple(user_action.shape))
        if is_numpy:
            result = out.cpu().numpy().astype(user_action.dtype if user_action.dtype.kind == "f" else np.float32, copy=False)
            if not np.isfinite(result).all():
                self._raise_non_finite_output(s, a, alpha, torch.from_numpy(result))
            return result
        result = out.to(device=user_action.device, dtype=_float_dtype(user_action))
        if not all_finite(result):
            self._raise_non_finite_output(s, a, alpha, result)
        return result

    def _as_batch(self, x: Any, dim: int, what: str) -> Tensor:
        """x as a float32 [B, dim] tensor on this copilot's device; cast first, then checked for NaN / inf."""
        if isinstance(x, np.ndarray):  # checked in numpy: cheaper than a torch reduction at batch 1
            arr = x.reshape(1, -1) if x.ndim == 1 else x
            if arr.ndim != 2 or arr.shape[-1] != dim:
                raise ValueError(f"{what} must have shape [{dim}] or [batch, {dim}], got {tuple(x.shape)}")
            if arr.dtype != np.float32:
                with np.errstate(over="ignore", invalid="ignore"):  # overflow is reported below, with the row
                    arr = arr.astype(np.float32)
            if not np.isfinite(arr).all():
                _raise_non_finite_input(what, x.reshape(arr.shape), arr)
            t = torch.from_numpy(np.ascontiguousarray(arr))
            return t if self.device.type == "cpu" else t.to(self.device)
        t = torch.as_tensor(x, dtype=torch.float32, device=self.device)
        if t.ndim == 1:
            t = t.unsqueeze(0)
        if t.ndim != 2 or t.shape[-1] != dim:
            raise ValueError(f"{what} must have shape [{dim}] or [batch, {dim}], got {tuple(t.shape)}")
        if not all_finite(t):
            original = x.detach().cpu().numpy() if isinstance(x, Tensor) else np.asarray(x)
            _raise_non_finite_input(what, original.reshape(t.shape), t.cpu().numpy())
        return t

    def _raise_non_finite_output(self, state: Tensor, user_action: Tensor, alpha: float, out: Tensor) -> None:
        """The inputs were finite but the output is not: name the rows and the inputs they held."""
        bad = (~torch.isfinite(out.reshape(state.shape[0], -1))).any(-1).nonzero().flatten().tolist()
        rows = "; ".join(f"row {i}: state {_short(state[i])}, user_action {_short(user_action[i])}" for i in bad[:3])
        raise ValueError(
            f"the {self.name} copilot produced a non-finite action at alpha={alpha:g} from finite inputs "
            f"(rows {bad[:10]}; {rows}): such inputs are far outside the training data (max |state| "
            f"{float(state[bad].abs().max()):.3g}, max |user_action| {float(user_action[bad].abs().max()):.3g}); "
            "the copilot does not clip non-finite outputs"
        )

    def reseed(self, seed: int) -> None:
        """Copilots that draw fresh noise (DDPM) reseed here, for reproducible evaluations."""

    def latency_ms(self, alpha: float, batch: int = 1, repeats: int = 200, warmup: int = 20) -> tuple[float, float]:
        """Median and std of one `act` call's wall time at this batch size, on this copilot's device."""
        s = torch.zeros(batch, self.state_dim, device=self.device)
        a = torch.zeros(batch, self.action_dim, device=self.device)
        times = []
        for i in range(warmup + repeats):
            if self.device.type == "cuda":
                torch.cuda.synchronize(self.device)
            t0 = time.perf_counter()
            self.act(s, a, alpha)
            if self.device.type == "cuda":
                torch.cuda.synchronize(self.device)
            if i >= warmup:
                times.append((time.perf_counter() - t0) * 1e3)
        return float(np.median(times)), float(np.std(times))


def _float_dtype(x: Tensor) -> torch.dtype:
    return x.dtype if x.is_floating_point() else torch.float32


def _short(row: Tensor | np.ndarray) -> str:
    values = row.tolist()
    text = ", ".join(f"{v:.3g}" for v in values[:6])
    return f"[{text}{', ...' if len(values) > 6 else ''}]"


def _raise_non_finite_input(what: str, original: np.ndarray, cast: np.ndarray) -> None:
    """NaN / inf in the input, or finite values beyond float32's range (they overflow on the cast)."""
    bad_rows = np.flatnonzero(~np.isfinite(cast).all(-1)).tolist()
    with np.errstate(invalid="ignore"):
        overflow = np.isfinite(original) & ~np.isfinite(cast) if original.dtype.kind in "fiu" else np.zeros(cast.shape, bool)
    if overflow.any():
        row = int(np.flatnonzero(overflow.any(-1))[0])
        raise ValueError(
            f"{what} holds values beyond float32's range (|x| > {FLOAT32_MAX:.3g}; rows {bad_rows[:10]}, "
            f"row {row}: {_short(original[row])}); the copilot computes in float32 and does not clip them"
        )
    raise ValueError(f"{what} contains NaN or inf (rows {bad_rows[:10]}); the copilot does not clip non-finite inputs")


class NoCopilot(Copilot):
    """The bare surrogate: returns the user's action (the 'Surrogate' / 'None' rows of the paper)."""

    name = "none"

    def __init__(self, state_dim: int, action_dim: int) -> None:
        self.state_dim, self.action_dim = state_dim, action_dim

    def _act(self, state: Tensor, user_action: Tensor, alpha: float) -> Tensor:
        return user_action

    def nfe(self, alpha: float) -> int:
        return 0
