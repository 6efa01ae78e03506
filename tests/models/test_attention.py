"""tau0_jax.models.attention: the blockwise kernel against the einsum reference (values and
gradients, fp32, ≤ 1e-5 relative) with the biases the models pass, sharded and unsharded on
the 2-device mesh; the cuDNN bias shapes; the Pallas TPU kernel in interpret mode; `auto`;
and a VAM whose every attention is blockwise against the einsum one."""

import dataclasses

import jax
import jax.numpy as jnp
import numpy as np
import pytest
from jax.sharding import NamedSharding
from jax.sharding import PartitionSpec as PS

from tau0_jax.configs import VAMConfig
from tau0_jax.models import attention as A
from tau0_jax.models import sharding, vam

B, NQ, NK, H, DH = 4, 37, 45, 2, 8
RTOL = 1e-5


def _qkv(seed=0, nq=NQ, nk=NK, dtype=jnp.float32):
    r = jax.random.split(jax.random.key(seed), 4)
    q = jax.random.normal(r[0], (B, nq, H, DH), dtype)
    k = jax.random.normal(r[1], (B, nk, H, DH), dtype)
    v = jax.random.normal(r[2], (B, nk, H, DH), dtype)
    return q, k, v, jax.random.normal(r[3], (B, nq, H, DH))  # the last: output weights for a loss


def _biases(nk=NK):
    """The models' biases: none, the text-padding logit [Nk] (wan.text_context), a per-sample
    missing-view key mask [B, 1, 1, Nk] (0 / -1e9, different per sample), and a per-head one."""
    missing = np.zeros((B, 1, 1, nk), np.float32)
    missing[0, ..., 10:30] = -1e9  # sample 0 misses a view's keys in the middle
    missing[2, ..., :20] = -1e9  # sample 2 its first keys: a whole first key block masked
    text = np.zeros((nk,), np.float32)
    text[-1] = np.log(12.0)  # the one pad key standing for 12 padded rows
    per_head = np.random.default_rng(0).standard_normal((1, H, 1, nk)).astype(np.float32)
    return {"none": None, "text_pad": jnp.asarray(text), "missing_views": jnp.asarray(missing), "per_head": per_head}


def _rel(a, b):
    return float(jnp.max(jnp.abs(a - b)) / jnp.max(jnp.abs(b)))


def _loss(fn, w):
    return lambda q, k, v, bias: jnp.sum(fn(q, k, v, bias) * w)


def _values_and_grads(fn, q, k, v, w, bias):
    if bias is None:
        out = fn(q, k, v, None)
        grads = jax.grad(lambda q, k, v: _loss(fn, w)(q, k, v, None), (0, 1, 2))(q, k, v)
    else:
        out = fn(q, k, v, bias)
        grads = jax.grad(_loss(fn, w), (0, 1, 2, 3))(q, k, v, jnp.asarray(bias))
    return out, grads


CASES = [  # (bias, (block_q, block_k)): every bias on tiles that pad both sequences, then other tilings
    *[(name, (8, 16)) for name in ("none", "text_pad", "missing_views", "per_head")],
    ("missing_views", (16, 45)),  # one key block
    ("text_pad", (512, 512)),  # the defaults: one tile
]


@pytest.mark.parametrize("bias_name,blocks", CASES, ids=[f"{n}-{q}x{k}" for n, (q, k) in CASES])
def test_blockwise_equals_einsum_values_and_grads(bias_name, blocks):
    q, k, v, w = _qkv()
    bias = _biases()[bias_name]
    bq, bk = blocks
    blockwise = jax.jit(lambda q, k, v, b: A.blockwise_attention(q, k, v, b, block_q=bq, block_k=bk))
    out, grads = _values_and_grads(blockwise, q, k, v, w, bias)
    ref_out, ref_grads = _values_and_grads(jax.jit(A.einsum_attention), q, k, v, w, bias)
    assert _rel(out, ref_out) <= RTOL
    for name, g, r in zip(("q", "k", "v", "bias")[: len(grads)], grads, ref_grads, strict=True):  # no bias: 3
        assert g.shape == r.shape, name
        assert _rel(g, r) <= RTOL, f"d{name}: {_rel(g, r):.3g}"


