"""The video and text encoders a shard set's build record names, for a policy.

Video (`make_stream_encoder(spec, ...)`, the specs of `data_pipeline.pipeline.make_encoder`):

| spec | streaming encoder |
|---|---|
| `pixel-pool[:z]` | `PixelPoolStream`: the parameter-free test encoder; latent i depends on frames 4i−3..4i only |
| `vae-tiny[:seed]` | `JaxVAEStream` on `VAEConfig.tiny()`, the build's random weights (`init_params(cfg, key(seed))`) |
| `vae:<dir>` | `JaxVAEStream` on a `tau0 convert-vae` directory (e.g. the real Wan2.2 VAE) |

`JaxVAEStream` runs `tau0_jax.models.vae.encode_stream` (the causal feature cache carried
between calls) with the views as the batch, sharded over the mesh's batch axes, two
compiled programs per image size (the first frame, then 4 frames; `compiled_programs()`
counts them). The other encoders compile nothing. `TorchVAEStream` does
the same with diffusers' `AutoencoderKLWan` (`tau0_jax.torch_models.vae`).

`fork()` (the JAX-side streams): a stream of its own (no causal history) on the same weights
and compiled programs, for a second episode running beside this one (`VAMPolicy.clone`, one
per connection of `tau0 serve`). `TorchVAEStream` has none: diffusers keeps the causal cache
inside the model.

Text: `make_text_encoder(spec)` of the data pipeline (hash / umt5-tiny / umt5:<dir>).
"""

from __future__ import annotations

import copy

import jax
import numpy as np

from data_pipeline import encode
from tau0_jax.configs import VAEConfig
from tau0_jax.convert import vae as vae_convert
from tau0_jax.models import sharding, vae

__all__ = ["JaxVAEStream", "PixelPoolStream", "TorchVAEStream", "make_stream_encoder", "vae_weights"]


class PixelPoolStream:
    """Streaming `encode.PixelPoolEncoder` (no state: a latent reads only its own frames)."""

    def __init__(self, z_dim: int = 8):
        self.inner = encode.PixelPoolEncoder(z_dim)

    def reset(self) -> None:
        pass

    def fork(self) -> PixelPoolStream:
        """This stream: it keeps no state, so episodes can share it."""
        return self

    def start(self, frames: np.ndarray) -> np.ndarray:
        return self.inner(frames)

    def step(self, frames: np.ndarray) -> np.ndarray:
        pad = np.zeros_like(frames[:, :1])  # latent 1 of [pad, 4 frames] is the 4 frames' latent
        return self.inner(np.concatenate([pad, frames], 1))[:, 1:]


def vae_weights(spec: str) -> tuple[VAEConfig, object] | None:
    """(VAEConfig, host params) of a `vae-tiny[:seed]` / `vae:<dir>` spec; None for pixel-pool."""
    name, _, arg = spec.partition(":")
    if name == "pixel-pool":
        return None
    if name == "vae-tiny":
        cfg = VAEConfig.tiny()
        return cfg, jax.device_get(vae.init_params(cfg, jax.random.key(int(arg) if arg else 0)))
    if name == "vae":
        cfg = vae_convert.load_config(arg)
        return cfg, jax.tree.map(np.asarray, vae_convert.load_params(arg, cfg))
    raise ValueError(f"unknown encoder {spec!r}: use pixel-pool[:z], vae-tiny[:seed] or vae:<convert-vae dir>")


class JaxVAEStream:
    """`vae.encode_stream` over the views of one camera rig (batch = views, padded to the
    mesh's batch shards)."""

    def __init__(self, cfg: VAEConfig, params, mesh):
        self.cfg, self.mesh = cfg, mesh
        self.params = jax.device_put(params, sharding.replicated(mesh))
        self.shards = int(np.prod([mesh.shape[a] for a in sharding.BATCH_AXES]))
        self._sharding = sharding.batch_sharding(mesh, 5)
        self.state = None

    def reset(self) -> None:
        self.state = None

    def fork(self) -> JaxVAEStream:
        """A stream with no causal history on this one's (device-resident) weights."""
        twin = copy.copy(self)
        twin.reset()
        return twin

    def _run(self, frames: np.ndarray, first: bool) -> np.ndarray:
        b = frames.shape[0]
        pad = -b % self.shards
        x = encode.to_unit(frames)
        if pad:
            x = np.concatenate([x, np.zeros((pad,) + x.shape[1:], np.float32)])
        z, self.state = vae.encode_stream(
            self.cfg, self.params, jax.device_put(x, self._sharding), None if first else self.state
        )
        return np.asarray(z)[:b]

    def start(self, frames: np.ndarray) -> np.ndarray:
        return self._run(frames, True)

    def step(self, frames: np.ndarray) -> np.ndarray:
        if self.state is None:
            raise RuntimeError("JaxVAEStream.step before start")
        return self._run(frames, False)

    def compiled_programs(self) -> int:
        """Encoder programs compiled so far (jit's cache of `vae.encode_stream`, process-wide)."""
        return vae._encode_jit._cache_size()  # type: ignore[attr-defined]  # jit's cache counter


class TorchVAEStream:
    """The export's diffusers VAE, streaming (`tau0_jax.torch_models.vae.StreamingVAEEncoder`)."""

    def __init__(self, encoder):
        self.encoder = encoder  # a StreamingVAEEncoder

    def reset(self) -> None:
        self.encoder.reset()

    def fork(self) -> TorchVAEStream:
        """A stream with no causal history on this one's model (one per served connection)."""
        return TorchVAEStream(self.encoder.fork())

    def _run(self, frames: np.ndarray) -> np.ndarray:
        # torch loads only for the PyTorch policy (tau0_jax.policy.vam_policy.from_export)
        import torch

        x = torch.from_numpy(np.ascontiguousarray(encode.to_unit(frames).transpose(0, 4, 1, 2, 3)))
        z = self.encoder.encode(x)  # [B, z, T', h, w]
        return z.permute(0, 2, 3, 4, 1).cpu().numpy()

    def start(self, frames: np.ndarray) -> np.ndarray:
        self.encoder.reset()
        return self._run(frames)

    def step(self, frames: np.ndarray) -> np.ndarray:
        return self._run(frames)


def make_stream_encoder(spec: str, mesh):
    """The JAX-side streaming encoder of a build record's encoder spec (module table)."""
    name, _, arg = spec.partition(":")
    if name == "pixel-pool":
        return PixelPoolStream(int(arg) if arg else 8)
    weights = vae_weights(spec)
    assert weights is not None
    return JaxVAEStream(*weights, mesh)
