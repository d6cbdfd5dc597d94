"""Videos of frames: an mp4 written by PyAV (the ``dartil[lerobot]`` extra), atomically.

:func:`write_video` serves ``dartil evaluate --render out.mp4`` and ``dartil render``
(H.264, which every player reads) and the LeRobot export (AV1, LeRobot's default).
"""

from __future__ import annotations

import os
import tempfile
from fractions import Fraction
from pathlib import Path

import numpy as np

from dartil.files import default_mode
from dartil.plugins import import_extra

__all__ = ["write_video"]


def rgb(frames: np.ndarray) -> np.ndarray:
    """Frames as ``(n, H, W, 3)`` uint8: gray ``(n, H, W)`` or ``(n, H, W, 1)`` repeated."""
    frames = np.asarray(frames, dtype=np.uint8)
    if frames.ndim == 3:
        return np.repeat(frames[..., None], 3, axis=3)
    return np.repeat(frames, 3, axis=3) if frames.shape[3] == 1 else frames[..., :3]


def write_video(path: str | os.PathLike, frames, fps: float, codec: str = "libx264") -> Path:
    """Write ``frames`` (``(n, H, W)`` gray or ``(n, H, W, 3)`` RGB) as an mp4 at ``fps``,
    atomically (beside ``path``, then renamed): yuv420p, odd sides padded by their edge.
    ``codec``: ``"libx264"`` (H.264, default) or ``"libsvtav1"`` (AV1 as LeRobot writes
    it: a key frame every 2 frames, crf 30)."""
    av = import_extra("av", "lerobot")
    path = Path(path)
    frames = rgb(np.stack(list(frames)) if not isinstance(frames, np.ndarray) else frames)
    if not len(frames):
        raise ValueError("a video needs at least one frame")
    if not (np.isfinite(fps) and fps > 0):
        raise ValueError(f"fps must be a positive number, got {fps!r}")
    h, w = frames.shape[1:3]
    padded = np.pad(frames, ((0, 0), (0, h % 2), (0, w % 2), (0, 0)), mode="edge")
    os.environ.setdefault("SVT_LOG", "1")  # (SVT-AV1's banner off: its errors only)
    path.parent.mkdir(parents=True, exist_ok=True)
    handle, temporary = tempfile.mkstemp(prefix=f".{path.name}-", suffix=".mp4", dir=path.parent)
    os.close(handle)
    try:
        with av.open(temporary, "w", format="mp4") as container:
            stream = container.add_stream(codec, rate=Fraction(fps).limit_denominator(1000))
            stream.width, stream.height = padded.shape[2], padded.shape[1]
            stream.pix_fmt = "yuv420p"
            if codec == "libsvtav1":
                stream.options = {"g": "2", "crf": "30"}
            for frame in padded:
                for packet in stream.encode(av.VideoFrame.from_ndarray(frame, format="rgb24")):
                    container.mux(packet)
            for packet in stream.encode():
                container.mux(packet)
        os.chmod(temporary, default_mode())  # (the umask's, as dartil's other files)
        os.replace(temporary, path)
    except BaseException:
        Path(temporary).unlink(missing_ok=True)
        raise
    return path


def read_video(path: str | os.PathLike, count: int | None = None) -> np.ndarray:
    """The first ``count`` frames (all: None) of a video, as ``(n, H, W, 3)`` uint8 RGB."""
    av = import_extra("av", "lerobot")
    frames = []
    with av.open(str(path)) as container:
        for frame in container.decode(video=0):
            frames.append(frame.to_ndarray(format="rgb24"))
            if count is not None and len(frames) == count:
                break
    return np.stack(frames)
