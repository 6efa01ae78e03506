"""VAM sampling: the action-only K/V cache is exact, candidates share it, the RCS entry point,
future-conditioned and rollout-enabled sampling."""

import functools

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from tau0_jax.base.context import Context
from tau0_jax.configs import VAMConfig
from tau0_jax.inference import vam as iv
from tau0_jax.models import vam
from tau0_jax.tasks import flow

CFG = VAMConfig.tiny()
B, N, H, W, V, L_TEXT, STEPS = 2, 3, 4, 4, 2, 5, 3
A, HA, S = CFG.action.action_dim, CFG.action.horizon, CFG.action.state_dim


@pytest.fixture(scope="module")
def model():
    p = jax.jit(lambda r: vam.init_params(CFG, r))(jax.random.key(0))
    k = p["video"]["head"]["head"]["kernel"]  # Wan zero-initialises its head: make it matter
    p["video"]["head"]["head"]["kernel"] = 0.2 * jax.random.normal(jax.random.key(9), k.shape)
    return vam.VAM(CFG, p)


@pytest.fixture(scope="module")
def params(model):
    return model.params


@pytest.fixture(scope="module")
def query():
    r = jax.random.split(jax.random.key(1), 6)
    c = CFG.video.in_channels
    return {
        "ctx": Context(
            context_latents=jax.random.normal(r[0], (B, CFG.n_context, H, V * W, c)),
            text=jax.random.normal(r[1], (B, L_TEXT, CFG.video.text_dim)),
            state=jax.random.normal(r[2], (B, S)),
            state_mask=jnp.ones((B, S)).at[1, -1].set(0.0),
            view_mask=jnp.array([[1.0, 1.0], [0.0, 1.0]]),
        ),
        "action_noise": jax.random.normal(r[3], (B, N, HA, A)),
        "future_noise": jax.random.normal(r[4], (B, CFG.future_frames, H, V * W, c)),
    }


def jit_sampler(fn):
    return jax.jit(functools.partial(fn, num_steps=STEPS, shift=2.0))


def test_cached_equals_recomputed_video_pass(model, query):
    q = query
    cached = jit_sampler(iv.sample_actions)(model, q["ctx"], q["action_noise"], q["future_noise"])
    recomputed = jit_sampler(iv.sample_actions_uncached)(model, q["ctx"], q["action_noise"], q["future_noise"])
    assert cached.shape == (B, N, HA, A)
    np.testing.assert_allclose(cached, recomputed, atol=1e-5)
    assert float(jnp.std(cached)) > 0.1
    assert float(jnp.max(jnp.abs(cached - q["action_noise"]))) > 0.1


def test_candidates_batched_equal_single_calls(model, query):
    q = query
    sample = jit_sampler(iv.sample_actions)
    batched = sample(model, q["ctx"], q["action_noise"], q["future_noise"])
    for c in range(N):
        single = sample(model, q["ctx"], q["action_noise"][:, c : c + 1], q["future_noise"])
        np.testing.assert_allclose(batched[:, c : c + 1], single, atol=1e-5)
    assert float(jnp.max(jnp.abs(batched[:, 0] - batched[:, 1]))) > 1e-3


