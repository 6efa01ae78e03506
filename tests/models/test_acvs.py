"""ACVS model: Wan equivalence at init, per-frame action conditioning, masks, configs, sizes."""

import dataclasses
import functools

import jax
import jax.numpy as jnp
import numpy as np
import pytest
from tiny_models import nonzero_params

from tau0_jax.base.schema import ACTION_DIM
from tau0_jax.configs import ACVSConfig, ConfigError, WanConfig, apply_overrides, from_dict, to_dict
from tau0_jax.models import acvs, reward_head, wan
from tau0_jax.models import params as P
from tau0_jax.tasks import registry

CFG = ACVSConfig.tiny()
H, W_VIEW, VIEWS = 4, 4, 2


def _inputs(key, batch=2, u=0.7):
    k = jax.random.split(key, 5)
    t = CFG.num_frames
    latents = jax.random.normal(k[0], (batch, t, H, VIEWS * W_VIEW, CFG.video.in_channels))
    u_z = jnp.concatenate([jnp.zeros((batch, CFG.n_context)), jnp.full((batch, CFG.future_frames), u)], axis=1)
    text = jax.random.normal(k[1], (batch, 5, CFG.video.text_dim))
    actions = jax.random.normal(k[2], (batch, CFG.action_horizon, CFG.action_dim))
    mask = jnp.ones_like(actions)
    rewards = jax.random.normal(k[3], (batch, CFG.action_horizon))
    u_r = jax.random.uniform(k[4], (batch,))
    return latents, u_z, text, actions, mask, rewards, u_r


@pytest.fixture(scope="module")
def params():
    return jax.jit(functools.partial(acvs.init_params, CFG))(jax.random.key(0))


def _live_video(params):
    """Randomise Wan's zero-initialised output head (as loaded Wan weights would be), so the
    velocities compared are not identically 0."""
    head = dict(params["video"]["head"], head=nonzero_params(params["video"]["head"]["head"], 9))
    return dict(params, video=dict(params["video"], head=head))


def _live(params):
    """Wan's head, ψ and the reward head randomised (so the action and reward paths are live)."""
    return dict(
        _live_video(params),
        action_cond=nonzero_params(params["action_cond"], 7),
        reward_head=nonzero_params(params["reward_head"], 8),
    )


@pytest.fixture(scope="module")
def random_params(params):
    return _live(params)


forward = jax.jit(functools.partial(acvs.forward, CFG))
conditioning = jax.jit(functools.partial(acvs.conditioning, CFG))


def _features(params, latents, u_z, text, actions, mask):
    _e, e0 = acvs.conditioning(CFG, params, u_z, actions, mask)
    context, bias = wan.text_context(CFG.video, params["video"], text)
    x, grid = wan.patch_embed(CFG.video, params["video"], latents)
    return acvs.backbone(CFG, params, x, e0, context, wan.rope_tables(CFG.video, grid), grid, text_bias=bias)


def test_init_equals_wan_forward(params):
    p = _live_video(params)  # ψ and the reward head as initialised
    latents, u_z, text, actions, mask, rewards, u_r = _inputs(jax.random.key(1))
    v_z, v_r = forward(p, latents, u_z, text, actions, mask, rewards, u_r)
    ref, hidden = jax.jit(functools.partial(wan.forward, CFG.video, return_block_hidden=True))(
        p["video"], latents, u_z, text
    )
    assert float(jnp.abs(ref).max()) > 1e-3
    # equal up to XLA's fp32 fusion/reassociation (the pieces are the same ops as wan.forward)
    np.testing.assert_allclose(np.asarray(v_z), np.asarray(ref), rtol=1e-5, atol=1e-5)
    np.testing.assert_array_equal(np.asarray(v_r), 0.0)  # zero-initialised reward output
    # the features the reward head reads are the outputs of the configured blocks
    _, feats = jax.jit(lambda q: _features(q, latents, u_z, text, actions, mask))(p)
    np.testing.assert_allclose(
        np.asarray(feats), np.asarray(hidden[np.asarray(CFG.reward.read_blocks)]), rtol=1e-5, atol=1e-5
    )


