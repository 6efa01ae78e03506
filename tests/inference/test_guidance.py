"""Generation-time guidance (tau0_jax.inference.guidance): CFG and ACG.

Plain settings (w = 1, λ = 0) take the unguided path exactly and make no extra evaluation;
ACG's identity attention equals attention computed with an explicit identity map; CFG's
batched evaluation equals two separate evaluations; a model without dropout refuses CFG."""

import dataclasses

import jax
import jax.numpy as jnp
import numpy as np
import pytest
from inference_helpers import make_context
from numerics import assert_fp32_close

from tau0_jax.configs import GuidanceConfig
from tau0_jax.inference import guidance as G
from tau0_jax.inference import vam as iv
from tau0_jax.models import action_dit
from tau0_jax.models import vam as vam_model
from tau0_jax.models.vam import VAM

N, STEPS = 3, 3


@pytest.fixture(scope="module")
def model(tiny_vam):
    cfg, params = tiny_vam
    return VAM(dataclasses.replace(cfg, text_dropout=0.1, state_dropout=0.1), params)


@pytest.fixture(scope="module")
def query(model):
    cfg = model.cfg
    ctx = make_context(cfg, jax.random.key(3))
    r = jax.random.split(jax.random.key(4), 2)
    b, _, h, w, c = ctx.context_latents.shape
    return {
        # a padded instruction; every action dim present
        "ctx": ctx._replace(text=ctx.text.at[:, -2:].set(0.0), action_mask=None),
        "action_noise": jax.random.normal(r[0], (b, N, cfg.action.horizon, cfg.action.action_dim)),
        "future_noise": jax.random.normal(r[1], (b, cfg.future_frames, h, w, c)),
    }


def sample(model, query, guidance):
    q = query
    return iv.sample_actions(model, q["ctx"], q["action_noise"], q["future_noise"], num_steps=STEPS, guidance=guidance)


def test_plain_settings_are_the_unguided_path_with_no_extra_evaluation(model, query, monkeypatch):
    plain = sample(model, query, None)
    widths = []
    real = iv._velocity
    monkeypatch.setattr(iv, "_velocity", lambda *a, **k: widths.append(a[3].shape[:2]) or real(*a, **k))
    for g in (GuidanceConfig(), GuidanceConfig.cfg(1.0, "text"), GuidanceConfig.cfg(1.0), GuidanceConfig.acg(0.0)):
        widths.clear()
        out = sample(model, query, g)
        np.testing.assert_array_equal(np.asarray(out), np.asarray(plain), err_msg=str(g))
        assert set(widths) == {(2, N)}, (g, widths)  # B = 2 contexts × N candidates, nothing more
    widths.clear()
    sample(model, query, GuidanceConfig.acg(1.0))
    assert set(widths) == {(2, 2 * N)}  # ACG: N more candidates on the same cache
    widths.clear()
    sample(model, query, GuidanceConfig.cfg(2.0, "text"))
    assert set(widths) == {(4, N)}  # text CFG: the 2B cache of one batched video pass


def _one_step_inputs(model, query):
    a = query["action_noise"]
    u = jnp.full(a.shape[:2], 0.7, jnp.float32)
    return model.cfg, model.params, query["ctx"], a, u


def _plain_field(model, text, state_mask, query, a, u):
    ctx = query["ctx"]._replace(text=text, state_mask=state_mask)
    cache = iv.build_cache(model, ctx, future_noise=query["future_noise"])
    return iv.action_velocity_from_cache(model, cache, ctx, a, u)


@pytest.mark.parametrize("condition", ["text", "state", "both"])
def test_cfg_batched_evaluation_equals_two_separate_evaluations(model, query, condition):
    cfg, params, ctx, a, u = _one_step_inputs(model, query)
    g = GuidanceConfig.cfg(2.5, condition)
    gc = iv.build_guided_cache(model, ctx, query["future_noise"], g)
    fused = action_dit.fuse_qkv(params["action"])
    got = G.guided_velocity(
        lambda kv, a2, s2, m2, ident: iv._velocity(cfg, fused, kv, a2, 0.7, s2, m2, ident),
        cfg,
        g,
        gc,
        a,
        ctx.state,
        ctx.state_mask,
    )
    v_c = _plain_field(model, ctx.text, ctx.state_mask, query, a, u)
    text_u = jnp.zeros_like(ctx.text) if condition != "state" else ctx.text
    mask_u = jnp.zeros_like(ctx.state_mask) if condition != "text" else ctx.state_mask
    v_u = _plain_field(model, text_u, mask_u, query, a, u)
    ref = v_u + 2.5 * (v_c - v_u)
    assert float(jnp.max(jnp.abs(v_c - v_u))) > 1e-3  # the condition matters
    # batched and separate evaluations associate the DiT's sums differently: depth = the widest
    # contraction (video FFN 64) x 2 layers; the guided combination -1.5 v_u + 2.5 v_c has gain 4
    assert_fp32_close(got, ref, depth=64 * 2, gain=4.0)


