"""Scripted Lunar Lander expert re-targeted to the randomised pad (torch, vectorised).

gymnasium's `heuristic(env, s)` (continuous branch) steers to x = 0 (the stock pad) with a
target altitude proportional to the horizontal offset. Here it is fed ``dx = x - pad_x`` instead
of x, and the target altitude is kept at least `min_hover_alt` (observation units: height above
the pad level, H/2 = 6.67 m per unit) while the lander is not yet horizontally within
`above_pad_tol` of the pad centre, so that it does not descend into terrain on its way across
(the bare re-targeting crashes / lands off the pad / hovers in ~22% of episodes). Once above the
pad the stock descent takes over unchanged; after leg contact only the fall speed is damped, as
in the stock controller.
"""

from __future__ import annotations

import torch
from tensordict.nn import TensorDictModule
from torch import Tensor, nn


class LanderHeuristic(nn.Module):
    """``forward(observation[B, 8], goal[B, 1]) -> action[B, 2]`` (also unbatched [8], [1] -> [2]).

    Args:
        min_hover_alt: minimum target altitude (observation y) while not above the pad.
        above_pad_tol: |x - pad_x| (observation units; the pad half-width is 0.2) under which the
            lander counts as above the pad and the stock descent applies.
        angle_limit: clamp of the target tilt in radians (stock 0.4).
    """

    def __init__(self, min_hover_alt: float = 0.4, above_pad_tol: float = 0.1, angle_limit: float = 0.4):
        super().__init__()
        self.min_hover_alt = float(min_hover_alt)
        self.above_pad_tol = float(above_pad_tol)
        self.angle_limit = float(angle_limit)

    def extra_repr(self) -> str:
        return (
            f"min_hover_alt={self.min_hover_alt}, above_pad_tol={self.above_pad_tol}, "
            f"angle_limit={self.angle_limit}"
        )

    def forward(self, observation: Tensor, goal: Tensor) -> Tensor:
        if observation.shape[-1] != 8 or goal.shape[-1] != 1:
            raise ValueError(
                f"expected observation [..., 8] and goal [..., 1], got {tuple(observation.shape)} "
                f"and {tuple(goal.shape)}"
            )
        s = observation
        dx = s[..., 0] - goal[..., 0]
        y, vx, vy, ang, vang = s[..., 1], s[..., 2], s[..., 3], s[..., 4], s[..., 5]
        contact = (s[..., 6] > 0.5) | (s[..., 7] > 0.5)

        angle_targ = (dx * 0.5 + vx * 1.0).clamp(-self.angle_limit, self.angle_limit)
        hover_targ = 0.55 * dx.abs()
        not_above = dx.abs() > self.above_pad_tol
        hover_targ = torch.where(not_above, hover_targ.clamp(min=self.min_hover_alt), hover_targ)

        angle_todo = (angle_targ - ang) * 0.5 - vang * 1.0
        hover_todo = (hover_targ - y) * 0.5 - vy * 0.5
        # after leg contact only reduce the fall speed (stock behaviour)
        angle_todo = torch.where(contact, torch.zeros_like(angle_todo), angle_todo)
        hover_todo = torch.where(contact, -vy * 0.5, hover_todo)

        action = torch.stack([hover_todo * 20 - 1, -angle_todo * 20], dim=-1)
        return action.clamp(-1.0, 1.0)


def make_lander_heuristic_expert(**kwargs) -> TensorDictModule:
    """`LanderHeuristic(**kwargs)` as a TensorDictModule: (observation, goal) -> action."""
    return TensorDictModule(LanderHeuristic(**kwargs), in_keys=["observation", "goal"], out_keys=["action"])
