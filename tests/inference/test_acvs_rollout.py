"""ACVS rollouts: equal a plain Euler loop over acvs.forward, deterministic, batched == single."""

import functools
import itertools

import jax
import jax.numpy as jnp
import numpy as np
import pytest
from tiny_models import nonzero_params

from tau0_jax.configs import ACVSConfig
from tau0_jax.inference import acvs as acvs_inference
from tau0_jax.models import acvs
from tau0_jax.tasks import flow

CFG = ACVSConfig.tiny()
STEPS = 3
N = 3


@pytest.fixture(scope="module")
def params():
    """ACVS with Wan's output head, ψ and the reward head randomised (all paths live)."""
    p = jax.jit(functools.partial(acvs.init_params, CFG))(jax.random.key(0))
    head = dict(p["video"]["head"], head=nonzero_params(p["video"]["head"]["head"], 1))
    return dict(
        p,
        video=dict(p["video"], head=head),
        action_cond=nonzero_params(p["action_cond"], 2),
        reward_head=nonzero_params(p["reward_head"], 3),
    )


@pytest.fixture(scope="module")
def query():
    rng = np.random.default_rng(4)
    context = rng.standard_normal((CFG.n_context, 4, 8, CFG.video.in_channels)).astype(np.float32)
    text = rng.standard_normal((5, CFG.video.text_dim)).astype(np.float32)
    candidates = rng.standard_normal((N, CFG.action_horizon, CFG.action_dim)).astype(np.float32)
    mask = np.ones_like(candidates)
    mask[2, :, 1] = 0.0  # candidate 2 lacks dim 1
    return context, text, candidates, mask


def test_rollout_equals_euler_over_forward(params, query):
    """The cached/batched rollout (text K/V once, context embedded once, head on the future)
    equals a plain Python Euler loop over the full acvs.forward."""
    context, text, candidates, mask = query
    rng = jax.random.key(11)
    future, rewards = acvs_inference.rollout(CFG, params, context, text, candidates, mask, steps=STEPS, rng=rng)
    assert future.shape == (N, CFG.future_frames, *context.shape[1:]) and rewards.shape == (N, CFG.action_horizon)

    z_noise, r_noise = acvs_inference.rollout_noise(CFG, rng, context)
    z, r = np.repeat(np.asarray(z_noise), N, 0), np.repeat(np.asarray(r_noise), N, 0)
    forward = jax.jit(functools.partial(acvs.forward, CFG))
    schedule = flow.sampling_schedule(STEPS, CFG.sampling_shift)
    texts = np.repeat(text[None], N, 0)
    for u, u_next in itertools.pairwise(schedule):
        latents = np.concatenate([np.repeat(context[None], N, 0), z], axis=1)
        u_z = np.concatenate([np.zeros((N, CFG.n_context)), np.full((N, CFG.future_frames), u)], 1).astype(np.float32)
        v_z, v_r = forward(params, latents, u_z, texts, candidates, mask, r, np.full((N,), u, np.float32))
        z = z + (u_next - u) * np.asarray(v_z)[:, CFG.n_context :]
        r = r + (u_next - u) * np.asarray(v_r)
    np.testing.assert_allclose(np.asarray(future), z, rtol=1e-4, atol=1e-4)
    np.testing.assert_allclose(np.asarray(rewards), r, rtol=1e-4, atol=1e-4)
    # the candidates lead to different futures and rewards (same noise for all of them)
    assert float(np.abs(z[0] - z[1]).max()) > 1e-3 and float(np.abs(r[0] - r[1]).max()) > 1e-3


def test_rollout_deterministic_and_batched_equals_single(params, query):
    context, text, candidates, mask = query
    rng = jax.random.key(12)
    out = acvs_inference.rollout(CFG, params, context, text, candidates, mask, steps=STEPS, rng=rng)
    again = acvs_inference.rollout(CFG, params, context, text, candidates, mask, steps=STEPS, rng=rng)
    for a, b in zip(out, again, strict=True):
        np.testing.assert_array_equal(np.asarray(a), np.asarray(b))
    other = acvs_inference.rollout(CFG, params, context, text, candidates, mask, steps=STEPS, rng=jax.random.key(13))
    assert float(jnp.abs(other[0] - out[0]).max()) > 1e-3  # the rng is really used
    for i in range(N):
        single = acvs_inference.rollout(
            CFG, params, context, text, candidates[i : i + 1], mask[i : i + 1], steps=STEPS, rng=rng
        )
        np.testing.assert_allclose(np.asarray(single[0][0]), np.asarray(out[0][i]), rtol=1e-5, atol=1e-5)
        np.testing.assert_allclose(np.asarray(single[1][0]), np.asarray(out[1][i]), rtol=1e-5, atol=1e-5)


def test_rollout_value_is_max_over_horizon():
    rewards = np.array([[0.1, 0.7, -0.2, 0.3], [-1.0, -0.5, -0.9, -0.6]], np.float32)
    np.testing.assert_array_equal(
        np.asarray(acvs_inference.rollout_value(jnp.asarray(rewards))), rewards[[0, 1], [1, 1]]
    )


def test_rollout_bad_inputs(params, query):
    context, text, candidates, mask = query
    with pytest.raises(ValueError, match=r"context_latents must be one observation \[n_context=2"):
        acvs_inference.rollout(CFG, params, context[None], text, candidates, mask, steps=1, rng=jax.random.key(0))
    with pytest.raises(ValueError, match=r"candidates must be \[N, H_a=8, A=3\]"):
        acvs_inference.rollout(
            CFG, params, context, text, candidates[:, :4], mask[:, :4], steps=1, rng=jax.random.key(0)
        )
    with pytest.raises(ValueError, match="num_steps must be >= 1"):
        acvs_inference.rollout(CFG, params, context, text, candidates, mask, steps=0, rng=jax.random.key(0))
