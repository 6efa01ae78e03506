"""Softmax attention: the one place the kernel is chosen (`attention(impl=...)`).

    out = softmax(q·kᵀ / √Dh + bias) · v      q [B, Nq, H, Dh], k/v [B, Nk, H, Dh] -> [B, Nq, H, Dh]

Implementations (`IMPLS`; every model config's `attention` field takes one):

    xla        einsum reference: fp32 logits and softmax, [B, H, Nq, Nk] held in memory
    blockwise  the same result computed block by block (FlashAttention's online softmax, in
               pure JAX): keys in blocks of `block_k` with a running max and sum, queries in
               blocks of `block_q`; a custom VJP recomputes each block's probabilities in the
               backward pass from the saved log-sum-exp, so neither pass stores more than one
               [B, H, block_q, block_k] tile. Runs on every backend.
    cudnn      jax.nn.dot_product_attention's cuDNN flash kernel (GPU, bf16/fp16)
    pallas     the Pallas TPU flash kernel (jax.experimental.pallas.ops.tpu.flash_attention);
               sequence padding is masked with segment ids. A call with a bias goes to
               `blockwise` (`resolve`): the kernel's `ab` is a dense [B, H, Nq, Nk] array, as
               large as the logits the kernel exists to avoid.
    auto       per backend and size (`resolve`): TPU -> pallas, GPU -> cudnn (bf16/fp16 inputs;
               else blockwise), CPU -> xla below AUTO_BLOCKWISE_LOGITS logits per (batch, head),
               blockwise from there (the pod's 1,471-token self-attention; `tau0 plan` on CPU)

Biases. Every bias the models pass varies along keys only: the text-padding logit of
`wan.text_context` ([Nk]) and the missing-view key mask of the action branch ([B, 1, 1, Nk],
0 or MISSING_KEY_BIAS). `xla` and `cudnn` take any bias broadcastable to [B, H, Nq, Nk];
`blockwise` takes biases broadcastable to [B, H, 1, Nk] and names the shape otherwise.
"""

from __future__ import annotations

import functools
import math

import jax
import jax.numpy as jnp

IMPLS = ("xla", "blockwise", "cudnn", "pallas", "auto")
BLOCK_Q = 512  # query rows per tile of `blockwise`
BLOCK_K = 512  # key rows per tile of `blockwise`
AUTO_BLOCKWISE_LOGITS = 1024 * 1024  # Nq·Nk from which `auto` on CPU goes blockwise
_PAD_BIAS = -1e30  # logit of a padded key: exp(_PAD_BIAS - max) is exactly 0 in fp32


def attention(q, k, v, *, impl: str = "xla", bias=None, block_q: int = BLOCK_Q, block_k: int = BLOCK_K) -> jax.Array:
    """Softmax attention with kernel `impl` (module docstring). q [B, Nq, H, Dh], k/v [B, Nk, H, Dh];
    `bias` broadcastable to [B, H, Nq, Nk] is added to the fp32 logits. Returns [B, Nq, H, Dh]
    in q's dtype."""
    impl = resolve(impl, q.dtype, nq=q.shape[1], nk=k.shape[1], has_bias=bias is not None)
    if impl == "xla":
        return einsum_attention(q, k, v, bias)
    if impl == "blockwise":
        return blockwise_attention(q, k, v, bias, block_q=block_q, block_k=block_k)
    if impl == "cudnn":
        return cudnn_attention(q, k, v, bias)
    if impl == "pallas":
        return pallas_attention(q, k, v)
    raise AssertionError(impl)  # resolve() returned an unknown name


def resolve(
    impl: str, dtype=jnp.float32, backend: str | None = None, *, nq: int = 0, nk: int = 0, has_bias: bool = False
) -> str:
    """The implementation `impl` runs as: itself, or for "auto" the one for `backend`
    (default: JAX's default backend), the input dtype and the Nq x Nk logits. A biased call
    never runs `pallas` (its `ab` is a dense [B, H, Nq, Nk] array): it runs `blockwise`."""
    if impl not in IMPLS:
        raise ValueError(f"unknown attention impl {impl!r}; expected one of {', '.join(IMPLS)}")
    if impl == "auto":
        impl = _auto(dtype, backend or jax.default_backend(), nq * nk)
    return "blockwise" if impl == "pallas" and has_bias else impl


