"""The Wan2.2 DiT against diffusers' WanTransformer3DModel, plus shapes, sharding and errors."""

import dataclasses
import os
import sys

import jax
import jax.numpy as jnp
import numpy as np
import pytest

sys.path.insert(0, os.path.dirname(os.path.abspath(__file__)))
from wan_reference import random_diffusers_model, run_diffusers

from tau0_jax.configs import WanConfig
from tau0_jax.configs.base import ConfigError
from tau0_jax.convert import wan as convert
from tau0_jax.models import canvas, sharding, wan
from tau0_jax.models import params as P

CFG = WanConfig.tiny()


@pytest.fixture(scope="module")
def reference():
    model = random_diffusers_model(CFG)
    params = convert.from_diffusers(model.state_dict(), CFG)
    return model, params


def _inputs(seed, b=2, t=3, h=4, w=6, text_len=CFG.text_len):
    rng = np.random.default_rng(seed)
    latents = rng.standard_normal((b, t, h, w, CFG.in_channels)).astype(np.float32)
    text = rng.standard_normal((b, text_len, CFG.text_dim)).astype(np.float32)
    return latents, text


def _assert_close(ours, ref):
    err = float(np.max(np.abs(np.asarray(ours) - ref)))
    scale = float(np.max(np.abs(ref)))
    assert scale > 0.1, "reference output is degenerate"
    assert err <= 1e-4 * scale, f"max err {err:.3g} vs output max {scale:.3g}"


def test_parity_first_frame_clean(reference):
    model, params = reference
    latents, text = _inputs(0)
    u = np.array([[0.0, 0.7, 0.7], [0.0, 0.25, 0.25]], np.float32)
    ours = jax.jit(lambda p, x, u, c: wan.forward(CFG, p, x, u, c))(params, latents, u, text)
    _assert_close(ours, run_diffusers(model, latents, u, text))


def test_parity_all_frames_one_u(reference):
    model, params = reference
    latents, text = _inputs(1)
    u = np.array([[0.4] * 3, [0.9] * 3], np.float32)
    ours = wan.forward(CFG, params, latents, u, text)
    _assert_close(ours, run_diffusers(model, latents, u, text, per_token=False))


def test_parity_multiview_canvas(reference):
    model, params = reference
    rng = np.random.default_rng(2)
    views = rng.standard_normal((1, 3, 2, 4, 4, CFG.in_channels)).astype(np.float32)  # [B, V, T, H, W, C]
    views[:, 1] = 0.0  # a missing view is zeros
    latents = np.asarray(canvas.views_to_canvas(views))
    assert latents.shape == (1, 2, 4, 12, CFG.in_channels)
    _, text = _inputs(2, b=1)
    u = np.array([[0.0, 0.55]], np.float32)
    ours = wan.forward(CFG, params, latents, u, text)
    _assert_close(ours, run_diffusers(model, latents, u, text))


def test_short_text_pads_like_wan(reference):
    """L < text_len: Wan zero-pads to text_len and attends to every pad; both our modes
    (one pad key with logit + log(#pads), and literal padding) equal diffusers on the padded text."""
    model, params = reference
    latents, text = _inputs(3, text_len=5)
    padded = np.concatenate([text, np.zeros((2, CFG.text_len - 5, CFG.text_dim), np.float32)], axis=1)
    u = np.array([[0.0, 0.3, 0.3], [0.0, 0.8, 0.8]], np.float32)
    ref = run_diffusers(model, latents, u, padded)
    one_key = wan.forward(CFG, params, latents, u, text)
    full = wan.forward(dataclasses.replace(CFG, text_pad="full"), params, latents, u, text)
    _assert_close(one_key, ref)
    _assert_close(full, ref)
    context, bias = wan.text_context(CFG, params, text)
    assert bias is not None  # CFG.text_pad == "one_key": one padding key, with a bias
    assert context.shape == (2, 6, CFG.dim) and float(bias[-1]) == pytest.approx(np.log(CFG.text_len - 5))


def test_pieces_compose_to_forward(reference):
    """forward == hand composition of the public pieces, with cached text K/V; hidden states."""
    _, params = reference
    latents, text = _inputs(4)
    u = jnp.array([[0.0, 0.5, 0.5], [0.0, 0.1, 0.1]])
    velocity, hidden = wan.forward(CFG, params, latents, u, text, return_block_hidden=True)
    e = wan.time_embedding(CFG, params, u)
    e0 = wan.time_projection(CFG, params, e)
    context = wan.text_embedding(CFG, params, text)
    k, v = wan.text_kv(CFG, params, context)
    x, grid = wan.patch_embed(CFG, params, latents)
    rope = wan.rope_tables(CFG, grid)
    assert e.shape == (2, 3, CFG.dim) and e0.shape == (2, 3, 6, CFG.dim) and grid == (3, 2, 3)
    assert k.shape == v.shape == (CFG.num_layers, 2, CFG.text_len, CFG.dim)

    def body(x, layer):
        block_params, k_i, v_i = layer
        x = wan.block(CFG, block_params, x, e0, None, rope, grid, text_kv=(k_i, v_i))
        return x, x

    x, hs = wan.scan_blocks(CFG, body, x, (params["blocks"], k, v))
    np.testing.assert_allclose(np.asarray(hs), hidden, rtol=1e-5, atol=1e-5)
    np.testing.assert_allclose(wan.head(CFG, params, x, e, grid), velocity, rtol=1e-5, atol=1e-5)
    assert hidden.shape == (CFG.num_layers, 2, 18, CFG.dim)