def test_masked_keys_get_no_weight_and_no_gradient():
    q, k, v, w = _qkv(1)
    mask = _biases()["missing_views"]
    f = lambda k, v: jnp.sum(A.blockwise_attention(q, k, v, mask, block_q=8, block_k=16) * w)
    dk, dv = jax.grad(f, (0, 1))(k, v)
    assert float(jnp.max(jnp.abs(dk[0, 10:30]))) == 0.0 and float(jnp.max(jnp.abs(dv[2, :20]))) == 0.0
    assert float(jnp.max(jnp.abs(dv[1, 10:30]))) > 0  # sample 1 sees those keys
    junk = k.at[0, 10:30].set(1e3)
    np.testing.assert_array_equal(
        A.blockwise_attention(q, junk, v, mask, block_q=8, block_k=16)[0],
        A.blockwise_attention(q, k, v, mask, block_q=8, block_k=16)[0],
    )


@pytest.mark.parametrize("spec", [PS("fsdp"), PS("fsdp", None, None, None)], ids=["batch", "batch-4d"])
def test_blockwise_sharded_equals_unsharded(spec):
    q, k, v, w = _qkv(2)
    bias = _biases()["missing_views"]
    mesh = sharding.make_mesh(sharding.MeshConfig(data=1, fsdp=2, tensor=1))
    put = lambda x: jax.device_put(x, NamedSharding(mesh, spec))
    fn = lambda q, k, v, b: A.blockwise_attention(q, k, v, b, block_q=16, block_k=16)
    with sharding.use_mesh(mesh):
        args = [put(x) for x in (q, k, v, w)] + [put(bias)]
        assert len({str(s.index) for s in args[0].addressable_shards}) == 2, "q is not really split"
        out, grads = _values_and_grads(jax.jit(fn), *args)
    ref_out, ref_grads = _values_and_grads(jax.jit(A.einsum_attention), q, k, v, w, bias)
    assert _rel(out, ref_out) <= RTOL
    for g, r in zip(grads, ref_grads, strict=True):
        assert _rel(g, r) <= RTOL


def test_blockwise_refuses_a_bias_that_varies_along_queries():
    q, k, v, _ = _qkv()
    with pytest.raises(ValueError, match=r"\[4, 2, 1, 45\].*got \(4, 1, 37, 45\)"):
        A.blockwise_attention(q, k, v, jnp.zeros((B, 1, NQ, NK)))
    np.testing.assert_allclose(  # the einsum reference takes it
        A.attention(q, k, v, impl="xla", bias=jnp.zeros((B, 1, NQ, NK))), A.einsum_attention(q, k, v), rtol=1e-6
    )


def test_bf16_blockwise_close_to_fp32_reference():
    q, k, v, _ = _qkv(3)
    bias = _biases()["missing_views"]
    ref = A.einsum_attention(q, k, v, bias)
    qb, kb, vb = (x.astype(jnp.bfloat16) for x in (q, k, v))
    lo = A.blockwise_attention(qb, kb, vb, bias, block_q=16, block_k=16)
    assert lo.dtype == jnp.bfloat16
    assert _rel(lo.astype(jnp.float32), ref) < 2e-2


@pytest.mark.parametrize("bias_name", ["text_pad", "missing_views", "per_head"])
def test_cudnn_bias_has_the_full_sequence_dims_and_keeps_per_sample_values(bias_name):
    """The shape cuDNN needs ([B', H', Nq, Nk], B' / H' 1 or full); checked through XLA's
    dot_product_attention (no GPU here), which must give the reference for B > 1 per-sample masks."""
    q, k, v, _ = _qkv(4)
    bias = jnp.asarray(_biases()[bias_name])
    full = A.cudnn_bias(bias, NQ, NK)
    assert full.ndim == 4 and full.shape[2:] == (NQ, NK) and full.shape[0] in (1, B) and full.shape[1] in (1, H)
    out = jax.nn.dot_product_attention(q, k, v, bias=full, implementation="xla")
    np.testing.assert_allclose(out, A.einsum_attention(q, k, v, bias), rtol=1e-5, atol=1e-6)


@pytest.mark.parametrize("bias_name", ["text_pad", "missing_views"])
def test_cudnn_padding_to_even_lengths_changes_nothing(bias_name):
    """cuDNN's biased backward needs even lengths (NQ, NK are odd): padded, the padded key
    masked and the padded query cut, XLA's dot_product_attention gives the reference."""
    q, k, v, _ = _qkv(6)
    bias = jnp.asarray(_biases()[bias_name])
    qp, kp, vp, bp = A.pad_to_even(q, k, v, bias)
    assert qp.shape[1] % 2 == 0 and kp.shape[1] % 2 == 0
    full = A.cudnn_bias(bp, qp.shape[1], kp.shape[1])
    out = jax.nn.dot_product_attention(qp, kp, vp, bias=full, implementation="xla")[:, :NQ]
    np.testing.assert_allclose(out, A.einsum_attention(q, k, v, bias), rtol=1e-5, atol=1e-6)


