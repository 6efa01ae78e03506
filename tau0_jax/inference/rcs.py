"""Re-denoising Consistency Score (paper §6.1; docs/inference.md "RCS: re-denoising consistency score (paper §6.1)").

For a context C and candidate action chunks ā⁽ⁱ⁾ (i = 1..N), pick K flow times u_k and
noises ε_k, re-noise every candidate with the training process (tau0_jax.tasks.flow)

    x_ik = (1 − u_k)·ā⁽ⁱ⁾ + u_k·ε_k,

evaluate VAM's action vector field v̂_a(x_ik, u_k | C) and score

    S_RCS⁽ⁱ⁾ = −E⁽ⁱ⁾,   E⁽ⁱ⁾ = (1/K) Σ_k masked_mean_{h,a} (v̂_a(x_ik, u_k) − (ε_k − ā⁽ⁱ⁾))².

All candidates (and all contexts of a batch) share the same K times and noises, as
Diffusion Classifier does, so score differences come from the candidates, not the noise.
The video branch runs once per context (`tau0_jax.inference.vam.build_cache`: clean
context, pure-noise future at u_z = 1, the action-only regime) and the N·K evaluations
are one batched action-branch call against that cache.

Time grid (`grid`): "stratified" (default) draws u_k = F⁻¹((k + U_k)/K), U_k ~ U(0, 1),
where F is the CDF of the training action-time distribution `cfg.action.time`, so the K
times cover that distribution evenly; "midpoint" uses F⁻¹((k + ½)/K) (deterministic);
"iid" draws K plain training times; or pass `times` [K] explicitly.

Masked action dims (action_mask = 0: dims the embodiment lacks) enter as exactly 0, as in
training (tau0_jax.tasks.losses.vam_loss), and are excluded from the error.

Weighting (`weighting`, TTCConfig.rcs_weighting): "velocity" is the paper's estimator, the
plain mean over the K times of the velocity error e_k. "x0" weights time k by u_k²: the
velocity field implies a clean chunk x̂₀ = x − u·v̂ and ‖x̂₀ − ā‖² = u²·e_k, so it scores the
error in action space. The velocity error of a candidate at small u is ≈ ‖a − â₀‖²/u², so
with "velocity" the smallest sampled time dominates the mean and the draw of that time
dominates the ranking; "x0" removes the 1/u² (docs/inference.md, "RCS estimator").

Contrast (`contrast`, TTCConfig.rcs_contrast): "none" is the paper's score. "state" scores how
much the robot state explains the candidate, S⁽ⁱ⁾(C) − S⁽ⁱ⁾(C without the state): the
difference of two re-denoising estimates of log p(a | C) and log p(a | C∖state), with the
state dropped as condition dropout trains it (state_mask = 0; VAMConfig.state_dropout > 0).
A chunk VAM would make whatever the state gains nothing from it (docs/inference.md,
"Contrastive RCS"). Both terms share the times and noises.

Scale (`scale`, TTCConfig.rcs_scale): "absolute" is the paper's score. "relative" divides a
candidate's score by its energy n⁽ⁱ⁾ = max(masked_mean_{h,a} (ā⁽ⁱ⁾)², ENERGY_FLOOR): the error per
unit of the chunk's own size. At large u the error is ≈ ‖ā − E[a | C]‖², the distance to VAM's
mean chunk, so the absolute score prefers small, still chunks whatever their direction; the
relative one compares a chunk's error with its size (docs/inference.md, "Relative RCS").

    rcs_times(cfg, rng, K, *, grid, time_cfg) -> u [K]
    rcs_noise(cfg, rng, K) -> ε [K, H_a, A]
    time_weights(u, weighting) -> w [K]
    time_errors_from_cache(model, cache, ctx, candidates, u, eps) -> e [B, N, K]
    without_state(ctx) -> ctx with state_mask = 0 (the state dropped)
    scores_from_cache(..., weights=None, contrast="none") -> −mean_k w_k·e_k [B, N]
    rescaled(scores, candidates, action_mask, scale) -> scores [..., N] / n⁽ⁱ⁾ with "relative"
    rcs_scores(model, context, candidates, *, K, rng, weighting, contrast, scale, ...) -> [B, N]    (jit-compiled)
"""

from __future__ import annotations

import functools
from typing import Literal, get_args

import jax
import jax.numpy as jnp
import numpy as np

from tau0_jax.base.context import Context
from tau0_jax.configs import TimeSamplerConfig, VAMConfig
from tau0_jax.inference import vam as vam_inference
from tau0_jax.models.vam import VAM, ActionKV
from tau0_jax.tasks import flow

