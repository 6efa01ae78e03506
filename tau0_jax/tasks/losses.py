"""Masked losses and per-source metrics (docs/design.md "Supervision masks and source rules").

A loss term is the mask-weighted mean of a per-element error over its supervision mask:

    term = Σ_i m_i · err_i / Σ_i m_i,         and term = 0 when Σ_i m_i = 0 (never NaN).

Masked-out elements are selected away with `jnp.where` before they are multiplied, so an
inf/NaN sitting at a masked position cannot leak into the value or the gradient.

Per-source metrics use the same ratio restricted to the samples of one source
(`tau0_jax.base.fields.SOURCES`): `"{term}/{source}"`. The overall term is the ratio of the
batch sums (not the mean of per-source ratios), so it is exactly what the optimiser sees.

Randomness is per sample: every noise level and noise tensor of sample i is drawn from
fold_in(rng, sample_id_i) (`sample_keys`; `sample_id` in tau0_jax.base.fields), never from
one draw over the [B] array, so a sample's draws do not depend on where in the assembled
batch it sits (process count, micro-batch split).

    masked_mean(x, mask)                       -> scalar
    masked_mse(pred, target, mask)             -> scalar
    per_sample_sums(x, mask)                   -> (num [B], den [B])
    source_metrics(name, num, den, source)     -> {"name": ., "name/robot": ., ...}
    masked_mse_term(name, pred, target, mask, source) -> (scalar, metrics)
    video_term(pred, target, video_mask, source)           -> (scalar, metrics)  canvas latents
    sample_keys(rng, batch)                    -> [B] keys, fold_in(rng, sample_id) per sample
    sample_vam_times(cfg, keys [B], T)         -> (regime [B], u_z [B, T], u_a [B])
    vam_loss(cfg, params, batch, rng)          -> (loss, metrics)   (paper Eq. 2, L_VAM)
    acvs_loss(cfg, params, batch, rng)         -> (loss, metrics)   (paper §5, L_ACVS)
    mlp_regression_loss(cfg, params, batch, rng) -> (loss, metrics)   the test MLP's regression
"""

from __future__ import annotations

from typing import Any

import jax
import jax.numpy as jnp

from tau0_jax.base.context import Context
from tau0_jax.base.fields import SOURCES, check_batch
from tau0_jax.configs import ACVSConfig, MLPConfig, VAMConfig
from tau0_jax.models import acvs as acvs_model
from tau0_jax.models import canvas
from tau0_jax.models import mlp as mlp_model
from tau0_jax.models import vam as vam_model
from tau0_jax.tasks import flow


def _broadcast_mask(x: jax.Array, mask: jax.Array) -> jax.Array:
    """Broadcast `mask` to `x`'s shape; a mask of lower rank aligns with x's leading dims."""
    mask = jnp.asarray(mask, jnp.float32)
    if mask.ndim < x.ndim:
        mask = mask.reshape(mask.shape + (1,) * (x.ndim - mask.ndim))
    try:
        return jnp.broadcast_to(mask, x.shape)
    except ValueError:
        raise ValueError(f"mask of shape {mask.shape} does not broadcast to values of shape {x.shape}") from None


def safe_ratio(num: jax.Array, den: jax.Array) -> jax.Array:
    """num / den, and 0 where den == 0 (gradient-safe: no 0/0 is ever evaluated)."""
    ok = den > 0
    return jnp.where(ok, num / jnp.where(ok, den, 1.0), 0.0)


def per_sample_sums(x: jax.Array, mask: jax.Array) -> tuple[jax.Array, jax.Array]:
    """Per-sample masked sums of x [B, ...] and of the mask: (num [B], den [B]), fp32."""
    x = jnp.asarray(x, jnp.float32)
    m = _broadcast_mask(x, mask)
    xm = jnp.where(m > 0, x, 0.0) * m
    axes = tuple(range(1, x.ndim))
    return jnp.sum(xm, axis=axes), jnp.sum(m, axis=axes)


