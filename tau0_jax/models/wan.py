"""The Wan2.2-TI2V-5B video DiT (docs/design.md "Wan2.2-TI2V-5B facts"), as pure functions of (config, params, inputs).

One forward pass, `forward`, is exactly the composition of the pieces below, which the VAM
and the ACVS compose differently (interleaved action blocks, action-conditioned
modulation, cached text K/V):

    e   = time_embedding(u)            [B, T, D]     sinusoid(1000·u) -> Linear -> SiLU -> Linear
    e0  = time_projection(e)           [B, T, 6, D]  SiLU -> Linear(D, 6D)
    ctx = text_context(text)           [B, L', D]    text_embedding of the zero-padded text
    x   = patch_embed(latents)         [B, N, D]     N = Tp·Hp·Wp tokens in (t, h, w) order
    x   = block(x, e0, ctx, rope) × num_layers       (lax.scan over stacked params, remat)
    v   = head(x, e)                   [B, T, H, W, C]

Each block (Wan naming; diffusers calls norm3 "norm2" and vice versa):

    m = modulation[1,6,D] + e0   -> shift_sa, scale_sa, gate_sa, shift_ffn, scale_ffn, gate_ffn
    x = x + gate_sa  · self_attn(norm1(x)·(1 + scale_sa) + shift_sa)       (3D RoPE on q, k)
    x = x + cross_attn(norm3(x), ctx)                                       (unmodulated)
    x = x + gate_ffn · ffn(norm2(x)·(1 + scale_ffn) + shift_ffn)

with q/k RMSNorm over all D channels before the head split. The time embedding,
modulation arithmetic, norms, softmax and the residual stream are fp32; matmuls run in
`cfg.dtype` (fp32 or bf16) with fp32 master weights (`cfg.param_dtype`).

Parameter tree (mirrors Wan's module names; dense layers hold `kernel [in, out]`, `bias`):
patch_embedding, text_embedding_0, text_embedding_2, time_embedding_0, time_embedding_2,
time_projection_1, blocks/{modulation, norm3, self_attn/{q,k,v,o,norm_q,norm_k},
cross_attn/{...}, ffn_0, ffn_2} (leading "layers" axis), head/{head, modulation}.
"""

from __future__ import annotations

import functools
import math
from typing import Literal, overload

import jax
import jax.core
import jax.numpy as jnp
import numpy as np
from flax import linen as nn

from tau0_jax.configs import WanConfig
from tau0_jax.models import params as P
from tau0_jax.models.attention import attention
from tau0_jax.models.layers import (
    Dense,
    LayerNorm,
    RMSNorm,
    Rope,
    apply_params,
    apply_rope,
    dtype_of,
    layer_norm,
    modulation_init,
    rope_angles,
    rope_from_angles,
    sinusoid,
)
from tau0_jax.models.sharding import constrain

__all__ = [
    "block",
    "check_inputs",
    "forward",
    "forward_flops",
    "head",
    "init_boxed",
    "init_params",
    "patch_embed",
    "rope_tables",
    "scan_blocks",
    "text_context",
    "text_embedding",
    "text_kv",
    "time_embedding",
    "time_projection",
]

Grid = tuple[int, int, int]

_BATCH_LEN_EMBED = ("activation_batch", "activation_length", "activation_embed")


# ----------------------------------------------------------------------------------------
# Attention
# ----------------------------------------------------------------------------------------


class Attention(nn.Module):
    """Wan's self/cross attention: q, k, v, o dense layers and q/k RMSNorm across heads."""

    cfg: WanConfig

    def setup(self):
        cfg = self.cfg
        dense = lambda names: Dense(cfg.dim, names, dtype_of(cfg.dtype), dtype_of(cfg.param_dtype))
        self.q = dense(("embed", "heads"))
        self.k = dense(("embed", "heads"))
        self.v = dense(("embed", "heads"))
        self.o = dense(("heads", "embed"))
        self.norm_q = RMSNorm(cfg.eps, dtype_of(cfg.param_dtype))
        self.norm_k = RMSNorm(cfg.eps, dtype_of(cfg.param_dtype))

    def _heads(self, x):  # [B, N, D] -> [B, N, H, Dh]
        b, n, _ = x.shape
        x = x.reshape(b, n, self.cfg.num_attention_heads, self.cfg.attention_head_dim)
        return constrain(x, ("activation_batch", "activation_length", "activation_heads", "activation_kv"))

    def kv(self, source):
        """Keys (after norm_k) and values of `source` [B, L, D], both [B, L, D] in cfg.dtype."""
        dt = dtype_of(self.cfg.dtype)
        return self.norm_k(self.k(source)).astype(dt), self.v(source).astype(dt)

    def __call__(self, x, source=None, rope: Rope | None = None, kv=None, bias=None):
        """x [B, N, D] queries; keys/values from `source` (x itself when None) or given `kv`."""
        dt = dtype_of(self.cfg.dtype)
        q = self.norm_q(self.q(x)).astype(dt)
        k, v = kv if kv is not None else self.kv(x if source is None else source)
        q, k, v = self._heads(q), self._heads(k), self._heads(v)
        if rope is not None:
            q, k = apply_rope(q, rope), apply_rope(k, rope)
        out = attention(q, k, v, impl=self.cfg.attention, bias=bias)
        b, n = out.shape[:2]
        return self.o(out.reshape(b, n, self.cfg.dim))


