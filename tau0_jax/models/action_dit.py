"""The VAM action branch: a DiT-style action decoder with one block per Wan video block.

Paper §4 / docs/design.md "Video Action Model" (Genie Envisioner's GE-Act is the closest public design). Tokens
are [state, a_1 .. a_H] (H = cfg.horizon); the state token sits at flow time u = 0 and its
output is dropped. Every block, at width D = cfg.dim:

    m = modulation[1,6,D] + e0(token's u)  -> shift_sa, scale_sa, gate_sa, shift_ff, scale_ff, gate_ff
    y = y + gate_sa · self_attn(norm1(y)·(1 + scale_sa) + shift_sa)     bidirectional, 1D RoPE
    y = y + cross_attn(norm3(y), K_i, V_i)                              keys/values: video block i output
    y = y + gate_ff · ffn(norm2(y)·(1 + scale_ff) + shift_ff)

where e0 is the action branch's own timestep embedding (sinusoid(1000·u) → MLP → SiLU →
Linear 6D, as Wan's) and K_i = norm_k(h_i W_k), V_i = h_i W_v from video block i's output
hidden states h_i [B, N, D_video] (all views, context + future tokens). Missing-view tokens
are excluded as keys through `key_bias` (0 present, −1e9 missing). The head is Wan's
(modulated LayerNorm, Linear D → A).

Inputs carry a candidate axis C so that many action chunks share one set of video K/V
without repeating it: actions [B, C, H, A], u_a [B, C]; self-attention runs per (b, c),
cross-attention flattens the C·(1+H) queries of a sample against its N video keys.

Inputs are cleaned here: state dims with state_mask = 0 are zeroed and the mask itself is
fed in (so an absent state is distinguishable from a zero state).

Parameter tree: action_embedding, state_embedding, time_embedding_0, time_embedding_2,
time_projection_1, blocks/{modulation, self_attn/{q,k,v,o,norm_q,norm_k}, norm3,
cross_attn/{q,k,v,o,norm_q,norm_k}, ffn_0, ffn_2} (leading "layers" axis), head/{head,
modulation}. At inference `fuse_qkv` replaces self_attn/{q,k,v} by one `qkv` matmul.
"""

from __future__ import annotations

import jax
import jax.numpy as jnp
from flax import linen as nn

from tau0_jax.configs import ActionConfig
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
    "MISSING_KEY_BIAS",
    "ActionInputError",
    "block",
    "block_kv",
    "check_inputs",
    "embed",
    "forward_from_kv",
    "fuse_qkv",
    "head",
    "init_boxed",
    "init_params",
    "rope_table",
]

MISSING_KEY_BIAS = -1e9  # logit bias of an excluded (missing-view) key; finite so no row is all -inf


class ActionInputError(ValueError):
    """Action-branch input with the wrong shape or a missing mask; the message names it."""


# ----------------------------------------------------------------------------------------
# Modules
# ----------------------------------------------------------------------------------------


class SelfAttention(nn.Module):
    """Bidirectional attention over [state, actions] with q/k RMSNorm across heads and 1D RoPE.

    fused=True reads one `qkv` kernel [D, 3D] (built by `fuse_qkv` at inference)."""

    cfg: ActionConfig
    fused: bool = False

    def setup(self):
        cfg = self.cfg
        dense = lambda f, names: Dense(f, names, dtype_of(cfg.dtype), dtype_of(cfg.param_dtype))
        if self.fused:
            self.qkv = dense(3 * cfg.dim, ("embed", "heads"))
        else:
            self.q = dense(cfg.dim, ("embed", "heads"))
            self.k = dense(cfg.dim, ("embed", "heads"))
            self.v = dense(cfg.dim, ("embed", "heads"))
        self.o = dense(cfg.dim, ("heads", "embed"))
        self.norm_q = RMSNorm(cfg.eps, dtype_of(cfg.param_dtype))
        self.norm_k = RMSNorm(cfg.eps, dtype_of(cfg.param_dtype))

    def __call__(self, x, rope: Rope, identity=None):  # x [B, C, S, D]; identity [C] or None
        """identity [C] (1 = yes): those candidates' attention map is the identity, each token
        attending only to itself, so their output is o(v) (ACG's incoherent field)."""
        cfg = self.cfg
        dt = dtype_of(cfg.dtype)
        b, c, s, d = x.shape
        if self.fused:
            q, k, v = jnp.split(self.qkv(x), 3, axis=-1)
        else:
            q, k, v = self.q(x), self.k(x), self.v(x)
        heads = lambda t: t.astype(dt).reshape(b * c, s, cfg.num_attention_heads, cfg.attention_head_dim)
        q = apply_rope(heads(self.norm_q(q)), rope)
        k = apply_rope(heads(self.norm_k(k)), rope)
        out = attention(q, k, heads(v), impl=cfg.attention).reshape(b, c, s, d)  # [B, C, S, D]
        if identity is not None:
            out = jnp.where(identity[None, :, None, None] > 0, v.astype(out.dtype), out)
        return self.o(out)


