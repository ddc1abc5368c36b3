"""`python -m csa_lightning replay <session> [--out video.mp4]`: a recorded session as a video and in TensorBoard.

The lander's renderer draws the Box2D bodies, not the 8-number observation, so each episode is
re-simulated: reset with its recorded seed, then step the recorded executed actions. Box2D is
deterministic, so the replay follows the recording; the largest gap between the replayed and the
recorded states is reported (and warned about when it is not ~0: a different Box2D / gymnasium).
Every frame carries the pilot's and the copilot's arrows and a HUD of the recorded alpha, sigma,
copilot switch and latency; each episode ends on its outcome banner.

TensorBoard (default: ``<session>/../tensorboard/<session name>``, written atomically): one video
per episode (an animated GIF, smaller and slower than the file) and the per-step alpha (the setting
and the one applied: an adaptive copilot's own), copilot switch, action correction and latency as scalars.
"""

from __future__ import annotations

import argparse
import logging
import math
from pathlib import Path
from typing import Any, Iterator, Sequence

import numpy as np

from csa_lightning.atomic import atomic_directory, ensure_writable
from csa_lightning.human.session import Session, SessionError, load_session

log = logging.getLogger(__name__)
BANNER_S = 1.0  # the outcome banner's hold at the end of each episode
TB_SCALE, TB_MAX_FRAMES = 0.5, 250  # TensorBoard GIFs: half size, at most 250 frames per episode (~1 MB)
DIVERGENCE_TOL = 1e-4  # replayed vs recorded state (observation units) above which the replay has diverged


class Replayer:
    """Re-simulates a session's episodes and yields the annotated frames."""

    def __init__(self, session: Session, episodes: Sequence[int] | None = None) -> None:
        from csa_lightning.envs.lander import GoalLunarLander

        self.session, self.meta = session, session.metadata
        self.episodes = list(range(len(self.meta["episodes"]))) if episodes is None else [int(e) for e in episodes]
        bad = [e for e in self.episodes if not 0 <= e < len(self.meta["episodes"])]
        if bad:
            raise SystemExit(f"--episodes {bad}: the session has episodes 0..{len(self.meta['episodes']) - 1}")
        self.env = GoalLunarLander(render_mode="rgb_array", **dict(self.meta.get("env_kwargs") or {}))
        self.fps = int(self.meta.get("fps", 50))
        self.max_deviation = 0.0
        self.tb_frames: dict[int, list[np.ndarray]] = {}

    def frames(self, tb: bool = False) -> Iterator[np.ndarray]:
        for e in self.episodes:
            stride = max(1, math.ceil(self.meta["episodes"][e]["num_steps"] / TB_MAX_FRAMES))
            for i, frame in enumerate(self.episode_frames(e)):
                if tb and i % stride == 0:
                    from csa_lightning.human.draw import scaled

                    self.tb_frames.setdefault(e, []).append(scaled(frame, TB_SCALE))
                yield frame

    def episode_frames(self, e: int) -> Iterator[np.ndarray]:
        from csa_lightning.human import draw

        info, rows = self.meta["episodes"][e], self.session.episode_rows(e)
        d = {k: self.session.data[k][rows].numpy() for k in ("observation", "pilot_action", "copilot_action", "action", "alpha", "applied_alpha",
                                                              "sigma", "copilot_on", "copilot_ms", "time", "step")}
        recorded_next = self.session.data["next", "observation"][rows].numpy()
        obs, _ = self.env.reset(seed=int(info["seed"]))
        if len(d["observation"]):
            self.max_deviation = max(self.max_deviation, float(np.abs(obs["observation"] - d["observation"][0]).max()))
        surface = None
        for i in range(len(d["action"])):
            obs, *_ = self.env.step(d["action"][i])
            self.max_deviation = max(self.max_deviation, float(np.abs(obs["observation"] - recorded_next[i]).max()))
            surface = draw.env_surface(self.env)
            assisted = bool(d["copilot_on"][i]) and float(d["alpha"][i]) > 0
            draw.draw_panel(surface, self.hud(e, i, d))
            draw.draw_actions(surface, draw.lander_xy(self.env), d["pilot_action"][i], d["copilot_action"][i] if assisted else None)
            yield draw.frame_array(surface)
        if surface is not None:
            draw.draw_banner(surface, info["outcome"])
            last = draw.frame_array(surface)
            for _ in range(int(BANNER_S * self.fps)):
                yield last

    def hud(self, e: int, i: int, d: dict[str, np.ndarray]) -> list:
        from csa_lightning.human import draw

        on, (p0, p1), (c0, c1) = bool(d["copilot_on"][i]), d["pilot_action"][i], d["copilot_action"][i]
        assisted = on and float(d["alpha"][i]) > 0
        return [f"replay {self.session.path.name}   episode {e + 1}/{len(self.meta['episodes'])}   step {int(d['step'][i])}   t {d['time'][i]:.2f} s",
                f"copilot {'ON' if on else 'OFF'}   {self._assistance(d, i)}   latency {d['copilot_ms'][i]:.2f} ms",
                (f"pilot ({p0:+.2f}, {p1:+.2f})", draw.PILOT_COLOR),
                (f"copilot ({c0:+.2f}, {c1:+.2f})" if assisted else "copilot -", draw.COPILOT_COLOR)]

    def _assistance(self, d: dict[str, np.ndarray], i: int) -> str:
        """alpha and sigma; for an adaptive copilot its cap, then the alpha it applied and that alpha's sigma
        (the recorded schedule's), since the cap's sigma is not what the row was denoised from."""
        from csa_lightning.diffusion.schedule import alpha_to_sigma

        copilot = self.meta.get("copilot") or {}
        if copilot.get("adaptive_rule") is None:
            return f"alpha {d['alpha'][i]:.2f}   sigma {d['sigma'][i]:.3f}"
        applied = float(d["applied_alpha"][i])
        sigma = alpha_to_sigma(applied, copilot["sigma_min"], copilot["sigma_max"], copilot["rho"]) if applied > 0 else 0.0
        return f"cap {d['alpha'][i]:.2f}   applied alpha {applied:.2f}   sigma {sigma:.3f}"

    def close(self) -> None:
        self.env.close()


