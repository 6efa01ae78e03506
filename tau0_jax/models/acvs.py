"""The Action-Conditioned Video Simulator (paper §5), as pure functions.

Design: docs/design.md ("Action-Conditioned Video Simulator"); equations: docs/architecture.md.

ACVS = the Wan backbone (no action branch) + the Cosmos-style action conditioning + a
dense reward head:

    G_φ(o_{t−M:t}, p, ā_{t:t+H_a−1}) -> (ẑ_{t+1:t+H_v}, r̂_{t:t+H_a−1})

Latent frames: the first `cfg.n_context` (M memory + current) are clean context (u = 0);
the next H_v are the noised future. The action chunk [B, H_a, A] is cut into H_v blocks of
k = H_a / H_v consecutive actions; block ℓ (with its action mask, values zeroed where the
mask is 0, so a missing dim is not a zero that looks like an action) is flattened to
b_ℓ ∈ R^{2·k·A} and drives future frame ℓ (paper Eq. of c^a_ℓ, m^a_ℓ):

    e'_ℓ  = e_ℓ + ψ_D(b_ℓ)                               time embedding      [B, T, D]
    e0'_ℓ = time_projection(e'_ℓ) + ψ_6D(b_ℓ)            AdaLN modulation    [B, T, 6, D]

Both are per latent frame, so Wan's block/head broadcast them over that frame's spatial
tokens and every camera view of the canvas; context frames get no action term (their e, e0
are exactly Wan's). ψ_D, ψ_6D are Linear -> GELU -> Linear with zero-initialised last
layers, so at initialisation ACVS's video velocity equals `wan.forward` exactly.

The reward head (`reward_head.py`) reads the output hidden states of the video blocks
`cfg.reward.read_blocks`, taken from the same layer scan (the scan is cut into segments at
those blocks), and predicts the reward velocity at its own flow time u_r.

Params: {"video": the Wan tree (Wan weights drop in), "action_cond": {psi_d_0, psi_d_2,
psi_6d_0, psi_6d_2}, "reward_head": a small Wan tree (see reward_head.py)}.
"""

from __future__ import annotations

from typing import Any

import jax
import jax.numpy as jnp
from flax import linen as nn
from flax import struct

from tau0_jax.configs import ACVSConfig, ConfigError
from tau0_jax.models import params as P
from tau0_jax.models import reward_head, wan
from tau0_jax.models.layers import Dense, apply_params, dtype_of
from tau0_jax.models.vam import mask_missing_views

__all__ = [
    "ACVS",
    "action_blocks",
    "action_embedding",
    "backbone",
    "check_config",
    "check_inputs",
    "condition",
    "conditioning",
    "forward",
    "init_boxed",
    "init_params",
]


@struct.dataclass
class ACVS:
    """An ACVS's config and params, travelling together (a pytree: params are the leaves, the
    config is static), as `tau0_jax.models.vam.VAM` does for VAM."""

    cfg: ACVSConfig = struct.field(pytree_node=False)
    params: Any = None


class ActionConditioning(nn.Module):
    """ψ_D: b -> D (added to e) and ψ_6D: b -> 6·D (added to e0); fp32 like Wan's time path."""

    cfg: ACVSConfig

    @nn.compact
    def __call__(self, blocks):  # blocks [B, H_v, 2·k·A]
        cfg = self.cfg
        d, pd = cfg.video.dim, dtype_of(cfg.video.param_dtype)
        zeros = nn.initializers.zeros

        def mlp(hidden, out, prefix):
            h = Dense(hidden, ("action", "mlp"), jnp.float32, pd, name=f"{prefix}_0")(blocks)
            h = jax.nn.gelu(h, approximate=True)
            return Dense(out, ("mlp", "embed"), jnp.float32, pd, kernel_init=zeros, name=f"{prefix}_2")(h)

        psi_d = mlp(cfg.psi_d_hidden, d, "psi_d")  # [B, H_v, D]
        psi_6d = mlp(cfg.psi_6d_hidden, 6 * d, "psi_6d").reshape(*blocks.shape[:-1], 6, d)  # [B, H_v, 6, D]
        return psi_d, psi_6d


def check_config(cfg: ACVSConfig) -> None:
    """Raise ConfigError for geometry the model cannot take (named numbers in the message)."""
    _ = cfg.actions_per_frame  # raises ConfigError unless H_a divides into H_v frames
    reward_head.check_read_blocks(cfg)
    if cfg.video.patch_size[0] != 1:
        raise ConfigError(
            f"ACVSConfig.video.patch_size={cfg.video.patch_size}: per-latent-frame action "
            "conditioning needs a temporal patch of 1"
        )
    if cfg.memory_frames < 0 or cfg.future_frames < 1:
        raise ConfigError(
            f"ACVSConfig: memory_frames={cfg.memory_frames} must be >= 0 and future_frames={cfg.future_frames} >= 1"
        )