class CrossAttention(nn.Module):
    """Action queries against one video block's hidden states (keys after norm_k)."""

    cfg: ActionConfig

    def setup(self):
        cfg = self.cfg
        dense = lambda names: Dense(cfg.dim, names, dtype_of(cfg.dtype), dtype_of(cfg.param_dtype))
        self.q = dense(("embed", "heads"))
        self.k = dense(("embed", "heads"))  # input width = the video width
        self.v = dense(("embed", "heads"))
        self.o = dense(("heads", "embed"))
        self.norm_q = RMSNorm(cfg.eps, dtype_of(cfg.param_dtype))
        self.norm_k = RMSNorm(cfg.eps, dtype_of(cfg.param_dtype))

    def kv(self, hidden):  # hidden [B, N, D_video] -> k, v [B, N, D]
        dt = dtype_of(self.cfg.dtype)
        return self.norm_k(self.k(hidden)).astype(dt), self.v(hidden).astype(dt)

    def __call__(self, x, k, v, key_bias=None):  # x [B, C, S, D]; k, v [B, N, D]; key_bias [B, N]
        cfg = self.cfg
        dt = dtype_of(cfg.dtype)
        b, c, s, d = x.shape
        nh, hd = cfg.num_attention_heads, cfg.attention_head_dim
        q = self.norm_q(self.q(x)).astype(dt).reshape(b, c * s, nh, hd)
        k = constrain(
            k.reshape(b, -1, nh, hd), ("activation_batch", "activation_length", "activation_heads", "activation_kv")
        )
        v = constrain(
            v.reshape(b, -1, nh, hd), ("activation_batch", "activation_length", "activation_heads", "activation_kv")
        )
        bias = None if key_bias is None else key_bias[:, None, None, :]  # [B, 1, 1, N]
        out = attention(q, k, v, impl=cfg.attention, bias=bias)  # [B, C·S, H, Dh]
        return self.o(out.reshape(b, c, s, d))


def _per_token(m, horizon: int):
    """[B, C, 2, k, D] (state, action) -> [B, C, 1 + H, k, D]: the state entry for token 0,
    the action entry broadcast to the H action tokens."""
    b, c, _, k, d = m.shape
    return jnp.concatenate([m[:, :, :1], jnp.broadcast_to(m[:, :, 1:], (b, c, horizon, k, d))], axis=2)


