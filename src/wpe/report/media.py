"""Rollout videos in a format every browser plays: WebM/VP9.

The stores hold H.264 mp4s, which Chromium builds without proprietary codecs (and some
distribution builds) refuse; VP9 in WebM is royalty-free and decoded by every Chromium,
Firefox and recent Safari. The PyAV wheels bundle libvpx; a PyAV built without it gets an
animated GIF instead, which any browser shows.
"""

from __future__ import annotations

from fractions import Fraction
from pathlib import Path

import av
import numpy as np

from wpe.data.video import read_video, video_info
from wpe.io import atomic_path

VIDEO_CODEC = "libvpx-vp9"


def can_encode_video() -> bool:
    try:
        av.codec.Codec(VIDEO_CODEC, "w")
    except av.codec.codec.UnknownCodecError:
        return False
    return True


def _write_webm(path: Path, frames: np.ndarray, fps: float) -> None:
    with atomic_path(path, suffix=".webm") as tmp, av.open(str(tmp), mode="w", format="webm") as container:
        stream = container.add_stream(VIDEO_CODEC, rate=Fraction(fps).limit_denominator(1000))
        stream.width, stream.height, stream.pix_fmt = frames.shape[2], frames.shape[1], "yuv420p"
        # Constant quality near-transparent at these sizes; realtime speed, since a report
        # may transcode hundreds of clips.
        stream.options = {"crf": "15", "b": "0", "deadline": "realtime", "cpu-used": "8"}
        for frame in frames:
            container.mux(stream.encode(av.VideoFrame.from_ndarray(frame, format="rgb24")))
        container.mux(stream.encode())


def _write_gif(path: Path, frames: np.ndarray, fps: float) -> None:
    from PIL import Image

    images = [Image.fromarray(f) for f in frames]
    with atomic_path(path, suffix=".gif") as tmp:
        images[0].save(tmp, format="GIF", save_all=True, append_images=images[1:], duration=round(1000 / fps), loop=0)


def transcode(src: Path, dst_stem: Path) -> Path:
    """Re-encode the video ``src`` beside ``dst_stem`` (.webm, or .gif without VP9); returns the file."""
    frames = read_video(src)
    fps = video_info(src)["fps"] or 10.0
    # yuv420p needs even sizes; a stray odd row or column is not worth a failed report.
    frames = frames[:, : frames.shape[1] // 2 * 2, : frames.shape[2] // 2 * 2]
    if can_encode_video():
        path = dst_stem.with_suffix(".webm")
        _write_webm(path, frames, fps)
    else:
        path = dst_stem.with_suffix(".gif")
        _write_gif(path, frames, fps)
    return path
