"""Videos: query clips (two segments side by side, scaled up without blur) and evaluation
rollouts, as H.264 mp4.

Browsers play H.264 in an mp4 with the ``yuv420p`` pixel format (OpenCV's default
``mp4v`` codec does not play in Chromium), so clips are written through
imageio-ffmpeg's bundled ffmpeg with ``libx264``.
"""

from __future__ import annotations

import os
from pathlib import Path

import numpy as np
import torch

from torchrl_pref._extras import require
from torchrl_pref.data.integrity import exclusive_temp


def pair_frames(pixels: torch.Tensor, scale: int = 4, gap: int = 8) -> np.ndarray:
    """One clip of a query: ``[2, T, C, H, W]`` uint8 -> ``[T, H', W', 3]`` uint8.

    Each frame is scaled up ``scale`` times by pixel repetition (no interpolation
    blur); the two segments sit side by side with a white gap; grayscale becomes RGB;
    the size is padded to even numbers, as ``yuv420p`` needs.

    Examples:
        >>> import torch
        >>> clip = pair_frames(torch.zeros(2, 5, 1, 48, 48, dtype=torch.uint8), scale=2)
        >>> clip.shape, clip.dtype
        ((5, 96, 200, 3), dtype('uint8'))
    """
    if pixels.ndim != 5 or pixels.shape[0] != 2 or pixels.shape[2] not in (1, 3):
        raise ValueError(
            f"pixels must be [2, T, C, H, W] with C = 1 or 3, got {tuple(pixels.shape)}."
        )
    if pixels.dtype != torch.uint8:
        raise ValueError(f"pixels must be uint8, got {pixels.dtype}.")
    if scale < 1 or gap < 0:
        raise ValueError(f"scale must be >= 1 and gap >= 0, got scale={scale}, gap={gap}.")
    frames = pixels.expand(-1, -1, 3, -1, -1) if pixels.shape[2] == 1 else pixels
    frames = frames.repeat_interleave(scale, dim=-2).repeat_interleave(scale, dim=-1)
    left, right = frames.permute(0, 1, 3, 4, 2).numpy()  # [T, H, W, 3] each
    steps, height = left.shape[:2]
    spacer = np.full((steps, height, gap, 3), 255, dtype=np.uint8)
    clip = np.concatenate([left, spacer, right], axis=2)
    return _even_size(clip, fill=255)


def _even_size(frames: np.ndarray, fill: int = 0) -> np.ndarray:
    """``[T, H, W, 3]`` frames padded (bottom, right) to even H and W, as ``yuv420p`` needs."""
    pad_h, pad_w = frames.shape[1] % 2, frames.shape[2] % 2
    if pad_h or pad_w:
        frames = np.pad(frames, ((0, 0), (0, pad_h), (0, pad_w), (0, 0)), constant_values=fill)
    return np.ascontiguousarray(frames)


def write_mp4(frames: np.ndarray, path: str | Path, fps: int = 15) -> Path:
    """Write ``[T, H, W, 3]`` uint8 frames as an H.264 mp4 that browsers play.

    The file is written beside ``path`` and moved into place, so a reader never sees
    a half-written clip.
    """
    require("human", "imageio_ffmpeg")
    import imageio_ffmpeg

    if frames.ndim != 4 or frames.shape[-1] != 3 or frames.dtype != np.uint8:
        raise ValueError(f"frames must be [T, H, W, 3] uint8, got {frames.shape} {frames.dtype}.")
    if frames.shape[1] % 2 or frames.shape[2] % 2:
        raise ValueError(f"H.264 (yuv420p) needs an even frame size, got {frames.shape[1:3]}.")
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    tmp = path.with_name(f".{path.name}.tmp.mp4")
    # created here, so ffmpeg (which opens it by name) never writes through a planted link
    exclusive_temp(tmp).close()
    writer = imageio_ffmpeg.write_frames(
        str(tmp),
        (frames.shape[2], frames.shape[1]),
        fps=fps,
        codec="libx264",
        pix_fmt_out="yuv420p",
        macro_block_size=2,
        output_params=["-movflags", "+faststart"],
        ffmpeg_log_level="error",
    )
    writer.send(None)
    for frame in frames:
        writer.send(frame)
    writer.close()
    os.replace(tmp, path)
    return path


def write_query_clip(pixels: torch.Tensor, path: str | Path, fps: int = 15, scale: int = 4) -> Path:
    """A query's two segments ``[2, T, C, H, W]`` as one side-by-side mp4 clip."""
    return write_mp4(pair_frames(pixels, scale=scale), path, fps=fps)


def log_rollout_video(
    logger, pixels: torch.Tensor, tag: str, step: int, path: str | Path, fps: int = 15
) -> Path:
    """One rollout's frames ``[T, C, H, W]`` uint8 as a video: ``path`` (mp4), and the logger.

    TorchRL's ``log_video`` takes it where the logger can encode it: the CSV logger
    saves it in its own format under its log directory; wandb encodes through moviepy,
    and without moviepy gets the mp4 at ``path`` instead (``wandb.Video`` of a file, as
    the query clips).

    Examples:
        >>> import tempfile, torch
        >>> from pathlib import Path
        >>> from torchrl.record.loggers import CSVLogger
        >>> from torchrl_pref.record.video import log_rollout_video
        >>> frames = torch.zeros(6, 1, 8, 8, dtype=torch.uint8)
        >>> with tempfile.TemporaryDirectory() as tmp:
        ...     logger = CSVLogger("demo", log_dir=tmp)
        ...     path = log_rollout_video(logger, frames, "eval/video", 0, Path(tmp) / "eval.mp4")
        ...     print(path.name, path.stat().st_size > 0)
        eval.mp4 True
    """
    if pixels.ndim != 4 or pixels.shape[1] not in (1, 3) or pixels.dtype != torch.uint8:
        raise ValueError(
            f"pixels must be [T, C, H, W] uint8 with C 1 or 3, got "
            f"{tuple(pixels.shape)} {pixels.dtype}."
        )
    rgb = pixels.expand(-1, 3, -1, -1) if pixels.shape[1] == 1 else pixels
    path = write_mp4(_even_size(rgb.permute(0, 2, 3, 1).numpy()), path, fps=fps)
    name = type(logger).__name__
    if name == "WandbLogger":
        from torchrl.record.loggers import wandb as torchrl_wandb

        if not getattr(torchrl_wandb, "_has_moviepy", False):
            return log_video_file(logger, tag, path, step)
    logger.log_video(tag, pixels.unsqueeze(0), step=step)
    return path


def log_video_file(logger, tag: str, path: str | Path, step: int) -> Path:
    """An mp4 already written, to a TorchRL ``WandbLogger`` at ``step`` (frames).

    Filed under its group's step (``queries/step`` beside ``queries/pair0``, as torchrl
    files every scalar and, with moviepy, ``log_video``'s videos): logged plainly, it
    would land at wandb's row count instead.
    """
    import wandb

    prefix, sep, _ = tag.rpartition("/")
    step_key = f"{prefix}{sep}step"
    logger.experiment.define_metric(tag, step_metric=step_key)
    logger.experiment.log({tag: wandb.Video(str(path), format="mp4"), step_key: step})
    return Path(path)
