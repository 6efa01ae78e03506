"""Egocentric video: MP4 (PyAV) + JSON sidecar -> `Episode` (source "ego", embodiment "human").

Sidecar `<clip>.json` (next to `<clip>.mp4`):

    {"instruction": "pick up the cup",                       # optional, "" if absent
     "segments": [{"name": "reach", "start_s": 0.0, "end_s": 1.2,
                   "progress": 0.5, "success": true}, ...],   # optional, seconds from clip start
     "outcome": "success" | "failure" | "unknown"}            # optional, default "unknown"

Frames are resampled by timestamp to `video_fps` (nearest earlier-or-equal decoded frame) and
trimmed to 4n+1 frames; the episode's control clock (no state/actions, masks 0) spans the
same time so `latent_step` and reward labels align as for robot data.
"""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np

from tau0_jax.base import video_io
from tau0_jax.base.schema import Episode, Segment, empty_vector


class IngestError(RuntimeError):
    """A raw file that cannot be ingested; the message names the file and the reason."""


class CorruptFileError(IngestError):
    """A raw file that is truncated or corrupt; the message names the file and the byte where
    reading stopped. Ingest counts these apart from the other skipped files."""


def write_mp4(path: str | Path, frames: np.ndarray, fps: float, crf: int = 10) -> None:
    """Write [T, H, W, 3] uint8 frames as H.264 MP4 (libx264, yuv420p); near-lossless default."""
    video_io.write_mp4(path, frames, fps, crf=crf)


def read_mp4(path: str | Path) -> tuple[np.ndarray, np.ndarray]:
    """(frames [N, H, W, 3] uint8, timestamps [N] seconds from the first frame); a file that
    cannot be decoded raises IngestError naming it."""
    from av.error import FFmpegError  # PyAV (the `data` extra) loads only when a video is read

    try:
        return video_io.read_mp4_with_times(path)
    except (FFmpegError, IndexError) as e:
        raise IngestError(f"{path}: cannot decode video ({type(e).__name__}: {e})") from e
    except ValueError as e:
        raise IngestError(f"{path}: no decodable video frames ({e})") from e


def resample_frames(frames: np.ndarray, times: np.ndarray, fps: float) -> np.ndarray:
    """Frames at k / fps (k = 0..) by the latest frame at or before each time, trimmed to 4n+1."""
    duration = times[-1]
    n = int(np.floor(duration * fps + 1e-6)) + 1
    n = 1 + 4 * ((n - 1) // 4)
    grid = np.arange(n) / fps
    idx = np.clip(np.searchsorted(times, grid + 1e-6, side="right") - 1, 0, len(times) - 1)
    return frames[idx]


def segments_from_seconds(items: list[dict], control_hz: float, num_steps: int, where: str) -> list[Segment]:
    segs = []
    for i, d in enumerate(items):
        try:
            start = round(float(d["start_s"]) * control_hz)
            end = min(round(float(d["end_s"]) * control_hz), num_steps)
            segs.append(
                Segment(
                    str(d.get("name", f"segment{i}")),
                    start,
                    end,
                    float(d.get("progress", 1.0)),
                    bool(d.get("success", True)),
                )
            )
        except (KeyError, TypeError, ValueError) as e:
            raise IngestError(f"{where}: segment {i} is malformed ({e!r}); needs start_s, end_s") from e
    return [s for s in segs if s.end > s.start]


def episode_from_clip(
    episode_id: str, frames: np.ndarray, sidecar: dict, video_fps: float, control_hz: float, origin: str = ""
) -> Episode:
    """An ego episode from frames already at `video_fps` (4n+1 of them) and a sidecar dict."""
    n = frames.shape[0]
    duration = (n - 1) / video_fps
    T = int(np.floor(duration * control_hz + 1e-6)) + 1
    state, mask = empty_vector(T)
    outcome = sidecar.get("outcome", "unknown")
    return Episode(
        episode_id=episode_id,
        source="ego",
        embodiment="human",
        control_hz=control_hz,
        video_fps=video_fps,
        timestamps=np.arange(T) / control_hz,
        state=state,
        state_mask=mask,
        actions=state.copy(),
        action_mask=mask.copy(),
        views=("ego",),
        instruction=str(sidecar.get("instruction", "")),
        segments=segments_from_seconds(sidecar.get("segments", []), control_hz, T, origin or episode_id),
        outcome=outcome,
        frames={"ego": frames},
        origin=origin,
        meta={k: v for k, v in sidecar.items() if k in ("synthetic", "seed")},
    )


def ingest_mp4(path: str | Path, video_fps: float = 20.0, control_hz: float = 30.0) -> Episode:
    """Read `<clip>.mp4` and its sidecar `<clip>.json` (optional) into an ego Episode."""
    path = Path(path)
    sidecar_path = path.with_suffix(".json")
    sidecar = {}
    if sidecar_path.exists():
        try:
            sidecar = json.loads(sidecar_path.read_text())
        except json.JSONDecodeError as e:
            raise IngestError(f"{sidecar_path}: invalid JSON sidecar ({e})") from e
    frames, times = read_mp4(path)
    frames = resample_frames(frames, times, video_fps)
    if frames.shape[0] < 5:
        raise IngestError(f"{path}: only {frames.shape[0]} frames at {video_fps} fps (need >= 5)")
    ep = episode_from_clip(f"ego-{path.stem}", frames, sidecar, video_fps, control_hz, origin=str(path))
    ep.validate()
    return ep
