"""A tiny diffusers `WanTransformer3DModel` with every parameter randomised (shared by the
Wan model and converter tests)."""

from __future__ import annotations

import numpy as np
import torch

from tau0_jax.configs import WanConfig


def diffusers_config(cfg: WanConfig) -> dict:
    return {
        "patch_size": tuple(cfg.patch_size),
        "num_attention_heads": cfg.num_attention_heads,
        "attention_head_dim": cfg.attention_head_dim,
        "in_channels": cfg.in_channels,
        "out_channels": cfg.out_channels,
        "text_dim": cfg.text_dim,
        "freq_dim": cfg.freq_dim,
        "ffn_dim": cfg.ffn_dim,
        "num_layers": cfg.num_layers,
        "cross_attn_norm": cfg.cross_attn_norm,
        "qk_norm": cfg.qk_norm,
        "eps": cfg.eps,
        "rope_max_seq_len": cfg.rope_max_seq_len,
    }


def random_diffusers_model(cfg: WanConfig, seed: int = 0):
    """fp32 eval-mode model; weights ~ N(0, 1/fan_in), norm scales 1 + N(0, 0.2), biases and
    modulation tables ~ N(0, 0.2): nothing is left at its (often zero) init."""
    from diffusers.models.transformers.transformer_wan import WanTransformer3DModel

    torch.manual_seed(seed)
    model = WanTransformer3DModel(**diffusers_config(cfg)).float().eval()
    gen = torch.Generator().manual_seed(seed + 1)
    with torch.no_grad():
        for name, p in model.named_parameters():
            noise = torch.randn(p.shape, generator=gen)
            if name.endswith(("norm_q.weight", "norm_k.weight")) or ".norm2." in name:
                p.copy_(1 + 0.2 * noise)
            elif p.ndim >= 2 and "scale_shift_table" not in name:
                p.copy_(noise / np.sqrt(np.prod(p.shape[1:])))
            else:
                p.copy_(0.2 * noise)
    return model


def run_diffusers(
    model, latents: np.ndarray, u: np.ndarray, text: np.ndarray, patch=(1, 2, 2), per_token: bool = True
) -> np.ndarray:
    """Channels-last in and out. `per_token`: timestep [B, seq_len] (Wan2.2 TI2V, as
    pipeline_wan expands it: each token gets its latent frame's 1000·u); else timestep [B]."""
    _b, _t, h, w, _ = latents.shape
    x = torch.from_numpy(np.ascontiguousarray(latents.transpose(0, 4, 1, 2, 3)))
    if per_token:
        tokens_per_frame = (h // patch[1]) * (w // patch[2])
        timestep = torch.from_numpy(np.repeat(1000.0 * u, tokens_per_frame, axis=1).astype(np.float32))
    else:
        assert np.all(u == u[:, :1])
        timestep = torch.from_numpy((1000.0 * u[:, 0]).astype(np.float32))
    with torch.no_grad():
        out = model(x, timestep, torch.from_numpy(text), return_dict=False)[0]
    return out.numpy().transpose(0, 2, 3, 4, 1)