def masked_mean(x: jax.Array, mask: jax.Array) -> jax.Array:
    """Σ m·x / Σ m over all elements; 0 for an empty mask. `mask` broadcasts to x (leading dims)."""
    num, den = per_sample_sums(x.reshape((1,) + x.shape), jnp.asarray(mask)[None])
    return safe_ratio(num[0], den[0])


def _masked_square_error(pred: jax.Array, target: jax.Array, mask: jax.Array) -> jax.Array:
    """(pred − target)² with masked positions selected to 0 *before* squaring (NaN/inf-safe grads)."""
    diff = jnp.asarray(pred, jnp.float32) - jnp.asarray(target, jnp.float32)
    return jnp.square(jnp.where(_broadcast_mask(diff, mask) > 0, diff, 0.0))


def masked_mse(pred: jax.Array, target: jax.Array, mask: jax.Array) -> jax.Array:
    """Masked mean of (pred − target)²; 0 for an empty mask."""
    return masked_mean(_masked_square_error(pred, target, mask), mask)


def source_metrics(
    name: str, num: jax.Array, den: jax.Array, source: jax.Array, sources: tuple[str, ...] = SOURCES
) -> dict[str, jax.Array]:
    """The term overall (`name`) and per source (`name/<source>`) from per-sample sums.

    num, den: [B] per-sample masked sums (see `per_sample_sums`); source: [B] int ids.
    A source with no supervised element in the batch reports 0.
    """
    out = {name: safe_ratio(jnp.sum(num), jnp.sum(den))}
    for i, src in enumerate(sources):
        sel = source == i
        out[f"{name}/{src}"] = safe_ratio(jnp.sum(jnp.where(sel, num, 0.0)), jnp.sum(jnp.where(sel, den, 0.0)))
    return out


def masked_mse_term(
    name: str, pred: jax.Array, target: jax.Array, mask: jax.Array, source: jax.Array
) -> tuple[jax.Array, dict[str, jax.Array]]:
    """One loss term: (masked MSE over the batch, its overall and per-source metrics).

    pred, target: [B, ...]; mask broadcasts to them (leading dims); source: [B].
    """
    num, den = per_sample_sums(_masked_square_error(pred, target, mask), mask)
    return term_from_sums(name, num, den, source)


def term_from_sums(
    name: str, num: jax.Array, den: jax.Array, source: jax.Array
) -> tuple[jax.Array, dict[str, jax.Array]]:
    """A loss term from per-sample sums [B]: (Σ num / Σ den, its per-source metrics and weight)."""
    metrics = source_metrics(name, num, den, source)
    metrics[f"{name}/weight"] = jnp.sum(den)
    return metrics[name], metrics


def video_term(
    pred: jax.Array, target: jax.Array, video_mask: jax.Array, source: jax.Array, name: str = "video"
) -> tuple[jax.Array, dict[str, jax.Array]]:
    """Masked video MSE over canvas latents: pred/target [B, T, H, V·W, C], video_mask [B, T, V]
    (weight per latent frame and view; a missing view's canvas columns carry 0)."""
    num_views = video_mask.shape[-1]
    to_views = lambda x: canvas.canvas_to_views(x, num_views)  # [B, V, T, H, W, C]
    return masked_mse_term(name, to_views(pred), to_views(target), jnp.swapaxes(video_mask, 1, 2), source)


# ----------------------------------------------------------------------------------------
# VAM (paper §4.3, Eq. 2)
# ----------------------------------------------------------------------------------------

REGIMES = ("independent", "action_only", "clean_future", "tied")