__all__ = [
    "CONTRASTS",
    "ENERGY_FLOOR",
    "GRIDS",
    "SCALES",
    "WEIGHTINGS",
    "Contrast",
    "Scale",
    "TimeGrid",
    "Weighting",
    "check_contrast",
    "future_noise",
    "rcs_noise",
    "rcs_scores",
    "rcs_times",
    "rescaled",
    "scores_from_cache",
    "time_errors_from_cache",
    "time_quantile",
    "time_weights",
    "without_state",
]

TimeGrid = Literal["stratified", "midpoint", "iid"]
GRIDS: tuple[TimeGrid, ...] = get_args(TimeGrid)
Weighting = Literal["velocity", "x0"]
WEIGHTINGS: tuple[Weighting, ...] = get_args(Weighting)
Contrast = Literal["none", "state"]
CONTRASTS: tuple[Contrast, ...] = get_args(Contrast)
Scale = Literal["absolute", "relative"]
SCALES: tuple[Scale, ...] = get_args(Scale)
# Candidates are in model units (tau0_jax.base.canvas.normalize: about unit scale). A chunk that
# moves has an energy far above this (decision bank: 1st percentile 0.026); an all-zero one stays finite.
ENERGY_FLOOR = 1e-3


# ----------------------------------------------------------------------------------------
# Times and noises shared by every candidate
# ----------------------------------------------------------------------------------------


def _beta_quantile(q: jax.Array, a: float, b: float, iters: int = 60) -> jax.Array:
    """Inverse of the regularised incomplete beta I_x(a, b) by bisection (monotone in x)."""

    def step(_, lohi):
        lo, hi = lohi
        mid = 0.5 * (lo + hi)
        below = jax.scipy.special.betainc(a, b, mid) < q
        return jnp.where(below, mid, lo), jnp.where(below, hi, mid)

    lo, hi = jax.lax.fori_loop(0, iters, step, (jnp.zeros_like(q), jnp.ones_like(q)))
    return 0.5 * (lo + hi)


@functools.partial(jax.jit, static_argnames=("cfg",))
def time_quantile(q: jax.Array, cfg: TimeSamplerConfig) -> jax.Array:
    """F⁻¹(q): the flow time at quantile q ∈ [0, 1] of `flow.sample_time(·, cfg)`.

    uniform: u = q; logit_normal: u = sigmoid(m + s·Φ⁻¹(q)); beta: u = 1 − β_max·(1 − x),
    x = I⁻¹_q(a, b). Every map is increasing, so Wan's shift (also increasing) is applied last.
    """
    q = jnp.clip(jnp.asarray(q, jnp.float32), 0.0, 1.0)
    if cfg.kind == "uniform":
        u = q
    elif cfg.kind == "logit_normal":
        eps = 1e-6  # Φ⁻¹(0) = −∞: keep the endpoints finite
        u = jax.nn.sigmoid(cfg.logit_mean + cfg.logit_std * jax.scipy.special.ndtri(jnp.clip(q, eps, 1 - eps)))
    elif cfg.kind == "beta":
        u = 1.0 - cfg.beta_max * (1.0 - _beta_quantile(q, cfg.beta_a, cfg.beta_b))
    else:
        raise ValueError(f"TimeSamplerConfig.kind={cfg.kind!r} is not one of uniform, logit_normal, beta")
    return flow.shift_time(u, cfg.shift).astype(jnp.float32)


def rcs_times(
    cfg: VAMConfig, rng: jax.Array, K: int, *, grid: str = "stratified", time_cfg: TimeSamplerConfig | None = None
) -> jax.Array:
    """The K shared flow times u [K] (see the module docstring for the grids).

    time_cfg defaults to the training action-time distribution `cfg.action.time`."""
    if K < 1:
        raise ValueError(f"RCS needs K >= 1 flow times, got K={K}")
    time_cfg = cfg.action.time if time_cfg is None else time_cfg
    k = jnp.arange(K, dtype=jnp.float32)
    if grid == "stratified":
        return time_quantile((k + jax.random.uniform(rng, (K,))) / K, time_cfg)
    if grid == "midpoint":
        return time_quantile((k + 0.5) / K, time_cfg)
    if grid == "iid":
        return flow.sample_time(rng, (K,), time_cfg)
    raise ValueError(f"RCS time grid {grid!r} is not one of {GRIDS}")


def rcs_noise(cfg: VAMConfig, rng: jax.Array, K: int) -> jax.Array:
    """The K shared action noises ε [K, H_a, A] ~ N(0, I)."""
    return jax.random.normal(rng, (K, cfg.action.horizon, cfg.action.action_dim), jnp.float32)


def future_noise(cfg: VAMConfig, rng: jax.Array, context_latents: jax.Array) -> jax.Array:
    """Pure-noise future latents [B, H_v, H, W, C] for the action-only cache; one draw shared
    by every context of the batch (so a context's score does not depend on its batch)."""
    shape = (1, cfg.future_frames) + tuple(context_latents.shape[2:])
    eps = jax.random.normal(rng, shape, jnp.float32).astype(context_latents.dtype)
    return jnp.broadcast_to(eps, (context_latents.shape[0],) + shape[1:])


