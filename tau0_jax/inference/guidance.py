"""Generation-time guidance of VAM's action field: classifier-free guidance and action
coherence guidance (`GuidanceConfig`).

    CFG  v = v_u + w·(v_c − v_u)        (Ho & Salimans 2022)
         v_c the conditional field, v_u the field without the guided condition: the
         zero-length text (every row of the padded text embedding zero, the rows Wan's own
         padding makes) and/or no state (state_mask = 0), as condition dropout trains it
         (VAMConfig.text_dropout / state_dropout, `tau0_jax.tasks.losses.drop_conditions`).
    ACG  v = v + λ·(v − v_ic)           (Park et al. 2025, arXiv 2510.22201)
         v_ic the incoherent field: the same action branch with its self-attention map
         replaced by the identity (each action token attends only to itself) in the
         configured blocks. Training-free.

Cost per evaluation, against the action-only cache of one video pass (`GuidedCache`):
  state CFG, ACG   the guided evaluation rides along as C more candidates on the same cache
                   (per-candidate state / identity flags): one action-branch call of 2C;
  text CFG         text enters through the video branch, so the unconditional field needs its
                   own video pass and K/V: `build_guided_cache` runs both in one batched call
                   (batch 2B) and every step evaluates [2B, C] in one call.
A plain config (`GuidanceConfig.is_plain`: none, w = 1, λ = 0) takes the unguided path: no
extra evaluation, the exact same numbers.

    check(vam_cfg, guidance)                             refuses CFG on a model without dropout
    identity_layers(num_layers, guidance) -> [L] bool    ACG's blocks (default: the middle third)
    build_guided_cache(...) -> GuidedCache               one (batched) video pass
    plain_cache(gc) -> ActionKV                          the conditional cache (what RCS reads)
    guided_velocity(cfg, fused, gc, guidance, a, u, state, state_mask) -> v̂_a
    guided_pair(guidance, v, v_other) -> v               the combination rule
"""

from __future__ import annotations

from typing import NamedTuple

import jax
import jax.numpy as jnp
import numpy as np

from tau0_jax.configs import GuidanceConfig, VAMConfig
from tau0_jax.models.vam import ActionKV

__all__ = [
    "GuidanceError",
    "GuidedCache",
    "check",
    "drops_state",
    "drops_text",
    "guided_pair",
    "identity_layers",
    "plain_cache",
]


class GuidanceError(ValueError):
    """A guidance the model cannot give (e.g. CFG on a model trained without condition dropout)."""


def drops_text(g: GuidanceConfig | None) -> bool:
    return g is not None and not g.is_plain and g.kind == "cfg" and g.condition in ("text", "both")


def drops_state(g: GuidanceConfig | None) -> bool:
    return g is not None and not g.is_plain and g.kind == "cfg" and g.condition in ("state", "both")


def check(cfg: VAMConfig, g: GuidanceConfig | None) -> None:
    """Raise GuidanceError for CFG of a condition the model never saw dropped, or ACG layers
    outside the action branch."""
    if g is None or g.is_plain:
        return
    if g.kind == "cfg":
        missing = [
            f"{name} (VAMConfig.{field} = 0)"
            for name, field, needed in (
                ("text", "text_dropout", drops_text(g)),
                ("state", "state_dropout", drops_state(g)),
            )
            if needed and getattr(cfg, field) == 0.0
        ]
        if missing:
            raise GuidanceError(
                f"CFG on {g.condition!r} needs a model trained with condition dropout; this checkpoint was "
                f"trained without dropping {', '.join(missing)}, so its unconditional field was never "
                f"learned: retrain with VAMConfig.text_dropout / state_dropout > 0, or use ACG (ttc.guidance.kind=acg)"
            )
    if g.kind == "acg":
        bad = [i for i in g.layers if i >= cfg.video.num_layers]
        if bad:
            raise GuidanceError(f"ACG layers {bad} do not exist: the action branch has {cfg.video.num_layers} blocks")