def sample_keys(rng: jax.Array, batch: dict) -> jax.Array:
    """One PRNG key per sample: fold_in(fold_in(rng, b), i) for sample_id (b, i) [B, 2].

    Keyed by the sample's place in the run's sample stream (tau0_jax.base.fields), a
    sample's noise and flow times are the same whatever the process count or micro-batch
    split. A batch without `sample_id` (hand-made batches, old inputs; the train step
    requires it) falls back to (0, index in this array): deterministic, but dependent on
    the array's layout."""
    ids = batch.get("sample_id")
    if ids is None:
        b = batch["latents"].shape[0]
        ids = jnp.stack([jnp.zeros(b, jnp.int32), jnp.arange(b, dtype=jnp.int32)], axis=-1)
    ids = jax.lax.bitcast_convert_type(jnp.asarray(ids, jnp.int32), jnp.uint32)
    if ids.ndim != 2 or ids.shape[1] != 2:
        raise ValueError(f"sample_id has shape {tuple(ids.shape)}, expected [B, 2]")
    return jax.vmap(lambda w: jax.random.fold_in(jax.random.fold_in(rng, w[0]), w[1]))(ids)


def _regime_probs(cfg: VAMConfig) -> jax.Array:
    """regime_probs over REGIMES; a 3-entry config (before the tied regime) has tied = 0."""
    p = tuple(cfg.regime_probs) + (0.0,) * (len(REGIMES) - len(cfg.regime_probs))
    return jnp.asarray(p, jnp.float32)


def sample_vam_times(cfg: VAMConfig, keys: jax.Array, num_frames: int):
    """Per-sample training noise levels under the regime mixture of VAMConfig.

    keys: [B] per-sample keys (`sample_keys`). Returns (regime [B] int in REGIMES order,
    u_z [B, T], u_a [B]): context frames u_z = 0; u_a ~ cfg.action.time in every regime;
    future frames u_z ~ cfg.video_time (independent), 1 (action-only), 0 (clean future) or
    u_a (tied: video and actions at one noise level, as `inference.vam.sample_rollout`
    denoises them).
    """
    probs = _regime_probs(cfg)
    is_future = jnp.arange(num_frames) >= cfg.n_context

    def one(key):
        r_regime, r_z, r_a = jax.random.split(key, 3)
        regime = jax.random.choice(r_regime, len(REGIMES), (), p=probs)
        u_sampled = flow.sample_time(r_z, (), cfg.video_time)
        u_a = flow.sample_time(r_a, (), cfg.action.time)
        u_future = jnp.select([regime == 0, regime == 1, regime == 3], [u_sampled, jnp.ones_like(u_sampled), u_a], 0.0)
        return regime, jnp.where(is_future, u_future, 0.0), u_a

    return jax.vmap(one)(keys)


DROPOUT_STREAM = 7  # fold_in constant of the condition-dropout draws (apart from split(key, 3))


def drop_conditions(
    cfg: VAMConfig, keys: jax.Array, cond: Context
) -> tuple[jax.Array, jax.Array, jax.Array, jax.Array]:
    """Condition dropout for CFG (VAMConfig.text_dropout / state_dropout).

    keys: [B] per-sample keys (`sample_keys`); the draws use fold_in(key, DROPOUT_STREAM), so
    enabling dropout leaves every regime, time and noise draw unchanged. Returns (text,
    state_mask, text_dropped [B] bool, state_dropped [B] bool): a dropped text is all zeros
    (the zero-length text), a dropped state has state_mask = 0.
    """
    text, state_mask = cond.text, cond.state_mask
    b = text.shape[0]
    if cfg.text_dropout == 0.0 and cfg.state_dropout == 0.0:
        no = jnp.zeros((b,), bool)
        return text, state_mask, no, no
    u = jax.vmap(lambda k: jax.random.uniform(jax.random.fold_in(k, DROPOUT_STREAM), (2,)))(keys)  # [B, 2]
    text_dropped, state_dropped = u[:, 0] < cfg.text_dropout, u[:, 1] < cfg.state_dropout
    text = jnp.where(text_dropped[:, None, None], jnp.zeros_like(text), text)
    state_mask = jnp.where(state_dropped[:, None], jnp.zeros_like(state_mask), state_mask)
    return text, state_mask, text_dropped, state_dropped


def _normal_per_sample(keys: jax.Array, shape: tuple[int, ...]) -> jax.Array:
    """[B, *shape] standard normals, sample i drawn from keys[i] alone."""
    return jax.vmap(lambda k: jax.random.normal(k, shape, jnp.float32))(keys)


