"""`python -m csa_lightning play --config conf/lander.yaml [--student CKPT] [--dagger] [--adaptive]`: fly the lander yourself.

A pygame window shows the gymnasium lander's own rendering (the flags mark the pad: the pad is drawn
for you, the copilot never sees it - it gets ``obs["observation"]`` as in training). Your action
(keyboard arrows or a gamepad, `csa_lightning.human.controls`) goes through the copilot at the live
alpha; +/- change alpha, C switches the copilot off and on. The HUD shows alpha, sigma(alpha), the
copilot's per-step latency, the frame time, the episode and the running success / crash counts; two
arrows from the lander show your action (orange) and the copilot's corrected one (blue).

The loop runs at the env's own rate (50 FPS) on absolute deadlines (`FramePacer`), so a slow frame
does not shift the ones after it; the frame-time distribution is recorded. Every step is recorded
(`csa_lightning.human.session`) and the session is written when you quit, even after an error.
Default copilot: the pipeline's student, ``Pipeline(config).artefact("student")``. `--adaptive` flies
`csa-adaptive` (`csa-dagger-adaptive` with `--dagger`): it picks each step's alpha itself, the live
alpha is its cap (starting at 1.0, the rule alone, as in evaluation: `copilots.OWN_ALPHAS`), and the
HUD and the recording show the alpha it applied.
"""

from __future__ import annotations

import argparse
import datetime as dt
import os
import sys
import time
from collections import deque
from pathlib import Path
from typing import Any, Sequence

import numpy as np

from csa_lightning.atomic import atomic_write_bytes, ensure_writable
from csa_lightning.human.settings import PlaySettings

SCREENSHOT_FRAME = 100  # 2 s in: the lander has left the spawn point and the arrows show
HUD_WINDOW = 100  # frames over which the HUD's latency / frame-time percentiles run (2 s)

DISPLAY_HELP = (
    "`python -m csa_lightning play` opens a window and needs a display, and none was found{why}.\n"
    "  * run it on a desktop session (Linux with X11 / Wayland, macOS or Windows): any laptop will do;\n"
    "  * over SSH, forward X (`ssh -X host`) or run it on the machine you sit at;\n"
    "  * headless (tests, CI): set SDL_VIDEODRIVER=dummy and drive it with scripted keys, e.g.\n"
    "    SDL_VIDEODRIVER=dummy python -m csa_lightning play --config conf/lander.yaml --keys keys.json --max_frames 500\n"
    "  * no window at all: `python -m csa_lightning.human.scripted_human --out <session>` records a scripted pilot."
)


def display_problem(environ: dict[str, str] | os._Environ = os.environ, platform: str = sys.platform) -> str | None:
    """Why no window can open, before pygame tries (None: there seems to be a display)."""
    if environ.get("SDL_VIDEODRIVER"):
        return None  # the user chose a driver (dummy, x11, wayland, ...): pygame will say if it fails
    if platform.startswith("linux") and not (environ.get("DISPLAY") or environ.get("WAYLAND_DISPLAY")):
        return DISPLAY_HELP.format(why=" (DISPLAY and WAYLAND_DISPLAY are unset)")
    return None


def open_window(size: tuple[int, int], title: str):
    """The pygame window, or a SystemExit that says how to run `play` (never a pygame traceback)."""
    import pygame

    try:
        pygame.display.init()
        window = pygame.display.set_mode(size)
    except pygame.error as err:
        raise SystemExit(DISPLAY_HELP.format(why=f" (SDL: {err})")) from None
    pygame.display.set_caption(title)
    pygame.font.init()
    pygame.joystick.init()
    return window


class FramePacer:
    """Frames on absolute deadlines k / fps: sleep until just before the deadline, then spin to it.

    Sleeping alone overshoots by up to ~1 ms on a loaded machine (timer slack and scheduling), so
    the last `SPIN_S` is spun. A frame more than one period late re-anchors the schedule (no burst
    of catch-up frames) and counts as late.
    """

    SPIN_S = 0.001

    def __init__(self, fps: int) -> None:
        self.period = 1.0 / fps
        self.deadline = time.perf_counter() + self.period
        self.late = 0

    def wait(self) -> None:
        now = time.perf_counter()
        if now - self.deadline > self.period:
            self.late += 1
            self.deadline = now + self.period
            return
        if self.deadline - now > self.SPIN_S:
            time.sleep(self.deadline - now - self.SPIN_S)
        while time.perf_counter() < self.deadline:
            pass
        self.deadline += self.period


