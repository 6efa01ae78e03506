"""Test-time computation (paper §6, Alg. 1 and 2).

User documentation: docs/inference.md ("Test-time computation: Alg. 1 and 2 (paper §6)").

    propose  N action chunks from VAM's action-only sampler (one video pass, cached K/V)
    RCS      score them against that same cache (tau0_jax.inference.rcs)
    pick     i* = rcs_pick(S_RCS): the best candidate (the paper's), or with "filter" proposal 0
             unless RCS ranks it last of the N (then the best)
    gate     g = gate_value(S_RCS): the best score ("best", the paper's), its margin
             over the other candidates of the decision ("margin"), or how much the
             proposals agree ("agreement", minus their mean RMS distance)
    if g ≥ γ: return candidate i*                                       (branch "rcs")
    else:
      ACVS   roll out every candidate: (ẑ⁽ⁱ⁾, r̂⁽ⁱ⁾) = G_φ(o_{t−M:t}, p, ā⁽ⁱ⁾),
             J⁽ⁱ⁾ = max_{0≤q<H_a} r̂⁽ⁱ⁾_{t+q}, j* = argmax J
      select return candidate j* (TTCConfig.rectify = "select", the default)  (branch "acvs-select")
      LAR    or (rectify = "lar", the paper's Alg. 2) re-query VAM with ẑ^{(j*)} as its future
             condition (clean, u_z = 0, or re-noised to TTCConfig.lar_future_time) and
             return the refined chunk                                     (branch "lar")

One decision is one context (batch 1), as on the robot. Each stage is its own jit-compiled
call, so the record can time them and the ACVS branch costs nothing when it is not taken.

    TTCConfig(...)
    select_action(vam, context, rng, *, ttc, acvs=None) -> (action [H_a, A], TTCRecord)
    rollout_values(acvs, context, candidates, rng, ...) -> (futures, rewards, J)

`vam` and `acvs` are the models with their params (`tau0_jax.models.vam.VAM`,
`tau0_jax.models.acvs.ACVS`); `context` is a `tau0_jax.base.Context`.
    rcs_pick(scores, pick) -> i*
    gate_value(scores, gate, candidates=None, action_mask=None) -> g
    calibrate_gamma(scores, quantile, gate="best", candidates=None, action_mask=None) -> γ
"""

from __future__ import annotations

import dataclasses
import functools
import time

import jax
import jax.numpy as jnp
import numpy as np

from tau0_jax.base.context import Context
from tau0_jax.configs import ACVSConfig, GuidanceConfig, TTCConfig, VAMConfig
from tau0_jax.inference import acvs as acvs_inference
from tau0_jax.inference import rcs
from tau0_jax.inference import vam as vam_inference
from tau0_jax.models.acvs import ACVS
from tau0_jax.models.vam import VAM
from tau0_jax.tasks import flow

__all__ = [
    "TTCConfig",
    "TTCRecord",
    "acvs_context",
    "calibrate_gamma",
    "gate_value",
    "propose",
    "rcs_pick",
    "rectify",
    "rollout_values",
    "select_action",
    "vam_context",
]


@dataclasses.dataclass
class TTCRecord:
    """What one decision did. Arrays are NumPy; J / rewards / rollouts are None on "rcs"."""

    branch: str  # "rcs" (best RCS ≥ γ) or "lar" (ACVS + LAR ran)
    gamma: float
    candidates: np.ndarray  # [N, H_a, A] the proposals
    scores: np.ndarray  # [N] RCS
    best: int  # the RCS pick i* (rcs_pick: argmax RCS, the paper's)
    gate_value: float = float("nan")  # what was compared with γ (gate_value)
    J: np.ndarray | None = None  # [N] rollout values
    rewards: np.ndarray | None = None  # [N, H_a] predicted dense rewards
    rollouts: np.ndarray | None = None  # [N, H_v, H, V·W, C] imagined futures ẑ⁽ⁱ⁾
    chosen_rollout: int | None = None  # j* = argmax J, the LAR condition
    timings: dict[str, float] = dataclasses.field(default_factory=dict)  # seconds per stage + "total"