def test_zero_length_text_is_wan_padding(model, query):
    """The unconditional text (every row zero) is what Wan makes of a zero-length text: only
    padding rows. Its cache does not depend on how many zero rows the batch carries."""
    cfg, ctx = model.cfg, query["ctx"]
    zero = G.unconditional_text(ctx.text)
    build = lambda text: iv.build_cache(model, ctx._replace(text=text), future_noise=query["future_noise"])
    a, b = build(zero), build(zero[:, :1])
    # the same values summed over another number of zero text keys: float32 reassociation over
    # the cross-attention's keys and each head's dims, through the video blocks
    depth = (zero.shape[1] + cfg.video.attention_head_dim) * cfg.video.num_layers
    assert_fp32_close(a.k, b.k, depth=depth, what="K of the action-query cache")
    assert_fp32_close(a.v, b.v, depth=depth, what="V of the action-query cache")
    assert float(jnp.max(jnp.abs(build(ctx.text).k - a.k))) > 1e-3


def _reference_action_field(cfg, params, cache, a, u, state, state_mask, layers, monkeypatch):
    """The action branch block by block, its self-attention in the chosen layers computed with
    an explicit identity attention map (probabilities = I)."""
    real = action_dit.attention
    s = cfg.action.horizon + 1

    def identity_map_attention(q, k, v, *, impl: str = "xla", bias=None):  # attention's signature
        if bias is None and q.shape[1] == k.shape[1] == s:  # the self-attention (cross has N keys)
            probs = jnp.broadcast_to(jnp.eye(s), (q.shape[0], q.shape[2], s, s))  # [B, H, S, S]
            return jnp.einsum("bhqk,bkhd->bqhd", probs, v.astype(jnp.float32)).astype(v.dtype)
        return real(q, k, v, impl=impl, bias=bias)

    ap = params["action"]
    y, e, e0 = action_dit.embed(cfg.action, ap, a, u, state, state_mask)
    rope = action_dit.rope_table(cfg.action)
    for i in range(cfg.video.num_layers):
        bp = jax.tree.map(lambda x, i=i: x[i], ap["blocks"])
        with monkeypatch.context() as m:
            if i in layers:
                m.setattr(action_dit, "attention", identity_map_attention)
            y = action_dit.block(cfg.action, bp, y, e0, rope, cache.k[i], cache.v[i], cache.key_bias)
    return action_dit.head(cfg.action, ap, y, e)


@pytest.mark.parametrize("layers", [(0,), (1,), (0, 1)])
def test_acg_identity_attention_equals_an_explicit_identity_map(model, query, layers, monkeypatch):
    cfg, params, ctx, a, u = _one_step_inputs(model, query)
    assert cfg.video.num_layers == 2
    cache = iv.build_cache(model, ctx, future_noise=query["future_noise"])
    assert cache.k.shape[2] != cfg.action.horizon + 1  # the reference tells self from cross attention
    g = GuidanceConfig.acg(1.7, layers)
    identity = jnp.asarray(G.identity_layers(cfg.video.num_layers, g), jnp.float32)[:, None] * jnp.ones(N)
    v_ic = action_dit.forward_from_kv(
        cfg.action,
        params["action"],
        (cache.k, cache.v),
        cache.key_bias,
        a,
        u,
        ctx.state,
        ctx.state_mask,
        identity=identity,
    )
    ref = _reference_action_field(cfg, params, cache, a, u, ctx.state, ctx.state_mask, layers, monkeypatch)
    np.testing.assert_allclose(np.asarray(v_ic), np.asarray(ref), rtol=1e-5, atol=1e-6)
    v = iv.action_velocity_from_cache(model, cache, ctx, a, u)
    assert float(jnp.max(jnp.abs(v - v_ic))) > 1e-3  # the perturbation changes the field
    # the guided field, batched with the normal evaluation on the same cache
    fused = action_dit.fuse_qkv(params["action"])
    got = G.guided_velocity(
        lambda kv, a2, s2, m2, ident: iv._velocity(cfg, fused, kv, a2, 0.7, s2, m2, ident),
        cfg,
        g,
        G.GuidedCache(cache, False),
        a,
        ctx.state,
        ctx.state_mask,
    )
    np.testing.assert_allclose(np.asarray(got), np.asarray(v + 1.7 * (v - ref)), rtol=1e-5, atol=1e-5)