# ----------------------------------------------------------------------------------------
# Block and head
# ----------------------------------------------------------------------------------------


def _per_frame(x, grid: Grid):
    """[B, N, D] -> [B, Tp, Hp·Wp, D] so per-frame modulation broadcasts over a frame's tokens."""
    b, n, d = x.shape
    return x.reshape(b, grid[0], n // grid[0], d)


class WanBlock(nn.Module):
    cfg: WanConfig

    def setup(self):
        cfg = self.cfg
        pd = dtype_of(cfg.param_dtype)
        init = modulation_init(cfg.dim)
        self.modulation = self.param(
            "modulation",
            nn.with_logical_partitioning(init, (None, "modulation", "embed")),
            (1, 6, cfg.dim),
            pd,
            unbox=True,
        )
        self.self_attn = Attention(cfg)
        self.cross_attn = Attention(cfg)
        if cfg.cross_attn_norm:
            self.norm3 = LayerNorm(cfg.eps, affine=True, param_dtype=pd)
        self.ffn_0 = Dense(cfg.ffn_dim, ("embed", "mlp"), dtype_of(cfg.dtype), pd)
        self.ffn_2 = Dense(cfg.dim, ("mlp", "embed"), dtype_of(cfg.dtype), pd)

    def _cross_norm(self, x):
        return self.norm3(x) if self.cfg.cross_attn_norm else x.astype(jnp.float32)

    def text_kv(self, context):
        return self.cross_attn.kv(context)

    def __call__(self, x, e0, context, rope: Rope, grid: Grid, text_kv=None, text_bias=None):
        cfg = self.cfg
        dt = dtype_of(cfg.dtype)
        x = x.astype(jnp.float32)  # the residual stream is fp32
        # [B, Tp, 1, 6, D] modulation per latent frame (never materialised per token)
        mod = self.modulation.astype(jnp.float32)[:, None] + e0.astype(jnp.float32)[:, :, None]
        shift_sa, scale_sa, gate_sa, shift_ff, scale_ff, gate_ff = (mod[:, :, :, i] for i in range(6))
        tokens = lambda y: y.reshape(x.shape)  # [B, Tp, Hp·Wp, D] -> [B, N, D]

        h = _per_frame(layer_norm(x, cfg.eps), grid) * (1 + scale_sa) + shift_sa
        y = self.self_attn(tokens(h).astype(dt), rope=rope)
        x = x + tokens(_per_frame(y.astype(jnp.float32), grid) * gate_sa)
        x = constrain(x, _BATCH_LEN_EMBED)

        y = self.cross_attn(self._cross_norm(x).astype(dt), source=context, kv=text_kv, bias=text_bias)
        x = x + y.astype(jnp.float32)
        x = constrain(x, _BATCH_LEN_EMBED)

        h = _per_frame(layer_norm(x, cfg.eps), grid) * (1 + scale_ff) + shift_ff
        y = self.ffn_0(tokens(h).astype(dt))
        y = constrain(jax.nn.gelu(y, approximate=True), ("activation_batch", "activation_length", "activation_mlp"))
        y = self.ffn_2(y)
        x = x + tokens(_per_frame(y.astype(jnp.float32), grid) * gate_ff)
        return constrain(x, _BATCH_LEN_EMBED)


class Head(nn.Module):
    """head.modulation[1,2,D] + e -> (shift, scale); LayerNorm; Linear D -> pt·ph·pw·C."""

    cfg: WanConfig

    @nn.compact
    def __call__(self, x, e, grid: Grid):
        cfg = self.cfg
        pd = dtype_of(cfg.param_dtype)
        init = modulation_init(cfg.dim)
        modulation = self.param(
            "modulation",
            nn.with_logical_partitioning(init, (None, "modulation", "embed")),
            (1, 2, cfg.dim),
            pd,
            unbox=True,
        )
        mod = modulation.astype(jnp.float32)[:, None] + e.astype(jnp.float32)[:, :, None]  # [B, T, 2, D]
        shift, scale = mod[:, :, None, 0], mod[:, :, None, 1]  # [B, Tp, 1, D]
        h = _per_frame(layer_norm(x, cfg.eps), grid) * (1 + scale) + shift
        out_features = int(np.prod(cfg.patch_size)) * cfg.out_channels
        # Wan zero-initialises the output projection.
        proj = Dense(
            out_features, ("embed", "patch"), dtype_of(cfg.dtype), pd, kernel_init=nn.initializers.zeros, name="head"
        )
        return proj(h.reshape(x.shape).astype(dtype_of(cfg.dtype))).astype(jnp.float32)


# ----------------------------------------------------------------------------------------
# The whole model (used for init and for the embedding pieces)
# ----------------------------------------------------------------------------------------


class Wan(nn.Module):
    cfg: WanConfig

    def setup(self):
        cfg = self.cfg
        dt, pd, f32 = dtype_of(cfg.dtype), dtype_of(cfg.param_dtype), jnp.float32
        self.patch_embedding = Dense(cfg.dim, ("patch", "embed"), dt, pd)
        self.text_embedding_0 = Dense(cfg.dim, ("text_embed", "mlp"), dt, pd, kernel_init=nn.initializers.normal(0.02))
        self.text_embedding_2 = Dense(cfg.dim, ("mlp", "embed"), dt, pd, kernel_init=nn.initializers.normal(0.02))
        self.time_embedding_0 = Dense(cfg.dim, ("freq", "mlp"), f32, pd, kernel_init=nn.initializers.normal(0.02))
        self.time_embedding_2 = Dense(cfg.dim, ("mlp", "embed"), f32, pd, kernel_init=nn.initializers.normal(0.02))
        self.time_projection_1 = Dense(6 * cfg.dim, ("embed", "mlp"), f32, pd)
        self.head = Head(cfg)

    def time_embedding(self, u):
        e = self.time_embedding_0(sinusoid(1000.0 * u, self.cfg.freq_dim))
        return self.time_embedding_2(jax.nn.silu(e))

    def time_projection(self, e):
        e0 = self.time_projection_1(jax.nn.silu(e.astype(jnp.float32)))
        return e0.reshape(*e.shape[:-1], 6, self.cfg.dim)

    def text_embedding(self, text):
        y = jax.nn.gelu(self.text_embedding_0(text), approximate=True)
        return self.text_embedding_2(y)

    def patch_embed(self, latents):
        cfg = self.cfg
        b, t, h, w, c = latents.shape
        pt, ph, pw = cfg.patch_size
        grid = (t // pt, h // ph, w // pw)
        x = latents.reshape(b, grid[0], pt, grid[1], ph, grid[2], pw, c)
        x = x.transpose(0, 1, 3, 5, 2, 4, 6, 7).reshape(b, int(np.prod(grid)), pt * ph * pw * c)
        x = self.patch_embedding(x).astype(jnp.float32)  # the residual stream is fp32
        return constrain(x, _BATCH_LEN_EMBED), grid

    def init_all(self):
        """Touch every non-block parameter once (tiny dummy inputs): used by `init_boxed`."""
        cfg = self.cfg
        e = self.time_embedding(jnp.zeros((1, 1)))
        self.time_projection(e)
        self.text_embedding(jnp.zeros((1, 1, cfg.text_dim)))
        x, grid = self.patch_embed(jnp.zeros((1, *cfg.patch_size, cfg.in_channels)))
        return self.head(x, e, grid)


# ----------------------------------------------------------------------------------------
# Public functions
# ----------------------------------------------------------------------------------------


def _init_blocks(cfg: WanConfig, rng: jax.Array):
    """num_layers independently initialised blocks stacked on a leading "layers" axis."""
    d = cfg.dim
    grid = (1, 1, 1)
    dummy = (jnp.zeros((1, 1, d)), jnp.zeros((1, 1, 6, d)), jnp.zeros((1, 1, d)), rope_tables(cfg, grid), grid)
    one = lambda key: WanBlock(cfg).init(key, *dummy)["params"]
    stacked = jax.vmap(one)(jax.random.split(rng, cfg.num_layers))
    return jax.tree.map(
        lambda box: box.add_axis(0, {nn.PARTITION_NAME: "layers"}),
        stacked,
        is_leaf=lambda v: isinstance(v, nn.Partitioned),
    )


def init_boxed(cfg: WanConfig, rng: jax.Array):
    """Params boxed with their logical axis names (works under jax.eval_shape)."""
    rng_model, rng_blocks = jax.random.split(rng)
    params = dict(Wan(cfg).init(rng_model, method=Wan.init_all)["params"])
    params["blocks"] = _init_blocks(cfg, rng_blocks)
    return params


def init_params(cfg: WanConfig, rng: jax.Array):
    """Plain params (one jit-compiled init; eager flax init compiles op by op)."""
    return jax.jit(lambda r: P.unbox(init_boxed(cfg, r)))(rng)


def _apply(cfg, params, method, *args):
    return apply_params(Wan(cfg), params, *args, method=method)


def time_embedding(cfg: WanConfig, params, u):
    """u [B, T] flow time in [0, 1] -> e [B, T, D] (fp32); the sinusoid sees 1000·u."""
    return _apply(cfg, params, Wan.time_embedding, jnp.asarray(u, jnp.float32))


def time_projection(cfg: WanConfig, params, e):
    """e [B, T, D] -> e0 [B, T, 6, D] (fp32): the six AdaLN chunks of every block."""
    return _apply(cfg, params, Wan.time_projection, e)


def text_embedding(cfg: WanConfig, params, text):
    """text [B, L, text_dim] -> context [B, L, D] (Linear -> GELU(tanh) -> Linear)."""
    return _apply(cfg, params, Wan.text_embedding, text)


def text_context(cfg: WanConfig, params, text):
    """What the cross-attention attends: (context [B, L', D], text_bias [L'] or None).

    Wan zero-pads the text to `cfg.text_len` rows *before* the text embedding and attends to
    every padded row. All padded rows embed to the same key/value, so with
    `cfg.text_pad == "one_key"` we append a single zero row and raise its logit by
    log(#pads): exp(s_pad + log n) = n·exp(s_pad), i.e. exactly the softmax over the full
    padded sequence, at L + 1 keys instead of text_len. `"full"` pads literally.
    Zero rows already inside `text` (batch padding) are pad rows too and stay exact.
    """
    _b, length, _ = text.shape
    n_pad = cfg.text_len - length
    if n_pad < 0:
        raise ValueError(f"text has {length} tokens (shape {tuple(text.shape)}), more than cfg.text_len={cfg.text_len}")
    if n_pad == 0:
        return text_embedding(cfg, params, text), None
    if cfg.text_pad == "full":
        padded = jnp.pad(text, ((0, 0), (0, n_pad), (0, 0)))
        return text_embedding(cfg, params, padded), None
    padded = jnp.pad(text, ((0, 0), (0, 1), (0, 0)))
    bias = jnp.concatenate([jnp.zeros((length,), jnp.float32), jnp.full((1,), math.log(n_pad), jnp.float32)])
    return text_embedding(cfg, params, padded), bias


def patch_embed(cfg: WanConfig, params, latents):
    """latents [B, T, H, W, C] -> (x [B, N, D] fp32, grid (Tp, Hp, Wp)); tokens in (t, h, w) order,
    each patch flattened as (pt, ph, pw, c) with c fastest (Wan's Conv3d)."""
    return _apply(cfg, params, Wan.patch_embed, latents)


def rope_split(head_dim: int) -> tuple[int, int, int]:
    """Channels of the head dim given to t, h, w: h = w = 2·(head_dim // 6), t the rest
    (44/42/42 for 128), as Wan and diffusers split it."""
    hw = 2 * (head_dim // 6)
    return head_dim - 2 * hw, hw, hw


def rope_tables(cfg: WanConfig, grid: Grid, theta: float = 10000.0) -> Rope:
    """Wan's 3D RoPE on integer grid positions: (cos, sin) [N, head_dim // 2] in fp32.

    Each of t/h/w gets `rope_split` channels, i.e. d/2 complex pairs with frequencies
    theta^(-2j/d); the pairs of t come first, then h, then w. Computed in float64 (numpy,
    the grid is static) like diffusers, then cast.
    """
    angles = []
    for size, d, axis in zip(grid, rope_split(cfg.attention_head_dim), range(3), strict=True):
        ang = rope_angles(size, d, theta)  # [size, d/2]
        shape = [1, 1, 1, d // 2]
        shape[axis] = size
        angles.append(np.broadcast_to(ang.reshape(shape), (*grid, d // 2)))
    return rope_from_angles(np.concatenate(angles, axis=-1).reshape(int(np.prod(grid)), -1))


def block(cfg: WanConfig, block_params, x, e0, context, rope: Rope, grid: Grid, *, text_kv=None, text_bias=None):
    """One Wan block. block_params: one layer of params["blocks"]; x [B, N, D]; e0 [B, Tp, 6, D]
    per latent frame; context [B, L, D] (or None when `text_kv` = (k, v) [B, L, D] is given);
    text_bias [L] from `text_context`. Returns x [B, N, D] (fp32)."""
    return apply_params(WanBlock(cfg), block_params, x, e0, context, rope, grid, text_kv, text_bias)


def text_kv(cfg: WanConfig, params, context):
    """Cross-attention keys (after norm_k) and values of every block: (k, v), each
    [num_layers, B, L, D]. Compute once per text and pass layer i to `block(text_kv=...)`."""

    def one(block_params):
        return apply_params(WanBlock(cfg), block_params, context, method=WanBlock.text_kv)

    return jax.vmap(one)(params["blocks"])


def head(cfg: WanConfig, params, x, e, grid: Grid):
    """x [B, N, D], e [B, T, D] -> velocity [B, T, H, W, C] (fp32): modulated LayerNorm,
    Linear D -> pt·ph·pw·C, unpatchify (c fastest)."""
    out = _apply(cfg, params, lambda m, *a: m.head(*a), x, e, grid)
    b = x.shape[0]
    pt, ph, pw = cfg.patch_size
    tp, hp, wp = grid
    out = out.reshape(b, tp, hp, wp, pt, ph, pw, cfg.out_channels)
    return out.transpose(0, 1, 4, 2, 5, 3, 6, 7).reshape(b, tp * pt, hp * ph, wp * pw, cfg.out_channels)


_REMAT_POLICIES = {
    "full": None,
    "nothing_saveable": jax.checkpoint_policies.nothing_saveable,
    "dots_saveable": jax.checkpoint_policies.dots_saveable,
}


def remat_group_for(num_layers: int, most: int) -> int:
    """The remat group of a scan over `num_layers`: the largest G <= `most` dividing it."""
    return max(g for g in range(1, min(most, num_layers) + 1) if num_layers % g == 0)


def scan_blocks(cfg: WanConfig, body, carry, xs) -> tuple[jax.Array, object]:
    """lax.scan of `body(carry, x) -> (carry, y)` over the leading (layer) axis of `xs`, with
    jax.checkpoint per `cfg.remat` ("none", "full", "nothing_saveable", "dots_saveable").

    `cfg.remat_group` G > 1: two levels. The L layers run as L / G checkpointed groups, each a
    scan of G checkpointed layers. The backward pass stores the L / G group inputs; it
    recomputes one group's forward (storing its G layer inputs), then each layer's, so it keeps
    L / G + G layer inputs instead of L (11 instead of 30 at L = 30, G = 5). Segments of
    other lengths (ACVS splits the scan at its read blocks) use the largest G' <= G dividing them."""
    if cfg.remat == "none":
        return jax.lax.scan(body, carry, xs)
    if cfg.remat not in _REMAT_POLICIES:
        raise ValueError(f"unknown remat policy {cfg.remat!r}; expected none or {sorted(_REMAT_POLICIES)}")
    layer = jax.checkpoint(body, policy=_REMAT_POLICIES[cfg.remat], prevent_cse=False)
    n = jax.tree.leaves(xs)[0].shape[0]
    group = remat_group_for(n, cfg.remat_group)
    if group == 1:
        return jax.lax.scan(layer, carry, xs)

    @functools.partial(jax.checkpoint, prevent_cse=False)
    def one_group(c, xg):  # xg: G layers' slices
        return jax.lax.scan(layer, c, xg)

    grouped = jax.tree.map(lambda x: x.reshape(n // group, group, *x.shape[1:]), xs)
    carry, ys = jax.lax.scan(one_group, carry, grouped)
    return carry, jax.tree.map(lambda y: y.reshape(n, *y.shape[2:]), ys)


def check_inputs(cfg: WanConfig, latents, u, text) -> None:
    """Raise ValueError naming the shape for inputs the model cannot take. `u` values are
    checked only when concrete (outside jit)."""
    shape = tuple(latents.shape)
    if latents.ndim != 5:
        raise ValueError(f"latents must be [B, T, H, W, C], got shape {shape}")
    b, t, h, w, c = shape
    if c != cfg.in_channels:
        raise ValueError(f"latents {shape} have {c} channels, the model takes in_channels={cfg.in_channels}")
    pt, ph, pw = cfg.patch_size
    if pt != 1:
        raise ValueError(f"patch_size {cfg.patch_size}: per-latent-frame u needs a temporal patch of 1")
    if h % ph or w % pw:
        raise ValueError(f"latents {shape}: H={h} and W={w} must be divisible by the patch ({ph}, {pw})")
    if tuple(u.shape) != (b, t):
        raise ValueError(f"u must be [B, T] = ({b}, {t}) for latents {shape}, got shape {tuple(u.shape)}")
    if not isinstance(u, jax.core.Tracer):
        un = np.asarray(u)
        if not np.all((un >= 0) & (un <= 1)):
            raise ValueError(f"u of shape {tuple(u.shape)} must lie in [0, 1]; got min {un.min()}, max {un.max()}")
    if text.ndim != 3 or text.shape[0] != b or text.shape[2] != cfg.text_dim:
        raise ValueError(f"text must be [B={b}, L, text_dim={cfg.text_dim}], got shape {tuple(text.shape)}")


@overload
def forward(cfg: WanConfig, params, latents, u, text, *, return_block_hidden: Literal[False] = False) -> jax.Array: ...
@overload
def forward(
    cfg: WanConfig, params, latents, u, text, *, return_block_hidden: Literal[True]
) -> tuple[jax.Array, jax.Array]: ...
def forward(cfg: WanConfig, params, latents, u, text, *, return_block_hidden: bool = False):
    """Velocity v̂ [B, T, H, W, C] (fp32) of latents [B, T, H, W, C] at flow times u [B, T]
    (u = 0 frames are clean context) given text [B, L, text_dim].

    With `return_block_hidden`, also every block's output hidden states
    [num_layers, B, N, D] in cfg.dtype (what the action branch and reward head read).
    """
    check_inputs(cfg, latents, u, text)
    e = time_embedding(cfg, params, u)  # [B, T, D]
    e0 = time_projection(cfg, params, e)  # [B, T, 6, D]
    context, text_bias = text_context(cfg, params, text)
    x, grid = patch_embed(cfg, params, latents)
    rope = rope_tables(cfg, grid)
    hidden_dtype = dtype_of(cfg.dtype)

    def body(x, block_params):
        x = block(cfg, block_params, x, e0, context, rope, grid, text_bias=text_bias)
        return x, (x.astype(hidden_dtype) if return_block_hidden else None)

    x, hidden = scan_blocks(cfg, body, x, params["blocks"])
    velocity = head(cfg, params, x, e, grid)
    return (velocity, hidden) if return_block_hidden else velocity


# ----------------------------------------------------------------------------------------
# Analytic FLOPs (for MFU)
# ----------------------------------------------------------------------------------------


def forward_flops(cfg: WanConfig, num_tokens: int, text_tokens: int, batch: int = 1) -> float:
    """Matmul FLOPs (2 per multiply-add) of one forward pass over `num_tokens` video tokens
    and `text_tokens` attended text keys per sample. Norms, RoPE, softmax and the per-frame
    time embedding are ignored (< 1%). Backward ≈ 2× forward (total fwd+bwd = 3×)."""
    d, f, n, lt = cfg.dim, cfg.ffn_dim, num_tokens, text_tokens
    patch = int(np.prod(cfg.patch_size))
    per_block = (
        2 * n * d * 3 * d  # self q, k, v
        + 2 * 2 * n * n * d  # self logits + probs·v
        + 2 * n * d * d  # self o
        + 2 * n * d * d  # cross q
        + 2 * lt * d * 2 * d  # cross k, v (of the text)
        + 2 * 2 * n * lt * d  # cross logits + probs·v
        + 2 * n * d * d  # cross o
        + 2 * n * d * f * 2  # ffn
    )
    embed = 2 * n * patch * cfg.in_channels * d + 2 * lt * (cfg.text_dim * d + d * d)
    out = 2 * n * d * patch * cfg.out_channels
    return float(batch * (cfg.num_layers * per_block + embed + out))
