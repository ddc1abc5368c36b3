"""The copilot interface: `act(state, user_action, alpha) -> action`, once for every copilot.

Input handling lives here so that every copilot (CSA, CSA-dagger, the EDM teacher, the DDPM
baseline, none) validates the same way: one state or a batch, numpy or torch in, the same kind
and shape out. Subclasses implement `_act` on float32 tensors [B, S], [B, A] in raw units.

The checks themselves live in the torch-free `csa_lightning.validation` (numpy arrays go through
`validation.guarded_act`, the very function the ONNX runtime `csa_lightning.runtime.OnnxCopilot`
calls), so a copilot and its exported graph accept and reject the same inputs with the same messages.
Guarantees of `act` (checked once, see `csa_lightning.validation`):
* alpha is a real number in [0, 1] (not a bool, a string or NaN): TypeError / ValueError otherwise;
* inputs are cast to float32 first and checked for NaN / inf after the cast, so a float64 value beyond
  float32's range (1e39) is caught as such instead of turning into inf inside the network;
* the returned action is finite: a non-finite output (e.g. from a finite but absurd state such as 1e30,
  which overflows the network) raises a ValueError naming the offending input rows. Nothing is
  silently clipped: `Normalizer.clip_action` lets NaN through and this check catches it.
"""

from __future__ import annotations

import math
import time
from abc import ABC, abstractmethod
from collections import OrderedDict
from typing import Any, Callable, Generic, Hashable, TypeVar

import numpy as np
import torch
from torch import Tensor

from csa_lightning import validation
from csa_lightning.validation import FLOAT32_MAX, check_alpha

ArrayLike = TypeVar("ArrayLike", np.ndarray, Tensor)
K = TypeVar("K", bound=Hashable)
V = TypeVar("V")

__all__ = ["FLOAT32_MAX", "Copilot", "LRUCache", "NoCopilot", "all_finite", "check_alpha"]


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
    _episode_rows: Any = None  # `act`'s rows, for a copilot that remembers

    @abstractmethod
    def _act(self, state: Tensor, user_action: Tensor, alpha: float) -> Tensor: ...

    @abstractmethod
    def nfe(self, alpha: float) -> int:
        """Denoiser network calls per `act` at this alpha (the paper's NFE column)."""

    def extra_calls(self, alpha: float) -> int:
        """Other network calls per `act` (the forward model of CSA-dagger)."""
        return 0

    def reset(self, num_rows: int) -> None:
        """New episodes start in batch rows 0 .. num_rows - 1. A copilot that remembers across steps of an episode (the
        adaptive rule's error memory) forgets them here; the others hold nothing, so for them this does nothing."""

    def act(self, state: ArrayLike, user_action: ArrayLike, alpha: float, rows: Any = None) -> ArrayLike:
        """Assist a pilot: alpha = 0 returns `user_action` unchanged, alpha = 1 ignores it.

        `rows`: which episodes (of the `reset` batch) this call's rows belong to, when it acts on some of them (a
        rollout's live episodes); default all, in order. Only a copilot that remembers reads it."""
        self._episode_rows = rows
        if isinstance(user_action, np.ndarray):  # a rollout: numpy in, numpy out
            if isinstance(state, Tensor):
                state = state.detach().cpu().numpy()
            return validation.guarded_act(self._act_numpy, state, user_action, alpha, self.state_dim, self.action_dim, self.name)
        alpha = check_alpha(alpha)
        if not isinstance(user_action, Tensor):
            raise validation.type_error(user_action, "a numpy array or a torch tensor")
        with torch.no_grad():
            return self._act_tensor(state, user_action, alpha)

    def _act_numpy(self, state: np.ndarray, user_action: np.ndarray, alpha: float) -> np.ndarray:
        """`_act` on validated float32 arrays (the `validation.ArrayAct` that `guarded_act` calls);
        subclasses with a leaner path (the scripted CSA graph) override it."""
        s, a = torch.from_numpy(state), torch.from_numpy(user_action)
        if self.device.type != "cpu":
            s, a = s.to(self.device), a.to(self.device)
        with torch.no_grad():
            return self._act(s, a, alpha).cpu().numpy()

    def _act_tensor(self, state: Any, user_action: Tensor, alpha: float) -> Tensor:
        """The torch-tensor path of `act`: the same checks as `validation.guarded_act`, as tensor reductions."""
        s = self._as_batch(state, self.state_dim, "state")
        a = self._as_batch(user_action, self.action_dim, "user_action")
        if s.shape[0] != a.shape[0]:
            raise validation.batch_size_error(s.shape[0], a.shape[0])
        dtype = _float_dtype(user_action)
        if alpha == 0.0:  # the inputs are finite (checked above)
            return a.reshape(tuple(user_action.shape)).to(device=user_action.device, dtype=dtype)
        out = self._act(s, a, alpha)
        if out.shape != user_action.shape:
            out = out.reshape(tuple(user_action.shape))
        result = out.to(device=user_action.device, dtype=dtype)
        if not all_finite(result):
            validation.raise_non_finite_output(self.name, s.cpu().numpy(), a.cpu().numpy(), alpha, result.cpu().numpy())
        return result

    def _as_batch(self, x: Any, dim: int, what: str) -> Tensor:
        """x as a float32 [B, dim] tensor on this copilot's device; cast first, then checked for NaN / inf."""
        if isinstance(x, np.ndarray):
            t = torch.from_numpy(validation.as_batch(x, dim, what))
            return t if self.device.type == "cpu" else t.to(self.device)
        t = torch.as_tensor(x, dtype=torch.float32, device=self.device)
        shape = tuple(t.shape)
        if t.ndim == 1:
            t = t.unsqueeze(0)
        if t.ndim != 2 or t.shape[-1] != dim:
            raise validation.shape_error(what, dim, shape)
        if not all_finite(t):
            original = x.detach().cpu().numpy() if isinstance(x, Tensor) else np.asarray(x)
            validation.raise_non_finite_input(what, original.reshape(t.shape), t.cpu().numpy())
        return t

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


class NoCopilot(Copilot):
    """The bare surrogate: returns the user's action (the 'Surrogate' / 'None' rows of the paper)."""

    name = "none"

    def __init__(self, state_dim: int, action_dim: int) -> None:
        self.state_dim, self.action_dim = state_dim, action_dim

    def _act(self, state: Tensor, user_action: Tensor, alpha: float) -> Tensor:
        return user_action

    def nfe(self, alpha: float) -> int:
        return 0