# ----------------------------------------------------------------------------------------
# Stages (each one jit-compiled call)
# ----------------------------------------------------------------------------------------


@functools.partial(jax.jit, static_argnames=("num_candidates", "num_steps", "shift", "guidance"))
def propose(
    vam: VAM,
    context: Context,
    rng,
    *,
    num_candidates: int,
    num_steps: int = 10,
    shift: float = 1.0,
    guidance: GuidanceConfig | None = None,
):
    """N proposals per context from action-only sampling, and the video cache they used.

    Returns (candidates [B, N, H_a, A], cache): one video pass at u_z = [0 … 0, 1 … 1].
    `guidance` (TTCConfig.guidance: CFG / ACG) guides the proposals; the returned cache is
    the plain conditional one, so RCS scores with the unguided field."""
    r_future, r_action = jax.random.split(rng)
    cfg, b = vam.cfg, context.batch_size
    noise = jax.random.normal(r_action, (b, num_candidates, cfg.action.horizon, cfg.action.action_dim))
    future = rcs.future_noise(cfg, r_future, context.context_latents)
    return vam_inference.sample_proposals(
        vam, context, noise, future, num_steps=num_steps, shift=shift, guidance=guidance
    )


def vam_context(vam_cfg: VAMConfig, context: Context) -> Context:
    """The context VAM conditions on: the last `vam_cfg.n_context` of the given context frames.

    A decision's context holds as many frames as the longer-memory model needs: with the
    paper's pairing VAM sees the current observation only (Eq. 1, F_θ(o_t, p, s_t)) and ACVS
    its memory o_{t−M:t} too (Eq. 3), so VAM takes the last frame of ACVS's memory."""
    n = context.context_latents.shape[1]
    if n < vam_cfg.n_context:
        raise ValueError(f"VAM needs {vam_cfg.n_context} context frames, the context has {n}")
    if n == vam_cfg.n_context:
        return context
    return context._replace(context_latents=context.context_latents[:, n - vam_cfg.n_context :])


def acvs_context(vam_cfg: VAMConfig, acvs_cfg: ACVSConfig, context: Context) -> jax.Array:
    """The ACVS context latents: the last `acvs_cfg.n_context` of the decision's context frames
    (both models see memory frames then the current observation, in time order; the context
    may be longer than VAM's own, see `vam_context`)."""
    n = context.context_latents.shape[1]
    if acvs_cfg.n_context > n:
        raise ValueError(
            f"ACVS needs {acvs_cfg.n_context} context frames (memory {acvs_cfg.memory_frames} + current), "
            f"the context has {n}; give the decision ACVS's memory (VAM takes the last "
            f"{vam_cfg.n_context} of them)"
        )
    if (acvs_cfg.future_frames, acvs_cfg.action_horizon) != (vam_cfg.future_frames, vam_cfg.action.horizon):
        raise ValueError(
            f"ACVS (H_v={acvs_cfg.future_frames}, H_a={acvs_cfg.action_horizon}) and VAM "
            f"(H_v={vam_cfg.future_frames}, H_a={vam_cfg.action.horizon}) must share the chunk geometry"
        )
    if acvs_cfg.action_dim != vam_cfg.action.action_dim:
        raise ValueError(f"ACVS action_dim={acvs_cfg.action_dim} != VAM action_dim={vam_cfg.action.action_dim}")
    return context.context_latents[:, n - acvs_cfg.n_context :]


