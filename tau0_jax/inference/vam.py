"""VAM sampling: action-only (cached video K/V), rollout-enabled, future-conditioned.

Flow convention of `tau0_jax.tasks.flow`: integrate from u = 1 (noise) to u = 0 (data) with
Euler steps on the grid `flow.sampling_schedule(num_steps, shift)`.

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

The model travels as one `tau0_jax.models.vam.VAM` (config + params) and the conditioning
as one `tau0_jax.base.Context` (context latents, text, state and its mask, view mask, action
mask [B, H_a, A]: the dims this embodiment lacks stay 0, as in training). The five samplers
share one signature:

    sampler(model, ctx, action_noise, future, *, num_steps=10, shift=1.0, guidance=None)

    sample_actions(...)                    (a) -> actions [B, N, H_a, A]
    sample_proposals(...)                  (a) -> (actions, the plain cache RCS scores with)
    sample_actions_uncached(...)           (a) without the cache: the reference / baseline
    sample_rollout(...)                    (b) -> (future latents, actions [B, H_a, A])
    sample_actions_future_conditioned(...) (c) `future` is the clean future condition

with action_noise [B, N, H_a, A] ([B, H_a, A] for the rollout), `future` [B, H_v, H, W, C]
(pure noise, or the clean future of (c)) and `guidance` CFG / ACG of every step
(`tau0_jax.inference.guidance`; (c) and the uncached reference take only a plain one). The
pieces they are made of:

    build_cache(model, ctx, *, future_noise=None, future_latents=None) -> ActionKV
    build_guided_cache(model, ctx, future_noise, guidance) -> GuidedCache   (text CFG: + zero-length text)
    action_velocity_from_cache(model, cache, ctx, actions_noisy, u_a) -> v̂_a
    sample_from_cache(model, cache, ctx, action_noise, *, num_steps, shift, guidance=None) -> actions
"""

from __future__ import annotations

from typing import cast

import jax
import jax.numpy as jnp

from tau0_jax.base.context import Context
from tau0_jax.configs import GuidanceConfig, VAMConfig
from tau0_jax.inference import guidance as guidance_lib
from tau0_jax.inference.guidance import GuidanceError, GuidedCache
from tau0_jax.models import action_dit
from tau0_jax.models import vam as vam_model
from tau0_jax.models.vam import VAM, ActionKV
from tau0_jax.tasks import flow

