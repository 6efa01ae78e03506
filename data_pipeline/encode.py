"""Frames -> latents: resize each view, encode whole episodes with the causal Wan VAE.

How VAE chunks align with training windows
------------------------------------------
Each view of an episode (T_vid = 4n+1 frames) is streamed through the causal VAE in one go:
frame 0 is encoded alone (latent 0), then every 4 frames give one latent (latent i covers
frames 4i-3..4i), with the causal feature cache carrying history across chunks. This is
exactly what the deployed encoder does on the live camera feed, so the "current
observation" latent i that a training window uses as context carries the same causal
history it will have on the robot. Latents are stored once per episode; the loader cuts
windows at latent boundaries: context latents [i-M, i], future latents [i+1, i+H_v], actions
from control step `latent_step[i]` (schema.py). Caveat, stated honestly: at deployment an
encoder restarted at time t encodes frame t alone as a "first frame"; we follow the
streaming convention (docs/design.md "Time geometry and latent encoding"), in which only the episode's first latent is a
single-frame latent.

Batches: clips are bucketed by (H, W) and padded at the end to a common length (a causal
encoder's earlier latents do not depend on later frames); `VAEEncoder` pads the batch to a
fixed multiple of the device count, shards it over the mesh's batch axes
(`sharding.batch_sharding`) and streams it in fixed-size chunks, so the encoder runs
data-parallel on every device with two compiled programs per frame size.

Encoders (same interface, `__call__(video uint8 [B, T, H, W, 3]) -> [B, T_lat, H/16, W/16, z]`):
- `VAEEncoder(cfg, params)`: the Wan2.2 VAE of `tau0_jax.models.vae` (the real path).
- `PixelPoolEncoder(z_dim)`: a deterministic, parameter-free encoder with the VAE's causal
  grouping (latent 0 = frame 0, latent i = mean of frames 4i-3..4i), 16x16 mean pooling and
  channels [r, g, b, luma, r-g, g-b, 0...] scaled to about [-1, 1]. For fast tests only.
"""

from __future__ import annotations

from collections import defaultdict
from collections.abc import Callable, Iterable

import jax
import numpy as np
from PIL import Image

from tau0_jax.base.schema import Episode
from tau0_jax.configs import VAEConfig
from tau0_jax.models import sharding, vae

SPATIAL = 16
TEMPORAL = 4


def resize_frames(frames: np.ndarray, size: tuple[int, int]) -> np.ndarray:
    """[T, H, W, 3] uint8 -> [T, size[0], size[1], 3] uint8 (bilinear; no-op when equal)."""
    h, w = size
    if frames.shape[1:3] == (h, w):
        return frames
    return np.stack([np.asarray(Image.fromarray(f).resize((w, h), Image.Resampling.BILINEAR)) for f in frames])


def to_unit(frames: np.ndarray) -> np.ndarray:
    """uint8 [0, 255] -> float32 [-1, 1]."""
    return frames.astype(np.float32) / 127.5 - 1.0