def test_acg_default_layers_are_the_middle_third():
    assert G.identity_layers(30, GuidanceConfig.acg(1.0)).nonzero()[0].tolist() == list(range(10, 20))
    assert G.identity_layers(2, GuidanceConfig.acg(1.0)).tolist() == [True, False]  # 2 // 3 = 0
    assert G.identity_layers(4, GuidanceConfig.acg(1.0, (0, 3))).tolist() == [True, False, False, True]


def test_cfg_on_a_model_trained_without_dropout_is_refused(tiny_vam, query):
    cfg, params = tiny_vam
    assert cfg.text_dropout == 0 and cfg.state_dropout == 0
    q = query
    with pytest.raises(G.GuidanceError, match=r"trained without dropping state \(VAMConfig.state_dropout = 0\)"):
        iv.sample_actions(
            VAM(cfg, params),
            q["ctx"],
            q["action_noise"],
            q["future_noise"],
            num_steps=2,
            guidance=GuidanceConfig.cfg(2.0),
        )
    with pytest.raises(G.GuidanceError, match="ACG layers"):
        G.check(cfg, GuidanceConfig.acg(1.0, (5,)))
    G.check(cfg, GuidanceConfig.acg(1.0))  # ACG is training-free
    G.check(cfg, GuidanceConfig.cfg(1.0))  # w = 1 is the plain field


@pytest.mark.parametrize("g", [GuidanceConfig.cfg(2.0, "text"), GuidanceConfig.cfg(2.0), GuidanceConfig.acg(1.0)])
def test_guided_rollout_mode_equals_its_two_separate_passes(model, query, g):
    """One joint rollout step: the batched guided evaluation equals the guidance rule applied
    to two separate `vam.forward` passes."""
    cfg, params = model.cfg, model.params
    fut = query["future_noise"]
    # the view mask is not part of the reference passes below
    ctx = query["ctx"]._replace(view_mask=None)
    a = query["action_noise"][:, 0]
    out_z, out_a = iv.sample_rollout(model, ctx, a, fut, num_steps=1, guidance=g)
    latents, u_z = iv._joint_latents(cfg, ctx.context_latents, fut, 1.0)
    u_a = jnp.ones(a.shape[0])

    def fwd(text, mask, identity=None):
        v_z, v_a = vam_model.forward_candidates(
            cfg, params, latents, u_z, text, a[:, None], u_a[:, None], ctx.state, mask, identity=identity
        )
        return v_z[:, cfg.n_context :], v_a[:, 0]

    v_z, v_a = fwd(ctx.text, ctx.state_mask)
    if g.kind == "cfg" and g.condition == "text":
        u_z_, u_a_ = fwd(jnp.zeros_like(ctx.text), ctx.state_mask)
        ref_z, ref_a = G.guided_pair(g, v_z, u_z_), G.guided_pair(g, v_a, u_a_)
    elif g.kind == "cfg":
        ref_z, ref_a = v_z, G.guided_pair(g, v_a, fwd(ctx.text, jnp.zeros_like(ctx.state_mask))[1])
    else:
        ident = jnp.asarray(G.identity_layers(cfg.video.num_layers, g), jnp.float32)[:, None]
        ref_z, ref_a = v_z, G.guided_pair(g, v_a, fwd(ctx.text, ctx.state_mask, ident)[1])
    # one Euler step from u = 1 to 0: x_0 = x_1 − v
    np.testing.assert_allclose(np.asarray(out_a), np.asarray(a - ref_a), rtol=1e-5, atol=1e-5)
    np.testing.assert_allclose(np.asarray(out_z), np.asarray(fut - ref_z), rtol=1e-5, atol=1e-5)