def frame_time_summary(intervals_ms: Sequence[float], fps: int) -> dict[str, Any]:
    """p50 / p99 / max / std of the frame-to-frame interval and the frames later than 1.5 periods."""
    x = np.asarray(intervals_ms, dtype=np.float64)
    if not len(x):
        return {"frames": 0}
    period = 1000.0 / fps
    return {"frames": int(len(x) + 1), "target_ms": period, "p50": float(np.percentile(x, 50)), "p99": float(np.percentile(x, 99)),
            "max": float(x.max()), "std": float(x.std()), "late_frames": int((x > 1.5 * period).sum()),
            "mean_fps": float(1000.0 / x.mean())}


# --- the loop -------------------------------------------------------------------------------------
class PlayLoop:
    """Events -> cockpit step -> frame, once per frame, until quit, `episodes` or `max_frames`."""

    def __init__(self, window, cockpit, controls, settings: PlaySettings, keys=None, max_frames: int | None = None,
                 screenshot: str | None = None, screenshot_frame: int = SCREENSHOT_FRAME) -> None:
        self.window, self.cockpit, self.controls, self.settings = window, cockpit, controls, settings
        self.keys, self.max_frames = keys, max_frames
        self.screenshot, self.screenshot_frame = screenshot, screenshot_frame
        self.intervals: list[float] = []
        self.recent: deque[float] = deque(maxlen=HUD_WINDOW)
        self.frame, self.pause_left, self.finished = 0, 0, 0
        self.shot: np.ndarray | None = None
        self.t0 = time.perf_counter()

    def run(self) -> dict[str, Any]:
        import pygame

        pacer, last, t = FramePacer(self.settings.fps), None, 0.0
        self.cockpit.start_episode(0.0)
        try:
            while True:
                start = time.perf_counter()
                frame_ms = 0.0 if last is None else (start - last) * 1e3
                if last is not None:
                    self.intervals.append(frame_ms)
                    self.recent.append(frame_ms)
                last, t = start, start - self.t0
                if not self.tick(pygame, frame_ms, t):
                    break
                self.frame += 1
                if self.max_frames and self.frame >= self.max_frames:
                    break
                pacer.wait()
        finally:
            self.cockpit.abort(t)
            self.save_screenshot()
        return {**frame_time_summary(self.intervals, self.settings.fps), "late_deadlines": pacer.late}

    def save_screenshot(self) -> None:
        if self.shot is not None:
            from csa_lightning.human.video import png_bytes

            atomic_write_bytes(self.screenshot, png_bytes(self.shot))

    def tick(self, pygame, frame_ms: float, t: float) -> bool:
        """One frame; False when the session is over."""
        if self.keys is not None:
            self.keys.post(self.frame)
        for event in pygame.event.get():
            if not self.command(self.controls.handle(event), t):
                return False
        c = self.cockpit
        if c.in_episode:
            if c.step(self.controls.action(), self.frame, frame_ms, t).done:
                self.end_episode()
        elif self.pause_left > 0:
            self.pause_left -= 1
        elif self.settings.episodes and self.finished >= self.settings.episodes:
            return False
        else:
            c.start_episode(t)
        self.draw(pygame)
        return True

    def end_episode(self) -> None:
        self.finished += 1
        self.pause_left = int(round(self.settings.pause_s * self.settings.fps))

    def command(self, cmd: str | None, t: float) -> bool:
        """Apply a control command; False on quit."""
        from csa_lightning.human import controls as keys

        if cmd == keys.QUIT:
            return False
        if cmd in (keys.RAISE, keys.LOWER):
            self.cockpit.change_alpha(1 if cmd == keys.RAISE else -1, t)
        elif cmd == keys.TOGGLE:
            self.cockpit.toggle_copilot(t)
        elif cmd == keys.RESTART and self.cockpit.in_episode:
            self.cockpit.abort(t)
            self.end_episode()
        return True

    def draw(self, pygame) -> None:
        from csa_lightning.human import draw

        c = self.cockpit
        surface = draw.env_surface(c.env)
        draw.draw_panel(surface, self.hud_lines())
        r = c.last_result
        if r is not None and c.in_episode:  # over the panel: the arrows stay visible when the lander flies behind it
            draw.draw_actions(surface, draw.lander_xy(c.env), r.pilot_action, r.copilot_action if c.assisting else None)
        if not c.in_episode and c.last_outcome:
            draw.draw_banner(surface, c.last_outcome)
        self.window.blit(surface, (0, 0))
        pygame.display.flip()
        if self.screenshot and self.frame == self.screenshot_frame:
            self.shot = draw.frame_array(self.window)  # encoded after the loop: a PNG write would stall this frame

    def hud_lines(self) -> list:
        from csa_lightning.human import draw
        from csa_lightning.human.controls import HELP

        c, counts = self.cockpit, self.cockpit.recorder.counts()
        if c.copilot is None:
            assist = "no copilot (--no_copilot)"
        else:
            assist = f"copilot {'ON' if c.copilot_on else 'OFF'} ({c.copilot.name})   alpha {c.alpha:.2f}   sigma {c.sigma:.3f}"
            if c.adaptive:  # the live alpha is its cap; the row was denoised from the applied alpha's sigma
                r = c.last_result
                applied = f"{r.applied_alpha:.2f}   sigma {c.copilot.sigma(r.applied_alpha):.3f}" if r is not None and c.assisting else "-"
                assist = f"copilot {'ON' if c.copilot_on else 'OFF'} ({c.copilot.name})   cap {c.alpha:.2f}   applied alpha {applied}"
        lat = list(c.latencies_ms)[-HUD_WINDOW:]
        lat_text = f"{np.percentile(lat, 50):.2f} ms (p99 {np.percentile(lat, 99):.2f})" if lat else "-"
        frame_text = f"{np.percentile(self.recent, 50):.1f} ms (p99 {np.percentile(self.recent, 99):.1f})" if self.recent else "-"
        r = c.last_result
        pilot = f"pilot ({r.pilot_action[0]:+.2f}, {r.pilot_action[1]:+.2f})" if r is not None else "pilot -"
        fixed = f"copilot ({r.copilot_action[0]:+.2f}, {r.copilot_action[1]:+.2f})" if r is not None and c.assisting else "copilot -"
        return [
            assist,
            f"episode {len(c.recorder.episodes)}   step {c.step_index}   landed {counts['success']}   crashed {counts['crash']}   "
            f"off-pad {counts['landed_off_pad']}   timeout {counts['timeout']}",
            f"copilot latency {lat_text}   frame {frame_text}",
            (pilot, draw.PILOT_COLOR),
            (fixed, draw.COPILOT_COLOR),
            HELP,
        ]


