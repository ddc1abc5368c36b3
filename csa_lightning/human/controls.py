"""The pilot's input: keyboard arrows and any gamepad (pygame joystick API) -> a lander action and commands.

Keyboard (the default device; actions quantised to {-1, 0, 1} like the scripted human's):
  UP / W      main engine (action[0] = +1; DOWN / S gives -1, which is "off" too)
  LEFT / A    left side engine (action[1] = -1)        RIGHT / D   right side engine (+1)
  + / = / PgUp   raise alpha by one step          - / PgDn   lower alpha
  C           copilot on / off                     R          restart the episode (recorded as aborted)
  Esc / Q     quit (the session is written)
Gamepad: the left stick (axis 1 up = main engine, axis 0 = side engines, with a dead zone) and the
d-pad act like the arrows; buttons (SDL's Xbox layout) RB / LB raise / lower alpha, Y toggles the
copilot, Start restarts. While any arrow key is held the keyboard wins over the stick.

Held keys are tracked from KEYDOWN / KEYUP events (not `pygame.key.get_pressed()`), so scripted
events (`ScriptedKeys`, tests) drive the pilot exactly as a keyboard does; losing the window focus
releases every key (no stuck engine).
"""

from __future__ import annotations

import json
import os
from dataclasses import dataclass
from typing import Any, Sequence

os.environ.setdefault("PYGAME_HIDE_SUPPORT_PROMPT", "1")  # no banner on stdout at import

import numpy as np
import pygame

MAIN_UP, MAIN_DOWN, SIDE_LEFT, SIDE_RIGHT = "up", "down", "left", "right"
KEYS = {
    pygame.K_UP: MAIN_UP, pygame.K_w: MAIN_UP, pygame.K_DOWN: MAIN_DOWN, pygame.K_s: MAIN_DOWN,
    pygame.K_LEFT: SIDE_LEFT, pygame.K_a: SIDE_LEFT, pygame.K_RIGHT: SIDE_RIGHT, pygame.K_d: SIDE_RIGHT,
}
RAISE, LOWER, TOGGLE, RESTART, QUIT = "raise", "lower", "toggle", "restart", "quit"
COMMAND_KEYS = {
    pygame.K_EQUALS: RAISE, pygame.K_PLUS: RAISE, pygame.K_KP_PLUS: RAISE, pygame.K_PAGEUP: RAISE,
    pygame.K_MINUS: LOWER, pygame.K_KP_MINUS: LOWER, pygame.K_PAGEDOWN: LOWER,
    pygame.K_c: TOGGLE, pygame.K_r: RESTART, pygame.K_ESCAPE: QUIT, pygame.K_q: QUIT,
}
PAD_BUTTONS = {5: RAISE, 4: LOWER, 3: TOGGLE, 7: RESTART}  # RB, LB, Y, Start in SDL's Xbox layout
HELP = "[arrows] fly  [+/-] alpha  [C] copilot  [R] restart  [Esc] quit"