@functools.partial(jax.jit, static_argnames=("vam_cfg", "num_steps"))
def rollout_values(acvs: ACVS, context: Context, candidates, rng, *, vam_cfg: VAMConfig, num_steps: int = 10):
    """ACVS rollouts of every candidate: (futures [B, N, H_v, H, W, C], rewards [B, N, H_a],
    J [B, N] = max over the horizon of the predicted reward, paper §6.2).

    Per context the N candidates are one `tau0_jax.inference.acvs.rollout` batch (shared
    starting noise); contexts are vmapped with the same rng, so a candidate's value does not
    depend on which batch it was scored in. Schedule shift: ACVSConfig.sampling_shift."""
    acvs_cfg = acvs.cfg
    ctx = acvs_context(vam_cfg, acvs_cfg, context)
    mask = (
        jnp.ones_like(candidates)
        if context.action_mask is None
        else jnp.broadcast_to(context.action_mask[:, None], candidates.shape)
    )

    def one(latents, text, cands, cand_mask, view_mask):
        return acvs_inference.rollout(
            acvs_cfg, acvs.params, latents, text, cands, cand_mask, steps=num_steps, rng=rng, view_mask=view_mask
        )

    futures, rewards = jax.vmap(one)(ctx, context.text, candidates, mask, context.view_mask)
    return futures, rewards, acvs_inference.rollout_value(rewards)


@functools.partial(jax.jit, static_argnames=("num_steps", "shift"))
def rectify(
    vam: VAM,
    context: Context,
    future_latents,
    rng,
    *,
    num_steps: int = 10,
    shift: float = 1.0,
    future_time: float | jax.Array = 0.0,
):
    """LAR (Alg. 2): the refined chunk [B, H_a, A] from a VAM query conditioned on the imagined
    future future_latents [B, H_v, H, W, C].

    future_time = 0 is the paper's: the future enters clean (u_z = 0), a regime VAM trained on
    real encoded futures only. u > 0 re-noises it to (1 − u)·z + u·ε and tells VAM so (u_z = u),
    a regime of the independent-time training mix: the query trusts the imagination less
    (docs/inference.md, "LAR variants"). At u = 0 the future is exactly the given one."""
    cfg = vam.cfg
    noise = jax.random.normal(rng, (context.batch_size, 1, cfg.action.horizon, cfg.action.action_dim))
    eps = jax.random.normal(jax.random.fold_in(rng, 1), future_latents.shape, future_latents.dtype)
    u = jnp.asarray(future_time, jnp.float32)
    future = flow.noise(future_latents, eps, jnp.broadcast_to(u, future_latents.shape[:1]))
    cache = vam_inference.build_cache(vam, context, future_latents=future, future_time=u)
    return vam_inference.sample_from_cache(vam, cache, context, noise, num_steps=num_steps, shift=shift)[:, 0]


# ----------------------------------------------------------------------------------------
# Alg. 1
# ----------------------------------------------------------------------------------------


def _timed(timings: dict, name: str, fn, *args, **kwargs):
    t0 = time.perf_counter()
    out = jax.block_until_ready(fn(*args, **kwargs))
    timings[name] = time.perf_counter() - t0
    return out


