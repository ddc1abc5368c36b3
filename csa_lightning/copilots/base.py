"""The copilot interface: `act(state, user_action, alpha) -> action`, once for every copilot.

Input handling lives here so that every copilot (CSA, CSA-dagger, the EDM teacher, the DDPM
baseline, none) validates the same way: one state or a batch, numpy or torch in, the same kind
and shape out; NaN or wrong-shaped inputs raise a ValueError that names the problem (no silent
clipping of NaN). Subclasses implement `_act` on float32 tensors [B, S], [B, A] in raw units.
"""

from __future__ import annotations

import time
from abc import ABC, abstractmethod
from typing import Any, TypeVar

import numpy as np
import torch
from torch import Tensor

ArrayLike = TypeVar("ArrayLike", np.ndarray, Tensor)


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
        alpha = float(alpha)
        if not 0.0 <= alpha <= 1.0 or alpha != alpha:
            raise ValueError(f"alpha must be in [0, 1], got {alpha}")
        is_numpy = isinstance(user_action, np.ndarray)
        if not is_numpy and not isinstance(user_action, Tensor):
            raise TypeError(f"user_action must be a numpy array or a torch tensor, got {type(user_action).__name__}")
        s = self._as_batch(state, self.state_dim, "state")
        a = self._as_batch(user_action, self.action_dim, "user_action")
        if s.shape[0] != a.shape[0]:
            raise ValueError(f"state has batch size {s.shape[0]} but user_action has {a.shape[0]}")
        out = a if alpha == 0.0 else self._act(s, a, alpha)
        if out.shape != user_action.shape:
            out = out.reshape(tuple(user_action.shape))
        if is_numpy:
            if alpha == 0.0:
                return user_action.copy()
            return out.cpu().numpy().astype(user_action.dtype if user_action.dtype.kind == "f" else np.float32, copy=False)
        return out.to(device=user_action.device, dtype=user_action.dtype if user_action.is_floating_point() else torch.float32)

    def _as_batch(self, x: Any, dim: int, what: str) -> Tensor:
        if isinstance(x, np.ndarray):  # checked in numpy: cheaper than a torch reduction at batch 1
            arr = x.reshape(1, -1) if x.ndim == 1 else x
            if arr.ndim != 2 or arr.shape[-1] != dim:
                raise ValueError(f"{what} must have shape [{dim}] or [batch, {dim}], got {tuple(x.shape)}")
            finite = np.isfinite(arr)
            if not finite.all():
                bad = np.flatnonzero(~finite.all(-1)).tolist()
                raise ValueError(f"{what} contains NaN or inf (rows {bad[:10]}); the copilot does not clip non-finite inputs")
            t = torch.from_numpy(np.ascontiguousarray(arr, dtype=np.float32))
            return t if self.device.type == "cpu" else t.to(self.device)
        t = torch.as_tensor(x, dtype=torch.float32, device=self.device)
        if t.ndim == 1:
            t = t.unsqueeze(0)
        if t.ndim != 2 or t.shape[-1] != dim:
            raise ValueError(f"{what} must have shape [{dim}] or [batch, {dim}], got {tuple(t.shape)}")
        if not torch.isfinite(t).all():
            bad = (~torch.isfinite(t)).any(-1).nonzero().flatten().tolist()
            raise ValueError(f"{what} contains NaN or inf (rows {bad[:10]}); the copilot does not clip non-finite inputs")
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


class NoCopilot(Copilot):
    """The bare surrogate: returns the user's action (the 'Surrogate' / 'None' rows of the paper)."""

    name = "none"

    def __init__(self, state_dim: int, action_dim: int) -> None:
        self.state_dim, self.action_dim = state_dim, action_dim

    def _act(self, state: Tensor, user_action: Tensor, alpha: float) -> Tensor:
        return user_action

    def nfe(self, alpha: float) -> int:
        return 0
