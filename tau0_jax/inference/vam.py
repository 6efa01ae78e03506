"""VAM sampling: action-only (cached video K/V), rollout-enabled, future-conditioned.

Flow convention of `tau0_jax.tasks.flow`: integrate from u = 1 (noise) to u = 0 (data) with Euler
steps on the grid `flow.sampling_schedule(num_steps, shift)`.

(a) Action-only deployment (paper §4.3, appendix "Cross-Attention KV Cache"):
    one video pass over [clean context, pure-noise future] at u_z = [0 … 0, 1 … 1]; every
    block's action cross-attention K/V are projected from it once (`build_cache`) and reused
    at every action step. The video branch never reads the actions, so this equals running
    the full joint model at every step with the future held at that noise
    (`sample_actions_uncached`, the reference and the benchmark baseline).
    N candidates per query share the one cache: actions [B, N, H_a, A] attend to the same
    K/V [L, B, tokens, D] (broadcast, never repeated).
(b) Rollout-enabled: future latents and actions denoised jointly, one full pass per step.
(c) Future-conditioned (LAR): a given future (e.g. the best ACVS rollout) enters clean at
    u_z = 0 in one video pass; the action chunk is sampled from that cache as in (a).

The text side (embedding MLP + every block's text K/V) is computed once per query, and the
action self-attention runs with fused QKV weights (built once per query; the stored params
stay unfused). Every function is pure and jit-able; `num_steps` must be static.

    build_cache(cfg, params, context_latents, text, *, future_noise=None, future_latents=None,
                view_mask=None) -> ActionKV
    build_guided_cache(..., guidance=) -> GuidedCache  (text CFG: conditional + zero-length text)
    action_velocity_from_cache(cfg, params, cache, actions_noisy, u_a, state, state_mask) -> v̂_a
    sample_from_cache(cfg, params, cache, action_noise, state, state_mask, *, num_steps, shift,
                      action_mask, guidance=None) -> actions   (guidance: CFG / ACG per step)
    sample_actions(...)                    (a)
    sample_proposals(...)                  (a), also returning the (plain) cache for RCS
    sample_actions_uncached(...)           (a) without the cache: the reference / baseline
    sample_rollout(...)                    (b) -> (future latents, actions)
    sample_actions_future_conditioned(...) (c)
"""

from __future__ import annotations

from typing import cast

import jax
import jax.numpy as jnp

from tau0_jax.configs import GuidanceConfig, VAMConfig
from tau0_jax.inference import guidance as guidance_lib
from tau0_jax.inference.guidance import GuidedCache
from tau0_jax.models import action_dit
from tau0_jax.models import vam as vam_model
from tau0_jax.models.vam import ActionKV
from tau0_jax.tasks import flow

__all__ = [
    "GuidedCache",
    "action_velocity_from_cache",
    "build_cache",
    "build_guided_cache",
    "query_flops",
    "sample_actions",
    "sample_actions_future_conditioned",
    "sample_actions_uncached",
    "sample_from_cache",
    "sample_proposals",
    "sample_rollout",
]


def _check_context(cfg: VAMConfig, context_latents, future, name: str):
    if context_latents.ndim != 5 or context_latents.shape[1] != cfg.n_context:
        raise ValueError(
            f"context_latents must be [B, n_context={cfg.n_context}, H, W, C], got shape {tuple(context_latents.shape)}"
        )
    if future.ndim != 5 or future.shape[0] != context_latents.shape[0] or future.shape[2:] != context_latents.shape[2:]:
        raise ValueError(
            f"{name} must be [B, H_v, H, W, C] matching context_latents "
            f"{tuple(context_latents.shape)}, got shape {tuple(future.shape)}"
        )


def _joint_latents(cfg: VAMConfig, context_latents, future, u_future):
    """latents [B, n_ctx + H_v, ...] and u_z [B, T]: context at u = 0, the future at u_future."""
    b, hv = future.shape[:2]
    latents = jnp.concatenate([context_latents, future.astype(context_latents.dtype)], axis=1)
    u_z = jnp.concatenate(
        [jnp.zeros((b, cfg.n_context), jnp.float32), jnp.broadcast_to(jnp.asarray(u_future, jnp.float32), (b, hv))],
        axis=1,
    )
    return latents, u_z