class ActionBlock(nn.Module):
    cfg: ActionConfig
    fused: bool = False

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
        self.self_attn = SelfAttention(cfg, self.fused)
        self.norm3 = LayerNorm(cfg.eps, affine=True, param_dtype=pd)
        self.cross_attn = CrossAttention(cfg)
        self.ffn_0 = Dense(cfg.ffn_dim, ("embed", "mlp"), dtype_of(cfg.dtype), pd)
        self.ffn_2 = Dense(cfg.dim, ("mlp", "embed"), dtype_of(cfg.dtype), pd)

    def kv(self, hidden):
        return self.cross_attn.kv(hidden)

    def __call__(self, y, e0, rope: Rope, k, v, key_bias=None, hidden=None, identity=None):
        """y [B, C, S, D] (S = 1 + H); e0 [B, C, 2, 6, D] (state, action); k, v [B, N, D]
        (or None with `hidden` [B, N, D_video], the video block output they come from);
        identity [C] or None: candidates whose self-attention map is the identity (ACG)."""
        cfg = self.cfg
        if hidden is not None:
            k, v = self.kv(hidden)
        dt = dtype_of(cfg.dtype)
        y = y.astype(jnp.float32)  # fp32 residual stream
        mod = _per_token(
            self.modulation.astype(jnp.float32)[None, None] + e0.astype(jnp.float32), y.shape[2] - 1
        )  # [B, C, S, 6, D]
        shift_sa, scale_sa, gate_sa, shift_ff, scale_ff, gate_ff = (mod[..., i, :] for i in range(6))

        h = layer_norm(y, cfg.eps) * (1 + scale_sa) + shift_sa
        y = y + gate_sa * self.self_attn(h.astype(dt), rope, identity).astype(jnp.float32)
        y = y + self.cross_attn(self.norm3(y).astype(dt), k, v, key_bias).astype(jnp.float32)
        h = layer_norm(y, cfg.eps) * (1 + scale_ff) + shift_ff
        h = jax.nn.gelu(self.ffn_0(h.astype(dt)), approximate=True)
        return y + gate_ff * self.ffn_2(h).astype(jnp.float32)


class ActionHead(nn.Module):
    """head.modulation[1,2,D] + e -> (shift, scale); LayerNorm; Linear D -> A."""

    cfg: ActionConfig

    @nn.compact
    def __call__(self, y, e):  # y [B, C, H, D] action tokens; e [B, C, D] action time embedding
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
        mod = modulation.astype(jnp.float32)[None] + e.astype(jnp.float32)[:, :, None]  # [B, C, 2, D]
        h = layer_norm(y, cfg.eps) * (1 + mod[:, :, None, 1]) + mod[:, :, None, 0]
        proj = Dense(cfg.action_dim, ("embed", "action"), dtype_of(cfg.dtype), pd, name="head")
        return proj(h.astype(dtype_of(cfg.dtype))).astype(jnp.float32)


class ActionDiT(nn.Module):
    """Holds every action-branch parameter; its methods are the pieces used below."""

    cfg: ActionConfig
    num_layers: int
    context_dim: int

    def setup(self):
        cfg = self.cfg
        dt, pd, f32 = dtype_of(cfg.dtype), dtype_of(cfg.param_dtype), jnp.float32
        self.action_embedding = Dense(cfg.dim, ("action", "embed"), dt, pd)
        self.state_embedding = Dense(cfg.dim, ("action", "embed"), dt, pd)  # input [state·mask, mask]
        self.time_embedding_0 = Dense(cfg.dim, ("freq", "mlp"), f32, pd, kernel_init=nn.initializers.normal(0.02))
        self.time_embedding_2 = Dense(cfg.dim, ("mlp", "embed"), f32, pd, kernel_init=nn.initializers.normal(0.02))
        self.time_projection_1 = Dense(6 * cfg.dim, ("embed", "mlp"), f32, pd)
        self.blocks = nn.vmap(
            ActionBlock,
            variable_axes={"params": 0},
            split_rngs={"params": True},
            # flax leaves vmap's in_axes unannotated, so pyright takes its default 0 for the type
            in_axes=(None,) * 7,  # pyright: ignore[reportArgumentType]
            axis_size=self.num_layers,
            metadata_params={nn.PARTITION_NAME: "layers"},
        )(cfg)
        self.head = ActionHead(cfg)

    def embed(self, actions, u_a, state, state_mask):
        """-> (y [B, C, 1+H, D], e [B, C, 2, D], e0 [B, C, 2, 6, D]); index 0 = state (u = 0)."""
        cfg = self.cfg
        b, c = u_a.shape
        a_tok = self.action_embedding(actions)  # [B, C, H, D]
        present = state_mask > 0
        s_in = jnp.concatenate([jnp.where(present, state, 0.0), state_mask.astype(jnp.float32)], axis=-1)
        s_emb = self.state_embedding(s_in)  # [B, D], or [B, C, D] for a state per candidate
        s_tok = jnp.broadcast_to(s_emb[:, None, None] if s_emb.ndim == 2 else s_emb[:, :, None], (b, c, 1, cfg.dim))
        y = jnp.concatenate([s_tok.astype(jnp.float32), a_tok.astype(jnp.float32)], axis=2)
        u = jnp.stack([jnp.zeros_like(u_a), u_a], axis=-1).astype(jnp.float32)  # [B, C, 2]
        e = self.time_embedding_2(jax.nn.silu(self.time_embedding_0(sinusoid(1000.0 * u, cfg.freq_dim))))
        e0 = self.time_projection_1(jax.nn.silu(e)).reshape(b, c, 2, 6, cfg.dim)
        return y, e, e0

    def init_all(self):
        """Touch every parameter once with tiny dummy inputs (used only by `init_boxed`)."""
        cfg = self.cfg
        y, e, e0 = self.embed(
            jnp.zeros((1, 1, 1, cfg.action_dim)),
            jnp.zeros((1, 1)),
            jnp.zeros((1, cfg.state_dim)),
            jnp.ones((1, cfg.state_dim)),
        )
        y = self.blocks(y, e0, rope_table(cfg, 2), None, None, None, jnp.zeros((1, 1, self.context_dim)))
        return self.head(y[0][:, :, 1:], e[:, :, 1])