def select_action(
    vam: VAM, context: Context, rng: jax.Array, *, ttc: TTCConfig, acvs: ACVS | None = None
) -> tuple[np.ndarray, TTCRecord]:
    """One TTC decision (Alg. 1) for a context of batch 1. Returns (action [H_a, A], record).

    The ACVS + LAR branch runs exactly when the gate value < ttc.gamma; it needs `acvs` (a
    ValueError says so only if the branch is actually needed)."""
    if context.batch_size != 1:
        raise ValueError(
            f"select_action decides for one context; got a batch of {context.batch_size} "
            "(use rcs.rcs_scores / inference.score for batches)"
        )
    r_propose, r_rcs, r_acvs, r_lar = jax.random.split(rng, 4)
    vam_cfg = vam.cfg
    full_context, context = context, vam_context(vam_cfg, context)
    timings: dict[str, float] = {}
    t0 = time.perf_counter()
    candidates, cache = _timed(
        timings,
        "propose",
        propose,
        vam,
        context,
        r_propose,
        num_candidates=ttc.num_candidates,
        num_steps=ttc.num_steps,
        shift=ttc.shift,
        guidance=None if ttc.guidance.is_plain else ttc.guidance,
    )
    scores = _timed(
        timings,
        "rcs",
        rcs.rcs_scores,
        vam,
        context,
        candidates,
        K=ttc.rcs_times,
        rng=r_rcs,
        grid=ttc.rcs_grid,
        cache=cache,
        weighting=ttc.rcs_weighting,
        contrast=ttc.rcs_contrast,
        scale=ttc.rcs_scale,
    )
    scores = np.asarray(scores[0])
    best = rcs_pick(scores, ttc.rcs_pick)
    mask = None if context.action_mask is None else np.asarray(context.action_mask[0])
    gate = gate_value(scores, ttc.gate, np.asarray(candidates[0]), mask)
    record = TTCRecord(
        branch="rcs",
        gamma=float(ttc.gamma),
        candidates=np.asarray(candidates[0]),
        scores=scores,
        best=best,
        gate_value=gate,
        timings=timings,
    )
    if gate >= float(ttc.gamma):
        timings["total"] = time.perf_counter() - t0
        return record.candidates[best], record
    if acvs is None:
        raise ValueError(f"gate value {gate:.4g} < gamma {ttc.gamma:.4g}: the ACVS + LAR branch needs an ACVS (acvs=)")
    futures, rewards, values = _timed(
        timings,
        "acvs",
        rollout_values,
        acvs,
        full_context,
        candidates,
        r_acvs,
        vam_cfg=vam_cfg,
        num_steps=ttc.acvs_num_steps,
    )
    values = np.asarray(values[0])
    j = int(np.argmax(values))
    record.J, record.chosen_rollout = values, j
    record.rewards, record.rollouts = np.asarray(rewards[0]), np.asarray(futures[0])
    if ttc.rectify == "select":  # execute the candidate ACVS values most, no LAR query
        timings["total"] = time.perf_counter() - t0
        record.branch = "acvs-select"
        return record.candidates[j], record
    action = _timed(
        timings,
        "lar",
        rectify,
        vam,
        context,
        futures[:, j],
        r_lar,
        num_steps=ttc.num_steps,
        shift=ttc.shift,
        future_time=ttc.lar_future_time,
    )
    timings["total"] = time.perf_counter() - t0
    record.branch = "lar"
    return np.asarray(action[0]), record


def proposal_disagreement(candidates, action_mask=None) -> np.ndarray:
    """The mean RMS distance between a decision's proposals: candidates [..., N, H_a, A] ->
    [...], over the dims action_mask [..., H_a, A] marks (every dim when None), in float64."""
    c = np.asarray(candidates, np.float64)
    if c.ndim < 3 or c.shape[-3] < 2:
        raise ValueError(f"candidates must be [..., N >= 2, H_a, A], got shape {c.shape}")
    m = np.ones(c.shape[:-3] + c.shape[-2:]) if action_mask is None else np.asarray(action_mask, np.float64)
    m = np.broadcast_to(np.expand_dims(m, -3) > 0, c.shape)
    c = np.where(m, c, 0.0)
    diff = np.expand_dims(c, -3) - np.expand_dims(c, -4)  # [..., N, N, H_a, A]
    dims = np.maximum(m.sum((-1, -2))[..., 0], 1)[..., None, None]
    n = c.shape[-3]
    return np.sqrt((diff**2).sum((-1, -2)) / dims).sum((-1, -2)) / (n * (n - 1))


PICKS = ("best", "filter")