def identity_layers(num_layers: int, g: GuidanceConfig) -> np.ndarray:
    """[L] bool: the action blocks whose self-attention ACG replaces by the identity. The
    default () is the middle third (at least one block), as the ACG authors perturb middle
    self-attention layers (their GR00T setting: the 4th–6th of 16)."""
    if g.layers:
        chosen = set(g.layers)
    else:
        lo, hi = num_layers // 3, max(num_layers // 3 + 1, (2 * num_layers) // 3)
        chosen = set(range(lo, hi))
    return np.array([i in chosen for i in range(num_layers)])


def guided_pair(g: GuidanceConfig, v, v_other):
    """CFG: v_other = v_u, returns v_u + w·(v − v_u). ACG: v_other = v_ic, returns v + λ·(v − v_ic)."""
    if g.kind == "cfg":
        return v_other + g.scale * (v - v_other)
    return v + g.scale * (v - v_other)


class GuidedCache(NamedTuple):
    """The action-only cache of one query, with the unconditional-text half for text CFG.

    cache.k / cache.v [L, B', N, D]: B' = B, or 2B with text CFG (the conditional contexts
    first, then the same contexts under the zero-length text)."""

    cache: ActionKV
    text_doubled: bool


def unconditional_text(text):
    """The zero-length text: every row of the padded embedding is zero (`wan.text_context`
    folds zero rows into Wan's padding), not umT5("") and not Wan's negative prompt."""
    return jnp.zeros_like(text)


def plain_cache(gc: GuidedCache) -> ActionKV:
    """The conditional cache (batch B): what RCS scores against (always the plain field)."""
    if not gc.text_doubled:
        return gc.cache
    b = gc.cache.k.shape[1] // 2
    bias = None if gc.cache.key_bias is None else gc.cache.key_bias[:b]
    return ActionKV(gc.cache.k[:, :b], gc.cache.v[:, :b], bias)


def _twice(x: jax.Array, axis: int) -> jax.Array:
    return jnp.concatenate([x, x], axis=axis)


def _twice_optional(x: jax.Array | None, axis: int) -> jax.Array | None:
    return None if x is None else _twice(x, axis)


def guided_inputs(cfg: VAMConfig, g: GuidanceConfig | None, actions, state, state_mask):
    """The one batched evaluation a guided step makes: (actions, state, state_mask, identity,
    split) where split(v) -> (v_c, v_other). Plain guidance returns the inputs unchanged and
    split = None."""
    if g is None or g.is_plain:
        return actions, state, state_mask, None, None
    b, c = actions.shape[:2]
    if drops_text(g):  # [2B, C] against the 2B cache: conditional rows, then the zero-length text
        mask_u = jnp.zeros_like(state_mask) if drops_state(g) else state_mask
        return (
            _twice(actions, 0),
            _twice(state, 0),
            jnp.concatenate([state_mask, mask_u], axis=0),
            None,
            lambda v: (v[:b], v[b:]),
        )
    split = lambda v: (v[:, :c], v[:, c:])
    if g.kind == "cfg":  # state CFG: C more candidates with no state, per-candidate state [B, 2C, S]
        per_c = lambda x: jnp.broadcast_to(x[:, None], (b, c, x.shape[-1]))
        mask2 = jnp.concatenate([per_c(state_mask), jnp.zeros_like(per_c(state_mask))], axis=1)
        return _twice(actions, 1), jnp.concatenate([per_c(state)] * 2, axis=1), mask2, None, split
    # ACG: C more candidates whose self-attention is the identity in the chosen blocks
    layers = jnp.asarray(identity_layers(cfg.video.num_layers, g))
    identity = layers[:, None] & (jnp.arange(2 * c) >= c)[None, :]  # [L, 2C]
    return _twice(actions, 1), state, state_mask, identity.astype(jnp.float32), split