# ----------------------------------------------------------------------------------------
# Public functions
# ----------------------------------------------------------------------------------------


def init_boxed(cfg: ActionConfig, rng: jax.Array, *, num_layers: int, context_dim: int):
    """Boxed params of an action branch with `num_layers` blocks reading video width `context_dim`."""
    return ActionDiT(cfg, num_layers, context_dim).init(rng, method=ActionDiT.init_all)["params"]


def init_params(cfg: ActionConfig, rng: jax.Array, *, num_layers: int, context_dim: int):
    return P.unbox(init_boxed(cfg, rng, num_layers=num_layers, context_dim=context_dim))


def _stem(params):
    return {k: v for k, v in params.items() if k not in ("blocks", "head")}


def check_inputs(cfg: ActionConfig, actions_noisy, u_a, state, state_mask) -> None:
    """Raise ActionInputError naming the argument for actions [B, C, H, A], u_a [B, C],
    state / state_mask [B, S] that do not match the config."""
    if state_mask is None:
        raise ActionInputError(
            "state given without state_mask: pass state_mask [B, S] (ones where the "
            "embodiment provides the dim, zeros elsewhere)"
        )
    a = tuple(actions_noisy.shape)
    if actions_noisy.ndim != 4:
        raise ActionInputError(f"actions must be [B, C, H_a, A], got shape {a}")
    b, c, h, ad = a
    if ad != cfg.action_dim:
        raise ActionInputError(f"actions {a}: action dim {ad} != ActionConfig.action_dim={cfg.action_dim}")
    if h != cfg.horizon:
        raise ActionInputError(f"actions {a}: horizon {h} != ActionConfig.horizon={cfg.horizon}")
    if tuple(u_a.shape) != (b, c):
        raise ActionInputError(f"u_a must be [B, C] = ({b}, {c}) for actions {a}, got {tuple(u_a.shape)}")
    for name, x in (("state", state), ("state_mask", state_mask)):
        if tuple(x.shape) not in ((b, cfg.state_dim), (b, c, cfg.state_dim)):
            raise ActionInputError(
                f"{name} must be [B, S] = ({b}, {cfg.state_dim}) (or [B, C, S] = ({b}, {c}, {cfg.state_dim}), "
                f"one per candidate), got {tuple(x.shape)}"
            )


def rope_table(cfg: ActionConfig, num_tokens: int | None = None) -> Rope:
    """Precomputed 1D RoPE (cos, sin) [S, head_dim/2] for positions 0..S−1 (S = 1 + horizon):
    pair j rotates by pos·θ^(−2j/d) (float64 numpy, static, then fp32)."""
    s = cfg.horizon + 1 if num_tokens is None else num_tokens
    return rope_from_angles(rope_angles(s, cfg.attention_head_dim, cfg.rope_theta))


