"""RCS: the vectorised scorer equals a per-candidate loop, is permutation-equivariant, and
its time grid follows the training time distribution."""

from typing import Any

import jax
import jax.numpy as jnp
import numpy as np
import pytest
from inference_helpers import make_context

from tau0_jax.base.context import Context
from tau0_jax.configs import TimeSamplerConfig, VAMConfig
from tau0_jax.inference import rcs
from tau0_jax.inference import vam as vam_inference
from tau0_jax.models.vam import VAM
from tau0_jax.tasks import flow

B, N, K = 2, 3, 4


@pytest.fixture(scope="module")
def setup(tiny_vam):
    cfg, params = tiny_vam
    context = make_context(cfg, jax.random.key(1))
    candidates = jax.random.normal(jax.random.key(2), (B, N, cfg.action.horizon, cfg.action.action_dim))
    return VAM(cfg, params), context, candidates


def loop_scores(model, context, candidates, u, eps, cache, weights=None):
    """Reference: one candidate and one time per action-branch call, error in float64 NumPy;
    time k's error times weights[k] (None: ones)."""
    eval_one = jax.jit(lambda x, uk: vam_inference.action_velocity_from_cache(model, cache, context, x, uk))
    mask = np.asarray(context.action_mask, np.float64)  # [B, H, A]
    out = np.zeros(candidates.shape[:2])
    for n in range(candidates.shape[1]):
        a0 = np.asarray(candidates[:, n], np.float64) * mask
        errs = []
        for k in range(len(u)):
            e = np.asarray(eps[k], np.float64)[None] * mask
            x = ((1 - u[k]) * a0 + u[k] * e) * mask
            v = np.asarray(eval_one(jnp.asarray(x[:, None], jnp.float32), jnp.full((B, 1), u[k])))[:, 0]
            w = 1.0 if weights is None else float(weights[k])
            errs.append(w * np.sum((v - (e - a0)) ** 2 * mask, axis=(1, 2)) / mask.sum(axis=(1, 2)))
        out[:, n] = -np.mean(errs, axis=0)
    return out


def test_vectorised_equals_per_candidate_loop(setup):
    model, context, candidates = setup
    cfg = model.cfg
    rng = jax.random.key(3)
    got = np.asarray(rcs.rcs_scores(model, context, candidates, K=K, rng=rng))
    assert got.shape == (B, N) and np.all(np.isfinite(got))
    # the same times, noises and future the jitted call draws from rng
    r_future, r_time, r_eps = jax.random.split(rng, 3)
    u = np.asarray(rcs.rcs_times(cfg, r_time, K))
    eps = rcs.rcs_noise(cfg, r_eps, K)
    cache = jax.jit(
        lambda m, c: vam_inference.build_cache(m, c, future_noise=rcs.future_noise(cfg, r_future, c.context_latents))
    )(model, context)
    want = loop_scores(model, context, candidates, u, eps, cache)
    np.testing.assert_allclose(got, want, atol=1e-6, rtol=0)
    # the score differs between candidates (it is not a constant of the context)
    assert np.ptp(got, axis=1).min() > 1e-4
    # a prebuilt cache gives the same scores
    again = rcs.rcs_scores(model, context, candidates, K=K, rng=rng, cache=cache)
    np.testing.assert_allclose(np.asarray(again), got, atol=1e-6, rtol=0)
    # the x0 weighting: time k's error times u_k² (the error of the implied clean chunk)
    x0 = np.asarray(rcs.rcs_scores(model, context, candidates, K=K, rng=rng, cache=cache, weighting="x0"))
    np.testing.assert_allclose(x0, loop_scores(model, context, candidates, u, eps, cache, u**2), atol=1e-6)
    assert np.abs(x0 - got).max() > 1e-4
    # the per-time errors are what both weightings average
    err = np.asarray(rcs.time_errors_from_cache(model, cache, context, candidates, jnp.asarray(u), eps))
    assert err.shape == (B, N, K)
    np.testing.assert_allclose(-err.mean(-1), got, atol=1e-6, rtol=0)
    np.testing.assert_allclose(-(err * u**2).mean(-1), x0, atol=1e-6, rtol=0)
    weighted = rcs.scores_from_cache(model, cache, context, candidates, jnp.asarray(u), eps, weights=u**2)
    np.testing.assert_allclose(np.asarray(weighted), x0, atol=1e-6, rtol=0)