def _check_cache(gc: GuidedCache, g: GuidanceConfig | None) -> None:
    if gc.text_doubled != drops_text(g):
        raise GuidanceError(
            "the cache was built for a different guidance: text CFG needs build_guided_cache(..., guidance=) "
            "with the same GuidanceConfig"
        )


def guided_velocity(evaluate, cfg: VAMConfig, g: GuidanceConfig | None, gc: GuidedCache, actions, state, state_mask):
    """The guided action field from `evaluate(cache, actions, state, state_mask, identity)` (one
    action-branch call against an ActionKV). actions [B, C, H_a, A] -> v̂ [B, C, H_a, A]."""
    _check_cache(gc, g)
    a2, s2, m2, identity, split = guided_inputs(cfg, g, actions, state, state_mask)
    v = evaluate(gc.cache, a2, s2, m2, identity)
    if split is None:
        return v
    assert g is not None
    v_c, v_other = split(v)
    return guided_pair(g, v_c, v_other)


def guided_text(g: GuidanceConfig | None, text):
    """text [B, L, D], or with text CFG [2B, L, D]: the conditional rows, then the zero-length text."""
    return jnp.concatenate([text, unconditional_text(text)], axis=0) if drops_text(g) else text


def guided_context(g: GuidanceConfig | None, context_latents, text, future, view_mask):
    """The video-pass inputs of a guided query: doubled (text CFG: conditional, then the
    zero-length text) or unchanged. Returns (context_latents, text, future, view_mask, doubled)."""
    if not drops_text(g):
        return context_latents, text, future, view_mask, False
    return (
        _twice(context_latents, 0),
        guided_text(g, text),
        _twice(future, 0),
        _twice_optional(view_mask, 0),
        True,
    )


def rollout_inputs(cfg: VAMConfig, g: GuidanceConfig | None, latents, u_z, text, actions, state, state_mask, view_mask):
    """Joint rollout mode (`inference.vam.sample_rollout`): the one forward a guided step
    makes, as (latents, u_z, text, actions [B', C', H_a, A], state, state_mask, view_mask,
    identity, combine) with combine(v_z, v_a) -> (v̂_z [B, ...], v̂_a [B, H_a, A]).

    Text CFG doubles the batch (the video itself is guided too: its field depends on the
    text); state CFG and ACG add a second action candidate on the same video pass (the
    video branch never reads actions or state, so v̂_z is the conditional one)."""
    b = actions.shape[0]
    a = actions[:, None]  # [B, 1, H_a, A]
    if g is None or g.is_plain:
        return latents, u_z, text, a, state, state_mask, view_mask, None, lambda v_z, v_a: (v_z, v_a[:, 0])
    if drops_text(g):
        mask_u = jnp.zeros_like(state_mask) if drops_state(g) else state_mask

        def combine_text(v_z, v_a):
            return guided_pair(g, v_z[:b], v_z[b:]), guided_pair(g, v_a[:b, 0], v_a[b:, 0])

        return (
            _twice(latents, 0),
            _twice(u_z, 0),
            guided_text(g, text),
            _twice(a, 0),
            _twice(state, 0),
            jnp.concatenate([state_mask, mask_u], axis=0),
            _twice_optional(view_mask, 0),
            None,
            combine_text,
        )
    a2, s2, m2, identity, split = guided_inputs(cfg, g, a, state, state_mask)
    assert split is not None

    def combine(v_z, v_a):
        v_c, v_other = split(v_a)
        return v_z, guided_pair(g, v_c, v_other)[:, 0]

    return latents, u_z, text, a2, s2, m2, view_mask, identity, combine


def describe(g: GuidanceConfig | None) -> str:
    if g is None or g.is_plain:
        return "none"
    if g.kind == "cfg":
        return f"cfg(w={g.scale:g}, {g.condition})"
    return f"acg(λ={g.scale:g}, layers={list(g.layers) or 'middle third'})"