class PixelPoolEncoder:
    """Deterministic pooling encoder with the VAE's shapes and causal grouping (tests only)."""

    def __init__(self, z_dim: int = 8):
        if z_dim < 1:
            raise ValueError(f"z_dim must be >= 1, got {z_dim}")
        self.z_dim = z_dim
        self.name = f"pixel_pool_z{z_dim}"

    def __call__(self, video: np.ndarray) -> np.ndarray:
        B, T, H, W, _ = video.shape
        if (T - 1) % TEMPORAL or H % SPATIAL or W % SPATIAL:
            raise ValueError(f"video {video.shape}: needs T = 4n+1 and H, W multiples of 16")
        x = to_unit(video)  # [B, T, H, W, 3]
        x = x.reshape(B, T, H // SPATIAL, SPATIAL, W // SPATIAL, SPATIAL, 3).mean((3, 5))
        first = x[:, :1]
        rest = x[:, 1:].reshape(B, (T - 1) // TEMPORAL, TEMPORAL, H // SPATIAL, W // SPATIAL, 3).mean(2)
        x = np.concatenate([first, rest], 1)  # [B, T_lat, h, w, 3]
        r, g, b = x[..., 0], x[..., 1], x[..., 2]
        chans = [r, g, b, 0.299 * r + 0.587 * g + 0.114 * b, r - g, g - b]
        z = np.zeros(x.shape[:-1] + (self.z_dim,), np.float32)
        for i in range(min(self.z_dim, len(chans))):
            z[..., i] = chans[i]
        return z


class VAEEncoder:
    """The Wan VAE encoder, streaming in fixed-size chunks, data-parallel over the mesh.

    Every call is padded to the same shapes, so only two programs are ever compiled per
    (H, W): the first segment (1 + 4c frames) and a continuation segment (4c frames, with the
    causal feature cache of `vae.encode_stream`), c = `chunk_latents`. The batch is padded to
    `batch_size` (a multiple of this host's device count) and sharded over the batch axes;
    time is padded at the END, which cannot change earlier latents of a causal encoder (the
    padded latents are dropped). The result equals `vae.encode` of each whole clip.
    """

    def __init__(self, cfg, params, mesh=None, batch_size: int = 8, chunk_latents: int = 4):
        self.cfg, self.params = cfg, params
        # This host's devices only: in a multi-host job every host encodes its own slice.
        self.mesh = (
            mesh
            if mesh is not None
            else sharding.make_mesh(sharding.MeshConfig(data=-1, fsdp=1), devices=jax.local_devices())
        )
        n_dev = self.mesh.devices.size
        self.batch_size = -(-batch_size // n_dev) * n_dev
        self.chunk_latents = chunk_latents
        self.z_dim = cfg.z_dim
        self.name = f"wan_vae_z{cfg.z_dim}"
        self._sharding = sharding.batch_sharding(self.mesh, 5)

    @classmethod
    def tiny(cls, seed: int = 0, mesh=None, **kw) -> VAEEncoder:
        """`VAEConfig.tiny()` with random weights (deterministic in `seed`)."""
        cfg = VAEConfig.tiny()
        return cls(cfg, vae.init_params(cfg, jax.random.key(seed)), mesh, **kw)

    def _encode_batch(self, x: np.ndarray) -> np.ndarray:
        """x [batch_size, 1 + 4 c m, H, W, 3] float32 -> latents [batch_size, 1 + c m, h, w, z]."""
        first = 1 + TEMPORAL * self.chunk_latents
        step = TEMPORAL * self.chunk_latents
        z, state = vae.encode_stream(self.cfg, self.params, jax.device_put(x[:, :first], self._sharding))
        out = [np.asarray(z)]
        for a in range(first, x.shape[1], step):
            z, state = vae.encode_stream(
                self.cfg, self.params, jax.device_put(x[:, a : a + step], self._sharding), state
            )
            out.append(np.asarray(z))
        return np.concatenate(out, 1)

    def __call__(self, video: np.ndarray) -> np.ndarray:
        B, T = video.shape[:2]
        if (T - 1) % TEMPORAL:
            raise ValueError(f"video {video.shape}: needs T = 4n+1 frames")
        step = TEMPORAL * self.chunk_latents
        t_pad = 1 + step * max(1, -(-(T - 1) // step))
        x = to_unit(video)
        x = np.concatenate([x, np.zeros((B, t_pad - T) + x.shape[2:], np.float32)], 1)
        outs = []
        for b in range(0, B, self.batch_size):
            xb = x[b : b + self.batch_size]
            n = xb.shape[0]
            if n < self.batch_size:
                xb = np.concatenate([xb, np.zeros((self.batch_size - n,) + xb.shape[1:], np.float32)])
            outs.append(self._encode_batch(xb)[:n])
        return np.concatenate(outs)[:, : 1 + (T - 1) // TEMPORAL]


def encode_episodes(
    episodes: Iterable[Episode],
    encoder,
    *,
    view_sizes: dict[str, tuple[int, int]] | None = None,
    batch_size: int = 8,
    keep_frames: bool = False,
    on_episode: Callable[[Episode], object] | None = None,
) -> list[Episode]:
    """Set `ep.latents` (view -> [T_lat, h, w, z] float32) for every episode, in place.

    view_sizes: optional per-view (H, W) resize before encoding (multiples of 16).
    Clips with the same (H, W) are encoded together in batches of `batch_size`, each padded
    at the end to the longest clip of its batch (exact for the causal encoders here).
    on_episode: called with each episode once all its views are encoded (progress).
    """
    episodes = list(episodes)
    view_sizes = view_sizes or {}
    # frame shape (H, W, 3) -> [(the episode's latents dict to fill, view, frames)]
    buckets: dict[tuple, list[tuple[dict[str, np.ndarray], str, np.ndarray]]] = defaultdict(list)
    views_left: dict[int, tuple[Episode, list[str]]] = {}  # id of a latents dict -> its episode, views to encode
    for ep in episodes:
        if not ep.frames:
            raise ValueError(f"episode {ep.episode_id}: no frames to encode")
        latents: dict[str, np.ndarray] = {}
        for v in ep.views:
            f = ep.frames[v]
            if v in view_sizes:
                f = resize_frames(f, view_sizes[v])
            if f.shape[1] % SPATIAL or f.shape[2] % SPATIAL:
                raise ValueError(
                    f"episode {ep.episode_id} view {v}: frame size {f.shape[1:3]} is not a "
                    f"multiple of {SPATIAL}; set view_sizes"
                )
            buckets[f.shape[1:]].append((latents, v, f))
        ep.latents = latents
        views_left[id(latents)] = (ep, list(ep.views))
    for items in buckets.values():
        items.sort(key=lambda it: it[2].shape[0])  # similar lengths share a batch
        for k in range(0, len(items), batch_size):
            chunk = items[k : k + batch_size]
            t_max = max(f.shape[0] for _, _, f in chunk)
            # pad each clip at the end (causal encoder: earlier latents unchanged), then slice
            video = np.stack(
                [np.concatenate([f, np.zeros((t_max - f.shape[0],) + f.shape[1:], f.dtype)]) for _, _, f in chunk]
            )
            z = encoder(video)
            for (target, v, f), zi in zip(chunk, z, strict=True):
                target[v] = np.asarray(zi[: 1 + (f.shape[0] - 1) // TEMPORAL], np.float32)
                ep, left = views_left[id(target)]
                left.remove(v)
                if not left and on_episode is not None:
                    on_episode(ep)
    for ep in episodes:
        ep.meta["encoder"] = encoder.name
        if not keep_frames:
            ep.frames = None
    return episodes
