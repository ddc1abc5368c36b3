"""Overlays on the gymnasium lander's own frame: the two action arrows, the HUD panel, the outcome banner.

Shared by `play` (the live window), `replay` (videos of sessions) and the training callback's
rollout videos, so the three show the same picture. An action is drawn as a vector from the
lander's body: up = main engine (action[0]), right = side engines (action[1], gymnasium's
convention: > 0.5 fires the right engine). The pilot's arrow is orange, the copilot's blue.
"""

from __future__ import annotations

import os
from functools import lru_cache
from typing import Sequence

os.environ.setdefault("PYGAME_HIDE_SUPPORT_PROMPT", "1")  # no banner on stdout at import

import numpy as np
import pygame
from gymnasium.envs.box2d.lunar_lander import SCALE, VIEWPORT_H

PILOT_COLOR = (255, 150, 30)
COPILOT_COLOR = (60, 170, 255)
TEXT_COLOR = (235, 235, 235)
PANEL_COLOR = (0, 0, 0, 110)  # see-through: the lander stays visible behind the HUD
OUTCOME_STYLE = {  # outcome -> (banner text, colour)
    "success": ("LANDED ON THE PAD", (60, 220, 90)),
    "crash": ("CRASHED", (240, 70, 60)),
    "timeout": ("TIMEOUT", (230, 200, 60)),
    "landed_off_pad": ("LANDED OFF THE PAD", (230, 200, 60)),
    "aborted": ("RESTARTED", (180, 180, 180)),
}
ARROW_PX = 60.0  # pixels per unit of action: a full action is ~1.5 lander widths (the body is ~40 px wide)
FONT_PX = 18


@lru_cache(maxsize=4)
def font(size: int = FONT_PX) -> pygame.font.Font:
    """pygame's bundled default font (no system fonts needed, works with the dummy video driver)."""
    if not pygame.font.get_init():
        pygame.font.init()
    return pygame.font.Font(None, size)


def env_surface(env) -> pygame.Surface:
    """The frame the lander's `render()` just drew, as a surface (its own, or built from the array)."""
    frame = env.render()
    surf = getattr(env, "surf", None)
    if isinstance(surf, pygame.Surface):
        return surf
    return pygame.surfarray.make_surface(np.ascontiguousarray(np.asarray(frame).swapaxes(0, 1)))


def lander_xy(env) -> tuple[float, float]:
    """Pixel position of the lander's body in the rendered (flipped) frame."""
    pos = env.lander.position
    return float(pos.x * SCALE), float(VIEWPORT_H - pos.y * SCALE)


def draw_arrow(surface: pygame.Surface, origin: tuple[float, float], action: np.ndarray, color: tuple[int, int, int], width: int = 3) -> None:
    """An action vector from `origin`: x = action[1] (side), y = action[0] (main, up on screen)."""
    a = np.asarray(action, dtype=np.float64).reshape(-1)
    vec = np.array([a[1], -a[0]]) * ARROW_PX
    length = float(np.hypot(*vec))
    start = np.asarray(origin, dtype=np.float64)
    if length < 2.0:  # a null action: a dot
        pygame.draw.circle(surface, color, start.round().astype(int).tolist(), width + 1)
        return
    end = start + vec
    pygame.draw.line(surface, color, start.tolist(), end.tolist(), width)
    unit, normal = vec / length, np.array([-vec[1], vec[0]]) / length
    head = min(10.0, 0.4 * length)
    pygame.draw.polygon(surface, color, [end.tolist(), (end - head * unit + 0.5 * head * normal).tolist(),
                                         (end - head * unit - 0.5 * head * normal).tolist()])


def draw_actions(surface: pygame.Surface, origin: tuple[float, float], pilot: np.ndarray, copilot: np.ndarray | None) -> None:
    """The pilot's arrow, and the copilot's corrected one when it is assisting."""
    draw_arrow(surface, origin, pilot, PILOT_COLOR, 4)
    if copilot is not None:
        draw_arrow(surface, origin, copilot, COPILOT_COLOR, 3)


def draw_panel(surface: pygame.Surface, lines: Sequence[tuple[str, tuple[int, int, int]] | str], topleft: tuple[int, int] = (6, 6),
               size: int = FONT_PX) -> None:
    """Text lines on a translucent box; a line is a string or (string, colour)."""
    f = font(size)
    rendered = [f.render(*((ln, True, TEXT_COLOR) if isinstance(ln, str) else (ln[0], True, ln[1]))) for ln in lines]
    if not rendered:
        return
    width = max(r.get_width() for r in rendered) + 10
    height = sum(r.get_height() + 2 for r in rendered) + 6
    box = pygame.Surface((width, height), pygame.SRCALPHA)
    box.fill(PANEL_COLOR)
    surface.blit(box, topleft)
    y = topleft[1] + 4
    for r in rendered:
        surface.blit(r, (topleft[0] + 5, y))
        y += r.get_height() + 2


def draw_banner(surface: pygame.Surface, outcome: str) -> None:
    """The episode's outcome, large, in the middle of the frame."""
    text, color = OUTCOME_STYLE.get(outcome, (outcome.upper(), TEXT_COLOR))
    r = font(44).render(text, True, color)
    box = pygame.Surface((r.get_width() + 30, r.get_height() + 16), pygame.SRCALPHA)
    box.fill(PANEL_COLOR)
    w, h = surface.get_size()
    surface.blit(box, ((w - box.get_width()) // 2, h // 3 - 8))
    surface.blit(r, ((w - r.get_width()) // 2, h // 3))


def legend_lines() -> list[tuple[str, tuple[int, int, int]]]:
    return [("pilot action", PILOT_COLOR), ("copilot action", COPILOT_COLOR)]


def frame_array(surface: pygame.Surface) -> np.ndarray:
    """uint8 [H, W, 3] of a surface (what video writers and TensorBoard take)."""
    return np.ascontiguousarray(pygame.surfarray.array3d(surface).swapaxes(0, 1))


def surface_frame(surface: pygame.Surface, scale: float = 1.0) -> np.ndarray:
    """A surface as a frame resized by `scale` (smooth; even sizes, as yuv420p videos need)."""
    if scale == 1.0:
        return frame_array(surface)
    w, h = surface.get_size()
    size = (max(2, int(round(w * scale / 2)) * 2), max(2, int(round(h * scale / 2)) * 2))
    return frame_array(pygame.transform.smoothscale(surface, size))


def scaled(frame: np.ndarray, scale: float) -> np.ndarray:
    """A frame resized by `scale` (smooth), for small videos."""
    if scale == 1.0:
        return frame
    return surface_frame(pygame.surfarray.make_surface(np.ascontiguousarray(frame.swapaxes(0, 1))), scale)


__all__ = ["ARROW_PX", "COPILOT_COLOR", "OUTCOME_STYLE", "PILOT_COLOR", "draw_actions", "draw_arrow", "draw_banner",
           "draw_panel", "env_surface", "font", "frame_array", "lander_xy", "legend_lines", "scaled", "surface_frame"]