def _mask_actions(x, action_mask):
    return x if action_mask is None else jnp.where(action_mask > 0, x, 0.0).astype(x.dtype)


def build_cache(
    cfg: VAMConfig, params, context_latents, text, *, future_noise=None, future_latents=None, view_mask=None
) -> ActionKV:
    """One video pass -> the action branch's per-block cross-attention K/V for the query.

    context_latents [B, n_context, H, W, C] clean; exactly one of
      future_noise   [B, H_v, H, W, C]: pure-noise future at u_z = 1 (action-only, mode a),
      future_latents [B, H_v, H, W, C]: a clean future condition at u_z = 0 (LAR, mode c).
    text [B, L, text_dim]; view_mask [B, V] optional. Returns ActionKV (k, v [L, B, N, D_a],
    key_bias [B, N] or None).
    """
    if (future_noise is None) == (future_latents is None):
        raise ValueError(
            "build_cache needs exactly one of future_noise (action-only) or future_latents (future-conditioned)"
        )
    future, u_future = (future_noise, 1.0) if future_latents is None else (future_latents, 0.0)
    _check_context(cfg, context_latents, future, "future_noise" if future_latents is None else "future_latents")
    latents, u_z = _joint_latents(cfg, context_latents, future, u_future)
    _, cache = vam_model.video_pass(cfg, params, latents, u_z, text, view_mask=view_mask)
    return cache


def build_guided_cache(
    cfg: VAMConfig, params, context_latents, text, *, future_noise, view_mask=None, guidance: GuidanceConfig | None
) -> GuidedCache:
    """`build_cache` (action-only) for guided sampling: text CFG runs the conditional and the
    zero-length-text video passes as one batched call (batch 2B); otherwise the plain cache."""
    guidance_lib.check(cfg, guidance)
    ctx, txt, fut, vm, doubled = guidance_lib.guided_context(guidance, context_latents, text, future_noise, view_mask)
    return GuidedCache(build_cache(cfg, params, ctx, txt, future_noise=fut, view_mask=vm), doubled)


def _as_guided(cache: ActionKV | GuidedCache) -> GuidedCache:
    return cache if isinstance(cache, GuidedCache) else GuidedCache(cache, False)


def _velocity(
    cfg: VAMConfig, fused_action_params, cache: ActionKV, actions_noisy, u_a, state, state_mask, identity=None
) -> jax.Array:
    b, c = actions_noisy.shape[:2]
    u_a = jnp.broadcast_to(jnp.asarray(u_a, jnp.float32), (b, c))
    # an array: flax types Module.apply as maybe returning (out, variables), which it does only with `mutable`
    return cast(
        jax.Array,
        action_dit.forward_from_kv(
            cfg.action,
            fused_action_params,
            (cache.k, cache.v),
            cache.key_bias,
            actions_noisy,
            u_a,
            state,
            state_mask,
            fused=True,
            identity=identity,
        ),
    )


def action_velocity_from_cache(
    cfg: VAMConfig, params, cache: ActionKV, actions_noisy, u_a, state, state_mask
) -> jax.Array:
    """The action vector field v̂_a for many (candidate, time, noise) evaluations against one
    cached video pass (what RCS scores, paper §6.1).

    cache: from `build_cache` (batch B); actions_noisy [B, C, H_a, A] (C evaluations per
    query, e.g. N candidates × K re-noisings flattened); u_a [B, C], [B, 1] or a scalar;
    state, state_mask [B, S]. Returns v̂_a [B, C, H_a, A] (fp32). The C evaluations share
    the cache's K/V (no copy per evaluation).
    """
    return _velocity(cfg, action_dit.fuse_qkv(params["action"]), cache, actions_noisy, u_a, state, state_mask)


