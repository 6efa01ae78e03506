"""ACVS rollouts: imagine the future of N candidate action chunks and score them (paper §5-6).

For one observation (clean context latents, instruction) and N candidate chunks, the future
latents and the dense reward trajectory are denoised *jointly* with Euler steps on the grid
`flow.sampling_schedule(steps, cfg.sampling_shift)` (u_z on the future frames = u_r = u;
context frames stay clean at u = 0 and are never updated):

    (ẑ⁽ⁱ⁾, r̂⁽ⁱ⁾) = G_φ(o_{t−M:t}, p, ā⁽ⁱ⁾),      J⁽ⁱ⁾ = max_{0≤q<H_a} r̂⁽ⁱ⁾_{t+q}   (paper §6, LAR)

All N candidates run as one batch. What does not depend on the candidate or the step is
computed once per query: the text embedding and every block's text cross-attention K/V
(`wan.text_kv`), the patch embedding of the context frames, the RoPE tables, and ψ_D/ψ_6D
of the candidates (they do not depend on u). Per step only the time embedding (one row),
the conditioned modulation, the future patch embedding, the blocks, the head on the
future tokens and the reward head run. The context tokens still go through every block:
Wan's self-attention is bidirectional, so their hidden states depend on the future.

Every candidate starts from the *same* noise (common random numbers): rollouts differ
because the candidates differ, not because their noise does, and a batched rollout equals
the single rollouts of its candidates.
"""

from __future__ import annotations

import functools
from typing import cast

import jax
import jax.numpy as jnp

from tau0_jax.configs import ACVSConfig
from tau0_jax.models import acvs as acvs_model
from tau0_jax.models import reward_head, wan
from tau0_jax.models.vam import mask_missing_views
from tau0_jax.tasks import flow

__all__ = ["rollout", "rollout_noise", "rollout_value"]

# What the model functions return, for `cast`: flax types Module.apply as maybe returning
# (out, variables), which it does only when called with `mutable`.
_Arrays = tuple[jax.Array, jax.Array]


def _check(cfg: ACVSConfig, context_latents, text, candidates, candidate_mask, view_mask) -> None:
    if context_latents.ndim != 4 or context_latents.shape[0] != cfg.n_context:
        raise ValueError(
            f"context_latents must be one observation [n_context={cfg.n_context}, H, W, C] "
            f"(pass context_latents[b] for a batch), got shape {tuple(context_latents.shape)}"
        )
    if text.ndim != 2 or text.shape[1] != cfg.video.text_dim:
        raise ValueError(
            f"text must be one instruction [L, text_dim={cfg.video.text_dim}], got shape {tuple(text.shape)}"
        )
    if candidates.ndim != 3 or tuple(candidates.shape[1:]) != (cfg.action_horizon, cfg.action_dim):
        raise ValueError(
            f"candidates must be [N, H_a={cfg.action_horizon}, A={cfg.action_dim}], got shape {tuple(candidates.shape)}"
        )
    if tuple(candidate_mask.shape) != tuple(candidates.shape):
        raise ValueError(
            f"candidate_mask must have the shape of candidates {tuple(candidates.shape)}, "
            f"got {tuple(candidate_mask.shape)}"
        )
    if view_mask is not None and view_mask.ndim != 1:
        raise ValueError(f"view_mask must be [V] for one observation, got shape {tuple(view_mask.shape)}")


def rollout_noise(cfg: ACVSConfig, rng: jax.Array, context_latents):
    """The starting noise of a rollout, shared by all candidates: (future [1, H_v, H, W, C],
    rewards [1, H_a]) for context_latents [n_context, H, W, C]."""
    r_z, r_r = jax.random.split(rng)
    _, h, w, c = context_latents.shape
    return (
        jax.random.normal(r_z, (1, cfg.future_frames, h, w, c), jnp.float32),
        jax.random.normal(r_r, (1, cfg.action_horizon), jnp.float32),
    )


