"""Videos: files written atomically (mp4 through imageio-ffmpeg, gif through pillow), TensorBoard videos,
and one rendered rollout episode with the action arrows (the training callback's videos).

TensorBoard shows a video as an animated GIF in its Images tab; `SummaryWriter.add_video` builds that
GIF with moviepy, which is not a dependency, so `log_video` encodes the GIF itself (pillow, through
imageio) and writes the same image summary. A logger without a file writer gets a frame strip.
"""

from __future__ import annotations

import io
import os
import tempfile
from pathlib import Path
from typing import TYPE_CHECKING, Any, Iterable, Sequence

import numpy as np

from csa_lightning.atomic import atomic_write_bytes
from csa_lightning.human import draw

if TYPE_CHECKING:  # pragma: no cover
    from csa_lightning.copilots.base import Copilot
    from csa_lightning.envs.base import BatchedEnv
    from csa_lightning.pilots import Pilot

FFMPEG_SUFFIXES = (".mp4", ".mkv", ".mov", ".avi")
STRIP_FRAMES = 8  # frames in a frame strip (loggers that cannot take a GIF)
GIF_COLORS, GIF_PALETTE_SAMPLE = 64, 8  # palette size and the frames it is built from (sky, terrain, lander, flags, text, arrows)


def write_video(path: str | os.PathLike, frames: Iterable[np.ndarray], fps: float) -> int:
    """Encode `frames` (uint8 [H, W, 3], even sizes) to `path` by its suffix; atomic. Returns the frame count."""
    path = Path(path)
    suffix = path.suffix.lower()
    if suffix == ".gif":
        stack = list(frames)
        atomic_write_bytes(path, gif_bytes(stack, fps))
        return len(stack)
    if suffix not in FFMPEG_SUFFIXES:
        raise SystemExit(f"cannot write a video to {str(path)!r}: name it .mp4, .mkv, .mov, .avi or .gif")
    import imageio.v2 as imageio

    count = 0
    with tempfile.TemporaryDirectory(dir=path.absolute().parent, prefix=f".{path.name}.") as tmp:
        tmp_file = Path(tmp) / f"video{suffix}"  # ffmpeg picks the container from the suffix
        writer = imageio.get_writer(tmp_file, format="FFMPEG", mode="I", fps=fps, codec="libx264", pixelformat="yuv420p",
                                    macro_block_size=2, ffmpeg_log_level="error")
        try:
            for frame in frames:
                writer.append_data(frame)
                count += 1
        finally:
            writer.close()
        if count == 0:
            raise ValueError(f"no frames to write to {str(path)!r}")
        atomic_write_bytes(path, tmp_file.read_bytes())
    return count


def gif_bytes(frames: Sequence[np.ndarray], fps: float) -> bytes:
    """An endlessly looping animated GIF of `frames`, on one palette for all of them.

    The palette comes from a sample of the frames (the lander has few colours); mapping each frame
    onto it is ~20x faster than pillow quantising every frame on its own (0.15 s vs 2.8 s for 140
    frames of 300 x 200), which is what keeps training-time videos cheap."""
    from PIL import Image

    if not len(frames):
        raise ValueError("no frames to encode")
    sample = np.concatenate([frames[i] for i in np.linspace(0, len(frames) - 1, min(GIF_PALETTE_SAMPLE, len(frames))).astype(int)], axis=0)
    palette = Image.fromarray(sample).quantize(colors=GIF_COLORS, method=Image.Quantize.MEDIANCUT, dither=Image.Dither.NONE)
    images = [Image.fromarray(np.ascontiguousarray(f)).quantize(palette=palette, dither=Image.Dither.NONE) for f in frames]
    buf = io.BytesIO()
    images[0].save(buf, format="GIF", save_all=True, append_images=images[1:], duration=int(round(1000.0 / fps)), loop=0, optimize=False)
    return buf.getvalue()


def png_bytes(frame: np.ndarray) -> bytes:
    import imageio.v3 as iio

    return iio.imwrite("<bytes>", frame, extension=".png")


def log_video(experiment: Any, tag: str, frames: Sequence[np.ndarray], step: int, fps: float) -> str:
    """Log `frames` to a TensorBoard writer as a video (a GIF image summary); "gif", "strip" or "none"."""
    file_writer = getattr(experiment, "_get_file_writer", None)
    if callable(file_writer) and len(frames):
        from tensorboard.compat.proto.summary_pb2 import Summary

        h, w = frames[0].shape[:2]
        image = Summary.Image(height=h, width=w, colorspace=3, encoded_image_string=gif_bytes(frames, fps))
        file_writer().add_summary(Summary(value=[Summary.Value(tag=tag, image=image)]), step)
        return "gif"
    if hasattr(experiment, "add_image") and len(frames):
        picks = np.linspace(0, len(frames) - 1, min(STRIP_FRAMES, len(frames))).round().astype(int)
        experiment.add_image(tag, np.concatenate([frames[i] for i in picks], axis=1), step, dataformats="HWC")
        return "strip"
    return "none"


def rollout_frames(env: "BatchedEnv", pilot: "Pilot", copilot: "Copilot | None", alpha: float, seed: int, pilot_seed: int,
                   max_steps: int, stride: int = 1, scale: float = 1.0, caption: str = "") -> tuple[list[np.ndarray], str | None]:
    """One episode of a single-env lander runner rendered every `stride` steps with the arrows; (frames, outcome)."""
    lander = env.envs[0]
    obs = env.reset([seed])
    pilot.reset(1, pilot_seed)
    if copilot is not None:
        copilot.reset(1)
    frames: list[np.ndarray] = []
    outcome = None
    for t in range(int(max_steps)):
        user = pilot.act(obs)
        action = copilot.act(obs["observation"], user, alpha) if copilot is not None and alpha > 0 else user
        obs, _, done, info = env.step(action)
        if done[0]:
            outcome = next((k for k in env.outcome_keys if info[k][0]), None)
        if t % stride == 0 or done[0]:
            surface = draw.env_surface(lander)
            draw.draw_panel(surface, [caption, f"step {t}", *draw.legend_lines()], size=16)
            draw.draw_actions(surface, draw.lander_xy(lander), user[0], action[0] if copilot is not None and alpha > 0 else None)
            if outcome:
                draw.draw_banner(surface, outcome)
            frames.append(draw.surface_frame(surface, scale))
        if done[0]:
            break
    return frames, outcome


__all__ = ["gif_bytes", "log_video", "png_bytes", "rollout_frames", "write_video"]
