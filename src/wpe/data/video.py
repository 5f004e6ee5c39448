"""Video files through PyAV: H.264 (or AV1) mp4, or lossless RGB H.264 (Matroska), in; uint8 (T, H, W, 3)
arrays out."""

from __future__ import annotations

from fractions import Fraction
from pathlib import Path

import av
import numpy as np

from wpe.errors import DatasetError
from wpe.io import atomic_path


def write_video(path: str | Path, frames: np.ndarray, fps: float, codec: str = "libx264", crf: int = 18) -> None:
    """Write frames atomically as an mp4. Sizes must be even for yuv420p (64, 128, 256 are)."""
    # Frequent keyframes are cheap at these sizes and make time-range reads fast.
    options = {
        "libx264": {"crf": str(crf), "preset": "fast", "g": "1"},
        "libsvtav1": {"crf": str(crf), "preset": "12", "g": "2"},
    }.get(codec, {})
    _write(path, frames, fps, "mp4", codec, "yuv420p", options)


def write_lossless(path: str | Path, frames: np.ndarray, fps: float) -> None:
    """Write frames atomically as lossless H.264 in RGB (libx264rgb at QP 0) in Matroska: `read_video`
    gives back exactly these frames. 1.2x the size of `write_video`'s mp4 on Meta-World renders, as
    its static background costs nothing between frames; browsers do not play it. Keyframes are
    left to the encoder: such a file is read whole, never by time range."""
    _write(path, frames, fps, "matroska", "libx264rgb", "rgb24", {"qp": "0", "preset": "fast"})


def _write(
    path: str | Path, frames: np.ndarray, fps: float, fmt: str, codec: str, pix_fmt: str, options: dict[str, str]
) -> None:
    frames = np.asarray(frames)
    if frames.ndim != 4 or frames.shape[-1] != 3 or frames.dtype != np.uint8:
        raise DatasetError(path, f"expected uint8 frames (T, H, W, 3), got {frames.dtype} {frames.shape}", "frames")
    t, h, w, _ = frames.shape
    with atomic_path(path) as tmp:
        with av.open(str(tmp), mode="w", format=fmt) as container:
            stream = container.add_stream(codec, rate=Fraction(fps).limit_denominator(1000))
            stream.width, stream.height, stream.pix_fmt = w, h, pix_fmt
            stream.options = options
            for frame in frames:
                for packet in stream.encode(av.VideoFrame.from_ndarray(frame, format="rgb24")):
                    container.mux(packet)
            for packet in stream.encode():
                container.mux(packet)


def video_info(path: str | Path) -> dict:
    """fps, frame count (from the container header; may be 0 if unknown), width, height, codec."""
    path = Path(path)
    try:
        with av.open(str(path)) as container:
            s = container.streams.video[0]
            return {
                "fps": float(s.average_rate or s.guessed_rate or 0),
                "frames": int(s.frames),
                "width": s.codec_context.width,
                "height": s.codec_context.height,
                "codec": s.codec_context.name,
            }
    except (av.FFmpegError, IndexError, OSError) as e:
        raise DatasetError(path, f"cannot open video: {e}") from e


def read_video(
    path: str | Path, start_s: float | None = None, end_s: float | None = None, expect_frames: int | None = None
) -> np.ndarray:
    """Decode all frames, or those with timestamps in [start_s, end_s), as uint8 RGB.

    ``expect_frames`` turns a truncated file into a clear error rather than a short episode.
    """
    path = Path(path)
    if not path.is_file():
        raise DatasetError(path, "video file not found", "frames")
    frames: list[np.ndarray] = []
    try:
        with av.open(str(path)) as container:
            stream = container.streams.video[0]
            if start_s is not None and start_s > 0:
                container.seek(int(start_s / stream.time_base), stream=stream, backward=True, any_frame=False)
            half_frame = 0.5 / float(stream.average_rate or 20)
            for frame in container.decode(stream):
                ts = float(frame.pts * stream.time_base) if frame.pts is not None else None
                if ts is not None and start_s is not None and ts < start_s - half_frame:
                    continue
                if ts is not None and end_s is not None and ts >= end_s - half_frame:
                    break
                frames.append(frame.to_ndarray(format="rgb24"))
    except (av.FFmpegError, IndexError, OSError) as e:
        raise DatasetError(path, f"corrupt or unreadable video: {e}") from e
    if not frames:
        raise DatasetError(path, "video has no decodable frames")
    out = np.stack(frames)
    if expect_frames is not None and out.shape[0] != expect_frames:
        raise DatasetError(
            path,
            f"frame/action count mismatch: decoded {out.shape[0]} frames, expected {expect_frames} "
            "(one per action): a truncated video or mismatched actions",
            "frames",
        )
    return out