# ----------------------------------------------------------------------------------------
# Scores
# ----------------------------------------------------------------------------------------


def _check_candidates(cfg: VAMConfig, candidates, batch_size: int) -> None:
    h, a = cfg.action.horizon, cfg.action.action_dim
    if candidates.ndim != 4 or candidates.shape[0] != batch_size or tuple(candidates.shape[2:]) != (h, a):
        raise ValueError(f"candidates must be [B={batch_size}, N, H_a={h}, A={a}], got shape {tuple(candidates.shape)}")


def time_weights(u, weighting: str):
    """The weight of each flow time u [K] in the score (module docstring): ones for
    "velocity" (the paper's mean), u² for "x0". NumPy in, NumPy out; JAX in, JAX out."""
    if weighting == "velocity":
        return u * 0 + 1
    if weighting == "x0":
        return u * u
    raise ValueError(f"RCS weighting {weighting!r} is not one of {WEIGHTINGS}")


def time_errors_from_cache(model: VAM, cache: ActionKV, ctx: Context, candidates, u, eps) -> jax.Array:
    """The velocity error e [B, N, K] of candidates [B, N, H_a, A] at each shared flow time,
    against a video cache (batch B): masked_mean_{h,a} (v̂_a(x_ik, u_k) − (ε_k − ā⁽ⁱ⁾))².

    u [K] and eps [K, H_a, A] are shared by every (context, candidate); ctx.action_mask
    broadcastable to [B, H_a, A] (None: every dim counts). The N·K re-noised chunks go
    through the action branch as one batch of C = N·K evaluations per context.
    """
    _check_candidates(model.cfg, candidates, cache.k.shape[1])
    action_mask = ctx.action_mask
    b, n, h, a = candidates.shape
    K = u.shape[0]
    if tuple(eps.shape) != (K, h, a):
        raise ValueError(f"eps must be [K={K}, H_a={h}, A={a}], got {tuple(eps.shape)}")
    mask = (
        jnp.ones((b, h, a), jnp.float32)
        if action_mask is None
        else jnp.broadcast_to(jnp.asarray(action_mask, jnp.float32), (b, h, a))
    )
    m = mask[:, None, None]  # [B, 1, 1, H, A]
    a0 = jnp.where(m > 0, candidates[:, :, None].astype(jnp.float32), 0.0)  # [B, N, 1, H, A]
    noise = jnp.where(m > 0, eps[None, None], 0.0)  # [B, 1, K, H, A]
    ue = u[None, None, :, None, None]
    x = jnp.where(m > 0, (1 - ue) * a0 + ue * noise, 0.0)  # [B, N, K, H, A]: flow.noise per (n, k)
    u_flat = jnp.broadcast_to(u[None, None, :], (b, n, K)).reshape(b, n * K)
    v = vam_inference.action_velocity_from_cache(model, cache, ctx, x.reshape(b, n * K, h, a), u_flat)
    v = v.reshape(b, n, K, h, a)
    sq = jnp.square(v - flow.velocity_target(a0, noise)) * m  # [B, N, K, H, A]
    return jnp.sum(sq, axis=(-2, -1)) / jnp.maximum(jnp.sum(mask, axis=(-2, -1)), 1.0)[:, None, None]


def without_state(ctx: Context) -> Context:
    """ctx with the state dropped (state_mask = 0), as condition dropout trains VAM's
    state-free field (tau0_jax.tasks.losses.drop_conditions)."""
    return ctx._replace(state_mask=jnp.zeros_like(ctx.state_mask))


def check_contrast(cfg: VAMConfig, contrast: str) -> None:
    """Refuses a contrast the model cannot give: "state" needs the state-free field, which only
    training with VAMConfig.state_dropout > 0 teaches."""
    if contrast not in CONTRASTS:
        raise ValueError(f"RCS contrast {contrast!r} is not one of {CONTRASTS}")
    if contrast == "state" and cfg.state_dropout <= 0.0:
        raise ValueError(
            "RCS contrast 'state' needs VAM's field without the state, which this model never trained "
            f"(VAMConfig.state_dropout = {cfg.state_dropout}); use contrast 'none'"
        )


def scores_from_cache(
    model: VAM, cache: ActionKV, ctx: Context, candidates, u, eps, weights=None, contrast: Contrast = "none"
) -> jax.Array:
    """S_RCS [B, N] = −mean_k w_k·e_k of `time_errors_from_cache` (weights [K]: `time_weights`;
    None: the paper's plain mean); with contrast "state", minus the same score without the
    state (module docstring), on the same times and noises."""

    def score(c: Context) -> jax.Array:
        err = time_errors_from_cache(model, cache, c, candidates, u, eps)
        if weights is not None:
            err = err * jnp.asarray(weights, jnp.float32)
        return -jnp.mean(err, axis=-1)

    if contrast == "none":
        return score(ctx)
    if contrast == "state":
        return score(ctx) - score(without_state(ctx))
    raise ValueError(f"RCS contrast {contrast!r} is not one of {CONTRASTS}")


