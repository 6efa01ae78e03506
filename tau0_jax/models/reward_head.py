"""The ACVS reward head: a miniature Wan DiT that denoises the dense reward trajectory.

Paper §5 (Eq. of L_ACVS): g^r_φ(r̃, u_r, h) predicts the flow velocity v_r = ε − r of the
noised reward trajectory r̃ = (1 − u_r)·r + u_r·ε ∈ R^{H_a}, reading the action-conditioned
video features h. It is built from the Wan pieces themselves (`tau0_jax.models.wan`), on a
small `WanConfig` derived by `dit_config`:

    tokens  x = patch_embed(r̃)               [B, H_a, W]   one token per reward step (patch 1×1×1, 1 channel)
    time    e = time_embedding(u_r), e0 = time_projection(e)   its own embedding of u_r (1000·u_r sinusoid)
    RoPE    Wan's 3D RoPE on the grid (H_a, 1, 1): the step index is the "time" axis
    layer i = Wan block: modulated self-attention over the H_a tokens, cross-attention to
              h_i = text_embedding(standardize(output of video block read_blocks[i]))  [B, N, W],
              modulated FFN
    out     v̂_r = head(x, e)                 [B, H_a]      (zero-initialised, so v̂_r = 0 at init)

In the parameter tree, `text_embedding_0/2` is therefore the adapter from the (LayerNorm-
standardised, parameter-free) video hidden states of width D to the head's width W; it is
shared by all reward layers, while each layer has its own cross-attention K/V projections.
"""

from __future__ import annotations

import dataclasses
import itertools

import jax
import jax.numpy as jnp

from tau0_jax.configs import ACVSConfig, ConfigError, WanConfig
from tau0_jax.models import params as P
from tau0_jax.models import wan
from tau0_jax.models.layers import dtype_of

__all__ = ["check_read_blocks", "dit_config", "forward", "init_boxed", "init_params"]


def check_read_blocks(cfg: ACVSConfig) -> tuple[int, ...]:
    """The video blocks the reward head reads: strictly increasing, within the backbone."""
    blocks = tuple(cfg.reward.read_blocks)
    n = cfg.video.num_layers
    if not blocks or any(b < 0 or b >= n for b in blocks) or any(a >= b for a, b in itertools.pairwise(blocks)):
        raise ConfigError(
            f"ACVSConfig.reward.read_blocks={blocks} must be a non-empty, strictly "
            f"increasing tuple of video block indices in [0, {n}) (video.num_layers={n})"
        )
    return blocks


def dit_config(cfg: ACVSConfig) -> WanConfig:
    """The reward head as a WanConfig: width `reward.width`, one layer per read block, one
    input/output channel per reward step; dtype, attention kernel and remat follow the video."""
    r = cfg.reward
    if r.num_heads < 1 or r.width % r.num_heads:
        raise ConfigError(f"ACVSConfig.reward.width={r.width} must be divisible by reward.num_heads={r.num_heads}")
    return dataclasses.replace(
        cfg.video,
        patch_size=(1, 1, 1),
        num_attention_heads=r.num_heads,
        attention_head_dim=r.width // r.num_heads,
        in_channels=1,
        out_channels=1,
        text_dim=cfg.video.dim,  # the adapter's input: video hidden states
        freq_dim=r.freq_dim,
        ffn_dim=r.ffn_dim,
        num_layers=len(check_read_blocks(cfg)),
        eps=r.eps,
        text_len=1,  # unused: the cross-attention context is the video features
    )


def init_boxed(cfg: ACVSConfig, rng: jax.Array):
    return wan.init_boxed(dit_config(cfg), rng)


def init_params(cfg: ACVSConfig, rng: jax.Array):
    return P.unbox(init_boxed(cfg, rng))


def forward(cfg: ACVSConfig, params, rewards_noisy: jax.Array, u_r: jax.Array, features: jax.Array) -> jax.Array:
    """Reward velocity v̂_r [B, H_a] (fp32).

    rewards_noisy [B, H_a]: r̃ at flow time u_r [B]; features [R, B, N, D]: the output hidden
    states of video blocks `cfg.reward.read_blocks` (R of them), as `acvs.backbone` returns.
    """
    rcfg = dit_config(cfg)
    b, horizon = rewards_noisy.shape
    if horizon != cfg.action_horizon or tuple(u_r.shape) != (b,):
        raise ValueError(
            f"reward head: rewards_noisy must be [B, H_a={cfg.action_horizon}] and u_r [B], "
            f"got {tuple(rewards_noisy.shape)} and {tuple(u_r.shape)}"
        )
    if (
        features.ndim != 4
        or features.shape[0] != rcfg.num_layers
        or features.shape[1] != b
        or features.shape[3] != cfg.video.dim
    ):
        raise ValueError(
            f"reward head: features must be [R={rcfg.num_layers}, B={b}, N, D={cfg.video.dim}], "
            f"got {tuple(features.shape)}"
        )
    u = jnp.broadcast_to(jnp.asarray(u_r, jnp.float32)[:, None], (b, horizon))  # one u_r per token "frame"
    e = wan.time_embedding(rcfg, params, u)  # [B, H_a, W]
    e0 = wan.time_projection(rcfg, params, e)  # [B, H_a, 6, W]
    x, grid = wan.patch_embed(rcfg, params, rewards_noisy.astype(jnp.float32)[:, :, None, None, None])
    rope = wan.rope_tables(rcfg, grid)  # grid = (H_a, 1, 1)
    # [R, B, N, W]: parameter-free standardisation, then the shared adapter MLP
    h = jax.nn.standardize(features.astype(jnp.float32), axis=-1, epsilon=cfg.reward.eps)
    contexts = wan.text_embedding(rcfg, params, h.astype(dtype_of(rcfg.dtype)))

    def body(x, layer):
        block_params, context = layer
        return wan.block(rcfg, block_params, x, e0, context, rope, grid), None

    x, _ = wan.scan_blocks(rcfg, body, x, (params["blocks"], contexts))
    return wan.head(rcfg, params, x, e, grid).reshape(b, horizon)
