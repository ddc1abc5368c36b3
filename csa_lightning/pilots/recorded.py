"""A surrogate pilot fitted to recorded play sessions: a person's behaviour, replayable in `evaluate`.

The pilot's action at (state, goal) is the recorded *pilot* action (before any copilot) of the
nearest recorded (state, goal), in units of each feature's spread over the recordings (so that
positions, velocities, the angle and the pad position weigh alike). On the recorded states it
reproduces the recordings exactly; elsewhere it does what the person did in the most similar
situation. It sees the goal, as a human pilot sees the pad. Sessions that met the very same state
with different keys (two sessions fly the same "play" episodes, and engines off is the same physics
for many actions) cannot both be reproduced: the earliest row, sessions in the order given, wins.

Use it like the corrupted experts: ``make_pilot("recorded", expert, 0.0, low, high, sessions=[...])``,
or in a config ``evaluate: {pilots: {recorded: 0.0}, pilot_kwargs: {recorded: {sessions: [<session>]}}}``.
Its eps is unused (a recording has no flaw knob); the expert is unused too.
"""

from __future__ import annotations

import os
from typing import Mapping, Sequence

import numpy as np
from tensordict.nn import TensorDictModule

from csa_lightning.human.session import load_session
from csa_lightning.pilots import Pilot

CANDIDATES = 8  # nearest rows by the fast matrix-product distance, re-ranked by the exact one
CHUNK_ELEMENTS = 4_000_000  # query rows x recorded rows per distance block (32 MB of float64)


class RecordedPilot(Pilot):
    name = "recorded"

    def __init__(self, expert: TensorDictModule, eps: float, action_low: Sequence[float], action_high: Sequence[float],
                 sessions: Sequence[str | os.PathLike] | str | None = None) -> None:
        super().__init__(expert, eps, action_low, action_high)
        if not sessions:
            raise ValueError("the recorded pilot needs the play sessions it imitates: pilot_kwargs: {recorded: {sessions: "
                             "[<session folder>, ...]}} (record one with `python -m csa_lightning play --config conf/lander.yaml` "
                             "or `python -m csa_lightning.human.scripted_human --out <session>`)")
        self.sessions = [os.fspath(sessions)] if isinstance(sessions, (str, os.PathLike)) else [os.fspath(s) for s in sessions]
        features, actions = _load(self.sessions)
        spread = features.std(axis=0)
        self.scale = np.where(spread > 1e-6, spread, 1.0)  # constant features (one pad, legs never down) count as is
        self.points = features / self.scale
        self.sq_norms = (self.points**2).sum(axis=1)
        self.actions = actions

    def act(self, obs: Mapping[str, np.ndarray]) -> np.ndarray:
        query = _features(obs["observation"], obs["goal"])
        if query.shape[1] != self.points.shape[1]:
            raise ValueError(f"the recorded sessions {self.sessions} hold (state, goal) of {self.points.shape[1]} dims, "
                             f"the env gives {query.shape[1]}: record sessions on this task")
        action = np.clip(self.actions[self.nearest(query)], self.low, self.high).astype(np.float32)
        self.previous = action
        return action

    def nearest(self, query: np.ndarray) -> np.ndarray:
        """Row index of the nearest recorded (state, goal) per query row; ties go to the earliest row."""
        q = query / self.scale
        rows = max(1, CHUNK_ELEMENTS // len(self.points))
        return np.concatenate([self._nearest(q[i : i + rows]) for i in range(0, len(q), rows)])

    def _nearest(self, q: np.ndarray) -> np.ndarray:
        k = min(CANDIDATES, len(self.points))
        approx = self.sq_norms[None, :] - 2.0 * q @ self.points.T  # |x|^2 - 2 q.x: ranks like |q - x|^2
        candidates = np.sort(np.argpartition(approx, k - 1, axis=1)[:, :k], axis=1)
        exact = ((self.points[candidates] - q[:, None, :]) ** 2).sum(axis=-1)  # 0 for a recorded state
        return candidates[np.arange(len(q)), exact.argmin(axis=1)]


def _features(observation: np.ndarray, goal: np.ndarray) -> np.ndarray:
    observation = np.asarray(observation, dtype=np.float64)
    goal = np.asarray(goal, dtype=np.float64).reshape(len(observation), -1)
    return np.concatenate([observation, goal], axis=1)


def _load(paths: Sequence[str]) -> tuple[np.ndarray, np.ndarray]:
    """(state, goal) features and pilot actions of every recorded step, sessions in the given order."""
    features, actions = [], []
    for path in paths:
        session = load_session(path)
        features.append(_features(session.data["observation"].numpy(), session.data["goal"].numpy()))
        actions.append(session.data["pilot_action"].numpy().astype(np.float32))
    dims = {f.shape[1] for f in features}
    if len(dims) != 1:
        raise ValueError(f"the sessions {list(paths)} were recorded on different tasks ((state, goal) dims {sorted(dims)})")
    return np.concatenate(features), np.concatenate(actions)


__all__ = ["RecordedPilot"]