def rescaled(scores, candidates, action_mask, scale: Scale):
    """scores [..., N] of candidates [..., N, H_a, A] on `scale` (module docstring): unchanged for
    "absolute", divided by each candidate's energy for "relative". action_mask broadcastable to
    [..., H_a, A] (None: every dim counts). NumPy in, NumPy out; JAX in, JAX out."""
    if scale == "absolute":
        return scores
    if scale != "relative":
        raise ValueError(f"RCS scale {scale!r} is not one of {SCALES}")
    xp = jnp if isinstance(candidates, jax.Array) else np
    c = xp.asarray(candidates, xp.float32)
    m = xp.ones(c.shape[-2:], xp.float32) if action_mask is None else xp.asarray(action_mask, xp.float32)
    m = xp.broadcast_to(m[..., None, :, :] if m.ndim == c.ndim - 1 else m, c.shape)
    energy = (c * c * m).sum(axis=(-2, -1)) / xp.maximum(m.sum(axis=(-2, -1)), 1.0)
    return scores / xp.maximum(energy, ENERGY_FLOOR)


@functools.partial(jax.jit, static_argnames=("K", "grid", "time_cfg", "weighting", "contrast", "scale"))
def _rcs_scores(
    model: VAM, context: Context, candidates, rng, times, cache, *, K, grid, time_cfg, weighting, contrast, scale
):
    cfg = model.cfg
    r_future, r_time, r_eps = jax.random.split(rng, 3)
    u = rcs_times(cfg, r_time, K, grid=grid, time_cfg=time_cfg) if times is None else jnp.asarray(times, jnp.float32)
    eps = rcs_noise(cfg, r_eps, K)
    if cache is None:
        cache = vam_inference.build_cache(
            model, context, future_noise=future_noise(cfg, r_future, context.context_latents)
        )
    s = scores_from_cache(
        model, cache, context, candidates, u, eps, weights=time_weights(u, weighting), contrast=contrast
    )
    return rescaled(s, candidates, context.action_mask, scale)


def rcs_scores(
    model: VAM,
    context: Context,
    candidates,
    *,
    K: int,
    rng: jax.Array,
    times=None,
    grid: TimeGrid = "stratified",
    time_cfg: TimeSamplerConfig | None = None,
    cache: ActionKV | None = None,
    weighting: Weighting = "velocity",
    contrast: Contrast = "none",
    scale: Scale = "absolute",
) -> jax.Array:
    """S_RCS of every candidate, in ONE jit-compiled call (paper §6.1).

    context: `Context` of B queries; candidates [B, N, H_a, A] (or [N, H_a, A] with B = 1,
    then the result is [N]); K flow times shared by all candidates (`times` [K] overrides
    the grid); rng draws the times, the K noises and the pure-noise future of the video
    pass. `cache`: an action-only cache of this context already built (e.g. the one the
    candidates were sampled from), which skips the video pass. `weighting`: "velocity"
    (the paper's) or "x0"; `contrast`: "none" (the paper's) or "state"; `scale`: "absolute"
    (the paper's) or "relative" (module docstring).
    Returns [B, N] (higher is more consistent).
    """
    squeeze = candidates.ndim == 3
    if squeeze:
        if context.batch_size != 1:
            raise ValueError(
                f"candidates {tuple(candidates.shape)} without a batch dim need a context of "
                f"batch 1, got {context.batch_size}"
            )
        candidates = candidates[None]
    _check_candidates(model.cfg, candidates, context.batch_size)
    if times is not None and tuple(jnp.shape(times)) != (K,):
        raise ValueError(f"times must be [K={K}], got shape {tuple(jnp.shape(times))}")
    if grid not in GRIDS:
        raise ValueError(f"RCS time grid {grid!r} is not one of {GRIDS}")
    if weighting not in WEIGHTINGS:
        raise ValueError(f"RCS weighting {weighting!r} is not one of {WEIGHTINGS}")
    check_contrast(model.cfg, contrast)
    if scale not in SCALES:
        raise ValueError(f"RCS scale {scale!r} is not one of {SCALES}")
    out = _rcs_scores(
        model,
        context,
        candidates,
        rng,
        times,
        cache,
        K=K,
        grid=grid,
        time_cfg=time_cfg,
        weighting=weighting,
        contrast=contrast,
        scale=scale,
    )
    return out[0] if squeeze else out