def rcs_pick(scores, pick: str = "best") -> int:
    """The candidate RCS picks from one decision's S_RCS [N] (TTCConfig.rcs_pick).

    "best": argmax S_RCS (paper Alg. 1), the lowest index among ties.
    "filter": proposal 0, the plain sample, unless it has the lowest score of the N (the
    lowest index among ties); then the best. RCS as the paper's "distributional filter"
    (§6.1): it only overrules the plain sample that it finds least consistent with VAM's
    learned p(a | C), not the ranking among samples it finds equally typical
    (docs/inference.md, "RCS as a filter")."""
    s = np.asarray(scores, np.float64)
    if s.ndim != 1 or s.size == 0:
        raise ValueError(f"scores must be one decision's [N], got shape {np.shape(scores)}")
    if pick == "best":
        return int(np.argmax(s))
    if pick == "filter":
        return int(np.argmax(s)) if int(np.argmin(s)) == 0 else 0
    raise ValueError(f"RCS pick {pick!r} is not one of {', '.join(PICKS)}")


GATES = ("best", "margin", "agreement")


def gate_value(scores, gate: str = "best", candidates=None, action_mask=None) -> float:
    """What TTC compares with γ for one decision's S_RCS [N] (paper §6.2: ACVS runs "only
    when the sampled candidates appear unreliable"); low = unreliable.

    "best": max S_RCS, the paper's. Its level is mostly a property of the context (how
    typical the state is of the training data, the task, the phase), so one global γ on it
    separates contexts more than reliable from unreliable decisions.
    "margin": max S_RCS minus the mean of the other candidates' scores, in float64. The
    context's level cancels; a small margin means RCS cannot tell the candidates apart.
    "agreement": minus `proposal_disagreement` of the decision's candidates [N, H_a, A]
    (action_mask [H_a, A]): when VAM's own proposals disagree, which one runs matters. It
    reads no score. On the benchmark's decision bank it is the gate whose AUROC for a large
    regret of the RCS pick is highest on the calibration decisions (docs/inference.md, "The
    gate")."""
    s = np.asarray(scores, np.float64)
    if s.ndim != 1 or s.size == 0:
        raise ValueError(f"scores must be one decision's [N], got shape {np.shape(scores)}")
    best = int(np.argmax(s))
    if gate == "best":
        return float(s[best])
    if gate == "margin":
        if s.size < 2:
            raise ValueError("gate 'margin' needs at least 2 candidates")
        return float(s[best] - (s.sum() - s[best]) / (s.size - 1))
    if gate == "agreement":
        if candidates is None or np.shape(candidates)[0] != s.size:
            raise ValueError(f"gate 'agreement' needs the decision's {s.size} candidates [N, H_a, A]")
        return float(-proposal_disagreement(candidates, action_mask))
    raise ValueError(f"gate {gate!r} is not one of {', '.join(GATES)}")


def calibrate_gamma(scores, quantile: float, gate: str = "best", candidates=None, action_mask=None) -> float:
    """γ from calibration decisions: the `quantile` of their gate values (`gate_value`).

    scores [C, N] (C decisions, N candidates each) or, for gate "best" only, [C] (already
    the gate values); gate "agreement" also needs candidates [C, N, H_a, A] (action_mask
    [C, H_a, A] or None). With γ = calibrate_gamma(s, q, gate), about a fraction q of such
    decisions take the ACVS + LAR branch."""
    s = np.asarray(scores, np.float64)
    if gate == "agreement" and s.ndim == 2:
        if candidates is None or np.shape(candidates)[:2] != s.shape:
            raise ValueError(f"gate 'agreement' needs candidates [C, N, H_a, A] for scores {s.shape}")
        s = -proposal_disagreement(candidates, action_mask)
    elif s.ndim == 2:
        s = np.array([gate_value(row, gate) for row in s])
    elif gate != "best":
        raise ValueError(f"gate {gate!r} needs every candidate's score: scores [contexts, candidates]")
    if s.ndim != 1 or s.size == 0:
        raise ValueError(f"scores must be [contexts, candidates] or [contexts], got shape {np.shape(scores)}")
    if not np.all(np.isfinite(s)):
        raise ValueError("scores contain non-finite values")
    if not 0.0 <= quantile <= 1.0:
        raise ValueError(f"quantile must be in [0, 1], got {quantile}")
    return float(np.quantile(s, quantile))
