"""One self-contained GPU check: matmul peak, a 5 B-width Wan train step and its MFU, three
attention kernels, the VAM action-query latency and the Wan2.2 VAE's streaming encode rate.

Run it on a bare GPU machine (it imports only jax, optax, numpy and the standard library, so
any recent `pip install "jax[cuda12]" optax` is enough; nothing from this repository):

    python experiments/bench/gpu_check.py --out gpu_check.json             # ~4 min on one H100
    python experiments/bench/gpu_check.py --sections matmul_peak,attention  # a subset
    JAX_PLATFORMS=cpu python experiments/bench/gpu_check.py --tiny         # CPU smoke run, < 1 min

It writes one JSON (`--out`) and prints a short summary. Every section is guarded: a failure
is recorded as {"error": ...} and the other sections still run. Every section has a
wall-time budget (`--budget-s`): timing loops stop early and later variants are skipped
once it is spent (a compilation in flight is never interrupted). Times are medians of
several calls after one warm-up call (the warm-up, which includes compilation, is
`first_call_s`). All weights are random; every number is recorded beside its sizes.
The model pieces are compact copies of tau0_jax/models (Wan block, action block, VAE
encoder, same parameter names); tests/experiments/test_gpu_check.py checks that they
compute what `wan.block`, `action_dit.block` and `vae.encode` compute.

Sections and what their numbers mean:

matmul_peak   measured bf16 n×n @ n×n matmul FLOP/s (2n³ per call): the denominator of every
              MFU here. `nominal_peak_flops` is the vendor's dense bf16 figure where known.
train_step    forward + backward + optax AdamW update of `--layers` Wan2.2-TI2V-5B blocks
              (dim 3072, 24 heads × 128, ffn 14336; the text embedding 4096 → 3072 of 512
              text tokens; patch embedding and head) on `--batch` samples of 1,471 tokens
              (the pod's VAM sample: 6 latent frames × 240 canvas tokens + 31 action
              tokens, run here as one video sequence). fp32 master weights, bf16 matmuls,
              fp32 norms/softmax/residual stream, jax.checkpoint per block, lax.scan over
              the stacked blocks. `model_flops` counts matmuls only (2·m·n·k each, attention
              QKᵀ and PV included), forward × 3 for forward + backward; the remat
              recomputation is NOT counted. MFU = model FLOP/s / measured matmul peak.
              One entry per attention kernel (`--train-attention`).
attention     [B, N, H, Dh] bf16 attention at N = 1,471 in two cases: self-attention with a
              per-sample key bias [B, 1, 1, N] (0 / -1e9, a different masked span per
              sample) and cross-attention to text keys with Wan's one-pad-key bias
              [1, 1, 1, L+1] (0 for the L tokens, log(512 − L) for the pad key). Kernels:
              `einsum` (fp32 softmax), `cudnn` (jax.nn.dot_product_attention, bias
              broadcast to [B, 1, Nq, Nk]), `cudnn_pad_even` (the same after padding Nq, Nk
              to even lengths: JAX's cuDNN path refuses bias + backward at odd lengths), and
              `blockwise` (pure-JAX online softmax over key blocks, queries in blocks, a
              custom_vjp that recomputes the blocks in the backward pass). Errors are
              against the einsum attention of the fp32-cast inputs at HIGHEST precision:
              `*_max_abs_err` = max |x − ref|, `*_rel_err` = max |x − ref| / max |ref|, for
              the output and the gradients of Σ out·g (fixed random g) w.r.t. q, k, v.
              `fwd_ms`, `fwd_bwd_ms`: jitted forward, and forward + those gradients.
vam_query     one VAM action-only query at the paper's sizes: the 30-block video DiT over
              1 clean context + 5 pure-noise future latent frames (6 × 240 = 1,440 tokens;
              text K/V cached once per task, `text_cache_ms`), producing each action
              block's cross-attention K/V, then 10 Euler flow steps of the 30-block action
              DiT (14 heads × 64 = 896, ffn 3584, 1 state + 30 action tokens, A = S = 37)
              for C candidates. `query_ms` = `video_pass_ms` + `action_steps_ms`, bf16
              weights and matmuls. `paper_rtx5090_ms` holds the paper's RTX 5090 figures.
vae_encode    the Wan2.2 VAE encoder (z 48, base 160, dim_mult [1, 2, 4, 4], 2 res blocks
              per stage, patch 2, causal 3D convs, temporal downsampling in stages 2 and 3,
              the mid attention block) at its real widths, streaming: the first frame
              alone, then 4-frame chunks carrying each causal conv's last 2 input frames.
              Timed: the steady-state 4-frame chunk (the first frame's call is not).
              `frames_per_s` = batch · 4 / median chunk time at 256×320; `shard_build`
              turns it into GPU-hours for 4.5–5.9 billion view-frames.
"""

from __future__ import annotations

import argparse
import dataclasses
import functools
import importlib.metadata
import json
import math
import platform
import statistics
import sys
import time
import traceback
from collections.abc import Callable
from typing import Any, cast

import jax
import jax.numpy as jnp
import numpy as np
import optax

F32 = jnp.float32
COMPUTE = jnp.bfloat16  # matmul dtype of every model here; norms, softmax, residuals stay fp32
EPS = 1e-6  # Wan's LayerNorm / RMSNorm eps
MASKED = -1e9  # logit bias of an excluded key (finite, as the model code uses)
PAD_LOGIT = -1e30  # logit of a key added only to fill a block (exp underflows to exactly 0)

# Vendor dense bf16 peaks (no sparsity), matched against device_kind in this order.
NOMINAL_BF16_FLOPS = (("H100 PCIe", 756e12), ("H100", 989e12), ("H200", 989e12), ("A100", 312e12))
PAPER_RTX5090_MS = (220, 180, 140)  # τ0-WM paper, VAM action-query latency on an RTX 5090
SHARD_VIEW_FRAMES = (4.5e9, 5.9e9)  # view-frames the pretraining shards encode (low, high estimate)


# ----------------------------------------------------------------------------------------
# Sizes: the real ones and a tiny CPU set
# ----------------------------------------------------------------------------------------


@dataclasses.dataclass(frozen=True)
class WanSizes:
    heads: int = 24
    head_dim: int = 128
    ffn: int = 14336
    text_dim: int = 4096  # umT5 width
    in_features: int = 192  # 48 latent channels × patch (1, 2, 2)
    freq_dim: int = 256

    @property
    def dim(self) -> int:
        return self.heads * self.head_dim


@dataclasses.dataclass(frozen=True)
class ActionSizes:
    heads: int = 14
    head_dim: int = 64
    ffn: int = 3584
    horizon: int = 30
    action_dim: int = 37
    state_dim: int = 37
    freq_dim: int = 256

    @property
    def dim(self) -> int:
        return self.heads * self.head_dim


@dataclasses.dataclass(frozen=True)
class VAESizes:
    base_dim: int = 160
    dim_mult: tuple[int, ...] = (1, 2, 4, 4)
    z_dim: int = 48
    num_res_blocks: int = 2
    temporal_down: tuple[bool, ...] = (False, True, True)
    patch: int = 2
    height: int = 256
    width: int = 320
    batch: int = 8  # view clips encoded together


@dataclasses.dataclass(frozen=True)
class Plan:
    """Every size the sections use (FULL on a GPU, TINY for the CPU smoke run)."""

    matmul_n: int = 8192
    repeats: int = 10
    wan: WanSizes = WanSizes()
    grid_hw: tuple[int, int] = (8, 30)  # canvas tokens per latent frame: 3 views × (8 × 10)
    # train_step
    train_tokens: int = 1471
    train_text_tokens: int = 512
    train_batch: int = 2
    train_layers: int = 4
    train_attention: tuple[str, ...] = ("cudnn", "xla")
    # attention
    attn_batch: int = 2
    attn_tokens: int = 1471
    attn_text_tokens: int = 64  # real text tokens; + 1 pad key
    text_len: int = 512  # Wan pads the text to this many rows
    attn_dtypes: tuple[str, ...] = ("bfloat16",)
    block: int = 512  # blockwise attention's query and key block
    # vam_query
    vam_layers: int = 30
    vam_frames: int = 6  # 1 context + 5 future latent frames
    vam_text_tokens: int = 64
    vam_candidates: tuple[int, ...] = (1, 8)
    vam_steps: int = 10
    vam_attention: str = "cudnn"
    action: ActionSizes = ActionSizes()
    # vae_encode
    vae: VAESizes = VAESizes()
    # seconds per section
    budgets: tuple[tuple[str, float], ...] = (
        ("matmul_peak", 20),
        ("train_step", 80),
        ("attention", 75),
        ("vam_query", 60),
        ("vae_encode", 40),
    )


FULL = Plan()
TINY = Plan(
    matmul_n=256,
    repeats=3,
    wan=WanSizes(heads=2, head_dim=16, ffn=64, text_dim=32, in_features=16, freq_dim=16),
    grid_hw=(3, 4),
    train_tokens=37,
    train_text_tokens=8,
    train_layers=2,
    train_attention=("xla",),
    attn_tokens=37,
    attn_text_tokens=8,
    text_len=16,
    attn_dtypes=("float32", "bfloat16"),
    block=16,
    vam_layers=2,
    vam_frames=2,
    vam_text_tokens=8,
    vam_candidates=(2,),
    vam_attention="xla",
    action=ActionSizes(heads=2, head_dim=8, ffn=32, horizon=6, action_dim=5, state_dim=4, freq_dim=16),
    # two down stages, both temporal: the same kinds of layer as the real encoder, fewer of them
    vae=VAESizes(base_dim=8, dim_mult=(1, 2, 2), z_dim=4, temporal_down=(True, True), height=32, width=32, batch=1),
    budgets=tuple((name, 300.0) for name, _ in FULL.budgets),  # a safety net only: tiny runs everything
)

SECTIONS = ("matmul_peak", "train_step", "attention", "vam_query", "vae_encode")


# ----------------------------------------------------------------------------------------
# Timing and budgets
# ----------------------------------------------------------------------------------------