@functools.partial(jax.jit, static_argnames=("cfg", "steps"))
def rollout(
    cfg: ACVSConfig,
    params,
    context_latents,
    text,
    candidates,
    candidate_mask,
    *,
    steps: int,
    rng: jax.Array,
    view_mask=None,
):
    """Imagined futures and rewards of N candidate chunks for one observation.

    context_latents [n_context, H, W, C] (clean canvas latents: M memory frames + current),
    text [L, text_dim], candidates / candidate_mask [N, H_a, A], view_mask [V] or None.
    Returns (future latents [N, H_v, H, W, C], rewards [N, H_a]), fp32. Deterministic given
    `rng`; `steps` Euler steps (static).
    """
    _check(cfg, context_latents, text, candidates, candidate_mask, view_mask)
    acvs_model.check_config(cfg)
    vcfg, video = cfg.video, params["video"]
    n, n_ctx, hv = candidates.shape[0], cfg.n_context, cfg.future_frames
    if view_mask is not None:
        context_latents = mask_missing_views(context_latents[None], view_mask[None])[0]
    many = lambda x: jnp.broadcast_to(x, (n, *x.shape[1:]))  # [1, ...] -> [N, ...] (shared, not recomputed)

    # once per query
    context, text_bias = wan.text_context(vcfg, video, text[None])  # [1, L', D]
    k, v = cast(_Arrays, wan.text_kv(vcfg, video, context))  # [layers, 1, L', D]
    text_kv = (jnp.broadcast_to(k, (k.shape[0], n, *k.shape[2:])), jnp.broadcast_to(v, (v.shape[0], n, *v.shape[2:])))
    x_context, (_, hp, wp) = cast(
        tuple[jax.Array, wan.Grid], wan.patch_embed(vcfg, video, context_latents[None])
    )  # [1, n_ctx·Hp·Wp, D]
    x_context = many(x_context)
    grid = (n_ctx + hv, hp, wp)
    future_grid = (hv, hp, wp)
    rope = wan.rope_tables(vcfg, grid)
    psi_d, psi_6d = cast(
        _Arrays, acvs_model.action_embedding(cfg, params, candidates, candidate_mask)
    )  # [N, H_v, D], [N, H_v, 6, D]
    is_future = jnp.arange(n_ctx + hv) >= n_ctx

    def velocity(state, u):
        future, rewards = state  # [N, H_v, H, W, C], [N, H_a]
        u_frames = jnp.where(is_future, u, 0.0)[None]  # [1, T]
        e = wan.time_embedding(vcfg, video, u_frames)  # [1, T, D]: one row for every candidate
        e, e0 = acvs_model.condition(cfg, params, many(e), psi_d, psi_6d)
        x_future, _ = wan.patch_embed(vcfg, video, future)
        x = jnp.concatenate([x_context, x_future], axis=1)
        x, features = cast(
            _Arrays, acvs_model.backbone(cfg, params, x, e0, None, rope, grid, text_bias=text_bias, text_kv=text_kv)
        )
        v_z = wan.head(vcfg, video, x[:, x_context.shape[1] :], e[:, n_ctx:], future_grid)
        v_r = reward_head.forward(cfg, params["reward_head"], rewards, jnp.full((n,), u, jnp.float32), features)
        return v_z, v_r

    z_noise, r_noise = rollout_noise(cfg, rng, context_latents)  # shared by all candidates
    if view_mask is not None:
        z_noise = mask_missing_views(z_noise, view_mask[None])
    init = (many(z_noise), many(r_noise))
    future, rewards = flow.euler_sample(velocity, init, flow.sampling_schedule(steps, cfg.sampling_shift))
    if view_mask is not None:
        future = mask_missing_views(future, many(view_mask[None]))
    return future, rewards


def rollout_value(rewards: jax.Array) -> jax.Array:
    """J = max over the horizon of the predicted reward (paper §6): [N, H_a] -> [N]."""
    if rewards.ndim < 1:
        raise ValueError(f"rewards must be [..., H_a], got shape {tuple(rewards.shape)}")
    return jnp.max(rewards, axis=-1)