def vam_loss(cfg: VAMConfig, params: Any, batch: dict, rng: jax.Array) -> tuple[jax.Array, dict[str, jax.Array]]:
    """L = λ_z·masked_mse(v̂_z, ε_z − z) + λ_a·masked_mse(v̂_a, ε_a − a)   (paper Eq. 2, L_VAM).

    batch: tau0_jax.base.fields. Missing data is zeroed on input: actions where
    action_loss_mask = 0 (noise included, so the branch sees exactly 0 there), state where
    state_mask = 0 (inside the model), canvas columns of absent views (inside the model).
    The video term covers future frames × present views × video_mask and is masked for
    clean-future (LAR-regime) samples; the action term is action_loss_mask-weighted.
    Each sample's regime, times and noise come from its own key (`sample_keys`).
    Metrics: loss, video, action (overall and "/<source>"), the regime fractions
    "regime/<r>", and the action term per regime, "action_loss/<r>" (masked mean over that
    regime's samples, 0 when it has none) with its weight "action_loss/<r>/weight" (the sum
    of action_loss_mask over them), so Σ_r weight_r·action_loss_r / Σ_r weight_r = action;
    with condition dropout on, the dropped fractions "dropout/text" and "dropout/state".
    """
    check_batch(batch)
    latents = batch["latents"]
    t = latents.shape[1]
    if t <= cfg.n_context:
        raise ValueError(
            f"batch latents {tuple(latents.shape)} have {t} frames; VAMConfig.n_context="
            f"{cfg.n_context} leaves no future frame"
        )
    per_sample = sample_keys(rng, batch)
    keys = jax.vmap(lambda k: jax.random.split(k, 3))(per_sample)  # [B, 3]
    regime, u_z, u_a = sample_vam_times(cfg, keys[:, 0], t)
    cond = Context.from_batch(batch, cfg.n_context)  # what VAM conditions on, as at sampling time
    text, state_mask, text_dropped, state_dropped = drop_conditions(cfg, per_sample, cond)

    view_mask = cond.view_mask
    z0 = vam_model.mask_missing_views(latents, view_mask)
    eps_z = _normal_per_sample(keys[:, 1], z0.shape[1:]).astype(z0.dtype)
    z_in = flow.noise(z0, eps_z, u_z)  # context frames (u = 0) stay clean

    a_mask = batch["action_loss_mask"]
    a0 = jnp.where(a_mask > 0, batch["actions"], 0.0)
    eps_a = _normal_per_sample(keys[:, 2], a0.shape[1:])
    a_in = jnp.where(a_mask > 0, flow.noise(a0, eps_a, u_a), 0.0)

    v_z, v_a = vam_model.forward(cfg, params, z_in, u_z, text, a_in, u_a, cond.state, state_mask, view_mask=view_mask)

    is_future = (jnp.arange(t) >= cfg.n_context).astype(jnp.float32)
    video_mask = (
        batch["video_mask"]
        * is_future[None, :, None]
        * view_mask[:, None, :]
        * (regime != REGIMES.index("clean_future")).astype(jnp.float32)[:, None, None]
    )
    source = batch["source"]
    video, metrics = video_term(v_z, flow.velocity_target(z0, eps_z), video_mask, source)
    num_a, den_a = per_sample_sums(_masked_square_error(v_a, flow.velocity_target(a0, eps_a), a_mask), a_mask)
    action, action_metrics = term_from_sums("action", num_a, den_a, source)
    loss = cfg.lambda_z * video + cfg.lambda_a * action
    metrics.update(action_metrics)
    metrics["loss"] = loss
    for i, name in enumerate(REGIMES):
        sel = regime == i
        weight = jnp.sum(jnp.where(sel, den_a, 0.0))
        metrics[f"regime/{name}"] = jnp.mean(sel.astype(jnp.float32))
        metrics[f"action_loss/{name}"] = safe_ratio(jnp.sum(jnp.where(sel, num_a, 0.0)), weight)
        metrics[f"action_loss/{name}/weight"] = weight
    if cfg.text_dropout > 0 or cfg.state_dropout > 0:
        metrics["dropout/text"] = jnp.mean(text_dropped.astype(jnp.float32))
        metrics["dropout/state"] = jnp.mean(state_dropped.astype(jnp.float32))
    return loss, metrics


