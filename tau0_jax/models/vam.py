"""The Video Action Model (paper §4, docs/design.md "Video Action Model"): Wan video branch + action DiT branch.

    (v̂_z, v̂_a) = forward(latents, u_z, text, ã, u_a, state, state_mask)

One lax.scan over the zipped stacked params of both branches; at block i

    x ← wan.block_i(x, e0(u_z), text)                      video tokens [B, N, D_v]
    y ← action_block_i(y, e0_a(u_a), K/V = proj_i(x))     action tokens [B, C, 1+H, D_a]

so the action branch cross-attends to video block i's *output* hidden states (all views,
context + future tokens). The coupling is one-way (video never reads actions), which is
what makes the action-only K/V cache of `tau0_jax.inference.vam` exact.

Missing views: with `view_mask` [B, V] the canvas columns of absent views are zeroed on
input and excluded as cross-attention keys of the action branch (Wan's own attention is
left as Wan has it; their video loss is masked in `tau0_jax.tasks.losses.vam_loss`).

Params: {"video": exactly wan.init_params(cfg.video) (Wan weights drop in),
         "action": action_dit.init_params(cfg.action, num_layers=L, context_dim=D_v)}.
"""

from __future__ import annotations

from typing import Any, NamedTuple

import jax
import jax.numpy as jnp
from flax import struct

from tau0_jax.configs import VAMConfig
from tau0_jax.models import action_dit, canvas, wan
from tau0_jax.models import params as P
from tau0_jax.models.action_dit import ActionInputError

__all__ = [
    "VAM",
    "ActionInputError",
    "ActionKV",
    "TextKV",
    "action_kv_flops",
    "action_step_flops",
    "forward",
    "forward_candidates",
    "forward_flops",
    "init_boxed",
    "init_params",
    "key_bias_of_views",
    "mask_missing_views",
    "text_cache",
    "video_pass",
]


@struct.dataclass
class VAM:
    """A VAM's config and params, which always travel together: a pytree whose leaves are the
    params and whose static part is the config, so a jitted function of a `VAM` compiles once
    per config."""

    cfg: VAMConfig = struct.field(pytree_node=False)
    params: Any = None


class TextKV(NamedTuple):
    """Per-block text cross-attention K/V of the video branch, computed once per query."""

    k: jax.Array  # [L, B, Lt, D_v]
    v: jax.Array  # [L, B, Lt, D_v]
    bias: jax.Array | None  # [Lt] logit bias of the folded padding key (wan.text_context)


class ActionKV(NamedTuple):
    """Per-block action cross-attention K/V of one video pass (the action-only cache)."""

    k: jax.Array  # [L, B, N, D_a]
    v: jax.Array  # [L, B, N, D_a]
    key_bias: jax.Array | None  # [B, N]: 0 for present-view tokens, MISSING_KEY_BIAS otherwise


def init_boxed(cfg: VAMConfig, rng: jax.Array):
    r_video, r_action = jax.random.split(rng)
    return {
        "video": wan.init_boxed(cfg.video, r_video),
        "action": action_dit.init_boxed(
            cfg.action, r_action, num_layers=cfg.video.num_layers, context_dim=cfg.video.dim
        ),
    }


def init_params(cfg: VAMConfig, rng: jax.Array):
    return P.unbox(init_boxed(cfg, rng))


# ----------------------------------------------------------------------------------------
# Missing views
# ----------------------------------------------------------------------------------------


def mask_missing_views(latents, view_mask):
    """Zero the canvas columns of absent views: latents [B, T, H, V·W, C], view_mask [B, V]."""
    if view_mask is None:
        return latents
    views = canvas.canvas_to_views(latents, view_mask.shape[1])  # [B, V, T, H, W, C]
    views = jnp.where(view_mask[:, :, None, None, None, None] > 0, views, 0.0).astype(latents.dtype)
    return canvas.views_to_canvas(views)


def key_bias_of_views(view_mask, grid):
    """[B, N] cross-attention key bias: 0 on tokens of present views, MISSING_KEY_BIAS elsewhere."""
    if view_mask is None:
        return None
    present = canvas.token_view_mask(view_mask, grid, view_mask.shape[1]) > 0
    return jnp.where(present, 0.0, action_dit.MISSING_KEY_BIAS).astype(jnp.float32)