def test_cache_is_shared_not_repeated(model, query):
    cache = iv.build_cache(model, query["ctx"], future_noise=query["future_noise"])
    tokens = CFG.num_frames * (H // 2) * (V * W // 2)
    assert cache.k.shape == (CFG.video.num_layers, B, tokens, CFG.action.dim)  # batch B, not B·N
    assert cache.key_bias is not None  # sample 1 misses a view: its keys are masked
    assert cache.key_bias.shape == (B, tokens) and float(cache.key_bias[1].min()) < -1e8


def test_action_velocity_from_cache_is_the_models_action_field(model, params, query):
    """RCS entry point: many (candidate, time) pairs against one cache == vam.forward each."""
    q, ctx = query, query["ctx"]
    cache = iv.build_cache(model, ctx, future_noise=q["future_noise"])
    u_a = jnp.array([[0.1, 0.5, 0.9], [0.3, 0.3, 0.7]])
    v = jax.jit(iv.action_velocity_from_cache)(model, cache, ctx, q["action_noise"], u_a)
    latents = jnp.concatenate([ctx.context_latents, q["future_noise"]], 1)
    u_z = jnp.concatenate([jnp.zeros((B, CFG.n_context)), jnp.ones((B, CFG.future_frames))], 1)
    for c in range(N):
        _, ref = vam.forward(
            CFG,
            params,
            latents,
            u_z,
            ctx.text,
            q["action_noise"][:, c],
            u_a[:, c],
            ctx.state,
            ctx.state_mask,
            view_mask=ctx.view_mask,
        )
        np.testing.assert_allclose(v[:, c], ref, atol=1e-5)


def test_future_conditioned_uses_the_clean_future(model, params, query):
    q, ctx = query, query["ctx"]
    future = jax.random.normal(jax.random.key(7), q["future_noise"].shape)
    cache = iv.build_cache(model, ctx, future_latents=future)
    u_a = jnp.full((B, N), 0.4)
    v = iv.action_velocity_from_cache(model, cache, ctx, q["action_noise"], u_a)
    latents = jnp.concatenate([ctx.context_latents, future], 1)
    _, ref = vam.forward(
        CFG,
        params,
        latents,
        jnp.zeros((B, CFG.num_frames)),
        ctx.text,
        q["action_noise"][:, 0],
        u_a[:, 0],
        ctx.state,
        ctx.state_mask,
        view_mask=ctx.view_mask,
    )
    np.testing.assert_allclose(v[:, 0], ref, atol=1e-5)
    sample = jit_sampler(iv.sample_actions_future_conditioned)
    a1 = sample(model, ctx, q["action_noise"], future)
    a2 = sample(model, ctx, q["action_noise"], future + 1.0)
    assert a1.shape == (B, N, HA, A) and float(jnp.max(jnp.abs(a1 - a2))) > 1e-3


def test_rollout_matches_a_stepwise_python_loop(model, params, query):
    action_mask = jnp.ones((B, HA, A)).at[:, :, -1].set(0.0)  # an embodiment without the last dim
    ctx = query["ctx"]._replace(action_mask=action_mask)
    action_noise, future_noise = query["action_noise"][:, 0], query["future_noise"]
    future, actions = jit_sampler(iv.sample_rollout)(model, ctx, action_noise, future_noise)
    assert future.shape == future_noise.shape and actions.shape == (B, HA, A)
    np.testing.assert_array_equal(actions[..., -1], 0.0)
    np.testing.assert_array_equal(future[1, :, :, :W], 0.0)  # sample 1 has no view 0
    # reference: the same Euler steps, one python iteration per step
    forward = jax.jit(functools.partial(vam.forward, CFG))
    sched = flow.sampling_schedule(STEPS, 2.0)
    z = vam.mask_missing_views(future_noise, ctx.view_mask)
    a = action_noise * action_mask
    for k in range(STEPS):
        u, u_next = float(sched[k]), float(sched[k + 1])
        latents = jnp.concatenate([ctx.context_latents, z], 1)
        u_z = jnp.concatenate([jnp.zeros((B, CFG.n_context)), jnp.full((B, CFG.future_frames), u)], 1)
        v_z, v_a = forward(
            params, latents, u_z, ctx.text, a, jnp.full((B,), u), ctx.state, ctx.state_mask, view_mask=ctx.view_mask
        )
        z = z + (u_next - u) * v_z[:, CFG.n_context :]
        a = (a + (u_next - u) * v_a) * action_mask
    np.testing.assert_allclose(actions, a, atol=1e-5)
    np.testing.assert_allclose(future, vam.mask_missing_views(z, ctx.view_mask), atol=1e-5)


def test_bad_queries_raise(model, query):
    q, ctx = query, query["ctx"]
    with pytest.raises(ValueError, match="exactly one of"):
        iv.build_cache(model, ctx)
    with pytest.raises(ValueError, match="n_context"):
        short = ctx._replace(context_latents=ctx.context_latents[:, :1])
        iv.build_cache(model, short, future_noise=q["future_noise"])
    with pytest.raises(vam.ActionInputError, match="action dim"):
        iv.sample_actions(model, ctx, q["action_noise"][..., :2], q["future_noise"], num_steps=2)