def sample_from_cache(
    cfg: VAMConfig,
    params,
    cache: ActionKV | GuidedCache,
    action_noise,
    state,
    state_mask,
    *,
    num_steps: int = 10,
    shift: float = 1.0,
    action_mask=None,
    guidance: GuidanceConfig | None = None,
):
    """Euler-sample action chunks from pure noise against a fixed video cache.

    action_noise [B, N, H_a, A] (N candidates per query); action_mask broadcastable to it
    (dims the embodiment lacks stay 0, as in training); returns actions [B, N, H_a, A].
    `guidance` (CFG / ACG, `tau0_jax.inference.guidance`) guides every step's field; text
    CFG needs the cache of `build_guided_cache`. A plain guidance is the unguided path.
    """
    fused = action_dit.fuse_qkv(params["action"])  # once per query, outside the step loop
    guided = _as_guided(cache)

    def velocity(a, u):  # a plain guidance is one unguided evaluation (guidance.guided_inputs)
        return guidance_lib.guided_velocity(
            lambda kv, a2, s2, m2, ident: _velocity(cfg, fused, kv, a2, u, s2, m2, ident),
            cfg,
            guidance,
            guided,
            _mask_actions(a, action_mask),
            state,
            state_mask,
        )

    out = flow.euler_sample(
        velocity, _mask_actions(action_noise, action_mask), flow.sampling_schedule(num_steps, shift)
    )
    return _mask_actions(out, action_mask)


def sample_proposals(
    cfg: VAMConfig,
    params,
    context_latents,
    text,
    state,
    state_mask,
    action_noise,
    future_noise,
    *,
    num_steps: int = 10,
    shift: float = 1.0,
    view_mask=None,
    action_mask=None,
    guidance: GuidanceConfig | None = None,
) -> tuple[jax.Array, ActionKV]:
    """(a) keeping the cache: (actions [B, N, H_a, A], the plain conditional cache they were
    sampled against, what RCS scores with). `guidance`: CFG / ACG of every step (text CFG
    batches a second video pass in; the cache returned is still the conditional one)."""
    cache = build_guided_cache(
        cfg, params, context_latents, text, future_noise=future_noise, view_mask=view_mask, guidance=guidance
    )
    actions = sample_from_cache(
        cfg,
        params,
        cache,
        action_noise,
        state,
        state_mask,
        num_steps=num_steps,
        shift=shift,
        action_mask=action_mask,
        guidance=guidance,
    )
    return actions, guidance_lib.plain_cache(cache)


def sample_actions(
    cfg: VAMConfig,
    params,
    context_latents,
    text,
    state,
    state_mask,
    action_noise,
    future_noise,
    *,
    num_steps: int = 10,
    shift: float = 1.0,
    view_mask=None,
    action_mask=None,
    guidance: GuidanceConfig | None = None,
):
    """(a) Action-only: one video pass (clean context + pure-noise future), then `num_steps`
    action steps from the cache. action_noise [B, N, H_a, A] -> actions [B, N, H_a, A].
    `guidance`: CFG / ACG of every step (text CFG batches a second video pass in)."""
    return sample_proposals(
        cfg,
        params,
        context_latents,
        text,
        state,
        state_mask,
        action_noise,
        future_noise,
        num_steps=num_steps,
        shift=shift,
        view_mask=view_mask,
        action_mask=action_mask,
        guidance=guidance,
    )[0]


def sample_actions_future_conditioned(
    cfg: VAMConfig,
    params,
    context_latents,
    future_latents,
    text,
    state,
    state_mask,
    action_noise,
    *,
    num_steps: int = 10,
    shift: float = 1.0,
    view_mask=None,
    action_mask=None,
):
    """(c) Future-conditioned (LAR re-query): future_latents [B, H_v, H, W, C] enter clean
    (u_z = 0, the regime VAM is trained on); returns refined actions [B, N, H_a, A]."""
    cache = build_cache(cfg, params, context_latents, text, future_latents=future_latents, view_mask=view_mask)
    return sample_from_cache(
        cfg, params, cache, action_noise, state, state_mask, num_steps=num_steps, shift=shift, action_mask=action_mask
    )