# ----------------------------------------------------------------------------------------
# Pieces
# ----------------------------------------------------------------------------------------


def text_cache(cfg: VAMConfig, params, text) -> TextKV:
    """Text embedding MLP and every video block's text K/V: once per query (paper App.: 220→180 ms)."""
    context, bias = wan.text_context(cfg.video, params["video"], text)
    k, v = wan.text_kv(cfg.video, params["video"], context)
    return TextKV(k, v, bias)


def _check(cfg: VAMConfig, latents, u_z, text, view_mask):
    wan.check_inputs(cfg.video, latents, u_z, text)
    if view_mask is not None and (view_mask.ndim != 2 or view_mask.shape[0] != latents.shape[0]):
        raise ValueError(f"view_mask must be [B, V] for latents {tuple(latents.shape)}, got {tuple(view_mask.shape)}")


def _video_stem(cfg: VAMConfig, params, latents, u_z, view_mask):
    vp = params["video"]
    e = wan.time_embedding(cfg.video, vp, u_z)  # [B, T, D]
    e0 = wan.time_projection(cfg.video, vp, e)  # [B, T, 6, D]
    x, grid = wan.patch_embed(cfg.video, vp, mask_missing_views(latents, view_mask))
    return x, e, e0, grid, wan.rope_tables(cfg.video, grid)


def forward_candidates(
    cfg: VAMConfig,
    params,
    latents,
    u_z,
    text,
    actions_noisy,
    u_a,
    state,
    state_mask,
    *,
    view_mask=None,
    text_kv: TextKV | None = None,
    identity=None,
):
    """The interleaved joint pass with C action candidates per sample sharing the video.

    latents [B, T, H, V·W, C] (context frames clean, u_z = 0), u_z [B, T], text [B, L, Dt],
    actions_noisy [B, C, H_a, A], u_a [B, C], state / state_mask [B, S] (or [B, C, S]),
    view_mask [B, V]; identity [L, C] or None: per block, candidates whose action
    self-attention map is the identity (ACG). Returns (v̂_z [B, T, H, V·W, C],
    v̂_a [B, C, H_a, A]), fp32. `text_kv` skips the text side.
    """
    _check(cfg, latents, u_z, text, view_mask)
    action_dit.check_inputs(cfg.action, actions_noisy, u_a, state, state_mask)
    ap = params["action"]
    text_kv = text_cache(cfg, params, text) if text_kv is None else text_kv
    x, e, e0, grid, rope = _video_stem(cfg, params, latents, u_z, view_mask)
    key_bias = key_bias_of_views(view_mask, grid)
    y, e_a, e0_a = action_dit.embed(cfg.action, ap, actions_noisy, u_a, state, state_mask)
    rope_a = action_dit.rope_table(cfg.action)

    def body(carry, xs):
        x, y = carry
        video_block, action_block, tk, tv = xs[:4]
        ident = xs[4] if identity is not None else None
        x = wan.block(cfg.video, video_block, x, e0, None, rope, grid, text_kv=(tk, tv), text_bias=text_kv.bias)
        k, v = action_dit.block_kv(cfg.action, action_block, x)
        y = action_dit.block(cfg.action, action_block, y, e0_a, rope_a, k, v, key_bias, identity=ident)
        return (x, y), None

    xs = (params["video"]["blocks"], ap["blocks"], text_kv.k, text_kv.v)
    if identity is not None:
        xs = (*xs, jnp.asarray(identity, jnp.float32))
    (x, y), _ = wan.scan_blocks(cfg.video, body, (x, y), xs)
    return wan.head(cfg.video, params["video"], x, e, grid), action_dit.head(cfg.action, ap, y, e_a)