def test_context_conditioning_is_action_free_future_is_not(random_params):
    p = random_params
    latents, u_z, text, a1, mask, rewards, u_r = _inputs(jax.random.key(3))
    a2 = a1 + jax.random.normal(jax.random.key(4), a1.shape)
    n = CFG.n_context
    e_ref = wan.time_embedding(CFG.video, p["video"], u_z)
    e0_ref = wan.time_projection(CFG.video, p["video"], e_ref)
    (e1, e01), (e2, e02) = conditioning(p, u_z, a1, mask), conditioning(p, u_z, a2, mask)
    for e, e0 in ((e1, e01), (e2, e02)):  # context frames: exactly Wan's unconditioned e, e0
        np.testing.assert_array_equal(np.asarray(e[:, :n]), np.asarray(e_ref[:, :n]))
        np.testing.assert_array_equal(np.asarray(e0[:, :n]), np.asarray(e0_ref[:, :n]))
    for x1, x2 in ((e1, e2), (e01, e02)):  # future frames: every frame depends on its block
        diff = np.abs(np.asarray(x1[:, n:] - x2[:, n:])).reshape(*x1.shape[:1], CFG.future_frames, -1).max(-1)
        assert (diff > 1e-4).all(), diff
    v1, r1 = forward(p, latents, u_z, text, a1, mask, rewards, u_r)
    v2, r2 = forward(p, latents, u_z, text, a2, mask, rewards, u_r)
    future_diff = np.abs(np.asarray(v1[:, n:] - v2[:, n:])).max(axis=(2, 3, 4))  # [B, H_v]
    assert (future_diff > 1e-4).all(), future_diff
    assert float(jnp.abs(r1 - r2).max()) > 1e-4  # the reward head reads action-conditioned features


def test_block_only_drives_its_own_frame(random_params):
    """Changing the actions of block ℓ changes e/e0 of future frame ℓ only."""
    _, u_z, _, a1, mask, _, _ = _inputs(jax.random.key(5))
    k = CFG.actions_per_frame
    a2 = a1.at[:, k : 2 * k].add(1.0)  # block 1
    (e1, e01), (e2, e02) = conditioning(random_params, u_z, a1, mask), conditioning(random_params, u_z, a2, mask)
    n = CFG.n_context
    changed = [bool(jnp.any(e1[:, t] != e2[:, t]) or jnp.any(e01[:, t] != e02[:, t])) for t in range(CFG.num_frames)]
    assert changed == [t == n + 1 for t in range(CFG.num_frames)]


def test_masked_action_dims_are_not_zero_actions(random_params):
    latents, u_z, text, actions, mask, rewards, u_r = _inputs(jax.random.key(6))
    mask = mask.at[:, :, 1].set(0.0).at[0, :3].set(0.0)
    garbage = jnp.where(mask > 0, actions, 1e3)
    zeros = jnp.where(mask > 0, actions, 0.0)
    out_a = forward(random_params, latents, u_z, text, garbage, mask, rewards, u_r)
    out_b = forward(random_params, latents, u_z, text, zeros, mask, rewards, u_r)
    for x, y in zip(out_a, out_b, strict=True):  # values under a zero mask never reach the model
        np.testing.assert_array_equal(np.asarray(x), np.asarray(y))
    # the same zeros observed (mask 1) are a different condition from missing dims (mask 0)
    out_c = forward(random_params, latents, u_z, text, zeros, jnp.ones_like(mask), rewards, u_r)
    assert float(jnp.abs(out_c[0] - out_b[0]).max()) > 1e-4


def test_action_blocks_layout():
    rng = np.random.default_rng(0)
    actions = rng.standard_normal((2, CFG.action_horizon, CFG.action_dim)).astype(np.float32)
    mask = (rng.random(actions.shape) > 0.3).astype(np.float32)
    blocks = np.asarray(acvs.action_blocks(CFG, jnp.asarray(actions), jnp.asarray(mask)))
    k, a = CFG.actions_per_frame, CFG.action_dim
    assert blocks.shape == (2, CFG.future_frames, 2 * k * a)
    for ell in range(CFG.future_frames):
        steps = slice(ell * k, (ell + 1) * k)
        np.testing.assert_array_equal(blocks[:, ell, : k * a], (actions * mask)[:, steps].reshape(2, -1))
        np.testing.assert_array_equal(blocks[:, ell, k * a :], mask[:, steps].reshape(2, -1))