def write_tensorboard(folder: Path, session: Session, tb_frames: dict[int, list[np.ndarray]], fps: int) -> Path:
    """Per-episode videos and per-step scalars of a session into `folder` (replaced atomically)."""
    from torch.utils.tensorboard import SummaryWriter

    from csa_lightning.human.video import log_video

    data, meta = session.data, session.metadata
    correction = np.linalg.norm(data["pilot_action"].numpy() - data["copilot_action"].numpy(), axis=1)
    with atomic_directory(folder) as tmp:
        writer = SummaryWriter(str(tmp))
        try:
            for e, frames in tb_frames.items():
                stride = max(1, math.ceil(meta["episodes"][e]["num_steps"] / TB_MAX_FRAMES))
                log_video(writer, f"replay/episode_{e:03d}", frames, e, fps / stride)
                writer.add_scalar("episode/return", meta["episodes"][e]["return"], e)
                writer.add_scalar("episode/success", float(meta["episodes"][e]["outcome"] == "success"), e)
            for name, values in (("alpha", data["alpha"].numpy()), ("applied_alpha", data["applied_alpha"].numpy()),
                                 ("copilot_on", data["copilot_on"].numpy().astype(float)),
                                 ("action_correction", correction), ("copilot_ms", data["copilot_ms"].numpy())):
                for row, value in enumerate(values):
                    writer.add_scalar(f"session/{name}", float(value), row)
            writer.add_text("session/metadata", "```\n" + _describe(meta) + "\n```", 0)
        finally:
            writer.close()
    return folder


def _describe(meta: dict[str, Any]) -> str:
    keys = ("env", "pilot", "copilot", "num_episodes", "num_transitions", "outcome_counts", "frame_time_ms", "copilot_latency_ms")
    return "\n".join(f"{k}: {meta.get(k)}" for k in keys)


def replay(session_path: str | Path, out: str | Path | None = None, tensorboard: str | Path | None | bool = None,
           episodes: Sequence[int] | None = None) -> dict[str, Any]:
    """Render a session to `out` (default ``<session>.mp4``) and TensorBoard (False: skip); a summary dict."""
    from csa_lightning.human.video import write_video

    try:
        session = load_session(session_path)
    except SessionError as err:
        raise SystemExit(str(err)) from None
    path = session.path
    out = Path(out) if out else path.with_name(path.name + ".mp4")
    ensure_writable(out.absolute().parent, "video folder")
    tb_dir = None if tensorboard is False else Path(tensorboard) if tensorboard else path.absolute().parent / "tensorboard" / path.name
    replayer = Replayer(session, episodes)
    try:
        count = write_video(out, replayer.frames(tb=tb_dir is not None), replayer.fps)
    finally:
        replayer.close()
    if tb_dir is not None:
        write_tensorboard(tb_dir, session, replayer.tb_frames, replayer.fps)
    if replayer.max_deviation > DIVERGENCE_TOL:
        log.warning("the replay diverged from the recording by up to %.3g (state units): recorded with another Box2D / gymnasium?",
                    replayer.max_deviation)
    return {"video": str(out), "frames": count, "tensorboard": str(tb_dir) if tb_dir else None, "episodes": replayer.episodes,
            "max_state_deviation": replayer.max_deviation}


def _parser() -> argparse.ArgumentParser:
    p = argparse.ArgumentParser(prog="python -m csa_lightning replay", description=__doc__.split("\n\n")[0])
    p.add_argument("session", help="a session folder written by `play` or `scripted_human`")
    p.add_argument("--out", default=None, help="video file: .mp4 (default <session>.mp4), .mkv, .mov, .avi or .gif")
    p.add_argument("--tensorboard", default=None, help="TensorBoard folder (default <session>/../tensorboard/<session name>)")
    p.add_argument("--no_tensorboard", action="store_true", help="write the video only")
    p.add_argument("--episodes", default=None, help="comma-separated episode indices (default: all)")
    return p


def main(args: Sequence[str]) -> dict[str, Any]:
    ns = _parser().parse_args(list(args))
    episodes = [int(e) for e in ns.episodes.split(",") if e] if ns.episodes else None
    summary = replay(ns.session, ns.out, False if ns.no_tensorboard else ns.tensorboard, episodes)
    print(f"replay: {summary['frames']} frames -> {summary['video']}"
          + (f"; TensorBoard: tensorboard --logdir {summary['tensorboard']}" if summary["tensorboard"] else "")
          + f"; max state deviation from the recording {summary['max_state_deviation']:.2g}")
    return summary


__all__ = ["Replayer", "main", "replay", "write_tensorboard"]