def forward(
    cfg: VAMConfig,
    params,
    latents,
    u_z,
    text,
    actions_noisy,
    u_a,
    state,
    state_mask,
    *,
    view_mask=None,
    text_kv: TextKV | None = None,
):
    """(v̂_z [B, T, H, W, C], v̂_a [B, H_a, A]) of paper Eq. 2, L_VAM in one interleaved pass.

    latents [B, T, H, W, C] (W = V·W_view canvas), u_z [B, T] (0 on context frames),
    text [B, L, text_dim], actions_noisy [B, H_a, A], u_a [B], state / state_mask [B, S],
    view_mask [B, V] optional. Raises ActionInputError for action/state inputs that do not
    match cfg.action (and when state_mask is missing)."""
    if actions_noisy.ndim != 3:
        raise ActionInputError(f"actions_noisy must be [B, H_a, A], got shape {tuple(actions_noisy.shape)}")
    if u_a.ndim != 1:
        raise ActionInputError(f"u_a must be [B], got shape {tuple(u_a.shape)}")
    v_z, v_a = forward_candidates(
        cfg,
        params,
        latents,
        u_z,
        text,
        actions_noisy[:, None],
        u_a[:, None],
        state,
        state_mask,
        view_mask=view_mask,
        text_kv=text_kv,
    )
    return v_z, v_a[:, 0]


def video_pass(
    cfg: VAMConfig, params, latents, u_z, text, *, view_mask=None, text_kv: TextKV | None = None
) -> tuple[jax.Array, ActionKV]:
    """The video branch alone, returning (v̂_z, the per-block action cross-attention K/V).

    Same scan as `forward` without the action tokens; block i's K/V are projected from its
    output inside the scan (the [L, B, N, D_v] hidden states are never stored)."""
    _check(cfg, latents, u_z, text, view_mask)
    ap = params["action"]
    text_kv = text_cache(cfg, params, text) if text_kv is None else text_kv
    x, e, e0, grid, rope = _video_stem(cfg, params, latents, u_z, view_mask)

    def body(x, xs):
        video_block, action_block, tk, tv = xs
        x = wan.block(cfg.video, video_block, x, e0, None, rope, grid, text_kv=(tk, tv), text_bias=text_kv.bias)
        return x, action_dit.block_kv(cfg.action, action_block, x)

    x, (k, v) = jax.lax.scan(body, x, (params["video"]["blocks"], ap["blocks"], text_kv.k, text_kv.v))
    return wan.head(cfg.video, params["video"], x, e, grid), ActionKV(k, v, key_bias_of_views(view_mask, grid))


# ----------------------------------------------------------------------------------------
# Analytic FLOPs
# ----------------------------------------------------------------------------------------


def action_step_flops(cfg: VAMConfig, num_video_tokens: int, candidates: int = 1) -> float:
    """Matmul FLOPs of one action-branch evaluation from cached K/V, per sample:
    C·(1+H) tokens through L blocks (self q,k,v,o + attention, cross q,o + attention over
    N keys, FFN) and the head. 2 FLOPs per multiply-add."""
    a = cfg.action
    d, f, s, n = a.dim, a.ffn_dim, a.horizon + 1, num_video_tokens
    t = candidates * s
    per_block = (
        2 * t * d * 4 * d
        + candidates * 2 * 2 * s * s * d  # self-attn
        + 2 * t * d * 2 * d
        + 2 * 2 * t * n * d  # cross q, o + attention
        + 2 * t * d * f * 2
    )  # ffn
    embed = 2 * candidates * a.horizon * a.action_dim * d + 2 * 2 * a.state_dim * d
    out = 2 * candidates * a.horizon * d * a.action_dim
    return float(cfg.video.num_layers * per_block + embed + out)


def action_kv_flops(cfg: VAMConfig, num_video_tokens: int) -> float:
    """Matmul FLOPs of projecting every block's video hidden states to action K/V, per sample."""
    return float(cfg.video.num_layers * 2 * num_video_tokens * cfg.video.dim * 2 * cfg.action.dim)


def forward_flops(cfg: VAMConfig, num_video_tokens: int, text_tokens: int, candidates: int = 1) -> float:
    """Matmul FLOPs of one joint forward (video + action K/V + action tokens), per sample;
    `text_tokens` = attended text keys (L + 1 with Wan's folded padding, see wan.text_context)."""
    return (
        wan.forward_flops(cfg.video, num_video_tokens, text_tokens)
        + action_kv_flops(cfg, num_video_tokens)
        + action_step_flops(cfg, num_video_tokens, candidates)
    )