def sample_actions_uncached(
    cfg: VAMConfig,
    params,
    context_latents,
    text,
    state,
    state_mask,
    action_noise,
    future_noise,
    *,
    num_steps: int = 10,
    shift: float = 1.0,
    view_mask=None,
    action_mask=None,
):
    """(a) without the cache: the full joint model (`vam.forward_candidates`) at every step,
    future held at pure noise. Same result as `sample_actions`; the benchmark's baseline.
    The text K/V are still computed once."""
    _check_context(cfg, context_latents, future_noise, "future_noise")
    latents, u_z = _joint_latents(cfg, context_latents, future_noise, 1.0)
    text_kv = vam_model.text_cache(cfg, params, text)
    b, n = action_noise.shape[:2]

    def velocity(a, u):
        _, v_a = vam_model.forward_candidates(
            cfg,
            params,
            latents,
            u_z,
            text,
            _mask_actions(a, action_mask),
            jnp.full((b, n), u, jnp.float32),
            state,
            state_mask,
            view_mask=view_mask,
            text_kv=text_kv,
        )
        return v_a

    out = flow.euler_sample(
        velocity, _mask_actions(action_noise, action_mask), flow.sampling_schedule(num_steps, shift)
    )
    return _mask_actions(out, action_mask)


def sample_rollout(
    cfg: VAMConfig,
    params,
    context_latents,
    text,
    state,
    state_mask,
    action_noise,
    future_noise,
    *,
    num_steps: int = 10,
    shift: float = 1.0,
    view_mask=None,
    action_mask=None,
    guidance: GuidanceConfig | None = None,
):
    """(b) Rollout-enabled: future latents and actions denoised jointly, u_z = u_a = u on the
    shared grid, context frames clean at u = 0 and rewritten clean every step.

    action_noise [B, H_a, A], future_noise [B, H_v, H, W, C] -> (future [B, H_v, H, W, C],
    actions [B, H_a, A]). Decode the future with the Wan VAE to see it. `guidance`: CFG / ACG
    of every step (`guidance.rollout_inputs`: text CFG doubles the batch and guides the
    video too; state CFG and ACG add a second action candidate to the one video pass).
    """
    _check_context(cfg, context_latents, future_noise, "future_noise")
    guidance_lib.check(cfg, guidance)
    nc = cfg.n_context
    text_kv = vam_model.text_cache(cfg, params, guidance_lib.guided_text(guidance, text))  # once per query

    def velocity(x, u):
        future, a = x
        latents, u_z = _joint_latents(cfg, context_latents, future, u)
        latents, u_z, text_b, a_b, s_b, m_b, vm_b, identity, combine = guidance_lib.rollout_inputs(
            cfg, guidance, latents, u_z, text, _mask_actions(a, action_mask), state, state_mask, view_mask
        )
        v_z, v_a = vam_model.forward_candidates(
            cfg,
            params,
            latents,
            u_z,
            text_b,
            a_b,
            jnp.full(a_b.shape[:2], u, jnp.float32),
            s_b,
            m_b,
            view_mask=vm_b,
            text_kv=text_kv,
            identity=identity,
        )
        v_z, v_a = combine(v_z, v_a)
        return v_z[:, nc:], v_a

    x0 = (vam_model.mask_missing_views(future_noise, view_mask), _mask_actions(action_noise, action_mask))
    future, actions = flow.euler_sample(velocity, x0, flow.sampling_schedule(num_steps, shift))
    return vam_model.mask_missing_views(future, view_mask), _mask_actions(actions, action_mask)


def query_flops(
    cfg: VAMConfig, num_video_tokens: int, text_tokens: int, *, num_steps: int, candidates: int = 1, cached: bool = True
) -> float:
    """Analytic matmul FLOPs of one action-only query per sample: with the cache one video
    pass (+ the action K/V projection) and `num_steps` action evaluations; without it
    `num_steps` full joint passes. The text K/V projection is counted in every video pass
    (the samplers compute it once per query; it is < 0.5% of a pass at the bench size)."""
    if cached:
        video = vam_model.forward_flops(cfg, num_video_tokens, text_tokens, candidates=0)
        return video + num_steps * vam_model.action_step_flops(cfg, num_video_tokens, candidates)
    return num_steps * vam_model.forward_flops(cfg, num_video_tokens, text_tokens, candidates)