# --- command line ---------------------------------------------------------------------------------
def _parser() -> argparse.ArgumentParser:
    d = PlaySettings()
    p = argparse.ArgumentParser(prog="python -m csa_lightning play", description=__doc__.split("\n\n")[0])
    p.add_argument("--config", "-c", required=True, help="a pipeline config, e.g. conf/lander.yaml")
    p.add_argument("--student", default=None, help="student checkpoint (default: the pipeline's student artefact)")
    p.add_argument("--dagger", action="store_true", help="CSA-dagger: the student's forward model gives the intent")
    p.add_argument("--adaptive", action="store_true", help="the adaptive copilot: alpha chosen per step, the live alpha its cap")
    p.add_argument("--adaptive_rule", default=None, metavar="NAME=V,...", help="with --adaptive: overrides of its rule's constants, e.g. gain=1")
    p.add_argument("--no_copilot", action="store_true", help="fly unassisted (no checkpoint needed)")
    p.add_argument("--alpha", type=float, default=None, help="starting alpha (default: the median of the config's evaluate.alphas, "
                                                              "conf/lander.yaml: 0.35; with --adaptive 1.0, the rule alone)")
    p.add_argument("--alpha_step", type=float, default=d.alpha_step, help=f"alpha change per key press (default {d.alpha_step})")
    p.add_argument("--copilot_off", action="store_true", help="start with the copilot switched off (C switches it on)")
    p.add_argument("--episodes", type=int, default=d.episodes, help="stop after this many episodes (default 0: until you quit)")
    p.add_argument("--first_episode", type=int, default=d.first_episode, help="first episode k of the 'play' seed stream")
    p.add_argument("--pause_s", type=float, default=d.pause_s, help=f"outcome banner between episodes (default {d.pause_s} s)")
    p.add_argument("--fps", type=int, default=d.fps, help=f"frame rate (default {d.fps}: the lander's own)")
    p.add_argument("--deadzone", type=float, default=d.deadzone, help=f"gamepad stick dead zone (default {d.deadzone:.3f}, XInput's)")
    p.add_argument("--seed", type=int, default=None, help="override the pipeline seed (the 'play' stream's)")
    p.add_argument("--run_dir", default=None, help="override the run directory")
    p.add_argument("--out", default=None, help="session folder (default: <run_dir>/play/session-<UTC time>)")
    p.add_argument("--keys", default=None, help="JSON list of scripted key events {frame, type: down|up|press|quit, key}")
    p.add_argument("--max_frames", type=int, default=None, help="stop after this many frames")
    p.add_argument("--screenshot", default=None, help="save a PNG of one frame here")
    p.add_argument("--screenshot_frame", type=int, default=SCREENSHOT_FRAME, help=f"which frame (default {SCREENSHOT_FRAME})")
    return p