class Budget:
    """A section's wall-time budget, checked between calls (compilation is never cut short)."""

    def __init__(self, seconds: float):
        self.seconds = seconds
        self.start = time.perf_counter()

    def elapsed(self) -> float:
        return time.perf_counter() - self.start

    def over(self) -> bool:
        return self.elapsed() > self.seconds

    def skipped(self) -> dict:
        return {"skipped": f"section budget of {self.seconds:g} s spent"}


def time_calls(fn: Callable[[], Any], budget: Budget, repeats: int) -> dict:
    """One warm-up call (compiles), then up to `repeats` timed calls (at least one) while the
    budget lasts. Times in ms; the result of the last call under "value"."""
    t0 = time.perf_counter()
    value = jax.block_until_ready(fn())
    first = time.perf_counter() - t0
    times: list[float] = []
    while len(times) < repeats and not (times and budget.over()):
        t = time.perf_counter()
        value = jax.block_until_ready(fn())
        times.append(time.perf_counter() - t)
    return {
        "median_ms": 1e3 * statistics.median(times),
        "min_ms": 1e3 * min(times),
        "runs": len(times),
        "first_call_s": round(first, 3),
        "value": value,
    }


def timing_record(t: dict) -> dict:
    return {k: (round(v, 4) if isinstance(v, float) else v) for k, v in t.items() if k != "value"}


def error_record(e: BaseException) -> dict:
    lines = traceback.format_exception(type(e), e, e.__traceback__)
    return {"error": f"{type(e).__name__}: {e}"[:2000], "traceback_tail": "".join(lines)[-3000:]}


# ----------------------------------------------------------------------------------------
# Parameters: a nested dict of leaf specs -> random arrays
# ----------------------------------------------------------------------------------------

# Leaf spec: (kind, shape). "dense"/"conv": N(0, 1/fan_in), fan_in = shape[-2] for a dense
# kernel [(L,) in, out], every axis but the last for a conv kernel; "mod": N(0, 1/dim)
# (Wan's AdaLN `modulation`); "zeros" / "ones".


def dense_spec(d_in: int, d_out: int) -> dict:
    return {"kernel": ("dense", (d_in, d_out)), "bias": ("zeros", (d_out,))}


def stack_spec(spec: dict, layers: int) -> dict:
    """The same spec with a leading layers axis (for lax.scan over blocks)."""
    return jax.tree.map(lambda leaf: (leaf[0], (layers, *leaf[1])), spec, is_leaf=lambda x: isinstance(x, tuple))


def _leaves(spec: dict):
    return jax.tree.flatten(spec, is_leaf=lambda x: isinstance(x, tuple))


def _std(kind: str, shape: tuple[int, ...]) -> float:
    fan_in = {"dense": shape[-2], "conv": math.prod(shape[:-1]), "mod": shape[-1]}[kind]
    return 1.0 / math.sqrt(fan_in)


def init_tree(key: jax.Array, spec: dict, dtype) -> dict:
    """Random params on the device (jit this: eager init would compile op by op)."""
    leaves, treedef = _leaves(spec)
    out = []
    for k, (kind, shape) in zip(jax.random.split(key, len(leaves)), leaves):
        if kind in ("zeros", "ones"):
            out.append((jnp.zeros if kind == "zeros" else jnp.ones)(shape, dtype))
        else:
            out.append((jax.random.normal(k, shape, F32) * _std(kind, shape)).astype(dtype))
    return jax.tree.unflatten(treedef, out)


HOST_INIT_MAX = 2**22  # trees up to this many numbers are drawn with numpy (the --tiny sizes)


def init_params(spec: dict, dtype, seed: int = 0) -> dict:
    """Random params: one jit-compiled draw per leaf on the device, or, for small trees, numpy
    on the host (XLA:CPU compiles each leaf's draw separately: tens of seconds for a VAE)."""
    leaves, treedef = _leaves(spec)
    if sum(math.prod(shape) for _, shape in leaves) > HOST_INIT_MAX:
        return jax.jit(functools.partial(init_tree, spec=spec, dtype=dtype))(jax.random.key(seed))
    rng = np.random.default_rng(seed)
    out = []
    for kind, shape in leaves:
        if kind in ("zeros", "ones"):
            x = np.full(shape, 0.0 if kind == "zeros" else 1.0, np.float32)
        else:
            x = rng.standard_normal(shape, np.float32) * _std(kind, shape)
        out.append(jnp.asarray(x, dtype))
    return jax.tree.unflatten(treedef, out)


def count_params(params) -> int:
    return int(sum(x.size for x in jax.tree.leaves(params)))


# ----------------------------------------------------------------------------------------
# Layers (the math of tau0_jax/models/layers.py)
# ----------------------------------------------------------------------------------------


def dense(p: dict, x, dtype=COMPUTE):
    """x @ kernel + bias in `dtype`."""
    return jnp.dot(x.astype(dtype), p["kernel"].astype(dtype)) + p["bias"].astype(dtype)


def layer_norm(x, p: dict | None = None):
    """fp32 LayerNorm over the last axis; affine (Wan's norm3) when `p` has scale and bias."""
    x = x.astype(F32)
    mean = jnp.mean(x, axis=-1, keepdims=True)
    y = (x - mean) * jax.lax.rsqrt(jnp.mean(jnp.square(x - mean), axis=-1, keepdims=True) + EPS)
    return y if p is None else y * p["scale"].astype(F32) + p["bias"].astype(F32)


def rms_norm(x, scale):
    """fp32 RMSNorm with a scale over the last axis (all heads at once for q/k)."""
    x = x.astype(F32)
    return x * jax.lax.rsqrt(jnp.mean(jnp.square(x), axis=-1, keepdims=True) + EPS) * scale.astype(F32)


def sinusoid(positions, dim: int):
    """Wan's cos-first sinusoid: [cos(p·f_i), sin(p·f_i)], f_i = 10000^(-i/(dim/2))."""
    half = dim // 2
    freqs = jnp.exp(-math.log(10000.0) * jnp.arange(half, dtype=F32) / half)
    angles = positions.astype(F32)[..., None] * freqs
    return jnp.concatenate([jnp.cos(angles), jnp.sin(angles)], axis=-1)


def rope_angles_1d(positions: np.ndarray, dim: int, theta: float = 10000.0) -> np.ndarray:
    """[N] integer positions -> angles [N, dim/2]: pair j turns by p·θ^(−2j/dim) (float64)."""
    freqs = 1.0 / theta ** (np.arange(0, dim, 2, dtype=np.float64) / dim)
    return positions.astype(np.float64)[:, None] * freqs