def _block_features(cfg: ACVSConfig) -> int:
    return 2 * cfg.actions_per_frame * cfg.action_dim


def init_boxed(cfg: ACVSConfig, rng: jax.Array):
    """Params boxed with their logical axis names (works under jax.eval_shape)."""
    check_config(cfg)
    r_video, r_action, r_reward = jax.random.split(rng, 3)
    dummy = jnp.zeros((1, cfg.future_frames, _block_features(cfg)), jnp.float32)
    return {
        "video": wan.init_boxed(cfg.video, r_video),
        "action_cond": ActionConditioning(cfg).init(r_action, dummy)["params"],
        "reward_head": reward_head.init_boxed(cfg, r_reward),
    }


def init_params(cfg: ACVSConfig, rng: jax.Array):
    return P.unbox(init_boxed(cfg, rng))


# ----------------------------------------------------------------------------------------
# Action conditioning
# ----------------------------------------------------------------------------------------


def _check_actions(cfg: ACVSConfig, actions, action_mask) -> None:
    expected = (cfg.action_horizon, cfg.action_dim)
    if actions.ndim != 3 or tuple(actions.shape[1:]) != expected:
        raise ValueError(
            f"actions must be [B, H_a={cfg.action_horizon}, A={cfg.action_dim}], got shape {tuple(actions.shape)}"
        )
    if tuple(action_mask.shape) != tuple(actions.shape):
        raise ValueError(
            f"action_mask must have the shape of actions {tuple(actions.shape)}, got {tuple(action_mask.shape)}"
        )


def action_blocks(cfg: ACVSConfig, actions: jax.Array, action_mask: jax.Array) -> jax.Array:
    """[B, H_a, A] actions and mask -> [B, H_v, 2·k·A] per-future-frame blocks b_ℓ.

    Block ℓ holds actions ℓ·k .. (ℓ+1)·k − 1 (k = H_a / H_v): their values (zeroed where
    the mask is 0) flattened step-major, then the mask flattened the same way.
    """
    _check_actions(cfg, actions, action_mask)
    b, k = actions.shape[0], cfg.actions_per_frame
    mask = jnp.asarray(action_mask, jnp.float32)
    values = jnp.where(mask > 0, jnp.asarray(actions, jnp.float32), 0.0)
    per_frame = lambda x: x.reshape(b, cfg.future_frames, k * cfg.action_dim)
    return jnp.concatenate([per_frame(values), per_frame(mask)], axis=-1)


def action_embedding(cfg: ACVSConfig, params, actions: jax.Array, action_mask: jax.Array):
    """(ψ_D(b) [B, H_v, D], ψ_6D(b) [B, H_v, 6, D]) of the chunk's blocks (independent of u)."""
    blocks = action_blocks(cfg, actions, action_mask)
    return apply_params(ActionConditioning(cfg), params["action_cond"], blocks)


def condition(cfg: ACVSConfig, params, e: jax.Array, psi_d: jax.Array, psi_6d: jax.Array):
    """Unconditioned e [B, T, D] + action terms -> (e' [B, T, D], e0' [B, T, 6, D]).

    Future frames (the last H_v): e' = e + ψ_D, e0' = time_projection(e') + ψ_6D. Context
    frames: e' = e and e0' = time_projection(e) exactly (the action terms are padded with 0).
    """
    n_ctx = e.shape[1] - cfg.future_frames
    if n_ctx != cfg.n_context:
        raise ValueError(
            f"time embedding of shape {tuple(e.shape)} has {e.shape[1]} frames; ACVS takes "
            f"n_context + future_frames = {cfg.n_context} + {cfg.future_frames}"
        )
    pad = lambda x: jnp.pad(x, ((0, 0), (n_ctx, 0)) + ((0, 0),) * (x.ndim - 2))
    e = e + pad(psi_d)
    e0 = wan.time_projection(cfg.video, params["video"], e) + pad(psi_6d)
    return e, e0


def conditioning(cfg: ACVSConfig, params, u_z: jax.Array, actions: jax.Array, action_mask: jax.Array):
    """The per-frame (e' [B, T, D], e0' [B, T, 6, D]) that reach each frame's tokens."""
    e = wan.time_embedding(cfg.video, params["video"], u_z)
    psi_d, psi_6d = action_embedding(cfg, params, actions, action_mask)
    return condition(cfg, params, e, psi_d, psi_6d)