def load_copilot(pipe, student: str | None, dagger: bool, warm_alpha: float, adaptive: bool = False,
                 adaptive_rule: str | None = None):
    """The copilot (`cockpit.session_copilot`) from `student` or the pipeline's artefact, compiled and warmed
    up; (copilot, record). Every problem is a SystemExit that says what to do."""
    from csa_lightning.copilots.adaptive_rule import AdaptiveRule
    from csa_lightning.human.cockpit import session_copilot

    path = Path(student) if student else Path(pipe.artefact("student"))
    if not path.is_file():
        raise SystemExit(f"no student checkpoint at {str(path)!r}: train one (`python -m csa_lightning fit --config {pipe.path}`), "
                         "pass --student <checkpoint>, or fly unassisted with --no_copilot")
    try:
        copilot, record = session_copilot(path, dagger, adaptive, AdaptiveRule.parse_overrides(adaptive_rule))
    except (ValueError, KeyError, RuntimeError) as err:
        raise SystemExit(f"cannot use {str(path)!r} as the copilot: {err}") from None
    state, action = np.zeros(copilot.state_dim, np.float32), np.zeros(copilot.action_dim, np.float32)
    for _ in range(5):  # trace / freeze the graph and let the profiling executor settle before the first frame
        copilot.act(state, action, max(warm_alpha, 0.05))
    return copilot, record


def settings_from(ns: argparse.Namespace) -> PlaySettings:
    try:
        return PlaySettings(fps=ns.fps, initial_alpha=ns.alpha, alpha_step=ns.alpha_step, copilot_on=not ns.copilot_off,
                            pause_s=ns.pause_s, episodes=ns.episodes, first_episode=ns.first_episode, deadzone=ns.deadzone)
    except ValueError as err:
        raise SystemExit(f"play: {err}") from None