def rope_3d(num_tokens: int, grid_hw: tuple[int, int], head_dim: int):
    """Wan's 3D RoPE tables (cos, sin) [N, head_dim/2] for tokens in (t, h, w) order on a grid
    of grid_hw tokens per frame (tokens past the last full frame continue in t). Channels:
    h = w = 2·(head_dim // 6), t the rest (44/42/42 for 128); t's pairs first, then h, w."""
    hp, wp = grid_hw
    i = np.arange(num_tokens)
    pos = (i // (hp * wp), (i // wp) % hp, i % wp)
    hw = 2 * (head_dim // 6)
    dims = (head_dim - 2 * hw, hw, hw)
    angles = np.concatenate([rope_angles_1d(p, d) for p, d in zip(pos, dims)], axis=-1)
    return jnp.asarray(np.cos(angles), F32), jnp.asarray(np.sin(angles), F32)


def rope_1d(num_tokens: int, head_dim: int):
    angles = rope_angles_1d(np.arange(num_tokens), head_dim)
    return jnp.asarray(np.cos(angles), F32), jnp.asarray(np.sin(angles), F32)


def apply_rope(x, rope):
    """Rotate interleaved channel pairs (x[2i], x[2i+1]) of x [B, N, H, Dh] by cos/sin [N, Dh/2]."""
    cos, sin = rope
    b, n, h, d = x.shape
    pairs = x.astype(F32).reshape(b, n, h, d // 2, 2)
    x1, x2 = pairs[..., 0], pairs[..., 1]
    c, s = cos[None, :, None, :], sin[None, :, None, :]
    return jnp.stack([x1 * c - x2 * s, x1 * s + x2 * c], axis=-1).reshape(b, n, h, d).astype(x.dtype)


# ----------------------------------------------------------------------------------------
# Attention: einsum reference, cuDNN, blockwise online softmax
# ----------------------------------------------------------------------------------------


def _precision(dtype):
    """fp32 matmuls at full precision (GPUs would otherwise use TF32); bf16 as is."""
    return jax.lax.Precision.HIGHEST if jnp.dtype(dtype) == jnp.float32 else None


def _pad_axis(x, axis: int, multiple: int, value: float = 0.0):
    pad = -x.shape[axis] % multiple
    if pad == 0:
        return x
    widths = [(0, 0)] * x.ndim
    widths[axis] = (0, pad)
    return jnp.pad(x, widths, constant_values=value)


def einsum_attention(q, k, v, bias=None):
    """q [B, Nq, H, Dh], k/v [B, Nk, H, Dh]; bias broadcastable to [B, H, Nq, Nk] (fp32 add).
    fp32 logits and softmax; returns [B, Nq, H, Dh] in v's dtype."""
    prec = _precision(q.dtype)
    logits = jnp.einsum("bqhd,bkhd->bhqk", q, k, preferred_element_type=F32, precision=prec)
    logits = logits / math.sqrt(q.shape[-1])
    if bias is not None:
        logits = logits + bias.astype(F32)
    probs = jax.nn.softmax(logits, axis=-1).astype(v.dtype)
    return jnp.einsum("bhqk,bkhd->bqhd", probs, v, precision=prec)


def cudnn_attention(q, k, v, bias=None, *, pad_even: bool = False):
    """jax.nn.dot_product_attention(implementation="cudnn"). The bias must be rank 4 with the
    full (Nq, Nk) trailing dims, so a key bias [B|1, 1, 1, Nk] is broadcast to [B|1, 1, Nq, Nk]
    in q's dtype. JAX's cuDNN path refuses a bias in training at odd Nq or Nk; `pad_even`
    pads both to even lengths (padded keys masked, padded query rows dropped)."""
    nq = q.shape[1]
    if pad_even and (q.shape[1] % 2 or k.shape[1] % 2):
        if bias is None:
            bias = jnp.zeros((1, 1, 1, k.shape[1]), F32)
        q = _pad_axis(q, 1, 2)
        k, v = _pad_axis(k, 1, 2), _pad_axis(v, 1, 2)
        bias = _pad_axis(bias.astype(F32), 3, 2, MASKED)
    if bias is not None:
        bias = jnp.broadcast_to(bias, (bias.shape[0], 1, q.shape[1], k.shape[1])).astype(q.dtype)
    out = jax.nn.dot_product_attention(q, k, v, bias=bias, implementation="cudnn")
    return cast(jax.Array, out)[:, :nq]  # typed as possibly (out, residual): that is return_residual=True


def _to_blocks(x, block: int):
    """[B, H, N, ...] (N a multiple of block) -> [N/block, B, H, block, ...]."""
    b, h, n = x.shape[:3]
    return jnp.moveaxis(x.reshape(b, h, n // block, block, *x.shape[3:]), 2, 0)


def _from_blocks(x):
    """[n, B, H, block, ...] -> [B, H, n·block, ...]."""
    x = jnp.moveaxis(x, 0, 2)
    b, h, n, block = x.shape[:4]
    return x.reshape(b, h, n * block, *x.shape[4:])


def _key_bias_blocks(bias, block: int):
    """Key bias [Bb, 1, 1, Nk] -> [Nk'/block, Bb, 1, 1, block]; keys added by padding get PAD_LOGIT."""
    bias = _pad_axis(bias.astype(F32), 3, block, PAD_LOGIT)
    bb, nk = bias.shape[0], bias.shape[3]
    return jnp.moveaxis(bias.reshape(bb, 1, 1, nk // block, block), 3, 0)


def _flash_forward(q, k, v, bias, block_q: int, block_k: int):
    """q [B, H, Nq, D], k/v [B, H, Nk, D], bias [Bb, 1, 1, Nk] -> out [B, H, Nq, D] (q's dtype)
    and the log-sum-exp of each query's logits [B, H, Nq] (fp32)."""
    b, h, nq, d = q.shape
    scale, prec = 1.0 / math.sqrt(d), _precision(q.dtype)
    qb = _to_blocks(_pad_axis(q, 2, block_q), block_q)  # [nQ, B, H, bq, D]
    kb = _to_blocks(_pad_axis(k, 2, block_k), block_k)  # [nK, B, H, bk, D]
    vb = _to_blocks(_pad_axis(v, 2, block_k), block_k)
    biasb = _key_bias_blocks(bias, block_k)  # [nK, Bb, 1, 1, bk]

    def one_query_block(qi):  # [B, H, bq, D]
        def step(carry, kv):
            m, l, acc = carry  # running max [B, H, bq], sum [B, H, bq], output [B, H, bq, D]
            kj, vj, bj = kv
            s = jnp.einsum("bhqd,bhkd->bhqk", qi, kj, preferred_element_type=F32, precision=prec) * scale + bj
            m_new = jnp.maximum(m, s.max(axis=-1))
            p = jnp.exp(s - m_new[..., None])  # [B, H, bq, bk]
            alpha = jnp.exp(m - m_new)
            pv = jnp.einsum("bhqk,bhkd->bhqd", p.astype(vj.dtype), vj, preferred_element_type=F32, precision=prec)
            return (m_new, l * alpha + p.sum(axis=-1), acc * alpha[..., None] + pv), None

        init = (
            jnp.full((b, h, block_q), -jnp.inf, F32),
            jnp.zeros((b, h, block_q), F32),
            jnp.zeros((b, h, block_q, d), F32),
        )
        (m, l, acc), _ = jax.lax.scan(step, init, (kb, vb, biasb))
        return (acc / l[..., None]).astype(q.dtype), m + jnp.log(l)

    out, lse = jax.lax.map(one_query_block, qb)  # [nQ, B, H, bq, D], [nQ, B, H, bq]
    return _from_blocks(out)[:, :, :nq], _from_blocks(lse)[:, :, :nq]


def _flash_backward(q, k, v, bias, out, lse, dout, block_q: int, block_k: int):
    """Gradients (dq, dk, dv) in fp32, [B, H, N, D] each, recomputing every logit block:
    an outer scan over key blocks (accumulating dk, dv of the block), an inner scan over
    query blocks whose dq contributions are summed over the key blocks."""
    nq, nk, d = q.shape[2], k.shape[2], q.shape[3]
    dt, scale, prec = q.dtype, 1.0 / math.sqrt(d), _precision(q.dtype)
    delta = jnp.sum(dout.astype(F32) * out.astype(F32), axis=-1)  # [B, H, Nq] = rowsum(dO ∘ O)
    qb = _to_blocks(_pad_axis(q, 2, block_q), block_q)
    dob = _to_blocks(_pad_axis(dout, 2, block_q), block_q)
    lseb = _to_blocks(_pad_axis(lse, 2, block_q, jnp.inf), block_q)  # padded rows: p = exp(-inf) = 0
    deltab = _to_blocks(_pad_axis(delta, 2, block_q), block_q)
    kb = _to_blocks(_pad_axis(k, 2, block_k), block_k)
    vb = _to_blocks(_pad_axis(v, 2, block_k), block_k)
    biasb = _key_bias_blocks(bias, block_k)
    mm = functools.partial(jnp.einsum, preferred_element_type=F32, precision=prec)

    def one_key_block(dq, kv):
        kj, vj, bj = kv

        def step(carry, qs):
            dk, dv = carry
            qi, doi, lsei, deltai = qs
            p = jnp.exp(mm("bhqd,bhkd->bhqk", qi, kj) * scale + bj - lsei[..., None])  # [B, H, bq, bk]
            dv = dv + mm("bhqk,bhqd->bhkd", p.astype(dt), doi)
            ds = p * (mm("bhqd,bhkd->bhqk", doi, vj) - deltai[..., None])
            dk = dk + mm("bhqk,bhqd->bhkd", ds.astype(dt), qi) * scale
            return (dk, dv), mm("bhqk,bhkd->bhqd", ds.astype(dt), kj) * scale

        zeros = jnp.zeros(kj.shape, F32)
        (dk, dv), dq_parts = jax.lax.scan(step, (zeros, zeros), (qb, dob, lseb, deltab))
        return dq + dq_parts, (dk, dv)

    dq, (dk, dv) = jax.lax.scan(one_key_block, jnp.zeros(qb.shape, F32), (kb, vb, biasb))
    return _from_blocks(dq)[:, :, :nq], _from_blocks(dk)[:, :, :nk], _from_blocks(dv)[:, :, :nk]


def _bhnd(x):  # [B, N, H, D] <-> [B, H, N, D]
    return jnp.swapaxes(x, 1, 2)


@functools.partial(jax.custom_vjp, nondiff_argnums=(4, 5))
def _blockwise(q, k, v, bias, block_q: int, block_k: int):
    return _bhnd(_flash_forward(_bhnd(q), _bhnd(k), _bhnd(v), bias, block_q, block_k)[0])


def _blockwise_fwd(q, k, v, bias, block_q: int, block_k: int):
    out, lse = _flash_forward(_bhnd(q), _bhnd(k), _bhnd(v), bias, block_q, block_k)
    return _bhnd(out), (q, k, v, bias, out, lse)


def _blockwise_bwd(block_q: int, block_k: int, residuals, dout):
    q, k, v, bias, out, lse = residuals
    grads = _flash_backward(_bhnd(q), _bhnd(k), _bhnd(v), bias, out, lse, _bhnd(dout), block_q, block_k)
    dq, dk, dv = (_bhnd(g).astype(x.dtype) for g, x in zip(grads, (q, k, v)))
    return dq, dk, dv, jnp.zeros_like(bias)  # the bias is a mask: no gradient


_blockwise.defvjp(_blockwise_fwd, _blockwise_bwd)


def blockwise_attention(q, k, v, bias=None, block: int = 512):
    """Online-softmax attention over key blocks, queries in blocks of `block`, with a
    custom_vjp that recomputes the blocks (memory O(N·block) instead of O(N²)). q [B, Nq, H, Dh],
    k/v [B, Nk, H, Dh]; bias: a key bias [B|1, 1, 1, Nk] or None (it gets no gradient)."""
    if bias is None:
        bias = jnp.zeros((1, 1, 1, k.shape[1]), F32)
    if bias.shape[1:3] != (1, 1):
        raise ValueError(f"blockwise attention takes a key bias [B|1, 1, 1, Nk], got {bias.shape}")
    return _blockwise(q, k, v, bias.astype(F32), block, block)


ATTENTION_IMPLS = ("xla", "cudnn", "cudnn_pad_even", "blockwise")


def attend(q, k, v, bias, impl: str, block: int = 512) -> jax.Array:
    """The models' one attention call: impl "xla" (einsum), "cudnn", "cudnn_pad_even", "blockwise"."""
    if impl == "xla":
        return einsum_attention(q, k, v, bias)
    if impl in ("cudnn", "cudnn_pad_even"):
        return cudnn_attention(q, k, v, bias, pad_even=impl == "cudnn_pad_even")
    if impl == "blockwise":
        return blockwise_attention(q, k, v, bias, block)
    raise ValueError(f"unknown attention impl {impl!r}; expected one of {ATTENTION_IMPLS}")


# ----------------------------------------------------------------------------------------
# Wan2.2 DiT block (tau0_jax/models/wan.py)
# ----------------------------------------------------------------------------------------


def attention_spec(d_q: int, d_kv: int, d: int) -> dict:
    """q, k, v, o dense layers and q/k RMSNorm scales across all heads (k, v read width d_kv)."""
    return {
        "q": dense_spec(d_q, d),
        "k": dense_spec(d_kv, d),
        "v": dense_spec(d_kv, d),
        "o": dense_spec(d, d_q),
        "norm_q": {"scale": ("ones", (d,))},
        "norm_k": {"scale": ("ones", (d,))},
    }


def wan_block_spec(s: WanSizes) -> dict:
    d = s.dim
    return {
        "modulation": ("mod", (1, 6, d)),
        "self_attn": attention_spec(d, d, d),
        "norm3": {"scale": ("ones", (d,)), "bias": ("zeros", (d,))},
        "cross_attn": attention_spec(d, d, d),
        "ffn_0": dense_spec(d, s.ffn),
        "ffn_2": dense_spec(s.ffn, d),
    }


def wan_stem_spec(s: WanSizes) -> dict:
    """Patch, text and time embeddings (Wan's names)."""
    d = s.dim
    return {
        "patch_embedding": dense_spec(s.in_features, d),
        "text_embedding_0": dense_spec(s.text_dim, d),
        "text_embedding_2": dense_spec(d, d),
        "time_embedding_0": dense_spec(s.freq_dim, d),
        "time_embedding_2": dense_spec(d, d),
        "time_projection_1": dense_spec(d, 6 * d),
    }


def kv_of(p: dict, source) -> tuple[jax.Array, jax.Array]:
    """Keys (after norm_k) and values [B, L, D] of `source` [B, L, D_source] for attention p."""
    return rms_norm(dense(p["k"], source), p["norm_k"]["scale"]).astype(COMPUTE), dense(p["v"], source)


def attention_layer(
    p: dict, x, kv: tuple[jax.Array, jax.Array] | None, heads: int, impl: str, *, rope=None, bias=None, block: int = 512
):
    """x [B, N, D] queries; kv = (k, v) [B, L, D] (None: from x itself) -> [B, N, D_out].
    q/k RMSNorm over all D channels before the head split, RoPE on q and k when given."""
    b, n = x.shape[:2]
    q = rms_norm(dense(p["q"], x), p["norm_q"]["scale"]).astype(COMPUTE)
    k, v = kv_of(p, x) if kv is None else kv
    q, k, v = (t.reshape(t.shape[0], t.shape[1], heads, -1) for t in (q, k, v))  # [B, N, D] -> [B, N, H, Dh]
    if rope is not None:
        q, k = apply_rope(q, rope), apply_rope(k, rope)
    out = attend(q, k, v, bias, impl, block)
    return dense(p["o"], out.reshape(b, n, -1))


def wan_block(p: dict, x, e0, text_kv, rope, s: WanSizes, impl: str, *, text_bias=None, block: int = 512):
    """One Wan block. x [B, N, D] fp32; e0 [B, G, 6, D] the AdaLN vectors of G equal token
    groups (latent frames); text_kv (k, v) [B, L, D]; rope (cos, sin) [N, Dh/2].

        m = modulation[1,6,D] + e0  -> shift_sa, scale_sa, gate_sa, shift_ff, scale_ff, gate_ff
        x = x + gate_sa · self_attn(norm1(x)·(1 + scale_sa) + shift_sa)      (3D RoPE on q, k)
        x = x + cross_attn(norm3(x), text)                                    (unmodulated)
        x = x + gate_ff · ffn(norm2(x)·(1 + scale_ff) + shift_ff)             (GELU tanh)
    """
    b, n, d = x.shape
    g = e0.shape[1]
    mod = (p["modulation"].astype(F32)[None] + e0.astype(F32))[:, :, None]  # [B, G, 1, 6, D]
    shift_sa, scale_sa, gate_sa, shift_ff, scale_ff, gate_ff = (mod[..., i, :] for i in range(6))
    grouped = lambda y: y.astype(F32).reshape(b, g, n // g, d)  # [B, N, D] -> [B, G, N/G, D]
    flat = lambda y: y.reshape(b, n, d)

    h = flat(grouped(layer_norm(x)) * (1 + scale_sa) + shift_sa)
    y = attention_layer(p["self_attn"], h, None, s.heads, impl, rope=rope, block=block)
    x = x + flat(grouped(y) * gate_sa)
    y = attention_layer(p["cross_attn"], layer_norm(x, p["norm3"]), text_kv, s.heads, impl, bias=text_bias, block=block)
    x = x + y.astype(F32)
    h = flat(grouped(layer_norm(x)) * (1 + scale_ff) + shift_ff)
    y = dense(p["ffn_2"], jax.nn.gelu(dense(p["ffn_0"], h), approximate=True))
    return x + flat(grouped(y) * gate_ff)


def wan_time(p: dict, u, d: int, freq_dim: int):
    """u [B, G] flow times -> (e [B, G, D], e0 [B, G, 6, D]) in fp32 (sinusoid of 1000·u)."""
    e = dense(p["time_embedding_0"], sinusoid(1000.0 * u, freq_dim), F32)
    e = dense(p["time_embedding_2"], jax.nn.silu(e), F32)
    e0 = dense(p["time_projection_1"], jax.nn.silu(e), F32)
    return e, e0.reshape(*u.shape, 6, d)


def wan_text(p: dict, text):
    """text [B, L, text_dim] -> context [B, L, D] (Linear -> GELU(tanh) -> Linear)."""
    return dense(p["text_embedding_2"], jax.nn.gelu(dense(p["text_embedding_0"], text), approximate=True))


def wan_head(p: dict, x, e):
    """head.modulation[1,2,D] + e -> (shift, scale); LayerNorm; Linear D -> patch features."""
    b, n, d = x.shape
    mod = p["modulation"].astype(F32)[None] + e.astype(F32)[:, :, None]  # [B, G, 2, D]
    h = layer_norm(x).reshape(b, e.shape[1], -1, d) * (1 + mod[:, :, None, 1]) + mod[:, :, None, 0]
    return dense(p["head"], h.reshape(b, n, d)).astype(F32)


def wan_matmul_flops(s: WanSizes, n: int, text_keys: int) -> float:
    """Forward matmul FLOPs of one block on one sample (2 per multiply-add), text K/V included."""
    d, f = s.dim, s.ffn
    return float(
        2 * n * d * d * 4  # self q, k, v, o
        + 2 * 2 * n * n * d  # self QKᵀ and PV
        + 2 * n * d * d * 2  # cross q, o
        + 2 * text_keys * d * d * 2  # cross k, v of the text
        + 2 * 2 * n * text_keys * d  # cross QKᵀ and PV
        + 2 * n * d * f * 2  # ffn
    )


# ----------------------------------------------------------------------------------------
# Section 1: matmul peak
# ----------------------------------------------------------------------------------------


def nominal_peak(device_kind: str) -> float | None:
    for name, flops in NOMINAL_BF16_FLOPS:
        if name.lower() in device_kind.lower():
            return flops
    return None


def section_matmul_peak(plan: Plan, budget: Budget, _results: dict) -> dict:
    n = plan.matmul_n
    ka, kb = jax.random.split(jax.random.key(0))
    a = jax.random.normal(ka, (n, n), COMPUTE)
    b = jax.random.normal(kb, (n, n), COMPUTE)
    mm = jax.jit(jnp.matmul)
    t = time_calls(lambda: mm(a, b), budget, 2 * plan.repeats)
    flops = 2.0 * n**3
    kind = jax.devices()[0].device_kind
    return {
        "sizes": {"m": n, "n": n, "k": n, "dtype": "bfloat16"},
        "device_kind": kind,
        "flops_per_call": flops,
        **timing_record(t),
        "peak_flops": flops / (t["median_ms"] / 1e3),
        "nominal_peak_flops": nominal_peak(kind),
    }


# ----------------------------------------------------------------------------------------
# Section 2: train step
# ----------------------------------------------------------------------------------------


def wan_train_loss(params: dict, batch: dict, s: WanSizes, rope, impl: str, block: int):
    """Mean squared error of the velocity of `batch["tokens"]` [B, N, in_features] at one flow
    time per sample (one AdaLN group) given 512 text tokens [B, L, text_dim]."""
    x = dense(params["patch_embedding"], batch["tokens"]).astype(F32)  # [B, N, D] fp32 residual
    e, e0 = wan_time(params, batch["u"][:, None], s.dim, s.freq_dim)  # [B, 1, D], [B, 1, 6, D]
    context = wan_text(params, batch["text"])  # [B, L, D]

    def body(x, p):
        return wan_block(p, x, e0, kv_of(p["cross_attn"], context), rope, s, impl, block=block), None

    x, _ = jax.lax.scan(jax.checkpoint(body, prevent_cse=False), x, params["blocks"])
    v = wan_head(params["head"], x, e)
    return jnp.mean(jnp.square(v - batch["target"]))


def time_train_steps(jitted, params, opt_state, batch, budget: Budget, repeats: int) -> dict:
    """time_calls of `jitted(params, opt_state, batch) -> (params, opt_state, loss)`, each call
    continuing from the previous one's (donated) state; "value" is the last loss."""
    state = [params, opt_state]

    def call():
        state[0], state[1], loss = jitted(state[0], state[1], batch)
        return loss

    return time_calls(call, budget, repeats)


def section_train_step(plan: Plan, budget: Budget, results: dict) -> dict:
    s, n, lt, bsz, layers = plan.wan, plan.train_tokens, plan.train_text_tokens, plan.train_batch, plan.train_layers
    spec = {
        **wan_stem_spec(s),
        "blocks": stack_spec(wan_block_spec(s), layers),
        "head": {"modulation": ("mod", (1, 2, s.dim)), "head": dense_spec(s.dim, s.in_features)},
    }
    rng = np.random.default_rng(0)
    batch = {
        "tokens": jnp.asarray(rng.standard_normal((bsz, n, s.in_features)), F32),
        "u": jnp.asarray(rng.uniform(size=(bsz,)), F32),
        "text": jnp.asarray(rng.standard_normal((bsz, lt, s.text_dim)), F32),
        "target": jnp.asarray(rng.standard_normal((bsz, n, s.in_features)), F32),
    }
    rope = rope_3d(n, plan.grid_hw, s.head_dim)
    optimizer = optax.adamw(1e-4, weight_decay=0.01)

    per_block = wan_matmul_flops(s, n, lt)
    stem = 2 * n * s.in_features * s.dim * 2 + 2 * lt * (s.text_dim * s.dim + s.dim * s.dim)  # patch, head, text
    model_flops = 3.0 * bsz * (layers * per_block + stem)
    peak = results.get("matmul_peak", {}).get("peak_flops")
    nominal = results.get("matmul_peak", {}).get("nominal_peak_flops")
    out: dict[str, Any] = {
        "sizes": {
            "layers": layers,
            "batch": bsz,
            "tokens_per_sample": n,
            "text_tokens": lt,
            "dim": s.dim,
            "heads": s.heads,
            "head_dim": s.head_dim,
            "ffn": s.ffn,
            "text_dim": s.text_dim,
            "params": "fp32 master weights, bf16 matmuls; norms, softmax, residual stream fp32",
            "remat": "jax.checkpoint per block (nothing saved), lax.scan over stacked blocks",
            "optimizer": "optax.adamw(1e-4, weight_decay=0.01)",
        },
        "model_flops_per_step": model_flops,
        "flops_note": "matmuls only (2·m·n·k; attention QKᵀ and PV included), forward × 3 for "
        "forward + backward; the remat recomputation of the forward is NOT counted",
        "mfu_denominator": "matmul_peak.peak_flops (measured in this run)",
    }

    def step(params, opt_state, batch, impl):
        loss, grads = jax.value_and_grad(wan_train_loss)(params, batch, s, rope, impl, plan.block)
        updates, opt_state = optimizer.update(grads, opt_state, params)
        return optax.apply_updates(params, updates), opt_state, loss

    variants: dict[str, Any] = {}
    for impl in plan.train_attention:
        if budget.over():
            variants[impl] = budget.skipped()
            continue
        try:
            params = init_params(spec, F32)  # fresh for each kernel: the steps donate them
            out["param_count"] = count_params(params)
            jitted = jax.jit(functools.partial(step, impl=impl), donate_argnums=(0, 1))
            t = time_train_steps(jitted, params, optimizer.init(params), batch, budget, plan.repeats)
            step_s = t["median_ms"] / 1e3
            rec = {**timing_record(t), "loss": float(t["value"]), "model_flops_per_s": model_flops / step_s}
            rec["mfu"] = model_flops / step_s / peak if peak else None
            rec["mfu_vs_nominal"] = model_flops / step_s / nominal if nominal else None
            variants[impl] = rec
        except Exception as e:  # noqa: BLE001 - one kernel failing (e.g. cuDNN refusing a shape) must not stop the others
            variants[impl] = error_record(e)
    out["by_attention"] = variants
    good = {k: v for k, v in variants.items() if v.get("mfu") is not None}
    if good:
        best = max(good, key=lambda k: good[k]["mfu"])
        out.update(best_attention=best, step_ms=good[best]["median_ms"], mfu=good[best]["mfu"])
    return out


# ----------------------------------------------------------------------------------------
# Section 3: attention agreement and speed
# ----------------------------------------------------------------------------------------


def _errors(x, ref) -> tuple[float, float]:
    x, ref = np.asarray(x, np.float64), np.asarray(ref, np.float64)
    err = float(np.max(np.abs(x - ref)))
    return err, err / max(float(np.max(np.abs(ref))), 1e-30)


def _attention_cases(plan: Plan) -> dict:
    """The two bias patterns the models use: (q, k, v, bias, g) in fp32, g the output cotangent."""
    b, n, h, dh = plan.attn_batch, plan.attn_tokens, plan.wan.heads, plan.wan.head_dim
    lt = plan.attn_text_tokens
    rng = np.random.default_rng(1)
    rand = lambda *shape: jnp.asarray(rng.standard_normal(shape), F32)
    # per-sample masked key spans (a missing view): sample i masks a different third
    key_bias = np.zeros((b, 1, 1, n), np.float32)
    for i in range(b):
        start = (i * n) // 3 % n
        key_bias[i, ..., start : start + n // 3] = MASKED
    text_bias = np.zeros((1, 1, 1, lt + 1), np.float32)
    text_bias[..., lt] = math.log(plan.text_len - lt)  # one pad key standing for text_len − L pad rows
    self_qkv = (rand(b, n, h, dh), rand(b, n, h, dh), rand(b, n, h, dh))
    cross_qkv = (rand(b, n, h, dh), rand(b, lt + 1, h, dh), rand(b, lt + 1, h, dh))
    return {
        "self_key_mask": (*self_qkv, jnp.asarray(key_bias), rand(b, n, h, dh)),
        "cross_text_pad": (*cross_qkv, jnp.asarray(text_bias), rand(b, n, h, dh)),
    }


def _attention_fns(fn: Callable, bias, g):
    """(jitted forward, jitted gradients of Σ out·g w.r.t. q, k, v) of attention `fn`."""
    fwd = jax.jit(lambda q, k, v: fn(q, k, v, bias))

    def grads(q, k, v):
        out, vjp = jax.vjp(lambda q, k, v: fn(q, k, v, bias), q, k, v)
        return vjp(g.astype(out.dtype))

    return fwd, jax.jit(grads)


def _compare(fwd, grads, qkv, ref_out, ref_grads, budget: Budget, repeats: int) -> dict:
    """Errors against the reference and median times of one kernel on one case."""
    rec: dict[str, Any] = {}
    try:
        t = time_calls(lambda: fwd(*qkv), budget, repeats)
        rec["out_max_abs_err"], rec["out_rel_err"] = _errors(t["value"], ref_out)
        rec["fwd_ms"] = round(t["median_ms"], 4)
        rec["fwd_first_call_s"] = t["first_call_s"]
    except Exception as e:  # noqa: BLE001 - e.g. a shape or dtype cuDNN does not support
        return error_record(e)
    try:
        t = time_calls(lambda: grads(*qkv), budget, repeats)
        for which, gx, gr in zip("qkv", t["value"], ref_grads):
            rec[f"grad_{which}_max_abs_err"], rec[f"grad_{which}_rel_err"] = _errors(gx, gr)
        rec["fwd_bwd_ms"] = round(t["median_ms"], 4)
        rec["fwd_bwd_first_call_s"] = t["first_call_s"]
    except Exception as e:  # noqa: BLE001 - the backward alone may be refused (cuDNN: odd lengths + bias)
        rec["fwd_bwd"] = error_record(e)
    return rec


def section_attention(plan: Plan, budget: Budget, _results: dict) -> dict:
    on_gpu = jax.devices()[0].platform == "gpu"
    impls: dict[str, Callable] = {
        "einsum": einsum_attention,
        "cudnn": cudnn_attention,
        "cudnn_pad_even": functools.partial(cudnn_attention, pad_even=True),
        "blockwise": functools.partial(blockwise_attention, block=plan.block),
    }
    out: dict[str, Any] = {
        "sizes": {
            "batch": plan.attn_batch,
            "tokens": plan.attn_tokens,
            "heads": plan.wan.heads,
            "head_dim": plan.wan.head_dim,
            "text_keys": plan.attn_text_tokens + 1,
            "blockwise_block": plan.block,
            "layout": "[B, N, H, Dh]",
        },
        "cases_note": "self_key_mask: Nq = Nk = tokens, key bias [B, 1, 1, N], 0 / -1e9, a different third "
        "of the keys masked per sample; cross_text_pad: Nk = text tokens + 1 pad key, bias [1, 1, 1, Nk] "
        "= 0 / log(text_len − L)",
        "reference": "einsum attention of the fp32-cast inputs, fp32 softmax, HIGHEST matmul precision",
        "error_definition": "max_abs = max |x − ref|; rel = max |x − ref| / max |ref|; grads of Σ out·g "
        "(fixed random g) w.r.t. q, k, v",
        "cases": {dtype: {} for dtype in plan.attn_dtypes},
    }
    for case, (q, k, v, bias, g) in _attention_cases(plan).items():
        if budget.over():
            for dtype_name in plan.attn_dtypes:
                out["cases"][dtype_name][case] = budget.skipped()
            continue
        ref_fwd, ref_grads = _attention_fns(einsum_attention, bias, g)  # fp32: shared by every dtype
        ref_out, ref_g = ref_fwd(q, k, v), ref_grads(q, k, v)
        for dtype_name in plan.attn_dtypes:
            dtype = jnp.dtype(dtype_name)
            qkv = tuple(x.astype(dtype) for x in (q, k, v))
            rows: dict[str, Any] = {"shapes": {"q": list(q.shape), "k": list(k.shape), "bias": list(bias.shape)}}
            for name, fn in impls.items():
                if name.startswith("cudnn") and not on_gpu:
                    rows[name] = {"skipped": "no GPU"}
                elif budget.over():
                    rows[name] = budget.skipped()
                elif name == "einsum" and dtype == jnp.float32:  # the reference itself: reuse its compilation
                    rows[name] = _compare(ref_fwd, ref_grads, qkv, ref_out, ref_g, budget, plan.repeats)
                else:
                    fwd, grads = _attention_fns(fn, bias, g)
                    rows[name] = _compare(fwd, grads, qkv, ref_out, ref_g, budget, plan.repeats)
            out["cases"][dtype_name][case] = rows
    return out


# ----------------------------------------------------------------------------------------
# Section 4: VAM action query
# ----------------------------------------------------------------------------------------


def action_block_spec(a: ActionSizes, video_dim: int) -> dict:
    d = a.dim
    return {
        "modulation": ("mod", (1, 6, d)),
        "self_attn": attention_spec(d, d, d),
        "norm3": {"scale": ("ones", (d,)), "bias": ("zeros", (d,))},
        "cross_attn": attention_spec(d, video_dim, d),  # keys/values read the video hidden states
        "ffn_0": dense_spec(d, a.ffn),
        "ffn_2": dense_spec(a.ffn, d),
    }


def action_spec(a: ActionSizes, video_dim: int, layers: int) -> dict:
    d = a.dim
    return {
        "action_embedding": dense_spec(a.action_dim, d),
        "state_embedding": dense_spec(2 * a.state_dim, d),  # input [state·mask, mask]
        "time_embedding_0": dense_spec(a.freq_dim, d),
        "time_embedding_2": dense_spec(d, d),
        "time_projection_1": dense_spec(d, 6 * d),
        "blocks": stack_spec(action_block_spec(a, video_dim), layers),
        "head": {"modulation": ("mod", (1, 2, d)), "head": dense_spec(d, a.action_dim)},
    }


def action_block(p: dict, y, e0, rope, k, v, key_bias, a: ActionSizes, impl: str):
    """y [B, C, S, D] (S = 1 + H: state token, then actions); e0 [B, C, 2, 6, D] (state, action);
    k, v [B, Nv, D] this block's video K/V; key_bias [B, 1, 1, Nv]. Self-attention per (b, c)
    with 1D RoPE; cross-attention of all C·S queries of a sample to its video keys."""
    b, c, s, d = y.shape
    m = p["modulation"].astype(F32)[None, None] + e0.astype(F32)  # [B, C, 2, 6, D]
    m = jnp.concatenate([m[:, :, :1], jnp.broadcast_to(m[:, :, 1:], (b, c, s - 1, 6, d))], axis=2)  # per token
    shift_sa, scale_sa, gate_sa, shift_ff, scale_ff, gate_ff = (m[..., i, :] for i in range(6))

    h = (layer_norm(y) * (1 + scale_sa) + shift_sa).reshape(b * c, s, d)
    y = y + gate_sa * attention_layer(p["self_attn"], h, None, a.heads, impl, rope=rope).reshape(y.shape).astype(F32)
    h = layer_norm(y, p["norm3"]).reshape(b, c * s, d)
    y = y + attention_layer(p["cross_attn"], h, (k, v), a.heads, impl, bias=key_bias).reshape(y.shape).astype(F32)
    h = layer_norm(y) * (1 + scale_ff) + shift_ff
    return y + gate_ff * dense(p["ffn_2"], jax.nn.gelu(dense(p["ffn_0"], h), approximate=True)).astype(F32)


def action_velocity(ap: dict, kv, key_bias, actions, u_a, state, state_mask, a: ActionSizes, impl: str):
    """kv = (k, v) [L, B, Nv, D]; actions [B, C, H, A] at flow times u_a [B, C]; state,
    state_mask [B, S] -> velocity [B, C, H, A] (fp32)."""
    b, c = u_a.shape
    s_in = jnp.concatenate([state * state_mask, state_mask], axis=-1)  # [B, 2S]
    s_tok = jnp.broadcast_to(dense(ap["state_embedding"], s_in)[:, None, None], (b, c, 1, a.dim))
    y = jnp.concatenate([s_tok, dense(ap["action_embedding"], actions)], axis=2).astype(F32)  # [B, C, 1+H, D]
    u = jnp.stack([jnp.zeros_like(u_a), u_a], axis=-1)  # [B, C, 2]: state at u = 0, actions at u_a
    e = dense(ap["time_embedding_0"], sinusoid(1000.0 * u, a.freq_dim), F32)
    e = dense(ap["time_embedding_2"], jax.nn.silu(e), F32)  # [B, C, 2, D]
    e0 = dense(ap["time_projection_1"], jax.nn.silu(e), F32).reshape(b, c, 2, 6, a.dim)
    rope = rope_1d(a.horizon + 1, a.head_dim)

    def body(y, layer):
        p, k, v = layer
        return action_block(p, y, e0, rope, k, v, key_bias, a, impl), None

    y, _ = jax.lax.scan(body, y, (ap["blocks"], kv[0], kv[1]))
    hp = ap["head"]
    mod = hp["modulation"].astype(F32)[None] + e[:, :, 1][:, :, None]  # [B, C, 2, D]
    h = layer_norm(y[:, :, 1:]) * (1 + mod[:, :, None, 1]) + mod[:, :, None, 0]
    return dense(hp["head"], h).astype(F32)


def section_vam_query(plan: Plan, budget: Budget, _results: dict) -> dict:
    """The query with `plan.vam_attention`; should that kernel fail, its error and the query
    with the einsum attention instead."""
    try:
        return vam_query(plan, budget, plan.vam_attention)
    except Exception as e:  # e.g. cuDNN refusing a shape: fall back to the einsum kernel (re-raised for xla)
        if plan.vam_attention == "xla":
            raise
        return {**vam_query(plan, budget, "xla"), f"{plan.vam_attention}_error": error_record(e)}


def vam_query(plan: Plan, budget: Budget, impl: str) -> dict:
    s, a, layers = plan.wan, plan.action, plan.vam_layers
    per_frame = plan.grid_hw[0] * plan.grid_hw[1]
    nv, lt = plan.vam_frames * per_frame, plan.vam_text_tokens
    video = init_params({**wan_stem_spec(s), "blocks": stack_spec(wan_block_spec(s), layers)}, COMPUTE, 1)
    action = init_params(action_spec(a, s.dim, layers), COMPUTE, 2)
    rope = rope_3d(nv, plan.grid_hw, s.head_dim)
    rng = np.random.default_rng(3)
    b = 1
    text = jnp.asarray(rng.standard_normal((b, lt, s.text_dim)), F32)
    text_bias = jnp.asarray(np.r_[np.zeros(lt), math.log(plan.text_len - lt)].reshape(1, 1, 1, lt + 1), F32)
    tokens = jnp.asarray(rng.standard_normal((b, nv, s.in_features)), F32)  # patchified context + noise latents
    u_z = jnp.asarray([[0.0] + [1.0] * (plan.vam_frames - 1)], F32)  # clean context, pure-noise future
    key_bias = jnp.zeros((b, 1, 1, nv), F32)  # all views present (a missing view would be -1e9)
    state = jnp.asarray(rng.standard_normal((b, a.state_dim)), F32)
    state_mask = jnp.ones((b, a.state_dim), F32)

    def text_cache(vp, text):
        """Per-block text K/V [L, B, L_text + 1, D]: the text plus one zero pad row (Wan's padding
        to text_len as one key with logit + log(#pads)); computed once per task."""
        context = wan_text(vp, jnp.pad(text, ((0, 0), (0, 1), (0, 0))))
        return jax.vmap(lambda p: kv_of(p, context))(vp["blocks"]["cross_attn"])

    def video_pass(vp, ap, tokens, text_kv):
        """One video pass over context + future tokens; every block's output feeds the matching
        action block's cross-attention K/V: (k, v) [L, B, Nv, D_action]."""
        x = dense(vp["patch_embedding"], tokens).astype(F32)
        _, e0 = wan_time(vp, u_z, s.dim, s.freq_dim)  # [B, frames, 6, D]

        def body(x, layer):
            p, tk, tv, ap_cross = layer
            x = wan_block(p, x, e0, (tk, tv), rope, s, impl, text_bias=text_bias)
            return x, kv_of(ap_cross, x)

        _, kv = jax.lax.scan(body, x, (vp["blocks"], *text_kv, ap["blocks"]["cross_attn"]))
        return kv

    def sample(ap, kv, noise):
        """`steps` Euler steps a ← a + (u_next − u)·v̂ from u = 1 (noise) to 0."""
        us = jnp.linspace(1.0, 0.0, plan.vam_steps + 1)

        def step(actions, i):
            u_a = jnp.full(noise.shape[:2], us[i])
            v = action_velocity(ap, kv, key_bias, actions, u_a, state, state_mask, a, impl)
            return actions + (us[i + 1] - us[i]) * v, None

        actions, _ = jax.lax.scan(step, noise, jnp.arange(plan.vam_steps))
        return actions

    video_flops = layers * (wan_matmul_flops(s, nv, lt + 1) - 2 * (lt + 1) * s.dim * s.dim * 2)  # text K/V cached
    video_flops += 2 * nv * s.in_features * s.dim + layers * 2 * 2 * nv * s.dim * a.dim  # patch embed, action K/V
    out: dict[str, Any] = {
        "sizes": {
            "video_layers": layers,
            "video_dim": s.dim,
            "video_tokens": nv,
            "latent_frames": f"{plan.vam_frames} (1 clean context + {plan.vam_frames - 1} pure noise)",
            "tokens_per_frame": per_frame,
            "text_keys": f"{lt} tokens + 1 pad key (padding to {plan.text_len})",
            "action_layers": layers,
            "action_dim": a.dim,
            "action_heads": a.heads,
            "action_ffn": a.ffn,
            "action_tokens": 1 + a.horizon,
            "flow_steps": plan.vam_steps,
            "batch": b,
            "attention": impl,
            "dtype": "bf16 weights and matmuls",
        },
        "video_params": count_params(video),
        "action_params": count_params(action),
        "paper_rtx5090_ms": list(PAPER_RTX5090_MS),
        "paper_note": "the τ0-WM paper's action-query latencies on an RTX 5090 (three settings)",
    }
    text_cache_fn = jax.jit(text_cache)
    t = time_calls(lambda: text_cache_fn(video, text), budget, 1)
    out["text_cache_ms"] = round(t["median_ms"], 3)
    text_kv = t["value"]
    video_fn = jax.jit(video_pass)
    t = time_calls(lambda: video_fn(video, action, tokens, text_kv), budget, plan.repeats)
    out["video_pass"] = {**timing_record(t), "matmul_flops": video_flops}
    out["video_pass_ms"] = round(t["median_ms"], 3)
    kv = t["value"]
    sample_fn = jax.jit(sample)
    queries: dict[str, Any] = {}
    for c in plan.vam_candidates:
        if budget.over():
            queries[str(c)] = budget.skipped()
            continue
        try:
            noise = jnp.asarray(rng.standard_normal((b, c, a.horizon, a.action_dim)), F32)
            t = time_calls(functools.partial(sample_fn, action, kv, noise), budget, plan.repeats)
            rec = timing_record(t)
            rec["action_steps_ms"] = round(t["median_ms"], 3)
            rec["query_ms"] = round(out["video_pass_ms"] + t["median_ms"], 3)
            rec["finite"] = bool(np.isfinite(np.asarray(t["value"])).all())
            queries[str(c)] = rec
        except Exception as e:  # noqa: BLE001 - one candidate count failing must not hide the others
            queries[str(c)] = error_record(e)
    out["by_candidates"] = queries
    return out


# ----------------------------------------------------------------------------------------
# Section 5: Wan2.2 VAE streaming encode (tau0_jax/models/vae.py)
# ----------------------------------------------------------------------------------------


def vae_resblock_spec(c_in: int, c_out: int) -> dict:
    spec = {
        "norm1": ("ones", (c_in,)),
        "conv1": {"kernel": ("conv", (3, 3, 3, c_in, c_out)), "bias": ("zeros", (c_out,))},
        "norm2": ("ones", (c_out,)),
        "conv2": {"kernel": ("conv", (3, 3, 3, c_out, c_out)), "bias": ("zeros", (c_out,))},
    }
    if c_in != c_out:
        spec["conv_shortcut"] = {"kernel": ("conv", (1, 1, 1, c_in, c_out)), "bias": ("zeros", (c_out,))}
    return spec


def vae_encoder_spec(v: VAESizes) -> dict:
    dims = [v.base_dim * m for m in (1, *v.dim_mult)]
    conv = lambda shape: {"kernel": ("conv", shape), "bias": ("zeros", (shape[-1],))}
    spec: dict[str, Any] = {"conv_in": conv((3, 3, 3, 3 * v.patch**2, dims[0]))}
    n = len(v.dim_mult)
    for i in range(n):
        block = {f"resnets_{j}": vae_resblock_spec(dims[i] if j == 0 else dims[i + 1], dims[i + 1]) for j in range(2)}
        if i < n - 1:  # down
            block["resample"] = conv((3, 3, dims[i + 1], dims[i + 1]))
            if v.temporal_down[i]:
                block["time_conv"] = conv((3, 1, 1, dims[i + 1], dims[i + 1]))
        spec[f"down_blocks_{i}"] = block
    c = dims[-1]
    spec["mid"] = {
        "resnets_0": vae_resblock_spec(c, c),
        "attention": {"norm": ("ones", (c,)), "to_qkv": dense_spec(c, 3 * c), "proj": dense_spec(c, c)},
        "resnets_1": vae_resblock_spec(c, c),
    }
    spec["norm_out"] = ("ones", (c,))
    spec["conv_out"] = conv((3, 3, 3, c, 2 * v.z_dim))
    spec["quant_conv"] = conv((1, 1, 1, 2 * v.z_dim, 2 * v.z_dim))
    return spec


class ConvCache:
    """What the causal convs carry between segments: `old` from the previous segment (None at
    the clip start: zeros, i.e. the causal zero padding), `new` written by this segment."""

    def __init__(self, old: dict | None):
        self.old = old
        self.new: dict[str, jax.Array] = {}


def vae_rms_norm(x, gamma):
    """Wan's RMS_norm: x / max(‖x‖, 1e-12) · sqrt(C) · gamma over channels, in fp32."""
    xf = x.astype(F32)
    norm = jnp.sqrt(jnp.sum(xf * xf, axis=-1, keepdims=True))
    return (xf / jnp.maximum(norm, 1e-12) * math.sqrt(x.shape[-1]) * gamma.astype(F32)).astype(x.dtype)


def _conv(x, p: dict, stride, padding):
    kernel = p["kernel"].astype(x.dtype)
    spec = ("NDHWC", "DHWIO", "NDHWC") if kernel.ndim == 5 else ("NHWC", "HWIO", "NHWC")
    y = jax.lax.conv_general_dilated(x, kernel, stride, padding, dimension_numbers=spec)
    return y + p["bias"].astype(y.dtype)


def causal_conv(p: dict, x, cache: ConvCache, name: str):
    """x [B, T, H, W, C] -> [B, T, H, W, C_out]: kernel kt in time over concat(last kt−1 input
    frames, x) (the feature cache), 'same' in space."""
    kt, kh, kw = p["kernel"].shape[:3]
    if kt > 1:
        history = jnp.zeros((x.shape[0], kt - 1, *x.shape[2:]), x.dtype) if cache.old is None else cache.old[name]
        x = jnp.concatenate([history, x], axis=1)
        cache.new[name] = x[:, -(kt - 1) :]
    return _conv(x, p, (1, 1, 1), [(0, 0), (kh // 2, kh // 2), (kw // 2, kw // 2)])


def vae_resblock(p: dict, x, cache: ConvCache, name: str):
    h = causal_conv(p["conv_shortcut"], x, cache, f"{name}.shortcut") if "conv_shortcut" in p else x
    x = causal_conv(p["conv1"], jax.nn.silu(vae_rms_norm(x, p["norm1"])), cache, f"{name}.conv1")
    x = causal_conv(p["conv2"], jax.nn.silu(vae_rms_norm(x, p["norm2"])), cache, f"{name}.conv2")
    return x + h


def avg_down(x, out_channels: int, ft: int, fs: int):
    """The parameter-free shortcut of a down block: front-pad time to a multiple of ft, fold
    each (ft, fs, fs) neighbourhood into channels, average groups down to out_channels."""
    x = jnp.pad(x, ((0, 0), (-x.shape[1] % ft, 0), (0, 0), (0, 0), (0, 0)))
    b, t, h, w, c = x.shape
    x = x.reshape(b, t // ft, ft, h // fs, fs, w // fs, fs, c).transpose(0, 1, 3, 5, 7, 2, 4, 6)
    return x.reshape(b, t // ft, h // fs, w // fs, out_channels, c * ft * fs * fs // out_channels).mean(axis=-1)


def vae_downsample(p: dict, x, cache: ConvCache, name: str, first: bool):
    """Zero-pad bottom/right, 3×3 stride-2 conv per frame; then (temporal) a (3,1,1) stride-2
    conv: the clip's first frame passes through, a later segment is prefixed by the previous
    segment's last frame."""
    b, t = x.shape[:2]
    y = _conv(x.reshape(b * t, *x.shape[2:]), p["resample"], (2, 2), [(0, 1), (0, 1)])
    x = y.reshape(b, t, *y.shape[1:])
    if "time_conv" not in p:
        return x
    if first:
        head, body = x[:, :1], x
    else:
        assert cache.old is not None, "a continuation segment needs the previous segment's cache"
        head, body = x[:, :0], jnp.concatenate([cache.old[name], x], axis=1)
    cache.new[name] = x[:, -1:]
    if body.shape[1] < 3:
        return head
    return jnp.concatenate([head, _conv(body, p["time_conv"], (2, 1, 1), [(0, 0)] * 3)], axis=1)


def vae_attention(p: dict, x):
    """Single-head self-attention over each frame's H·W positions (fp32 softmax)."""
    b, t, h, w, c = x.shape
    q, k, v = jnp.split(dense(p["to_qkv"], vae_rms_norm(x, p["norm"]).reshape(b * t, h * w, c), x.dtype), 3, -1)
    logits = jnp.einsum("nqc,nkc->nqk", q, k, preferred_element_type=F32) / math.sqrt(c)
    y = jnp.einsum("nqk,nkc->nqc", jax.nn.softmax(logits, axis=-1).astype(v.dtype), v)
    return dense(p["proj"], y, x.dtype).reshape(x.shape) + x


def vae_encode_segment(params: dict, cache_old: dict | None, video, v: VAESizes, first: bool, dtype):
    """video [B, T, H, W, 3] (T = 1 for the clip's first segment, 4 after) -> (posterior mean
    [B, T', H/16, W/16, z], the cache for the next segment)."""
    cache = ConvCache(cache_old)
    b, t, h, w, c = video.shape
    p = v.patch
    x = video.astype(dtype).reshape(b, t, h // p, p, w // p, p, c).transpose(0, 1, 2, 4, 6, 5, 3)
    x = x.reshape(b, t, h // p, w // p, c * p * p)  # patchify: channel = (c, w-offset, h-offset)
    x = causal_conv(params["conv_in"], x, cache, "conv_in")
    dims = [v.base_dim * m for m in (1, *v.dim_mult)]
    n = len(v.dim_mult)
    for i in range(n):
        bp, down = params[f"down_blocks_{i}"], i < n - 1
        temporal = down and v.temporal_down[i]
        shortcut = avg_down(x, dims[i + 1], 2 if temporal else 1, 2 if down else 1)
        for j in range(v.num_res_blocks):
            x = vae_resblock(bp[f"resnets_{j}"], x, cache, f"down_{i}.res_{j}")
        if down:
            x = vae_downsample(bp, x, cache, f"down_{i}.resample", first)
        x = x + shortcut
    x = vae_resblock(params["mid"]["resnets_0"], x, cache, "mid.res_0")
    x = vae_attention(params["mid"]["attention"], x)
    x = vae_resblock(params["mid"]["resnets_1"], x, cache, "mid.res_1")
    x = causal_conv(params["conv_out"], jax.nn.silu(vae_rms_norm(x, params["norm_out"])), cache, "conv_out")
    x = causal_conv(params["quant_conv"], x, cache, "quant_conv")
    return x[..., : v.z_dim].astype(F32), cache.new


def section_vae_encode(plan: Plan, budget: Budget, _results: dict) -> dict:
    v = plan.vae
    params = init_params(vae_encoder_spec(v), F32, 4)
    rng = np.random.default_rng(4)
    frames = lambda t: jnp.asarray(rng.uniform(-1, 1, (v.batch, t, v.height, v.width, 3)), F32)
    first = functools.partial(vae_encode_segment, v=v, first=True, dtype=COMPUTE)
    chunk_fn = jax.jit(functools.partial(vae_encode_segment, v=v, first=False, dtype=COMPUTE))
    # The stream's state after a first frame: its structure from tracing the first segment
    # (nothing compiled), zeros as values (the cost of a chunk does not depend on them).
    _, cache_shapes = jax.eval_shape(first, params, None, frames(1))
    state = [jax.tree.map(lambda s: jnp.zeros(s.shape, s.dtype), cache_shapes)]
    chunk = frames(4)

    def call():  # each timed call continues the stream from the previous one's cache
        out, state[0] = chunk_fn(params, state[0], chunk)
        return out

    t = time_calls(call, budget, plan.repeats)
    fps = 4 * v.batch / (t["median_ms"] / 1e3)
    return {
        "sizes": {
            "batch": v.batch,
            "height": v.height,
            "width": v.width,
            "chunk_frames": 4,
            "base_dim": v.base_dim,
            "dim_mult": list(v.dim_mult),
            "z_dim": v.z_dim,
            "num_res_blocks": v.num_res_blocks,
            "temporal_down": list(v.temporal_down),
            "patch": v.patch,
            "dtype": "bf16 convs, fp32 norms and softmax",
            "latent_shape_per_chunk": list(t["value"].shape),
        },
        "encoder_params": count_params(params),
        "chunk": timing_record(t),
        "cache_mib": round(sum(x.size * x.dtype.itemsize for x in jax.tree.leaves(state[0])) / 2**20, 2),
        "frames_per_s": fps,
        "shard_build": {
            "view_frames": list(SHARD_VIEW_FRAMES),
            "gpu_hours": [round(n / fps / 3600, 1) for n in SHARD_VIEW_FRAMES],
            "note": "view-frames / frames_per_s, this GPU, encoder only (no decode, IO or labels)",
        },
    }


# ----------------------------------------------------------------------------------------
# Main
# ----------------------------------------------------------------------------------------

RUNNERS: dict[str, Callable[[Plan, Budget, dict], dict]] = {
    "matmul_peak": section_matmul_peak,
    "train_step": section_train_step,
    "attention": section_attention,
    "vam_query": section_vam_query,
    "vae_encode": section_vae_encode,
}


def environment() -> dict:
    dev = jax.devices()[0]
    versions = {}
    for pkg in ("jax", "jaxlib", "optax", "numpy"):
        try:
            versions[pkg] = importlib.metadata.version(pkg)
        except importlib.metadata.PackageNotFoundError:
            versions[pkg] = None
    try:
        platform_version = str(dev.client.platform_version)
    except Exception:  # noqa: BLE001 - an attribute that moves between jax versions; informative only
        platform_version = None
    return {
        "python": sys.version.split()[0],
        "host": platform.platform(),
        "versions": versions,
        "platform": dev.platform,
        "device_kind": dev.device_kind,
        "device_count": jax.device_count(),
        "platform_version": platform_version,
    }


def summary(report: dict) -> str:
    s = report["sections"]
    lines = [f"{report['env']['device_kind']} ({report['env']['platform']}), jax {report['env']['versions']['jax']}"]

    def fmt(name: str, ok: Callable[[dict], str]) -> None:
        sec = s.get(name)
        if sec is None:
            return
        try:
            text = f"error: {sec['error'][:200]}" if "error" in sec else ok(sec)
        except Exception as e:  # noqa: BLE001 - a partial section: say so rather than fail the summary
            text = f"(incomplete: {type(e).__name__}: {e})"
        lines.append(f"{name:12s} {text}")

    fmt("matmul_peak", lambda r: f"{r['peak_flops'] / 1e12:.1f} TFLOP/s (bf16 {r['sizes']['m']}^3)")

    def train(r):
        parts = []
        for impl, v in r["by_attention"].items():
            if "mfu" in v:
                mfu = f"{v['mfu']:.3f}" if v["mfu"] is not None else "n/a"
                parts.append(f"{impl} {v['median_ms']:.1f} ms/step MFU {mfu}")
            else:
                parts.append(f"{impl} {v.get('error', v.get('skipped', '?'))[:80]}")
        z = r["sizes"]
        return f"{z['layers']} layers x {z['batch']} x {z['tokens_per_sample']} tok: " + "; ".join(parts)

    fmt("train_step", train)

    def attn(r):
        parts = []
        for dtype, cases in r["cases"].items():
            for case, rows in cases.items():
                for impl in ("einsum", "cudnn", "cudnn_pad_even", "blockwise"):
                    x = rows.get(impl, {})
                    if "out_rel_err" in x:
                        bwd = f"{x['fwd_bwd_ms']:.2f}" if "fwd_bwd_ms" in x else "err"
                        parts.append(
                            f"{dtype[:4]}/{case}/{impl}: rel {x['out_rel_err']:.1e} "
                            f"(grad q {x.get('grad_q_rel_err', float('nan')):.1e}), {x['fwd_ms']:.2f}/{bwd} ms"
                        )
        return "\n             ".join(parts)

    fmt("attention", attn)

    def vam(r):
        q = "; ".join(
            f"C={c}: {x['query_ms']:.1f} ms" if "query_ms" in x else f"C={c}: {x.get('error', x.get('skipped'))}"
            for c, x in r["by_candidates"].items()
        )
        return f"video pass {r['video_pass_ms']:.1f} ms, query {q} (paper RTX 5090: {r['paper_rtx5090_ms']} ms)"

    fmt("vam_query", vam)
    fmt(
        "vae_encode",
        lambda r: (
            f"{r['frames_per_s']:.1f} frames/s at {r['sizes']['height']}x{r['sizes']['width']}; "
            f"shards {r['shard_build']['gpu_hours']} GPU-h"
        ),
    )
    return "\n".join(lines)


def parse_args(argv: list[str] | None) -> argparse.Namespace:
    p = argparse.ArgumentParser(description="One self-contained GPU check (see the module docstring).")
    p.add_argument("--out", default="gpu_check.json", help="the JSON written")
    p.add_argument("--tiny", action="store_true", help="tiny sizes: the whole script on CPU in under a minute")
    p.add_argument("--sections", default=",".join(SECTIONS), help=f"comma-separated subset of {','.join(SECTIONS)}")
    p.add_argument("--budget-s", type=float, default=None, help="wall-time budget per section (default: per section)")
    p.add_argument("--batch", type=int, default=None, help="train_step samples (default 2)")
    p.add_argument("--layers", type=int, default=None, help="train_step Wan blocks (default 4)")
    p.add_argument("--train-attention", default=None, help=f"train_step kernels, of {','.join(ATTENTION_IMPLS)}")
    p.add_argument("--candidates", default=None, help="vam_query candidate counts, e.g. 1,8")
    p.add_argument("--steps", type=int, default=None, help="vam_query flow steps (default 10)")
    p.add_argument("--vam-attention", default=None, choices=ATTENTION_IMPLS, help="vam_query kernel")
    p.add_argument("--vae-batch", type=int, default=None, help="vae_encode view clips per call (default 8)")
    p.add_argument("--repeats", type=int, default=None, help="timed calls per measurement")
    return p.parse_args(argv)


def make_plan(args: argparse.Namespace) -> Plan:
    plan = TINY if args.tiny else FULL
    if not args.tiny and jax.devices()[0].platform != "gpu":
        plan = dataclasses.replace(plan, train_attention=("xla",), vam_attention="xla")  # cuDNN needs a GPU
    overrides: dict[str, Any] = {}
    if args.batch is not None:
        overrides["train_batch"] = args.batch
    if args.layers is not None:
        overrides["train_layers"] = args.layers
    if args.train_attention is not None:
        overrides["train_attention"] = tuple(args.train_attention.split(","))
    if args.candidates is not None:
        overrides["vam_candidates"] = tuple(int(c) for c in args.candidates.split(","))
    if args.steps is not None:
        overrides["vam_steps"] = args.steps
    if args.vam_attention is not None:
        overrides["vam_attention"] = args.vam_attention
    if args.vae_batch is not None:
        overrides["vae"] = dataclasses.replace(plan.vae, batch=args.vae_batch)
    if args.repeats is not None:
        overrides["repeats"] = args.repeats
    if args.budget_s is not None:
        overrides["budgets"] = tuple((name, args.budget_s) for name in SECTIONS)
    return dataclasses.replace(plan, **overrides)


def _json_safe(x: Any) -> Any:
    """numpy scalars to Python numbers, non-finite floats to strings (strict JSON)."""
    if isinstance(x, dict):
        return {str(k): _json_safe(v) for k, v in x.items()}
    if isinstance(x, (list, tuple)):
        return [_json_safe(v) for v in x]
    if isinstance(x, (np.floating, float)):
        return float(x) if math.isfinite(x) else str(x)
    if isinstance(x, np.integer):
        return int(x)
    return x


def main(argv: list[str] | None = None) -> dict:
    args = parse_args(argv)
    chosen = [s.strip() for s in args.sections.split(",") if s.strip()]
    unknown = sorted(set(chosen) - set(SECTIONS))
    if unknown:
        raise SystemExit(f"unknown sections {unknown}; expected a subset of {list(SECTIONS)}")
    plan = make_plan(args)
    budgets = dict(plan.budgets)
    report: dict[str, Any] = {
        "script": "experiments/bench/gpu_check.py",
        "mode": "tiny" if args.tiny else "full",
        "started": time.strftime("%Y-%m-%dT%H:%M:%S%z"),
        "env": environment(),
        "sections": {},
    }
    t0 = time.perf_counter()
    for name in SECTIONS:
        if name not in chosen:
            continue
        budget = Budget(budgets[name])
        try:
            result = RUNNERS[name](plan, budget, report["sections"])
        except Exception as e:  # noqa: BLE001 - a failed section is recorded; the others still run
            result = error_record(e)
        result["wall_s"] = round(budget.elapsed(), 2)
        result["budget_s"] = budget.seconds
        report["sections"][name] = result
        print(f"[gpu_check] {name}: {result['wall_s']} s{' (error)' if 'error' in result else ''}", flush=True)
    report["total_wall_s"] = round(time.perf_counter() - t0, 2)
    report = _json_safe(report)
    with open(args.out, "w") as f:
        json.dump(report, f, indent=1)
    print(summary(report))
    print(f"wrote {args.out} ({report['total_wall_s']} s)")
    return report


if __name__ == "__main__":
    main()