# ----------------------------------------------------------------------------------------
# Backbone with the reward head's read-out
# ----------------------------------------------------------------------------------------


def _segments(cfg: ACVSConfig) -> list[tuple[int, int, bool]]:
    """(start, stop, emit) layer ranges: each read block ends a segment whose output is read."""
    out, start = [], 0
    for b in reward_head.check_read_blocks(cfg):
        out.append((start, b + 1, True))
        start = b + 1
    if start < cfg.video.num_layers:
        out.append((start, cfg.video.num_layers, False))
    return out


def _layer_slice(tree, start: int, stop: int):
    """Layers [start, stop) of every leaf of a stacked-layers tree ([num_layers, ...] leaves)."""
    return jax.tree.map(lambda a: a[start:stop], tree)


def backbone(cfg: ACVSConfig, params, x, e0, context, rope, grid, *, text_bias=None, text_kv=None):
    """The Wan blocks over tokens x [B, N, D] with per-frame modulation e0 [B, T, 6, D].

    Cross-attention reads `context` [B, L, D], or the precomputed `text_kv` = (k, v), each
    [num_layers, B, L, D] (`wan.text_kv`). Returns (x [B, N, D] fp32, features [R, B, N, D]
    in cfg.video.dtype: the outputs of the blocks `cfg.reward.read_blocks`). The layer scan
    is split at the read blocks (a few `wan.scan_blocks` segments), so only those R hidden
    states are kept, never all num_layers of them.
    """
    vcfg, blocks = cfg.video, params["video"]["blocks"]
    features = []

    def body(x, layer):
        block_params, kv = layer
        return wan.block(vcfg, block_params, x, e0, context, rope, grid, text_kv=kv, text_bias=text_bias), None

    for start, stop, emit in _segments(cfg):
        layers = _layer_slice((blocks, text_kv), start, stop)  # text_kv None stays None
        x, _ = wan.scan_blocks(vcfg, body, x, layers)
        if emit:
            features.append(x.astype(dtype_of(vcfg.dtype)))
    return x, jnp.stack(features)


def check_inputs(cfg: ACVSConfig, latents, u_z, text, actions, action_mask, rewards_noisy, u_r) -> None:
    """Raise ValueError naming the shape for inputs the model cannot take."""
    wan.check_inputs(cfg.video, latents, u_z, text)
    b, t = latents.shape[:2]
    if t != cfg.num_frames:
        raise ValueError(
            f"latents {tuple(latents.shape)} have T={t} frames; ACVS takes n_context + "
            f"future_frames = {cfg.n_context} + {cfg.future_frames} = {cfg.num_frames}"
        )
    _check_actions(cfg, actions, action_mask)
    if actions.shape[0] != b:
        raise ValueError(f"actions {tuple(actions.shape)} and latents {tuple(latents.shape)} differ in batch")
    if tuple(rewards_noisy.shape) != (b, cfg.action_horizon) or tuple(u_r.shape) != (b,):
        raise ValueError(
            f"rewards_noisy must be [B={b}, H_a={cfg.action_horizon}] and u_r [B={b}], "
            f"got {tuple(rewards_noisy.shape)} and {tuple(u_r.shape)}"
        )


def forward(cfg: ACVSConfig, params, latents, u_z, text, actions, action_mask, rewards_noisy, u_r, *, view_mask=None):
    """(v̂_z [B, T, H, W, C], v̂_r [B, H_a]), both fp32.

    latents [B, T, H, W, C] (context frames clean, future frames noised at u_z [B, T], u = 0
    on context); text [B, L, text_dim]; actions, action_mask [B, H_a, A] (a clean condition);
    rewards_noisy [B, H_a] at reward flow time u_r [B]. With `view_mask` [B, V] the canvas
    columns of absent views are zeroed on input (`vam.mask_missing_views`).
    """
    check_config(cfg)
    check_inputs(cfg, latents, u_z, text, actions, action_mask, rewards_noisy, u_r)
    vcfg, video = cfg.video, params["video"]
    e, e0 = conditioning(cfg, params, u_z, actions, action_mask)
    context, text_bias = wan.text_context(vcfg, video, text)
    x, grid = wan.patch_embed(vcfg, video, mask_missing_views(latents, view_mask))
    rope = wan.rope_tables(vcfg, grid)
    x, features = backbone(cfg, params, x, e0, context, rope, grid, text_bias=text_bias)
    v_z = wan.head(vcfg, video, x, e, grid)
    v_r = reward_head.forward(cfg, params["reward_head"], rewards_noisy, u_r, features)
    return v_z, v_r