def test_time_weights():
    u = np.array([0.1, 0.5, 1.0], np.float32)
    np.testing.assert_array_equal(rcs.time_weights(u, "velocity"), [1, 1, 1])
    np.testing.assert_allclose(rcs.time_weights(u, "x0"), [0.01, 0.25, 1.0], rtol=1e-6)
    with pytest.raises(ValueError, match="weighting 'u3'"):
        rcs.time_weights(u, "u3")


def test_permuting_candidates_permutes_scores(setup):
    model, context, candidates = setup
    rng = jax.random.key(4)
    base = np.asarray(rcs.rcs_scores(model, context, candidates, K=K, rng=rng))
    perm = np.array([2, 0, 1])
    permuted = np.asarray(rcs.rcs_scores(model, context, candidates[:, perm], K=K, rng=rng))
    np.testing.assert_allclose(permuted, base[:, perm], atol=1e-6, rtol=0)
    # one context without a batch dim
    one = Context(*(None if x is None else x[:1] for x in context))
    single = np.asarray(rcs.rcs_scores(model, one, candidates[0], K=K, rng=rng))
    np.testing.assert_allclose(single, base[0], atol=1e-6, rtol=0)


def test_masked_dims_do_not_count(setup):
    model, context, candidates = setup
    rng = jax.random.key(5)
    base = rcs.rcs_scores(model, context, candidates, K=K, rng=rng)
    changed = candidates.at[..., -1].add(100.0)  # action_mask is 0 on the last dim
    np.testing.assert_allclose(
        np.asarray(rcs.rcs_scores(model, context, changed, K=K, rng=rng)), np.asarray(base), atol=1e-6, rtol=0
    )
    changed = candidates.at[..., 0].add(1.0)
    assert np.abs(np.asarray(rcs.rcs_scores(model, context, changed, K=K, rng=rng)) - base).max() > 1e-4


def test_explicit_times_and_bad_shapes(setup):
    model, context, candidates = setup
    times = jnp.array([0.1, 0.4, 0.7, 0.9])
    a = rcs.rcs_scores(model, context, candidates, K=4, rng=jax.random.key(6), times=times)
    b = rcs.rcs_scores(model, context, candidates, K=4, rng=jax.random.key(6), times=times.at[0].set(0.5))
    assert np.abs(np.asarray(a) - np.asarray(b)).max() > 1e-5
    with pytest.raises(ValueError, match="candidates must be"):
        rcs.rcs_scores(model, context, candidates[..., :-1], K=4, rng=jax.random.key(6))
    with pytest.raises(ValueError, match="times must be"):
        rcs.rcs_scores(model, context, candidates, K=3, rng=jax.random.key(6), times=times)
    with pytest.raises(ValueError, match="grid"):
        not_a_grid: Any = "sobol"  # outside TimeGrid on purpose: the runtime check is under test
        rcs.rcs_scores(model, context, candidates, K=4, rng=jax.random.key(6), grid=not_a_grid)


@pytest.mark.parametrize(
    "time_cfg",
    [
        TimeSamplerConfig(kind="beta"),
        TimeSamplerConfig(kind="logit_normal", shift=3.0),
        TimeSamplerConfig(kind="uniform"),
    ],
)
def test_time_quantile_matches_the_training_sampler(time_cfg):
    draws = np.asarray(flow.sample_time(jax.random.key(0), (50_000,), time_cfg))
    q = np.linspace(0.02, 0.98, 25)
    np.testing.assert_allclose(np.asarray(rcs.time_quantile(q, time_cfg)), np.quantile(draws, q), atol=1e-2)


def test_stratified_grid_has_one_time_per_stratum():
    cfg = VAMConfig.tiny()
    K = 8
    edges = np.asarray(rcs.time_quantile(np.arange(K + 1) / K, cfg.action.time))
    for seed in range(3):
        u = np.asarray(rcs.rcs_times(cfg, jax.random.key(seed), K))
        assert np.all(u >= edges[:-1] - 1e-6) and np.all(u <= edges[1:] + 1e-6)
    mid = np.asarray(rcs.rcs_times(cfg, jax.random.key(0), K, grid="midpoint"))
    np.testing.assert_allclose(mid, np.asarray(rcs.time_quantile((np.arange(K) + 0.5) / K, cfg.action.time)))