__all__ = [
    "VAM",
    "Context",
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


def _action_mask(ctx: Context, actions):
    """ctx.action_mask [B, H_a, A] laid out like `actions` ([B, N, H_a, A] or [B, H_a, A])."""
    m = ctx.action_mask
    return m if m is None or m.ndim == actions.ndim else jnp.expand_dims(m, 1)


def _mask_actions(x, action_mask):
    return x if action_mask is None else jnp.where(action_mask > 0, x, 0.0).astype(x.dtype)


def _integrate(velocity, action_noise, ctx: Context, num_steps: int, shift: float):
    """Euler from masked noise along `flow.sampling_schedule`; the lacking dims stay 0 throughout."""
    mask = _action_mask(ctx, action_noise)
    out = flow.euler_sample(
        lambda a, u: velocity(_mask_actions(a, mask), u),
        _mask_actions(action_noise, mask),
        flow.sampling_schedule(num_steps, shift),
    )
    return _mask_actions(out, mask)


def _refuse_guidance(guidance: GuidanceConfig | None, sampler: str) -> None:
    if guidance is not None and not guidance.is_plain:
        raise GuidanceError(f"{sampler} takes no guidance (got {guidance_lib.describe(guidance)})")


def build_cache(
    model: VAM, ctx: Context, *, future_noise=None, future_latents=None, future_time: float | jax.Array = 0.0
) -> ActionKV:
    """One video pass -> the action branch's per-block cross-attention K/V for the query.

    Exactly one of
      future_noise   [B, H_v, H, W, C]: pure-noise future at u_z = 1 (action-only, mode a),
      future_latents [B, H_v, H, W, C]: a future condition at u_z = future_time (mode c; 0, a
                     clean future, by default; the caller has noised it to that time).
    Returns ActionKV (k, v [L, B, N, D_a], key_bias [B, N] or None).
    """
    if (future_noise is None) == (future_latents is None):
        raise ValueError(
            "build_cache needs exactly one of future_noise (action-only) or future_latents (future-conditioned)"
        )
    future, u_future = (future_noise, 1.0) if future_latents is None else (future_latents, future_time)
    cfg = model.cfg
    _check_context(cfg, ctx.context_latents, future, "future_noise" if future_latents is None else "future_latents")
    latents, u_z = _joint_latents(cfg, ctx.context_latents, future, u_future)
    _, cache = vam_model.video_pass(cfg, model.params, latents, u_z, ctx.text, view_mask=ctx.view_mask)
    return cache


def build_guided_cache(model: VAM, ctx: Context, future_noise, guidance: GuidanceConfig | None) -> GuidedCache:
    """`build_cache` (action-only) for guided sampling: text CFG runs the conditional and the
    zero-length-text video passes as one batched call (batch 2B); otherwise the plain cache."""
    guidance_lib.check(model.cfg, guidance)
    latents, text, future, view_mask, doubled = guidance_lib.guided_context(
        guidance, ctx.context_latents, ctx.text, future_noise, ctx.view_mask
    )
    doubled_ctx = ctx._replace(context_latents=latents, text=text, view_mask=view_mask)
    return GuidedCache(build_cache(model, doubled_ctx, future_noise=future), doubled)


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


def action_velocity_from_cache(model: VAM, cache: ActionKV, ctx: Context, actions_noisy, u_a) -> jax.Array:
    """The action vector field v̂_a for many (candidate, time, noise) evaluations against one
    cached video pass (what RCS scores, paper §6.1).

    cache: from `build_cache` (batch B); actions_noisy [B, C, H_a, A] (C evaluations per
    query, e.g. N candidates × K re-noisings flattened); u_a [B, C], [B, 1] or a scalar;
    the state and its mask come from ctx. Returns v̂_a [B, C, H_a, A] (fp32). The C
    evaluations share the cache's K/V (no copy per evaluation).
    """
    fused = action_dit.fuse_qkv(model.params["action"])
    return _velocity(model.cfg, fused, cache, actions_noisy, u_a, ctx.state, ctx.state_mask)


def sample_from_cache(
    model: VAM,
    cache: ActionKV | GuidedCache,
    ctx: Context,
    action_noise,
    *,
    num_steps: int = 10,
    shift: float = 1.0,
    guidance: GuidanceConfig | None = None,
):
    """Euler-sample action chunks [B, N, H_a, A] from pure noise action_noise [B, N, H_a, A]
    against a fixed video cache. `guidance` (CFG / ACG) guides every step's field; text CFG
    needs the cache of `build_guided_cache`. A plain guidance is the unguided path."""
    cfg = model.cfg
    fused = action_dit.fuse_qkv(model.params["action"])  # once per query, outside the step loop
    guided = _as_guided(cache)

    def velocity(a, u):  # a plain guidance is one unguided evaluation (guidance.guided_inputs)
        return guidance_lib.guided_velocity(
            lambda kv, a2, s2, m2, ident: _velocity(cfg, fused, kv, a2, u, s2, m2, ident),
            cfg,
            guidance,
            guided,
            a,
            ctx.state,
            ctx.state_mask,
        )

    return _integrate(velocity, action_noise, ctx, num_steps, shift)


def sample_proposals(
    model: VAM, ctx: Context, action_noise, future, *, num_steps=10, shift=1.0, guidance: GuidanceConfig | None = None
) -> tuple[jax.Array, ActionKV]:
    """(a) keeping the cache: (actions [B, N, H_a, A], the plain conditional cache they were
    sampled against, what RCS scores with). With text CFG a second video pass is batched in;
    the cache returned is still the conditional one."""
    cache = build_guided_cache(model, ctx, future, guidance)
    actions = sample_from_cache(model, cache, ctx, action_noise, num_steps=num_steps, shift=shift, guidance=guidance)
    return actions, guidance_lib.plain_cache(cache)


def sample_actions(
    model: VAM, ctx: Context, action_noise, future, *, num_steps=10, shift=1.0, guidance: GuidanceConfig | None = None
):
    """(a) Action-only: one video pass (clean context + pure-noise future), then `num_steps`
    action steps from the cache. action_noise [B, N, H_a, A] -> actions [B, N, H_a, A]."""
    return sample_proposals(model, ctx, action_noise, future, num_steps=num_steps, shift=shift, guidance=guidance)[0]


def sample_actions_future_conditioned(
    model: VAM, ctx: Context, action_noise, future, *, num_steps=10, shift=1.0, guidance: GuidanceConfig | None = None
):
    """(c) Future-conditioned (LAR re-query): the clean future [B, H_v, H, W, C] enters at
    u_z = 0 (the regime VAM is trained on); returns refined actions [B, N, H_a, A]."""
    _refuse_guidance(guidance, "sample_actions_future_conditioned")
    cache = build_cache(model, ctx, future_latents=future)
    return sample_from_cache(model, cache, ctx, action_noise, num_steps=num_steps, shift=shift)


def sample_actions_uncached(
    model: VAM, ctx: Context, action_noise, future, *, num_steps=10, shift=1.0, guidance: GuidanceConfig | None = None
):
    """(a) without the cache: the full joint model (`vam.forward_candidates`) at every step,
    the future held at pure noise. Same result as `sample_actions`; the benchmark's baseline.
    The text K/V are still computed once."""
    _refuse_guidance(guidance, "sample_actions_uncached")
    cfg, params = model.cfg, model.params
    _check_context(cfg, ctx.context_latents, future, "future_noise")
    latents, u_z = _joint_latents(cfg, ctx.context_latents, future, 1.0)
    text_kv = vam_model.text_cache(cfg, params, ctx.text)
    b, n = action_noise.shape[:2]

    def velocity(a, u):
        u_a = jnp.full((b, n), u, jnp.float32)
        _, v_a = vam_model.forward_candidates(
            cfg,
            params,
            latents,
            u_z,
            ctx.text,
            a,
            u_a,
            ctx.state,
            ctx.state_mask,
            view_mask=ctx.view_mask,
            text_kv=text_kv,
        )
        return v_a

    return _integrate(velocity, action_noise, ctx, num_steps, shift)


def sample_rollout(
    model: VAM, ctx: Context, action_noise, future, *, num_steps=10, shift=1.0, guidance: GuidanceConfig | None = None
):
    """(b) Rollout-enabled: future latents and actions denoised jointly, u_z = u_a = u on the
    shared grid, context frames clean at u = 0 and rewritten clean every step.

    action_noise [B, H_a, A], future (noise) [B, H_v, H, W, C] -> (future [B, H_v, H, W, C],
    actions [B, H_a, A]). Decode the future with the Wan VAE to see it. `guidance`: CFG / ACG
    of every step (`guidance.rollout_inputs`: text CFG doubles the batch and guides the
    video too; state CFG and ACG add a second action candidate to the one video pass).
    """
    cfg, params = model.cfg, model.params
    _check_context(cfg, ctx.context_latents, future, "future_noise")
    guidance_lib.check(cfg, guidance)
    nc = cfg.n_context
    text_kv = vam_model.text_cache(cfg, params, guidance_lib.guided_text(guidance, ctx.text))  # once per query
    mask = _action_mask(ctx, action_noise)

    def velocity(x, u):
        future_u, a = x
        latents, u_z = _joint_latents(cfg, ctx.context_latents, future_u, u)
        latents, u_z, text_b, a_b, s_b, m_b, vm_b, identity, combine = guidance_lib.rollout_inputs(
            cfg, guidance, latents, u_z, ctx.text, _mask_actions(a, mask), ctx.state, ctx.state_mask, ctx.view_mask
        )
        u_a = jnp.full(a_b.shape[:2], u, jnp.float32)
        v_z, v_a = vam_model.forward_candidates(
            cfg, params, latents, u_z, text_b, a_b, u_a, s_b, m_b, view_mask=vm_b, text_kv=text_kv, identity=identity
        )
        v_z, v_a = combine(v_z, v_a)
        return v_z[:, nc:], v_a

    x0 = (vam_model.mask_missing_views(future, ctx.view_mask), _mask_actions(action_noise, mask))
    future_0, actions = flow.euler_sample(velocity, x0, flow.sampling_schedule(num_steps, shift))
    return vam_model.mask_missing_views(future_0, ctx.view_mask), _mask_actions(actions, mask)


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