def _auto(dtype, backend: str, logits: int) -> str:
    if backend == "tpu":
        return "pallas"
    if backend in ("gpu", "cuda", "rocm"):
        return "cudnn" if jnp.dtype(dtype) in (jnp.bfloat16, jnp.float16) else "blockwise"
    return "blockwise" if logits >= AUTO_BLOCKWISE_LOGITS else "xla"


# ----------------------------------------------------------------------------------------
# The einsum reference
# ----------------------------------------------------------------------------------------


def einsum_attention(q, k, v, bias=None):
    """fp32 logits [B, H, Nq, Nk] and softmax; probabilities cast to v's dtype for the second matmul."""
    scale = 1.0 / math.sqrt(q.shape[-1])
    logits = jnp.einsum("bqhd,bkhd->bhqk", q, k, preferred_element_type=jnp.float32) * scale
    if bias is not None:
        logits = logits + bias.astype(jnp.float32)
    probs = jax.nn.softmax(logits, axis=-1).astype(v.dtype)
    return jnp.einsum("bhqk,bkhd->bqhd", probs, v)


# ----------------------------------------------------------------------------------------
# Blockwise (online softmax) with a recomputing VJP
# ----------------------------------------------------------------------------------------


def _rank4(bias):
    """A bias of rank <= 4 as rank 4, leading axes of 1 added: [Nk] -> [1, 1, 1, Nk]."""
    return bias.reshape((1,) * (4 - bias.ndim) + tuple(bias.shape))


def key_bias(bias, q_shape, k_shape):
    """A bias broadcastable to [B, H, 1, Nk] as fp32 [B', H', Nk] (B' in {1, B}, H' in {1, H});
    zeros when None. Raises naming the shape when the bias varies along queries."""
    b, _, h, _ = q_shape
    nk = k_shape[1]
    if bias is None:
        return jnp.zeros((1, 1, nk), jnp.float32)
    shape = (1,) * (4 - bias.ndim) + tuple(bias.shape)  # as _rank4 gives it, checked before reshaping
    ok = bias.ndim <= 4 and shape[0] in (1, b) and shape[1] in (1, h) and shape[2] == 1 and shape[3] in (1, nk)
    if not ok:
        raise ValueError(
            f"blockwise attention takes biases broadcastable to [B, H, 1, Nk] = [{b}, {h}, 1, {nk}] "
            f"(key biases: text padding, missing-view masks), got {tuple(bias.shape)} for q {tuple(q_shape)}; "
            "use impl='xla' for a bias that varies along queries"
        )
    full = jnp.broadcast_to(_rank4(bias).astype(jnp.float32), (shape[0], shape[1], 1, nk))
    return full[:, :, 0, :]