def test_state_contrast_is_the_score_minus_the_score_without_the_state(setup):
    """contrast "state" = S(C) − S(C without the state) on the same times and noises; the
    model it needs trained the state-free field, else a clear refusal."""
    import dataclasses

    model, context, candidates = setup
    cfg = model.cfg
    u = jnp.asarray([0.2, 0.5, 0.8], jnp.float32)
    eps = jax.random.normal(jax.random.key(4), (3, cfg.action.horizon, cfg.action.action_dim))
    future = rcs.future_noise(cfg, jax.random.key(5), context.context_latents)
    cache = jax.jit(lambda m, c: vam_inference.build_cache(m, c, future_noise=future))(model, context)
    full = rcs.scores_from_cache(model, cache, context, candidates, u, eps)
    stateless = rcs.scores_from_cache(model, cache, rcs.without_state(context), candidates, u, eps)
    got = rcs.scores_from_cache(model, cache, context, candidates, u, eps, contrast="state")
    np.testing.assert_allclose(np.asarray(got), np.asarray(full - stateless), atol=1e-6, rtol=0)
    assert np.abs(np.asarray(stateless - full)).max() > 1e-5  # the state does enter the field
    assert np.asarray(rcs.without_state(context).state_mask).max() == 0.0
    # rcs_scores: refused for a model without state dropout, computed for one with it
    with pytest.raises(ValueError, match=r"contrast 'state' needs.*VAMConfig.state_dropout = 0"):
        rcs.rcs_scores(model, context, candidates, K=K, rng=jax.random.key(3), cache=cache, contrast="state")
    with pytest.raises(ValueError, match=r"contrast 'pmi' is not one of \('none', 'state'\)"):
        rcs.check_contrast(cfg, "pmi")
    dropped = VAM(dataclasses.replace(cfg, state_dropout=0.1), model.params)
    rng = jax.random.key(3)
    both = rcs.rcs_scores(dropped, context, candidates, K=K, rng=rng, cache=cache, contrast="state")
    plain = rcs.rcs_scores(dropped, context, candidates, K=K, rng=rng, cache=cache)
    assert both.shape == (B, N) and np.abs(np.asarray(both - plain)).max() > 1e-5


def test_relative_scale_divides_each_score_by_its_chunks_energy(setup):
    """scale "relative" = the score over masked_mean(ā²) (floored), computed the same in NumPy and
    JAX and inside rcs_scores; "absolute" is the paper's score unchanged; a typo is refused."""
    model, context, candidates = setup
    mask = np.asarray(context.action_mask, np.float64)  # [B, H, A]
    c = np.asarray(candidates, np.float64)
    energy = np.sum(c**2 * mask[:, None], axis=(2, 3)) / mask.sum(axis=(1, 2))[:, None]  # [B, N]
    rng = jax.random.key(3)
    plain = np.asarray(rcs.rcs_scores(model, context, candidates, K=K, rng=rng))
    relative = np.asarray(rcs.rcs_scores(model, context, candidates, K=K, rng=rng, scale="relative"))
    np.testing.assert_allclose(relative, plain / energy, rtol=1e-5)
    in_numpy = rcs.rescaled(plain, c, mask, "relative")
    assert isinstance(in_numpy, np.ndarray)
    np.testing.assert_allclose(in_numpy, plain / energy, rtol=1e-6)
    assert rcs.rescaled(plain, c, mask, "absolute") is plain
    # one context's N candidates against a [1, H, A] mask (the policy's shapes), and a still chunk
    still = c[0].copy()
    still[1] = 0.0
    one = rcs.rescaled(np.array([-1.0, -1.0, -1.0]), still, mask[:1], "relative")
    assert one[1] == pytest.approx(-1.0 / rcs.ENERGY_FLOOR) and np.all(np.isfinite(one))
    with pytest.raises(ValueError, match=r"RCS scale 'rel' is not one of \('absolute', 'relative'\)"):
        rcs.rcs_scores(model, context, candidates, K=K, rng=rng, scale="rel")  # pyright: ignore[reportArgumentType]
