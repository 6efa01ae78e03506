"""Write decoded video: H.264 MP4 through PyAV, and a contact-sheet PNG of a multi-view canvas.

Videos are `[T, H, W, 3]`, either floats in [-1, 1] (what `tau0_jax.models.vae.decode`
returns, one batch element) or uint8. A multi-view canvas is `[T, H, V·W, 3]`: the views
side by side along W (docs/design.md "Multi-view canvas"); the contact sheet lays it out with one row per view
and one column per frame.
"""

from __future__ import annotations

from collections.abc import Sequence
from fractions import Fraction
from pathlib import Path

import numpy as np

__all__ = [
    "contact_sheet",
    "read_mp4",
    "read_mp4_with_times",
    "split_views",
    "to_uint8",
    "write_contact_sheet",
    "write_mp4",
]


def to_uint8(video) -> np.ndarray:
    """[-1, 1] floats (or uint8, passed through) -> uint8 with 0 <-> -1 and 255 <-> +1."""
    x = np.asarray(video)
    if x.dtype == np.uint8:
        return x
    if not np.issubdtype(x.dtype, np.floating):
        raise ValueError(f"video has dtype {x.dtype}; expected floats in [-1, 1] or uint8")
    return np.round((np.clip(x.astype(np.float32), -1.0, 1.0) + 1.0) * 127.5).astype(np.uint8)


def _check_frames(video: np.ndarray, what: str) -> None:
    if video.ndim != 4 or video.shape[-1] != 3:
        raise ValueError(f"{what} must be [T, H, W, 3], got shape {video.shape}")
    if video.shape[0] == 0:
        raise ValueError(f"{what} has no frames")


def write_mp4(path: str | Path, video, fps: float = 20.0, crf: int = 18) -> Path:
    """Write `[T, H, W, 3]` frames as an H.264 (libx264, yuv420p) MP4; H and W must be even."""
    # PyAV is the optional [data] extra: loaded only when a video is written
    import av

    frames = to_uint8(video)
    _check_frames(frames, "video")
    _t, h, w, _ = frames.shape
    if h % 2 or w % 2:
        raise ValueError(f"video is {h}x{w} (HxW); H.264 yuv420p needs even height and width")
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    with av.open(str(path), "w") as out:
        stream = out.add_stream("libx264", rate=Fraction(fps).limit_denominator(1000))
        stream.width, stream.height, stream.pix_fmt = w, h, "yuv420p"
        stream.options = {"crf": str(crf)}
        for frame in frames:
            out.mux(stream.encode(av.VideoFrame.from_ndarray(np.ascontiguousarray(frame), format="rgb24")))
        out.mux(stream.encode())  # flush
    return path


def read_mp4(path: str | Path) -> np.ndarray:
    """All frames of the first video stream as uint8 `[T, H, W, 3]`."""
    return read_mp4_with_times(path)[0]


def read_mp4_with_times(path: str | Path) -> tuple[np.ndarray, np.ndarray]:
    """(frames uint8 `[T, H, W, 3]`, presentation times `[T]` in seconds from the first frame).
    PyAV's errors propagate (`av.error.FFmpegError`); no frames raises ValueError."""
    # PyAV is the optional [data] extra: loaded only when a video is read
    import av

    frames, times = [], []
    with av.open(str(path)) as container:
        stream = container.streams.video[0]
        for frame in container.decode(stream):
            frames.append(frame.to_ndarray(format="rgb24"))
            if frame.pts is not None and frame.time_base is not None:
                times.append(float(frame.pts * frame.time_base))
            elif stream.average_rate is not None:  # no timestamp: the frame index at the average rate
                times.append(len(times) / float(stream.average_rate))
            else:
                raise ValueError(f"{path}: a frame without a timestamp in a stream without a frame rate")
    if not frames:
        raise ValueError(f"{path}: no video frames")
    t = np.asarray(times)
    return np.stack(frames), t - t[0]


def split_views(canvas, num_views: int) -> np.ndarray:
    """`[T, H, V·W, C]` canvas -> `[V, T, H, W, C]` views."""
    x = np.asarray(canvas)
    if x.ndim != 4:
        raise ValueError(f"canvas must be [T, H, V*W, C], got shape {x.shape}")
    t, h, vw, c = x.shape
    if num_views < 1 or vw % num_views:
        raise ValueError(f"canvas width {vw} is not divisible by num_views={num_views}")
    w = vw // num_views
    return x.reshape(t, h, num_views, w, c).transpose(2, 0, 1, 3, 4)


def contact_sheet(
    canvas,
    num_views: int = 1,
    frames: Sequence[int] | None = None,
    gap: int = 2,
    view_present: Sequence[bool] | None = None,
) -> np.ndarray:
    """uint8 image `[V·H + (V-1)·gap, F·W + (F-1)·gap, 3]`: row v, column f is view v at
    frame `frames[f]` (default: all frames). Gaps are white; a view marked absent in
    `view_present` is drawn mid-grey instead of its (zero) pixels."""
    views = split_views(to_uint8(canvas), num_views)  # [V, T, H, W, 3]
    v, t, h, w, _ = views.shape
    idx = list(range(t)) if frames is None else list(frames)
    bad = [i for i in idx if not -t <= i < t]
    if bad or not idx:
        raise ValueError(f"frames {bad or idx} out of range for a clip of {t} frames")
    present = [True] * v if view_present is None else list(view_present)
    if len(present) != v:
        raise ValueError(f"view_present has {len(present)} entries for {v} views")
    sheet = np.full((v * h + (v - 1) * gap, len(idx) * w + (len(idx) - 1) * gap, 3), 255, np.uint8)
    for row in range(v):
        for col, f in enumerate(idx):
            y, x = row * (h + gap), col * (w + gap)
            sheet[y : y + h, x : x + w] = views[row, f] if present[row] else 128
    return sheet


def write_contact_sheet(path: str | Path, canvas, num_views: int = 1, **kwargs) -> Path:
    """`contact_sheet(...)` saved as PNG."""
    # Pillow is the optional [data] extra: loaded only when a sheet is written
    from PIL import Image

    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    Image.fromarray(contact_sheet(canvas, num_views, **kwargs)).save(path)
    return path