class PilotInput:
    """Keyboard + gamepad state -> `action()`; `handle(event)` returns a command or None."""

    def __init__(self, deadzone: float) -> None:
        self.deadzone = float(deadzone)
        self.held: set[str] = set()
        self.hat = (0, 0)
        self.pads: dict[int, Any] = {}

    @property
    def device(self) -> str:
        names = [p.get_name() for p in self.pads.values()]
        return "keyboard" + "".join(f" + gamepad {n!r}" for n in names)

    def open_pads(self) -> None:
        """Every gamepad already plugged in (hot-plugged ones arrive as JOYDEVICEADDED)."""
        for i in range(pygame.joystick.get_count()):
            self._add_pad(i)

    def _add_pad(self, index: int) -> None:
        pad = pygame.joystick.Joystick(index)
        self.pads[pad.get_instance_id()] = pad

    def handle(self, event: pygame.event.Event) -> str | None:
        kind = event.type
        if kind == pygame.QUIT:
            return QUIT
        if kind == pygame.KEYDOWN:
            if event.key in KEYS:
                self.held.add(KEYS[event.key])
            return COMMAND_KEYS.get(event.key)
        if kind == pygame.KEYUP and event.key in KEYS:
            self.held.discard(KEYS[event.key])
        elif kind in (pygame.WINDOWFOCUSLOST, pygame.WINDOWMINIMIZED):
            self.held.clear()
        elif kind == pygame.JOYDEVICEADDED:
            self._add_pad(event.device_index)
        elif kind == pygame.JOYDEVICEREMOVED:
            self.pads.pop(event.instance_id, None)
        elif kind == pygame.JOYHATMOTION:
            self.hat = tuple(event.value)
        elif kind == pygame.JOYBUTTONDOWN:
            return PAD_BUTTONS.get(event.button)
        return None

    def action(self) -> np.ndarray:
        """float32 [main, side]: the held keys (or d-pad) if any, else the first gamepad's stick."""
        main = float((MAIN_UP in self.held) - (MAIN_DOWN in self.held) or self.hat[1])
        side = float((SIDE_RIGHT in self.held) - (SIDE_LEFT in self.held) or self.hat[0])
        if not self.held and self.hat == (0, 0) and self.pads:
            pad = next(iter(self.pads.values()))
            if pad.get_numaxes() >= 2:
                side, main = self._dead(pad.get_axis(0)), self._dead(-pad.get_axis(1))
        return np.array([main, side], dtype=np.float32)

    def _dead(self, value: float) -> float:
        """A stick axis with the dead zone cut out and the rest rescaled to [-1, 1]."""
        mag = abs(value)
        if mag <= self.deadzone:
            return 0.0
        return float(np.sign(value) * min(1.0, (mag - self.deadzone) / (1.0 - self.deadzone)))


@dataclass(frozen=True)
class KeyEvent:
    frame: int
    type: str  # "down", "up", "press" (down and up in the same frame) or "quit"
    key: str | None = None  # pygame key name ("up", "=", "c", "escape"), see pygame.key.key_code


class ScriptedKeys:
    """Key events posted into pygame's queue at given frames: tests, demos and bug reports replay a
    keyboard exactly. The file is a JSON list of {"frame": int, "type": "down"|"up"|"press"|"quit", "key": name}."""

    def __init__(self, events: Sequence[KeyEvent]) -> None:
        self.events: dict[int, list[KeyEvent]] = {}
        for e in events:
            if e.type not in ("down", "up", "press", "quit"):
                raise ValueError(f"scripted key event type must be down / up / press / quit, got {e.type!r}")
            if e.type != "quit" and not e.key:
                raise ValueError(f"scripted key event at frame {e.frame} needs a key name")
            self.events.setdefault(int(e.frame), []).append(e)

    @classmethod
    def from_file(cls, path: str | os.PathLike) -> "ScriptedKeys":
        try:
            raw = json.loads(open(path).read())
            return cls([KeyEvent(int(e["frame"]), str(e["type"]), e.get("key")) for e in raw])
        except (OSError, ValueError, KeyError, TypeError) as err:
            raise SystemExit(f"--keys {os.fspath(path)!r}: not a JSON list of {{frame, type, key}} events ({err})") from None

    def post(self, frame: int) -> None:
        """Post this frame's events (before the frame reads its events)."""
        for e in self.events.get(frame, []):
            if e.type == "quit":
                pygame.event.post(pygame.event.Event(pygame.QUIT))
                continue
            code = _key_code(e.key)
            if e.type in ("down", "press"):
                pygame.event.post(pygame.event.Event(pygame.KEYDOWN, key=code, mod=0, unicode="", scancode=0))
            if e.type in ("up", "press"):
                pygame.event.post(pygame.event.Event(pygame.KEYUP, key=code, mod=0, unicode="", scancode=0))


def _key_code(name: str) -> int:
    try:
        return pygame.key.key_code(name)
    except ValueError:
        raise SystemExit(f"--keys: unknown key name {name!r} (pygame names: 'up', 'left', '=', '-', 'c', 'r', 'escape')") from None


__all__ = ["HELP", "KeyEvent", "PilotInput", "ScriptedKeys"]