def main(args: Sequence[str]) -> Path:
    ns = _parser().parse_args(list(args))
    problem = display_problem()
    if problem:
        raise SystemExit(problem)
    from csa_lightning.pipeline import Pipeline

    pipe = Pipeline(ns.config, ns)
    task = pipe.task
    if task.env != "lander":
        raise SystemExit(f"play flies the lander; {ns.config} has env {task.env!r} (use conf/lander.yaml)")
    settings = settings_from(ns)
    if ns.no_copilot and (ns.adaptive or ns.adaptive_rule):
        raise SystemExit("play: --no_copilot flies unassisted; drop --adaptive / --adaptive_rule, or --no_copilot")
    from csa_lightning.human.cockpit import starting_alpha

    alpha = starting_alpha(settings.initial_alpha, ns.adaptive, settings.alpha(task.alphas))
    copilot, copilot_record = (None, None) if ns.no_copilot else load_copilot(pipe, ns.student, ns.dagger, alpha, ns.adaptive, ns.adaptive_rule)
    keys = None
    if ns.keys:
        from csa_lightning.human.controls import ScriptedKeys

        keys = ScriptedKeys.from_file(ns.keys)
    stamp = dt.datetime.now(dt.timezone.utc).strftime("%Y%m%d-%H%M%S")
    out = Path(ns.out) if ns.out else Path(pipe.run_dir) / "play" / f"session-{stamp}"
    meta = {"config": {"path": str(ns.config), "resolved": pipe.resolved()}, "copilot": copilot_record, "settings": settings.to_dict(),
            "created_utc": stamp, "keys": str(ns.keys) if ns.keys else None}
    return fly(task.env_kwargs, copilot, settings, alpha, pipe.seed, out, meta, keys, ns.max_frames, ns.screenshot, ns.screenshot_frame)


def fly(env_kwargs: dict[str, Any], copilot, settings: PlaySettings, alpha: float, pipeline_seed: int, out: Path, meta: dict[str, Any],
        keys=None, max_frames: int | None = None, screenshot: str | None = None, screenshot_frame: int = SCREENSHOT_FRAME) -> Path:
    """Open the window, fly until done, write the session to `out` (also after an error) and return it."""
    from gymnasium.envs.box2d.lunar_lander import VIEWPORT_H, VIEWPORT_W

    window = open_window((VIEWPORT_W, VIEWPORT_H), "CSA copilot - lunar lander")
    ensure_writable(Path(out).absolute().parent, "session folder")  # before the flight, not after it
    import pygame

    from csa_lightning.envs.lander import GoalLunarLander, lander_spec
    from csa_lightning.human.cockpit import Cockpit
    from csa_lightning.human.controls import PilotInput
    from csa_lightning.human.session import SessionRecorder

    try:
        env = GoalLunarLander(render_mode="rgb_array", **env_kwargs)
    except TypeError as err:
        raise SystemExit(f"the lander does not take env_kwargs {env_kwargs}: {err}") from None
    spec = lander_spec(env.max_episode_steps)
    controls = PilotInput(settings.deadzone)
    controls.open_pads()
    recorder = SessionRecorder({"state": spec.state_dim, "goal": spec.goal_dim, "action": spec.action_dim}, {
        "env": "lander", "env_kwargs": dict(env_kwargs), "env_spec": spec.to_dict(), "fps": settings.fps,
        "clock": "wall (time.perf_counter)", "pilot": {"kind": "human", "input": controls.device}, "pipeline_seed": int(pipeline_seed),
        "alpha_step": settings.alpha_step, "sdl": ".".join(map(str, pygame.get_sdl_version())), "pygame": pygame.version.ver, **meta})
    cockpit = Cockpit(env, copilot, alpha, settings.alpha_step, pipeline_seed, recorder, settings.copilot_on, settings.first_episode)
    loop = PlayLoop(window, cockpit, controls, settings, keys, max_frames, screenshot, screenshot_frame)
    timing: dict[str, Any] = {}
    try:
        timing = loop.run()
    finally:
        pygame.display.quit()
        env.close()
        if recorder.rows:
            recorder.write(out, {**cockpit.metadata(), "frame_time_ms": timing, "input": controls.device})
    if not recorder.rows:
        print("play: no step was flown, nothing recorded")
        return out
    counts = recorder.counts()
    print(f"play: {len(recorder.episodes)} episodes ({counts['success']} landed, {counts['crash']} crashed), "
          f"frame time p50 {timing.get('p50', 0):.1f} ms / p99 {timing.get('p99', 0):.1f} ms -> {out}\n"
          f"replay it: python -m csa_lightning replay {out}")
    return out


__all__ = ["DISPLAY_HELP", "FramePacer", "PlayLoop", "display_problem", "fly", "frame_time_summary", "main"]
