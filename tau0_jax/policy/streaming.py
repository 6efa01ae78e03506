"""From a live camera feed to the latent context VAM saw in training.

1. `FrameClock`: observations arrive at the robot's rate with timestamps (seconds since the
   episode started); the shards hold video resampled to `video_fps` on the episode's clock,
   frame k at k / video_fps, each frame the camera sample *nearest in time* to its tick, an
   exact tie going to the earlier sample (`data_pipeline.ingest`, in integer nanoseconds).
   The clock fills tick k as soon as a sample at or after it exists, which is exactly when
   the nearest sample is known; with fewer observations than video frames (a controller
   that only calls `infer`), the nearest observation fills several ticks (held frames).
2. `LatentStream`: the causal Wan VAE streamed over those frames as the build streamed whole
   episodes (`data_pipeline.encode`): frame 0 alone -> latent 0, frames 4i−3..4i -> latent
   i, the causal feature cache carried from chunk to chunk (`tau0_jax.models.vae.
   encode_stream`, or diffusers' cache on the PyTorch side). Each latent is encoded once,
   as soon as its last frame exists; no frame is re-encoded.
3. `context_indices`: the episode-start rule. A training window with current latent c has
   memory latents c−M..c−1 and the loader only cuts windows with c ≥ M (`WindowGeometry.
   num_windows`), so no window ever started before the episode. At a decision whose
   current latent c < n − 1 (n context frames), the missing memory is filled by repeating
   the episode's first latent: context = [z_max(0, c−n+1), ..., z_c]. The first decisions
   of an episode are therefore slightly off the training distribution (a repeated first
   latent instead of real history); from c = n − 1 on the context is exactly a training
   window's.
"""

from __future__ import annotations

import collections
from collections.abc import Mapping, Sequence
from typing import Protocol

import numpy as np

from data_pipeline.encode import resize_frames

__all__ = ["FrameClock", "LatentStream", "StreamEncoder", "context_indices", "prepare_image"]

TEMPORAL = 4  # video frames per latent after the first


def context_indices(current: int, n: int) -> list[int]:
    """Latent indices of the n-frame context ending at latent `current` (the episode-start
    rule of the module docstring: indices before the episode are the first latent, 0)."""
    if current < 0 or n < 1:
        raise ValueError(f"context_indices needs current >= 0 and n >= 1, got current={current}, n={n}")
    return [max(0, current - n + 1 + k) for k in range(n)]


def prepare_image(image, size: tuple[int, int], view: str) -> np.ndarray:
    """A camera image uint8 [H, W, 3] -> [size, 3], resized as the shard build resized it
    (`data_pipeline.encode.resize_frames`: PIL bilinear; a no-op at the same size)."""
    x = np.asarray(image)
    if x.dtype != np.uint8 or x.ndim != 3 or x.shape[-1] != 3:
        raise ValueError(f"image of camera {view!r} must be uint8 [H, W, 3], got {x.dtype} {x.shape}")
    return resize_frames(x[None], size)[0]


class FrameClock:
    """Resample timestamped observations onto the video clock (see the module docstring)."""

    def __init__(self, video_fps: float):
        if video_fps <= 0:
            raise ValueError(f"video_fps must be > 0, got {video_fps}")
        self.video_fps = float(video_fps)
        self.reset()

    def reset(self) -> None:
        self.next_tick = 0  # the first video frame not yet filled
        self.prev: tuple[int, object] | None = None  # (time ns, sample) of the latest observation
        self.held = 0  # ticks filled by a sample more than half a frame away (frames missing)

    def tick_ns(self, k: int) -> int:
        return round(k * 1e9 / self.video_fps)

    def push(self, t: float, sample) -> list:
        """Add the observation `sample` at time `t` (s); returns the video frames (samples)
        whose ticks are now decided, in order."""
        t_ns = round(float(t) * 1e9)
        if self.prev is not None and t_ns < self.prev[0]:
            raise ValueError(
                f"observation timestamps must not decrease: {t} s after {self.prev[0] / 1e9} s "
                "(reset for a new episode)"
            )
        out = []
        half = 0.5e9 / self.video_fps
        while self.tick_ns(self.next_tick) <= t_ns:
            tick = self.tick_ns(self.next_tick)
            if self.prev is None or tick - self.prev[0] > t_ns - tick:
                chosen, dist = sample, t_ns - tick
            else:
                chosen, dist = self.prev[1], tick - self.prev[0]
            self.held += int(dist > half)
            out.append(chosen)
            self.next_tick += 1
        self.prev = (t_ns, sample)
        return out

    @property
    def frames(self) -> int:
        """Video frames decided so far."""
        return self.next_tick


class StreamEncoder(Protocol):
    """A causal streaming video encoder: `start` on a clip's first frame, `step` on each
    further 4 frames; both take uint8 frames [B, T, H, W, 3] and return latents [B, T', h, w, z]."""

    def reset(self) -> None: ...

    def start(self, frames: np.ndarray) -> np.ndarray: ...

    def step(self, frames: np.ndarray) -> np.ndarray: ...


class LatentStream:
    """Frames -> streamed latents of each present camera; keeps the last `keep` latents."""

    def __init__(self, encoder: StreamEncoder, keep: int):
        self.encoder = encoder
        self.keep = keep
        self.reset()

    def reset(self) -> None:
        self.encoder.reset()
        self.views: tuple[str, ...] | None = None  # the episode's camera set (fixed per episode)
        self.pending: list[Mapping[str, np.ndarray]] = []  # frames of the latent being filled
        self.latents: collections.deque[dict[str, np.ndarray]] = collections.deque(maxlen=self.keep)
        self.count = 0  # latents encoded so far in this episode

    def _encode(self, frames: Sequence[Mapping[str, np.ndarray]], first: bool) -> None:
        assert self.views is not None
        video = np.stack([np.stack([f[v] for f in frames]) for v in self.views])  # [V, T, H, W, 3]
        z = self.encoder.start(video) if first else self.encoder.step(video)  # [V, 1, h, w, z]
        self.latents.append({v: np.asarray(z[i, -1], np.float32) for i, v in enumerate(self.views)})
        self.count += 1

    def add(self, frames: Sequence[Mapping[str, np.ndarray]]) -> int:
        """Append video frames (view -> uint8 image, every frame the same cameras); encodes each
        latent whose frames are complete. Returns the number of latents encoded."""
        before = self.count
        for f in frames:
            views = tuple(sorted(f))
            if self.views is None:
                self.views = views
            elif views != self.views:
                raise ValueError(
                    f"the camera set changed within an episode: {list(self.views)} then {list(views)} "
                    "(reset for a new episode)"
                )
            self.pending.append(f)
            if self.count == 0:
                self._encode(self.pending, first=True)
                self.pending = []
            elif len(self.pending) == TEMPORAL:
                self._encode(self.pending, first=False)
                self.pending = []
        return self.count - before

    def context(self, n: int) -> tuple[list[dict[str, np.ndarray]], list[int]]:
        """The n latents of the context ending at the latest latent (episode-start rule), and their indices."""
        if self.count == 0:
            raise RuntimeError("no latent yet: observe at least one camera frame first")
        if n > self.keep:
            raise ValueError(f"a context of {n} latents but the stream keeps {self.keep}")
        current = self.count - 1
        idx = context_indices(current, n)
        first_kept = self.count - len(self.latents)
        return [self.latents[i - first_kept] for i in idx], idx