def test_rope_split_and_sinusoid():
    assert wan.rope_split(128) == (44, 42, 42)
    assert wan.rope_split(16) == (8, 4, 4)
    cos, sin = wan.rope_tables(CFG, (2, 3, 4))
    assert cos.shape == sin.shape == (24, CFG.attention_head_dim // 2)
    # token (t=1, h=2, w=3): its first t pair turns by 1 rad, first h pair by 2, first w pair by 3
    tok = 1 * 12 + 2 * 4 + 3
    first_pairs = [0, 4, 6]  # t owns pairs 0..3, h 4..5, w 6..7 (head_dim 16)
    np.testing.assert_allclose(np.arctan2(sin[tok, first_pairs], cos[tok, first_pairs]), [1.0, 2.0, 3.0], atol=1e-6)


@pytest.mark.parametrize("dtype", ["bfloat16"])
def test_bf16_close_to_fp32(reference, dtype):
    _, params = reference
    latents, text = _inputs(5)
    u = jnp.array([[0.0, 0.5, 0.5], [0.0, 0.2, 0.2]])
    ref = wan.forward(CFG, params, latents, u, text)
    low = wan.forward(dataclasses.replace(CFG, dtype=dtype), params, latents, u, text)
    assert low.dtype == jnp.float32
    rel = float(jnp.max(jnp.abs(low - ref)) / jnp.max(jnp.abs(ref)))
    assert 0 < rel < 0.05


def test_remat_group_must_divide_the_layers_and_needs_remat():
    with pytest.raises(ConfigError, match=r"remat_group=4 must be >= 1 and divide num_layers=30"):
        dataclasses.replace(WanConfig.ti2v_5b(), remat_group=4)
    with pytest.raises(ConfigError, match="needs a remat policy"):
        dataclasses.replace(WanConfig.ti2v_5b(), remat="none", remat_group=5)


def test_5b_parameter_count():
    abstract = P.abstract_params(wan.init_boxed, WanConfig.ti2v_5b())
    assert P.count(abstract) == 4_999_787_712


def test_every_param_has_logical_names():
    logical = P.flatten(P.logical_axes(wan.init_boxed, CFG))
    abstract = P.flatten(P.abstract_params(wan.init_boxed, CFG))
    assert set(logical) == set(abstract)
    for name, spec in logical.items():
        assert len(spec) == abstract[name].ndim, name
        if name.startswith("blocks/"):
            assert spec[0] == "layers", name


@pytest.mark.parametrize(
    "remat,group", [("full", 1), ("full", 2), pytest.param("dots_saveable", 1, marks=pytest.mark.slow)]
)
def test_grad_same_under_remat_policies(reference, remat, group):
    _, params = reference
    latents, text = _inputs(6, b=1)
    u = jnp.array([[0.0, 0.5, 0.5]])

    def grad(remat, group=1):
        c = dataclasses.replace(CFG, remat=remat, remat_group=group)
        return jax.jit(jax.grad(lambda p: jnp.mean(wan.forward(c, p, latents, u, text) ** 2)))(params)

    g_ref = grad("none")
    assert float(jnp.max(jnp.abs(g_ref["blocks"]["self_attn"]["q"]["kernel"]))) > 0
    for a, b in zip(jax.tree.leaves(g_ref), jax.tree.leaves(grad(remat, group)), strict=True):
        np.testing.assert_allclose(a, b, rtol=1e-4, atol=1e-6)


MESHES = {
    "fsdp": sharding.MeshConfig(data=1, fsdp=2, tensor=1),
    "tensor": sharding.MeshConfig(data=1, fsdp=1, tensor=2),
}


@pytest.mark.parametrize("name", list(MESHES))
def test_sharded_forward_equals_unsharded(reference, name):
    _, params = reference
    latents, text = _inputs(7)
    u = jnp.array([[0.0, 0.6, 0.6], [0.0, 0.3, 0.3]])
    ref = wan.forward(CFG, params, latents, u, text)
    mesh = sharding.make_mesh(MESHES[name])
    shardings = P.shardings(wan.init_boxed, CFG, mesh)
    sharded = jax.device_put(params, shardings)
    leaf = sharded["blocks"]["ffn_0"]["kernel"]
    assert len({str(s.index) for s in leaf.addressable_shards}) == 2, "params are not really split"
    batch = sharding.global_batch((latents, np.asarray(u), text), mesh)
    with sharding.use_mesh(mesh):
        out = jax.jit(lambda p, x, u, c: wan.forward(CFG, p, x, u, c))(sharded, *batch)
    np.testing.assert_allclose(np.asarray(out), np.asarray(ref), rtol=1e-5, atol=1e-5)


@pytest.mark.parametrize(
    "latent_shape,u_shape,text_shape,match",
    [
        ((1, 2, 4, 4, 5), (1, 2), (1, 4, 24), r"\(1, 2, 4, 4, 5\).*5 channels"),
        ((1, 2, 3, 4, 8), (1, 2), (1, 4, 24), r"\(1, 2, 3, 4, 8\).*divisible"),
        ((1, 2, 4, 5, 8), (1, 2), (1, 4, 24), r"\(1, 2, 4, 5, 8\).*divisible"),
        ((1, 2, 4, 4, 8), (1, 3), (1, 4, 24), r"\(1, 3\)"),
        ((1, 2, 4, 4, 8), (1, 2), (1, 4, 23), r"\(1, 4, 23\)"),
        ((1, 2, 4, 4, 8), (1, 2), (1, 17, 24), r"\(1, 17, 24\)"),
    ],
)
def test_bad_inputs_name_the_shape(reference, latent_shape, u_shape, text_shape, match):
    _, params = reference
    with pytest.raises(ValueError, match=match):
        wan.forward(CFG, params, jnp.zeros(latent_shape), jnp.zeros(u_shape), jnp.zeros(text_shape))


@pytest.mark.parametrize("bad_u", [-0.1, 1.5])
def test_u_outside_unit_interval(reference, bad_u):
    _, params = reference
    with pytest.raises(ValueError, match=r"u of shape \(1, 2\).*\[0, 1\]"):
        wan.forward(CFG, params, jnp.zeros((1, 2, 4, 4, 8)), jnp.array([[0.0, bad_u]]), jnp.zeros((1, 4, 24)))


def test_flops_count_matches_xla_cost_analysis():
    """The analytic matmul count is within 10% of XLA's flop count for the same forward."""
    # XLA counts a loop body once: one layer. Wide enough that matmuls dominate, as at scale.
    cfg = dataclasses.replace(CFG, num_layers=1, attention_head_dim=64, ffn_dim=512, text_pad="full")
    params = P.abstract_params(wan.init_boxed, cfg)
    x = jax.ShapeDtypeStruct((1, 3, 8, 8, cfg.in_channels), jnp.float32)
    u = jax.ShapeDtypeStruct((1, 3), jnp.float32)
    t = jax.ShapeDtypeStruct((1, cfg.text_len, cfg.text_dim), jnp.float32)
    compiled = jax.jit(lambda p, x, u, t: wan.forward(cfg, p, x, u, t)).lower(params, x, u, t).compile()
    cost = compiled.cost_analysis()
    cost = cost[0] if isinstance(cost, list) else cost
    assert cost is not None
    analytic = wan.forward_flops(cfg, num_tokens=48, text_tokens=cfg.text_len)
    assert 0.9 < analytic / cost["flops"] < 1.1, (analytic, cost["flops"])


@pytest.mark.slow
def test_5b_grad_aot_compiles_sharded_over_fsdp():
    """The 5B model's gradient AOT-compiles on fsdp=2 (bf16 compute, nothing allocated) and
    every device holds half the fp32 params and half the grads."""
    cfg = dataclasses.replace(WanConfig.ti2v_5b(), dtype="bfloat16")
    mesh = sharding.make_mesh(MESHES["fsdp"])
    abstract = P.abstract_params(wan.init_boxed, cfg)
    shardings = P.shardings(wan.init_boxed, cfg, mesh)
    target = jax.tree.map(lambda a, s: jax.ShapeDtypeStruct(a.shape, a.dtype, sharding=s), abstract, shardings)
    batch = lambda shape: jax.ShapeDtypeStruct(shape, jnp.float32, sharding=sharding.batch_sharding(mesh, len(shape)))
    args = (target, batch((2, 2, 8, 8, 48)), batch((2, 2)), batch((2, 16, 4096)))
    loss = lambda p, x, u, c: jnp.mean(wan.forward(cfg, p, x, u, c) ** 2)
    with sharding.use_mesh(mesh):
        compiled = jax.jit(jax.grad(loss), out_shardings=shardings).lower(*args).compile()
    memory = compiled.memory_analysis()
    assert memory is not None
    half = 4 * 4_999_787_712 / 2
    assert abs(memory.argument_size_in_bytes - half) / half < 0.01
    assert abs(memory.output_size_in_bytes - half) / half < 0.01