def embed(cfg: ActionConfig, params, actions_noisy, u_a, state, state_mask):
    """Tokens and time embeddings: (y [B, C, 1+H, D], e [B, C, 2, D], e0 [B, C, 2, 6, D]);
    entry 0 of e/e0 is the state token's (u = 0), entry 1 the actions' (u_a)."""
    check_inputs(cfg, actions_noisy, u_a, state, state_mask)
    return apply_params(
        ActionDiT(cfg, 1, 1), _stem(params), actions_noisy, u_a, state, state_mask, method=ActionDiT.embed
    )


def block_kv(cfg: ActionConfig, block_params, hidden):
    """One block's cross-attention keys (after norm_k) and values of video hidden states
    [B, N, D_video] -> (k, v) [B, N, D]."""
    return apply_params(ActionBlock(cfg), block_params, hidden, method=ActionBlock.kv)


def block(
    cfg: ActionConfig, block_params, y, e0, rope: Rope, k, v, key_bias=None, *, fused: bool = False, identity=None
):
    """One action block: y [B, C, 1+H, D] -> y (fp32). k, v [B, N, D] from `block_kv`;
    key_bias [B, N] (0 / MISSING_KEY_BIAS) or None. fused=True for `fuse_qkv` params;
    identity [C] or None: candidates with an identity self-attention map (ACG)."""
    return apply_params(ActionBlock(cfg, fused), block_params, y, e0, rope, k, v, key_bias, None, identity)


def head(cfg: ActionConfig, params, y, e):
    """Drop the state token: y [B, C, 1+H, D], e [B, C, 2, D] -> v̂_a [B, C, H, A] (fp32)."""
    return apply_params(ActionHead(cfg), params["head"], y[:, :, 1:], e[:, :, 1])


def forward_from_kv(
    cfg: ActionConfig,
    params,
    kv,
    key_bias,
    actions_noisy,
    u_a,
    state,
    state_mask,
    *,
    fused: bool = False,
    identity=None,
):
    """Action velocity from precomputed per-block video K/V.

    kv = (k, v), each [L, B, N, D] (one entry per block, see `block_kv`); key_bias [B, N] or
    None; actions_noisy [B, C, H, A]; u_a [B, C]; state, state_mask [B, S] (or [B, C, S]);
    identity [L, C] or None: per block, the candidates whose self-attention map is the
    identity (ACG's incoherent field). Returns v̂_a [B, C, H, A]. A lax.scan over the blocks.
    """
    y, e, e0 = embed(cfg, params, actions_noisy, u_a, state, state_mask)
    rope = rope_table(cfg)

    if identity is None:

        def body(y, xs):
            bp, k, v = xs
            return block(cfg, bp, y, e0, rope, k, v, key_bias, fused=fused), None

        y, _ = jax.lax.scan(body, y, (params["blocks"], kv[0], kv[1]))
    else:

        def body_identity(y, xs):
            bp, k, v, ident = xs
            return block(cfg, bp, y, e0, rope, k, v, key_bias, fused=fused, identity=ident), None

        y, _ = jax.lax.scan(body_identity, y, (params["blocks"], kv[0], kv[1], jnp.asarray(identity, jnp.float32)))
    return head(cfg, params, y, e)


def fuse_qkv(params):
    """Inference copy of action params with self_attn/{q,k,v} fused into one `qkv` dense
    (kernel [L, D, 3D], bias [L, 3D]); use with `fused=True`. Checkpoints stay unfused."""
    blocks = dict(params["blocks"])
    sa = dict(blocks["self_attn"])
    q, k, v = sa.pop("q"), sa.pop("k"), sa.pop("v")
    sa["qkv"] = {name: jnp.concatenate([q[name], k[name], v[name]], axis=-1) for name in ("kernel", "bias")}
    blocks["self_attn"] = sa
    return {**params, "blocks": blocks}
