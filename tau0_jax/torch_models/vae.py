"""The Wan2.2 VAE encoder of a policy export, streaming over a live camera feed (torch only).

An export made for deployment from pixels (`tau0_jax.policy.export_policy`) holds the VAE
that encoded the training shards as a plain diffusers `AutoencoderKLWan` directory
(`export_dir/vae`: config.json + diffusion_pytorch_model.safetensors). Training latents were
made by streaming each whole episode through the causal encoder (frame 0 alone -> latent 0,
frames 4i-3..4i -> latent i, with the 2-frame causal feature cache carried across chunks;
`tau0_jax.models.vae.encode_stream`); this class does the same with diffusers' own
feature cache, one chunk at a time, so a robot encodes its camera exactly as the shards were.

    enc = StreamingVAEEncoder.from_pretrained("export_dir/vae")
    enc.reset()                                   # a new episode
    twin = enc.fork()                             # another stream on the same weights
    z0 = enc.encode(frames[:, :, :1])             # [B, 3, 1, H, W] in [-1, 1] -> [B, z, 1, H/16, W/16]
    z1 = enc.encode(frames[:, :, 1:5])            # the next 4 frames -> the next latent

Returns the normalised posterior mean (mu − latents_mean) / latents_std, as the shards store.
The causal feature cache is the encoder's own (diffusers' `encoder(x, feat_cache=...)` takes
it as an argument), not the model's, so several streams (one per robot connection of `tau0
serve`) share one set of weights.
"""

from __future__ import annotations

import copy
import json
from pathlib import Path

import torch

from tau0_jax.torch_models import layout

__all__ = ["StreamingVAEEncoder", "load_vae"]

TEMPORAL = 4  # frames per latent after the first


def load_vae(directory: str | Path, dtype="float32", device: str | torch.device = "cpu"):
    """A diffusers `AutoencoderKLWan` from a directory (config.json + safetensors), strictly
    loaded (every tensor present, none unexpected), without `accelerate`."""
    # diffusers (with torch) loads on first use, as in layout.load_transformer
    from diffusers.models.autoencoders.autoencoder_kl_wan import AutoencoderKLWan

    directory = Path(directory)
    file = directory / "config.json"
    if not file.is_file():
        raise layout.ExportFormatError(f"{file}: missing (expected a diffusers AutoencoderKLWan directory)")
    config = json.loads(file.read_text())
    if config.get("_class_name") not in (None, "AutoencoderKLWan") or not config.get("is_residual", False):
        raise layout.ExportFormatError(f"{file}: not a Wan2.2 AutoencoderKLWan config (is_residual=True)")
    model = AutoencoderKLWan.from_config(config)  # pyright: ignore[reportCallIssue]  # a classmethod via ConfigMixin
    assert isinstance(model, AutoencoderKLWan)  # not the (model, unused kwargs) pair
    layout.load_strict(model, directory)
    return torch.nn.Module.to(model, device=device, dtype=layout.torch_dtype(dtype)).eval()  # ModelMixin.to's typing


class StreamingVAEEncoder:
    """Causal streaming encode with diffusers' feature cache kept between calls."""

    def __init__(self, model):
        self.model = model
        cfg = model.config
        self.z_dim = int(cfg.z_dim)
        self.patch_size = cfg.patch_size
        self.mean = torch.tensor(cfg.latents_mean, dtype=torch.float32).view(1, -1, 1, 1, 1)
        self.std = torch.tensor(cfg.latents_std, dtype=torch.float32).view(1, -1, 1, 1, 1)
        self.started = False
        self.reset()

    @classmethod
    def from_pretrained(
        cls, directory: str | Path, dtype="float32", device: str | torch.device = "cpu"
    ) -> StreamingVAEEncoder:
        return cls(load_vae(directory, dtype, device))

    def reset(self) -> None:
        """Forget the causal history: the next `encode` starts a clip (its first frame alone)."""
        self.model.clear_cache()  # sets the encoder's causal-conv count, read here
        self._feat_map: list = [None] * int(self.model._enc_conv_num)
        self.started = False

    def fork(self) -> StreamingVAEEncoder:
        """A stream with no causal history on this one's model (the weights are shared)."""
        twin = copy.copy(self)
        twin.reset()
        return twin

    @torch.no_grad()
    def encode(self, frames: torch.Tensor) -> torch.Tensor:
        """frames [B, 3, T, H, W] in [-1, 1]: T = 1 + 4k for the first call after `reset`,
        4m afterwards -> normalised latent means [B, z, 1 + k | m, H/16, W/16] (fp32)."""
        # diffusers' module-level patchify, the one its own `_encode` uses
        from diffusers.models.autoencoders.autoencoder_kl_wan import patchify

        m = self.model
        t = frames.shape[2]
        if (not self.started and (t - 1) % TEMPORAL) or (self.started and (t == 0 or t % TEMPORAL)):
            need = "1 + 4k frames (a clip's start)" if not self.started else "a positive multiple of 4 frames"
            raise ValueError(f"StreamingVAEEncoder.encode: got {t} frames, needs {need}")
        p = next(m.parameters())
        x = frames.to(device=p.device, dtype=p.dtype)
        if self.patch_size is not None:
            x = patchify(x, patch_size=self.patch_size)
        chunks = []
        if not self.started:
            chunks.append(x[:, :, :1])
            x = x[:, :, 1:]
            self.started = True
        chunks += [x[:, :, a : a + TEMPORAL] for a in range(0, x.shape[2], TEMPORAL)]
        outs = [m.encoder(chunk, feat_cache=self._feat_map, feat_idx=[0]) for chunk in chunks]
        enc = m.quant_conv(torch.cat(outs, 2))
        mu = enc[:, : self.z_dim].float()
        return (mu - self.mean.to(mu.device)) / self.std.to(mu.device)
