"""The Wan2.2 backbone in PyTorch: a diffusers `WanTransformer3DModel`, run piece by piece.

`WanTransformer3DModel.forward` only returns the final velocity; VAM and ACVS need what
happens in between (every block's output hidden states, action-conditioned modulation,
per-latent-frame flow times). These functions run the model's *own* modules in the order
its forward does (tau0_jax.models.wan documents the math):

    e   = time_embedding(m, u)           [B, T, D]      condition_embedder.timesteps_proj(1000·u) -> time_embedder
    e0  = time_projection(m, e)          [B, T, 6, D]   condition_embedder.act_fn -> time_proj
    ctx = text_context(m, text, L)       [B, L, D]      zero-pad to the Wan text length L, text_embedder
    x   = patch_embed(m, latents)        [B, N, D]      patch_embedding, tokens in (t, h, w) order
    x   = m.blocks[i](x, ctx, per_token(e0), m.rope(latents))   for each block (`run_blocks` yields them)
    v   = head(m, x, e, grid)            [B, C, T, H, W]  scale_shift_table + e, norm_out, proj_out, unpatchify

Layout is diffusers': latents [B, C, T, H, W] (the multi-view canvas concatenates views
along W). Flow time u ∈ [0, 1] per sample and latent frame (u = 0 clean context); the
time embedding sees 1000·u as Wan's does.
"""

from __future__ import annotations

from collections.abc import Iterator

import torch

__all__ = [
    "MISSING_KEY_BIAS",
    "head",
    "key_bias_of_views",
    "mask_missing_views",
    "patch_embed",
    "per_token",
    "run_blocks",
    "text_context",
    "time_embedding",
    "time_projection",
]

MISSING_KEY_BIAS = -1e9  # logit bias of a missing-view key (tau0_jax.models.action_dit.MISSING_KEY_BIAS)
Grid = tuple[int, int, int]


def time_embedding(m, u: torch.Tensor) -> torch.Tensor:
    """u [B, T] flow time -> e [B, T, D] (in the time embedder's dtype, fp32 under diffusers)."""
    ce = m.condition_embedder
    b, t = u.shape
    sinusoid = ce.timesteps_proj((1000.0 * u.float()).flatten())  # [B·T, freq_dim], cos first
    weight_dtype = ce.time_embedder.linear_1.weight.dtype
    return ce.time_embedder(sinusoid.to(weight_dtype)).unflatten(0, (b, t))


def time_projection(m, e: torch.Tensor) -> torch.Tensor:
    """e [B, T, D] -> e0 [B, T, 6, D]: the six AdaLN chunks of every block."""
    ce = m.condition_embedder
    return ce.time_proj(ce.act_fn(e).to(ce.time_proj.weight.dtype)).unflatten(-1, (6, -1))


def text_context(m, text: torch.Tensor, text_len: int) -> torch.Tensor:
    """text [B, L, text_dim] umT5 embeddings -> context [B, text_len, D]. Wan zero-pads the
    text to `text_len` rows and attends to all of them; so do we."""
    _b, length, _ = text.shape
    if length > text_len:
        raise ValueError(f"text has {length} tokens (shape {tuple(text.shape)}), more than text_len={text_len}")
    embedder = m.condition_embedder.text_embedder
    padded = torch.nn.functional.pad(text, (0, 0, 0, text_len - length))
    return embedder(padded.to(embedder.linear_1.weight.dtype))


def patch_embed(m, latents: torch.Tensor) -> tuple[torch.Tensor, Grid]:
    """latents [B, C, T, H, W] -> (x [B, N, D], grid (Tp, Hp, Wp))."""
    if latents.ndim != 5 or latents.shape[1] != m.config.in_channels:
        raise ValueError(f"latents must be [B, C={m.config.in_channels}, T, H, W], got {tuple(latents.shape)}")
    x = m.patch_embedding(latents.to(m.patch_embedding.weight.dtype))
    grid = tuple(x.shape[2:])
    return x.flatten(2).transpose(1, 2).contiguous(), grid


def per_token(e: torch.Tensor, grid: Grid) -> torch.Tensor:
    """Per-latent-frame [B, Tp, ...] -> per-token [B, N, ...] (each frame's Hp·Wp tokens)."""
    tp, hp, wp = grid
    return e.unsqueeze(2).expand(e.shape[0], tp, hp * wp, *e.shape[2:]).flatten(1, 2)


def run_blocks(m, x: torch.Tensor, context, e0: torch.Tensor, rope, grid: Grid) -> Iterator[torch.Tensor]:
    """Yield every block's output hidden states [B, N, D]. `context` is one [B, L, D] tensor
    for all blocks or a list with one per block (the reward head's per-layer features)."""
    e0_tokens = per_token(e0, grid)  # [B, N, 6, D], what diffusers' Wan2.2 TI2V path feeds its blocks
    for i, block in enumerate(m.blocks):
        x = block(x, context[i] if isinstance(context, (list, tuple)) else context, e0_tokens, rope)
        yield x


def head(m, x: torch.Tensor, e: torch.Tensor, grid: Grid) -> torch.Tensor:
    """x [B, N, D], e [B, Tp, D] -> velocity [B, C, T, H, W] (fp32)."""
    b = x.shape[0]
    mod = m.scale_shift_table.unsqueeze(0) + per_token(e, grid).unsqueeze(2)  # [B, N, 2, D]
    shift, scale = mod[:, :, 0], mod[:, :, 1]
    h = (m.norm_out(x.float()) * (1 + scale) + shift).type_as(x)
    out = m.proj_out(h)
    pt, ph, pw = m.config.patch_size
    tp, hp, wp = grid
    out = out.reshape(b, tp, hp, wp, pt, ph, pw, -1).permute(0, 7, 1, 4, 2, 5, 3, 6)
    return out.flatten(6, 7).flatten(4, 5).flatten(2, 3).float()


def mask_missing_views(latents: torch.Tensor, view_mask: torch.Tensor | None) -> torch.Tensor:
    """Zero the canvas columns of absent views: latents [B, C, T, H, V·W], view_mask [B, V]."""
    if view_mask is None:
        return latents
    b, v = view_mask.shape
    if latents.shape[0] != b or latents.shape[-1] % v:
        raise ValueError(f"view_mask [B, V] = {tuple(view_mask.shape)} does not fit latents {tuple(latents.shape)}")
    columns = (view_mask > 0).repeat_interleave(latents.shape[-1] // v, dim=1)  # [B, V·W]
    return torch.where(columns[:, None, None, None, :], latents, 0.0)


def key_bias_of_views(view_mask: torch.Tensor | None, grid: Grid) -> torch.Tensor | None:
    """[B, N] key bias of the canvas tokens: 0 for present views, MISSING_KEY_BIAS otherwise."""
    if view_mask is None:
        return None
    tp, hp, wp = grid
    b, v = view_mask.shape
    present = (view_mask > 0).repeat_interleave(wp // v, dim=1)  # [B, Wp]
    present = present[:, None, None, :].expand(b, tp, hp, wp).reshape(b, tp * hp * wp)
    return torch.zeros(present.shape, device=view_mask.device).masked_fill(~present, MISSING_KEY_BIAS)
