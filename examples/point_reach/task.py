"""PointReach: a 2-D point mass that must stop on one of four goals, the goal hidden from the copilot.

A task the package does not have, brought in from user code only: `PointReach` is a plain
gymnasium env meeting the contract of `csa_lightning.envs.gym_task` and `PointReachExpert` a
scripted expert meeting the one of `csa_lightning.experts`. `pipeline.yaml` names them as
``examples.point_reach.task:PointReach`` and ``examples.point_reach.task:PointReachExpert``.

* State (what the copilot sees): position and velocity, ``[px, py, vx, vy]``.
* Goal (what only the expert and the surrogate pilots see): the target's position, drawn from
  `num_goals` points on a circle of radius `goal_radius` by the reset seed.
* Action: an acceleration command in ``[-1, 1]^2`` (the Box the copilot clips to).
* Dynamics (dt = `dt`): ``v <- v + dt * (thrust * a - drag * v)``, ``p <- p + dt * v``.
* success: within `tolerance` of the goal and slower than `stop_speed` (it must *stop* there);
  crash: touching the arena wall (``|p|_inf >= 1``); timeout after `max_episode_steps` steps.

The goals sit `1 - goal_radius` from the wall, so a pilot that overshoots crashes, and the copilot
must infer which goal the user is heading for from the state alone.
"""

from __future__ import annotations

from typing import Any

import gymnasium as gym
import numpy as np
import torch
from gymnasium import spaces
from torch import Tensor, nn


class PointReach(gym.Env):
    """See the module docstring; every default below is this example's own choice."""

    metadata = {"render_modes": []}

    def __init__(
        self,
        num_goals: int = 4,  # goals on the axes: the user's first move tells them apart
        goal_radius: float = 0.75,  # 0.25 from the wall: overshooting crashes
        tolerance: float = 0.08,  # success radius around the goal
        stop_speed: float = 0.15,  # ... and the speed under which the mass counts as stopped
        start_spread: float = 0.15,  # start position uniform in [-spread, spread]^2, at rest
        thrust: float = 2.0,  # acceleration per unit action
        drag: float = 1.0,  # linear drag: top speed thrust / drag = 2 units/s
        dt: float = 0.1,
        max_episode_steps: int = 60,  # the expert needs ~25
    ) -> None:
        super().__init__()
        angles = 2 * np.pi * np.arange(num_goals) / num_goals
        self.goals = (goal_radius * np.stack([np.cos(angles), np.sin(angles)], 1)).astype(np.float32)
        self.tolerance, self.stop_speed, self.start_spread = tolerance, stop_speed, start_spread
        self.thrust, self.drag, self.dt = thrust, drag, dt
        self.max_episode_steps = int(max_episode_steps)  # the episode limit gym_task reads
        box = lambda n, bound: spaces.Box(-bound, bound, (n,), dtype=np.float32)  # noqa: E731
        self.observation_space = spaces.Dict({"observation": box(4, np.inf), "goal": box(2, 1.0)})
        self.action_space = box(2, 1.0)
        self.pos = np.zeros(2, np.float32)
        self.vel = np.zeros(2, np.float32)
        self.goal = self.goals[0]

    def _obs(self) -> dict[str, np.ndarray]:
        return {"observation": np.concatenate([self.pos, self.vel]).astype(np.float32), "goal": self.goal.copy()}

    def reset(self, *, seed: int | None = None, options: dict | None = None):
        super().reset(seed=seed)
        self.goal = self.goals[self.np_random.integers(len(self.goals))]
        self.pos = self.np_random.uniform(-self.start_spread, self.start_spread, 2).astype(np.float32)
        self.vel = np.zeros(2, np.float32)
        return self._obs(), {}

    def step(self, action):
        a = np.clip(np.asarray(action, dtype=np.float32), -1.0, 1.0)
        self.vel = self.vel + self.dt * (self.thrust * a - self.drag * self.vel)
        self.pos = self.pos + self.dt * self.vel
        distance = float(np.linalg.norm(self.pos - self.goal))
        crash = bool(np.abs(self.pos).max() >= 1.0)
        success = (not crash) and distance < self.tolerance and float(np.linalg.norm(self.vel)) < self.stop_speed
        reward = -distance + 10.0 * success - 10.0 * crash
        info: dict[str, Any] = {"success": success, "crash": crash}
        return self._obs(), reward, success or crash, False, info


class PointReachExpert(nn.Module):
    """A PD controller on the goal: ``a = clip(kp (goal - p) - kd v, -1, 1)``.

    With the default thrust / drag the closed loop is ``p'' = 2 kp e - (2 kd + 1) v``: kp 2, kd 1.5
    make it critically damped (omega 2 rad/s), so it stops on the goal without overshoot."""

    def __init__(self, kp: float = 2.0, kd: float = 1.5) -> None:
        super().__init__()
        self.kp, self.kd = float(kp), float(kd)

    def forward(self, observation: Tensor, goal: Tensor) -> Tensor:
        pos, vel = observation[..., :2], observation[..., 2:4]
        return (self.kp * (goal - pos) - self.kd * vel).clamp(-1.0, 1.0)


__all__ = ["PointReach", "PointReachExpert"]