def test_cudnn_needs_half_precision():
    q, k, v, _ = _qkv()
    with pytest.raises(ValueError, match=r"needs bf16/fp16 inputs.*float32"):
        A.attention(q, k, v, impl="cudnn")


def test_auto_picks_per_backend_and_unknown_names_fail():
    assert A.resolve("auto", jnp.float32, "cpu", nq=64, nk=64) == "xla"
    assert A.resolve("auto", jnp.float32, "cpu", nq=1471, nk=1471) == "blockwise"
    assert A.resolve("auto", jnp.float32, "tpu") == "pallas"
    assert A.resolve("auto", jnp.bfloat16, "gpu") == "cudnn"
    assert A.resolve("auto", jnp.float32, "gpu") == "blockwise"
    assert A.resolve("blockwise", jnp.float32, "tpu") == "blockwise"
    assert A.resolve("auto", jnp.bfloat16, "tpu", has_bias=True) == "blockwise"  # pallas takes no bias
    assert A.resolve("pallas", jnp.bfloat16, "tpu", has_bias=True) == "blockwise"
    with pytest.raises(ValueError, match="unknown attention impl 'flash'"):
        A.attention(*_qkv()[:3], impl="flash")


@pytest.mark.slow
def test_pallas_tpu_kernel_in_interpret_mode():
    """The TPU flash kernel (interpret mode on CPU), with sequences padded to its tile and the
    padding masked by segment ids; a biased call goes to blockwise (module docstring)."""
    from jax.experimental.pallas import tpu as pltpu  # the TPU interpret mode: this test only

    q, k, v, w = _qkv(5, nq=150, nk=130)
    with pltpu.force_tpu_interpret_mode():
        out = A.attention(q, k, v, impl="pallas")
        dq = jax.grad(lambda q: jnp.sum(A.attention(q, k, v, impl="pallas") * w))(q)
        bias = _biases(130)["missing_views"]
        biased = A.attention(q, k, v, impl="pallas", bias=bias)
    assert _rel(out, A.einsum_attention(q, k, v)) <= RTOL
    assert _rel(dq, jax.grad(lambda q: jnp.sum(A.einsum_attention(q, k, v) * w))(q)) <= RTOL
    assert _rel(biased, A.einsum_attention(q, k, v, bias)) <= RTOL


def test_vam_with_blockwise_attention_equals_einsum():
    """Every attention of the VAM (video self / text cross with the padding logit, action self /
    cross with a missing-view key mask) blockwise gives the einsum fields (the kernel's
    gradients are checked above, op by op)."""
    ref_cfg = VAMConfig.tiny()
    cfg = dataclasses.replace(
        ref_cfg,
        video=dataclasses.replace(ref_cfg.video, attention="blockwise"),
        action=dataclasses.replace(ref_cfg.action, attention="blockwise"),
    )
    params = jax.jit(lambda r: vam.init_params(ref_cfg, r))(jax.random.key(0))
    params["video"]["head"]["head"]["kernel"] = 0.2 * jax.random.normal(
        jax.random.key(9), params["video"]["head"]["head"]["kernel"].shape
    )
    b, t, hh, views, ww = 2, ref_cfg.num_frames, 4, 2, 4
    a = ref_cfg.action
    r = jax.random.split(jax.random.key(1), 6)
    latents = jax.random.normal(r[0], (b, t, hh, views * ww, ref_cfg.video.in_channels))
    u_z = jnp.concatenate([jnp.zeros((b, ref_cfg.n_context)), jnp.full((b, t - ref_cfg.n_context), 0.6)], 1)
    text = jax.random.normal(r[1], (b, 5, ref_cfg.video.text_dim))  # 5 < text_len: the padding logit
    args = (latents, u_z, text, jax.random.normal(r[2], (b, a.horizon, a.action_dim)), jax.random.uniform(r[3], (b,)))
    state = (jax.random.normal(r[4], (b, a.state_dim)), jnp.ones((b, a.state_dim)))
    view_mask = jnp.array([[1.0, 0.0], [1.0, 1.0]])
    run = lambda c: jax.jit(lambda p: vam.forward(c, p, *args, *state, view_mask=view_mask))(params)
    (z, act), (z_ref, act_ref) = run(cfg), run(ref_cfg)
    assert float(jnp.std(act_ref)) > 1e-2
    assert _rel(z, z_ref) <= RTOL and _rel(act, act_ref) <= RTOL