def _blocks(x, size: int, axis: int, fill: float = 0.0):
    """Pad `axis` of x up to a multiple of `size` with `fill`, then move the block index first:
    [..., N, ...] -> [N/size, ..., size, ...]."""
    n = x.shape[axis]
    pad = -n % size
    if pad:
        widths = [(0, 0)] * x.ndim
        widths[axis] = (0, pad)
        x = jnp.pad(x, widths, constant_values=fill)
    shape = x.shape[:axis] + ((n + pad) // size, size) + x.shape[axis + 1 :]
    return jnp.moveaxis(x.reshape(shape), axis, 0)


def _unblock(x, axis: int, n: int):
    """Inverse of `_blocks` (block index first, block at `axis` + 1 of the result) cut to n."""
    x = jnp.moveaxis(x, 0, axis)
    shape = x.shape[:axis] + (x.shape[axis] * x.shape[axis + 1],) + x.shape[axis + 2 :]
    return jax.lax.slice_in_dim(x.reshape(shape), 0, n, axis=axis)


def blockwise_attention(q, k, v, bias=None, *, block_q: int = BLOCK_Q, block_k: int = BLOCK_K) -> jax.Array:
    """Attention equal to `einsum_attention` (fp32 statistics), one [B, H, block_q, block_k]
    tile at a time; `bias` broadcastable to [B, H, 1, Nk] (`key_bias`)."""
    kb = key_bias(bias, q.shape, k.shape)
    out = _blockwise(q, k, v, kb, balanced_block(q.shape[1], block_q), balanced_block(k.shape[1], block_k))
    return out  # type: ignore[return-value]  # custom_vjp erases the return type


def balanced_block(n: int, most: int) -> int:
    """The tile for a sequence of n: as few tiles as `most` allows, of equal size (1,471 rows in
    tiles of at most 512 -> 3 of 491, not 512 + 512 + 447 padded to 1,536)."""
    tiles = -(-n // most)
    return -(-n // tiles)


@functools.partial(jax.custom_vjp, nondiff_argnums=(4, 5))
def _blockwise(q, k, v, kb, block_q: int, block_k: int):
    return _blockwise_fwd(q, k, v, kb, block_q, block_k)[0]


def _tile_logits(q_i, k_j, kb_j, scale):
    """fp32 logits of one tile: q_i [B, bq, H, Dh], k_j [B, bk, H, Dh], kb_j [B', H', bk] -> [B, H, bq, bk]."""
    s = jnp.einsum("bqhd,bkhd->bhqk", q_i, k_j, preferred_element_type=jnp.float32) * scale
    return s + kb_j[:, :, None, :]


def _blockwise_fwd(q, k, v, kb, block_q: int, block_k: int):
    nq, dh = q.shape[1], q.shape[-1]
    scale = 1.0 / math.sqrt(dh)
    qb = _blocks(q, block_q, 1)  # [nQ, B, bq, H, Dh]
    kbk = _blocks(k, block_k, 1)  # [nK, B, bk, H, Dh]
    vb = _blocks(v, block_k, 1)
    biasb = _blocks(kb, block_k, 2, fill=_PAD_BIAS)  # [nK, B', H', bk]: padded keys get no weight

    def one_query_block(q_i):  # [B, bq, H, Dh] -> out [B, bq, H, Dh] (v dtype), lse [B, H, bq]
        b, bq, h, _ = q_i.shape

        def step(carry, kv):
            m, l, acc = carry  # m, l [B, H, bq]; acc [B, H, bq, Dh] fp32
            k_j, v_j, kb_j = kv
            s = _tile_logits(q_i, k_j, kb_j, scale)
            m_new = jnp.maximum(m, s.max(-1))
            p = jnp.exp(s - m_new[..., None])
            corr = jnp.exp(m - m_new)
            pv = jnp.einsum("bhqk,bkhd->bhqd", p.astype(v_j.dtype), v_j, preferred_element_type=jnp.float32)
            return (m_new, l * corr + p.sum(-1), acc * corr[..., None] + pv), None

        init = (
            jnp.full((b, h, bq), -jnp.inf, jnp.float32),
            jnp.zeros((b, h, bq), jnp.float32),
            jnp.zeros((b, h, bq, v.shape[-1]), jnp.float32),
        )
        (m, l, acc), _ = jax.lax.scan(step, init, (kbk, vb, biasb))
        out = (acc / l[..., None]).transpose(0, 2, 1, 3)  # [B, bq, H, Dh]
        return out.astype(q.dtype), m + jnp.log(l)

    outb, lseb = jax.lax.map(one_query_block, qb)  # [nQ, B, bq, H, Dh], [nQ, B, H, bq]
    out = _unblock(outb, 1, nq)
    lse = _unblock(lseb, 2, nq)  # [B, H, Nq]
    return out, (q, k, v, kb, out, lse)


def _blockwise_bwd(block_q: int, block_k: int, res, d_out):
    """FlashAttention-2's backward: per key block j (outer scan, emitting dK_j, dV_j, d bias_j)
    and query block i (inner scan, carrying them), P = exp(S − lse) is recomputed;
    dV += Pᵀ dO, dS = P ∘ (dO Vᵀ − rowsum(dO ∘ O)), dQ += dS K / √Dh, dK += dSᵀ Q / √Dh."""
    q, k, v, kb, out, lse = res
    nq, nk, dh = q.shape[1], k.shape[1], q.shape[-1]
    scale = 1.0 / math.sqrt(dh)
    delta = jnp.einsum("bqhd,bqhd->bhq", d_out.astype(jnp.float32), out.astype(jnp.float32))  # [B, H, Nq]
    qb, dob = _blocks(q, block_q, 1), _blocks(d_out, block_q, 1)  # [nQ, B, bq, H, Dh]
    lseb = _blocks(lse, block_q, 2)  # [nQ, B, H, bq] (padded rows: lse 0, dO 0 -> no gradient)
    deltab = _blocks(delta, block_q, 2)
    kbk, vb = _blocks(k, block_k, 1), _blocks(v, block_k, 1)  # [nK, B, bk, H, Dh]
    biasb = _blocks(kb, block_k, 2, fill=_PAD_BIAS)  # [nK, B', H', bk]

    def one_key_block(dq, kv):
        k_j, v_j, kb_j = kv

        def step(acc, qs):
            dk, dv, dbias = acc
            q_i, do_i, lse_i, delta_i = qs
            p = jnp.exp(_tile_logits(q_i, k_j, kb_j, scale) - lse_i[..., None])  # [B, H, bq, bk]
            dv = dv + jnp.einsum("bhqk,bqhd->bkhd", p, do_i, preferred_element_type=jnp.float32)
            dp = jnp.einsum("bqhd,bkhd->bhqk", do_i, v_j, preferred_element_type=jnp.float32)
            ds = p * (dp - delta_i[..., None])
            dq_i = jnp.einsum("bhqk,bkhd->bqhd", ds, k_j, preferred_element_type=jnp.float32) * scale
            dk = dk + jnp.einsum("bhqk,bqhd->bkhd", ds, q_i, preferred_element_type=jnp.float32) * scale
            return (dk, dv, dbias + ds.sum(2)), dq_i

        zeros = jnp.zeros(k_j.shape, jnp.float32)
        dbias0 = jnp.zeros((q.shape[0], q.shape[2], k_j.shape[1]), jnp.float32)  # [B, H, bk]
        (dk, dv, dbias), dqb = jax.lax.scan(step, (zeros, zeros, dbias0), (qb, dob, lseb, deltab))
        return dq + dqb, (dk, dv, dbias)

    dq0 = jnp.zeros(qb.shape, jnp.float32)  # [nQ, B, bq, H, Dh]
    dqb, (dkb, dvb, dbiasb) = jax.lax.scan(one_key_block, dq0, (kbk, vb, biasb))
    dq = _unblock(dqb, 1, nq).astype(q.dtype)
    dk = _unblock(dkb, 1, nk).astype(k.dtype)
    dv = _unblock(dvb, 1, nk).astype(v.dtype)
    dbias = _unblock(dbiasb, 2, nk)  # [B, H, Nk]; sum over the bias's broadcast dimensions
    dbias = dbias.sum(axis=tuple(i for i in (0, 1) if kb.shape[i] == 1), keepdims=True)
    return dq, dk, dv, dbias.astype(kb.dtype)


_blockwise.defvjp(_blockwise_fwd, _blockwise_bwd)


# ----------------------------------------------------------------------------------------
# Accelerator kernels
# ----------------------------------------------------------------------------------------


def cudnn_bias(bias, nq: int, nk: int):
    """A bias for the cuDNN kernel, which needs rank 4 with the full [Nq, Nk] trailing dims and
    takes batch and head dims of 1 or full: [B?, H?, Nq?, Nk?] -> [B', H', Nq, Nk]."""
    bias = _rank4(bias)
    return jnp.broadcast_to(bias, (bias.shape[0], bias.shape[1], nq, nk))


def cudnn_attention(q, k, v, bias=None):
    """jax.nn.dot_product_attention(implementation="cudnn"): bf16/fp16 on a GPU. With a bias,
    cuDNN's backward pass needs even sequence lengths (the pod's 1,471 video tokens and 513
    text keys are odd): an odd length is padded by one, the padded key masked by its bias and
    the padded query row dropped."""
    if q.dtype not in (jnp.bfloat16, jnp.float16):
        raise ValueError(
            f"attention impl 'cudnn' needs bf16/fp16 inputs, got q {q.dtype} {q.shape}; "
            "set dtype=bfloat16 or attention=blockwise"
        )
    if bias is None:
        return jax.nn.dot_product_attention(q, k, v, implementation="cudnn")
    nq = q.shape[1]
    q, k, v, bias = pad_to_even(q, k, v, bias)
    bias = cudnn_bias(bias, q.shape[1], k.shape[1]).astype(q.dtype)
    out = jax.nn.dot_product_attention(q, k, v, bias=bias, implementation="cudnn")
    return out[:, :nq]


def pad_to_even(q, k, v, bias):
    """q, k, v and a key bias padded to even Nq / Nk (`cudnn_attention`); the padded key gets
    the bias _PAD_BIAS (no weight), the padded query row is zeros (cut off by the caller)."""
    bias = _rank4(bias)
    nk = k.shape[1]
    if nk % 2:
        widths = ((0, 0), (0, 1), (0, 0), (0, 0))
        k, v = jnp.pad(k, widths), jnp.pad(v, widths)
        bias = jnp.broadcast_to(bias, (*bias.shape[:3], nk))
        bias = jnp.pad(bias, ((0, 0), (0, 0), (0, 0), (0, 1)), constant_values=_PAD_BIAS)
    if q.shape[1] % 2:
        q = jnp.pad(q, ((0, 0), (0, 1), (0, 0), (0, 0)))
        if bias.shape[2] != 1:  # a bias that varies along queries gets a row for the padded one
            bias = jnp.pad(bias, ((0, 0), (0, 0), (0, 1), (0, 0)))
    return q, k, v, bias


PALLAS_BLOCK = 128  # the TPU kernel's tile (sequence lengths are padded up to a multiple)


def pallas_attention(q, k, v, *, block: int = PALLAS_BLOCK):
    """The Pallas TPU flash kernel, no bias. Sequences are padded to a multiple of `block`;
    segment ids (0 real, 1 padding) keep the padded keys out of every real query's softmax."""
    # Pallas' TPU ops load only when this kernel runs (they import the Mosaic lowering)
    from jax.experimental.pallas.ops.tpu import flash_attention as fa

    nq, nk = q.shape[1], k.shape[1]
    pad_q, pad_k = -nq % block, -nk % block
    qt, kt, vt = (x.transpose(0, 2, 1, 3) for x in (q, k, v))  # [B, H, N, Dh]
    qt = jnp.pad(qt, ((0, 0), (0, 0), (0, pad_q), (0, 0)))
    kt = jnp.pad(kt, ((0, 0), (0, 0), (0, pad_k), (0, 0)))
    vt = jnp.pad(vt, ((0, 0), (0, 0), (0, pad_k), (0, 0)))
    segments = None
    if pad_q or pad_k:
        b = q.shape[0]
        seg_q = jnp.broadcast_to((jnp.arange(nq + pad_q) >= nq).astype(jnp.int32), (b, nq + pad_q))
        seg_k = jnp.broadcast_to((jnp.arange(nk + pad_k) >= nk).astype(jnp.int32), (b, nk + pad_k))
        segments = fa.SegmentIds(q=seg_q, kv=seg_k)
    sizes = fa.BlockSizes(
        block_q=block,
        block_k_major=block,
        block_k=block,
        block_b=1,
        block_q_major_dkv=block,
        block_k_major_dkv=block,
        block_k_dkv=block,
        block_q_dkv=block,
        block_k_major_dq=block,
        block_k_dq=block,
        block_q_dq=block,
    )
    out = fa.flash_attention(qt, kt, vt, segment_ids=segments, sm_scale=1.0 / math.sqrt(q.shape[-1]), block_sizes=sizes)
    return out[:, :, :nq].transpose(0, 2, 1, 3).astype(q.dtype)