def test_horizon_must_divide_into_future_frames():
    bad = dataclasses.replace(CFG, action_horizon=7)
    with pytest.raises(ConfigError, match=r"action_horizon=7.*future_frames=2"):
        _ = bad.actions_per_frame  # the property raises
    with pytest.raises(ConfigError, match=r"action_horizon=7.*future_frames=2"):
        acvs.init_params(bad, jax.random.key(0))
    # overrides change the geometry freely; the check runs where the model is built
    ok = apply_overrides(CFG, ["action_horizon=9", "future_frames=3"])
    assert ok.actions_per_frame == 3


@pytest.mark.parametrize("blocks", [(), (2,), (1, 0), (0, 0)])
def test_bad_read_blocks(blocks):
    bad = dataclasses.replace(CFG, reward=dataclasses.replace(CFG.reward, read_blocks=blocks))
    with pytest.raises(ConfigError, match="read_blocks"):
        acvs.init_params(bad, jax.random.key(0))


def test_bad_inputs_are_named(params):
    latents, u_z, text, actions, mask, rewards, u_r = _inputs(jax.random.key(1))
    with pytest.raises(ValueError, match=r"actions must be \[B, H_a=8, A=3\]"):
        acvs.forward(CFG, params, latents, u_z, text, actions[:, :5], mask[:, :5], rewards, u_r)
    with pytest.raises(ValueError, match="T=3 frames"):
        acvs.forward(CFG, params, latents[:, :3], u_z[:, :3], text, actions, mask, rewards, u_r)
    with pytest.raises(ValueError, match="rewards_noisy"):
        acvs.forward(CFG, params, latents, u_z, text, actions, mask, rewards[:, :4], u_r)
    with pytest.raises(ValueError, match="action_mask"):
        acvs.forward(CFG, params, latents, u_z, text, actions, mask[..., :2], rewards, u_r)


def test_param_tree_and_registry(params):
    video = P.abstract_params(wan.init_boxed, CFG.video)
    assert jax.tree.structure(params["video"]) == jax.tree.structure(video)
    assert jax.tree.map(jnp.shape, params["video"]) == jax.tree.map(lambda x: x.shape, video)
    assert set(params) == {"video", "action_cond", "reward_head"}
    assert set(params["action_cond"]) == {"psi_d_0", "psi_d_2", "psi_6d_0", "psi_6d_2"}
    kind = registry.get("acvs")
    assert kind.init_boxed is acvs.init_boxed and kind.config_class is ACVSConfig and kind.is_trainable
    assert registry.config("acvs", "tiny", ("reward.width=8",)).reward.width == 8
    assert from_dict(to_dict(CFG)) == CFG


def test_5b_sizes_by_eval_shape():
    cfg = ACVSConfig.tau0_5b()
    assert cfg.video == WanConfig.ti2v_5b() and cfg.action_dim == ACTION_DIM
    assert (cfg.action_horizon, cfg.future_frames, cfg.actions_per_frame) == (30, 5, 6)
    abstract = P.abstract_params(acvs.init_boxed, cfg)
    counts = {k: P.count(v) for k, v in abstract.items()}
    print("ACVS 5B parameter counts:", counts)
    assert counts["video"] == 4_999_787_712
    d, b = cfg.video.dim, 2 * 6 * ACTION_DIM
    assert counts["action_cond"] == (b * 3072 + 3072 + 3072 * d + d) + (b * 3072 + 3072 + 3072 * 6 * d + 6 * d)
    additions = counts["action_cond"] + counts["reward_head"]
    assert additions <= 0.05 * counts["video"], additions / counts["video"]
    assert P.count(P.abstract_params(lambda c, r: reward_head.init_boxed(c, r), cfg)) == counts["reward_head"]


def test_5b_forward_traces_by_eval_shape():
    """The 5B graph (segmented scan, 6·D modulation, reward head) traces at a small canvas."""
    cfg = ACVSConfig.tau0_5b()
    params = P.abstract_params(acvs.init_boxed, cfg)
    f32 = lambda *s: jax.ShapeDtypeStruct(s, jnp.float32)
    b, t = 1, cfg.num_frames
    v_z, v_r = jax.eval_shape(
        functools.partial(acvs.forward, cfg),
        params,
        f32(b, t, 4, 8, 48),
        f32(b, t),
        f32(b, 7, 4096),
        f32(b, 30, ACTION_DIM),
        f32(b, 30, ACTION_DIM),
        f32(b, 30),
        f32(b),
    )
    assert v_z.shape == (b, t, 4, 8, 48) and v_r.shape == (b, 30)