# ----------------------------------------------------------------------------------------
# ACVS (paper §5, L_ACVS)
# ----------------------------------------------------------------------------------------


def acvs_loss(cfg: ACVSConfig, params: Any, batch: dict, rng: jax.Array) -> tuple[jax.Array, dict[str, jax.Array]]:
    """L = λ_z·masked_mse(g^z(z̃, u_z, c, p, ā), ε_z − z) + λ_r·masked_mse(g^r(r̃, u_r, h), ε_r − r).

    batch: tau0_jax.base.fields; each sample's times and noise come from its own key
    (`sample_keys`). u_z ~ cfg.video_time (one per sample, on the future frames;
    context frames stay clean at u = 0) and u_r ~ cfg.reward_time, independently. The
    actions are a clean condition under `action_mask`; reward labels are zeroed where
    reward_mask = 0 before noising, so unlabelled values never reach the model. The video
    term covers future frames × present views × video_mask, the reward term reward_mask;
    an empty mask contributes 0. Metrics: loss, video, reward (overall and "/<source>").
    """
    check_batch(batch)
    latents = batch["latents"]
    t = latents.shape[1]
    if t != cfg.num_frames:
        raise ValueError(
            f"batch latents {tuple(latents.shape)} have {t} frames; ACVSConfig takes n_context + "
            f"future_frames = {cfg.n_context} + {cfg.future_frames} = {cfg.num_frames}"
        )
    keys = jax.vmap(lambda k: jax.random.split(k, 4))(sample_keys(rng, batch))  # [B, 4]
    is_future = jnp.arange(t) >= cfg.n_context
    draw_time = lambda ks, time_cfg: jax.vmap(lambda k: flow.sample_time(k, (), time_cfg))(ks)
    u_z = jnp.where(is_future[None, :], draw_time(keys[:, 0], cfg.video_time)[:, None], 0.0)
    u_r = draw_time(keys[:, 1], cfg.reward_time)

    cond = Context.from_batch(batch, cfg.n_context)  # the context side ACVS conditions on
    view_mask = cond.view_mask
    z0 = vam_model.mask_missing_views(latents, view_mask)
    eps_z = _normal_per_sample(keys[:, 2], z0.shape[1:]).astype(z0.dtype)
    z_in = flow.noise(z0, eps_z, u_z)  # context frames (u = 0) stay clean

    r_mask = batch["reward_mask"]
    r0 = jnp.where(r_mask > 0, batch["rewards"], 0.0)
    eps_r = _normal_per_sample(keys[:, 3], r0.shape[1:])
    r_in = flow.noise(r0, eps_r, u_r)

    v_z, v_r = acvs_model.forward(
        cfg, params, z_in, u_z, cond.text, batch["actions"], cond.action_mask, r_in, u_r, view_mask=view_mask
    )

    video_mask = batch["video_mask"] * is_future.astype(jnp.float32)[None, :, None] * view_mask[:, None, :]
    source = batch["source"]
    video, metrics = video_term(v_z, flow.velocity_target(z0, eps_z), video_mask, source)
    reward, reward_metrics = masked_mse_term("reward", v_r, flow.velocity_target(r0, eps_r), r_mask, source)
    loss = cfg.lambda_z * video + cfg.lambda_r * reward
    metrics.update(reward_metrics)
    metrics["loss"] = loss
    return loss, metrics


def mlp_regression_loss(cfg: MLPConfig, params: Any, batch: dict, rng: jax.Array) -> tuple[jax.Array, dict]:
    """mean((MLP(x) − y)²) over the batch. `rng` is unused (the loss is deterministic)."""
    del rng
    pred = mlp_model.forward(cfg, params, batch["x"])
    loss = jnp.mean(jnp.square(pred.astype(jnp.float32) - batch["y"]))
    return loss, {"mse": loss}
