"""The VAM action branch in PyTorch (the JAX original: tau0_jax.models.action_dit).

Tokens [state, a_1 .. a_H] (state at flow time 0, its output dropped). Block i, at width D:

    m = modulation[1,6,D] + e0(token's u)  -> shift_sa, scale_sa, gate_sa, shift_ff, scale_ff, gate_ff
    y = y + gate_sa · self_attn(norm1(y)·(1 + scale_sa) + shift_sa)     bidirectional, 1D RoPE
    y = y + cross_attn(norm3(y), K_i, V_i)                              K_i = norm_k(h_i W_k), V_i = h_i W_v
    y = y + gate_ff · ffn(norm2(y)·(1 + scale_ff) + shift_ff)

h_i = output hidden states of video block i (all canvas tokens; missing views excluded by a
key bias). Inputs carry a candidate axis C: actions [B, C, H, A], u_a [B, C].

Tensor names (the safetensors keys of `action_branch/`; L = video blocks, D = action width):
    action_embedding.{weight [D, A], bias}          state_embedding.{weight [D, 2S], bias}  (input [state·mask, mask])
    time_embedding_0.{weight [D, freq_dim], bias}   time_embedding_2.{weight [D, D], bias}
    time_projection_1.{weight [6D, D], bias}
    blocks.{i}.modulation [1, 6, D]
    blocks.{i}.self_attn.{q,k,v,o}.{weight [D, D], bias}, blocks.{i}.self_attn.norm_{q,k}.weight [D]
    blocks.{i}.norm3.{weight, bias} [D]
    blocks.{i}.cross_attn.q.{weight [D, D], bias}, .cross_attn.{k,v}.{weight [D, D_video], bias}, .cross_attn.o.*
    blocks.{i}.cross_attn.norm_{q,k}.weight [D]
    blocks.{i}.ffn_0.{weight [F, D], bias}, blocks.{i}.ffn_2.{weight [D, F], bias}
    head.modulation [1, 2, D], head.head.{weight [A, D], bias}

Dtypes: matmuls in the weights' dtype; norms, softmax, the time path and the residual stream fp32.
"""

from __future__ import annotations

import torch
import torch.nn.functional as F
from diffusers.models.embeddings import get_timestep_embedding
from torch import nn

__all__ = ["ActionBranch", "LayerNorm", "RMSNorm", "apply_rope", "linear", "linear32", "rope_1d"]


def linear(layer: nn.Linear, x: torch.Tensor) -> torch.Tensor:
    """layer(x) computed in the layer's dtype."""
    return layer(x.to(layer.weight.dtype))


def linear32(layer: nn.Linear, x: torch.Tensor) -> torch.Tensor:
    """layer(x) in fp32 whatever the weights' dtype (the time path, as in JAX)."""
    return F.linear(x.float(), layer.weight.float(), layer.bias.float())


class RMSNorm(nn.Module):
    """fp32 RMSNorm over the last axis (all heads at once), with a `weight`."""

    def __init__(self, dim: int, eps: float):
        super().__init__()
        self.eps = eps
        self.weight = nn.Parameter(torch.ones(dim))

    def forward(self, x):
        x = x.float()
        return x * torch.rsqrt(x.square().mean(-1, keepdim=True) + self.eps) * self.weight.float()


class LayerNorm(nn.Module):
    """fp32 LayerNorm with `weight` and `bias` (the cross-attention norm, Wan's norm3)."""

    def __init__(self, dim: int, eps: float):
        super().__init__()
        self.eps = eps
        self.weight = nn.Parameter(torch.ones(dim))
        self.bias = nn.Parameter(torch.zeros(dim))

    def forward(self, x):
        return F.layer_norm(x.float(), (x.shape[-1],), self.weight.float(), self.bias.float(), self.eps)


def _norm(x, eps):
    return F.layer_norm(x.float(), (x.shape[-1],), eps=eps)


def rope_1d(num_tokens: int, head_dim: int, theta: float, device=None) -> tuple[torch.Tensor, torch.Tensor]:
    """(cos, sin) [S, head_dim/2] for positions 0..S−1; pair j rotates by pos·θ^(−2j/d) (float64, then fp32)."""
    freqs = 1.0 / theta ** (torch.arange(0, head_dim, 2, dtype=torch.float64) / head_dim)
    ang = torch.arange(num_tokens, dtype=torch.float64)[:, None] * freqs
    return ang.cos().float().to(device), ang.sin().float().to(device)


def apply_rope(x: torch.Tensor, rope) -> torch.Tensor:
    """Rotate interleaved channel pairs of x [B, S, H, Dh] by the token angles (cos/sin [S, Dh/2])."""
    cos, sin = rope
    pairs = x.float().unflatten(-1, (-1, 2))
    x1, x2 = pairs[..., 0], pairs[..., 1]
    c, s = cos[None, :, None, :], sin[None, :, None, :]
    return torch.stack([x1 * c - x2 * s, x1 * s + x2 * c], dim=-1).flatten(-2).to(x.dtype)


def _attention(q, k, v, bias=None):
    """q [B, Nq, H, Dh], k/v [B, Nk, H, Dh], bias broadcastable to [B, H, Nq, Nk] -> [B, Nq, H, Dh]."""
    if bias is not None:
        bias = bias.to(q.dtype)
    out = F.scaled_dot_product_attention(q.transpose(1, 2), k.transpose(1, 2), v.transpose(1, 2), attn_mask=bias)
    return out.transpose(1, 2)


class SelfAttention(nn.Module):
    def __init__(self, dim: int, heads: int, eps: float):
        super().__init__()
        self.heads = heads
        self.q, self.k, self.v, self.o = (nn.Linear(dim, dim) for _ in range(4))
        self.norm_q, self.norm_k = RMSNorm(dim, eps), RMSNorm(dim, eps)

    def forward(self, x, rope):  # x [B, C, S, D]
        b, c, s, d = x.shape
        dt = self.q.weight.dtype
        heads = lambda t: t.to(dt).reshape(b * c, s, self.heads, d // self.heads)
        q = apply_rope(heads(self.norm_q(linear(self.q, x))), rope)
        k = apply_rope(heads(self.norm_k(linear(self.k, x))), rope)
        out = _attention(q, k, heads(linear(self.v, x)))
        return linear(self.o, out.reshape(b, c, s, d))


class CrossAttention(nn.Module):
    """Action queries against one video block's hidden states."""

    def __init__(self, dim: int, context_dim: int, heads: int, eps: float):
        super().__init__()
        self.heads = heads
        self.q, self.o = nn.Linear(dim, dim), nn.Linear(dim, dim)
        self.k, self.v = nn.Linear(context_dim, dim), nn.Linear(context_dim, dim)
        self.norm_q, self.norm_k = RMSNorm(dim, eps), RMSNorm(dim, eps)

    def kv(self, hidden):  # hidden [B, N, D_video] -> k, v [B, N, D]
        dt = self.k.weight.dtype
        return self.norm_k(linear(self.k, hidden)).to(dt), linear(self.v, hidden)

    def forward(self, x, k, v, key_bias=None):  # x [B, C, S, D]; k, v [B, N, D]; key_bias [B, N]
        b, c, s, d = x.shape
        hd = d // self.heads
        q = self.norm_q(linear(self.q, x)).to(self.q.weight.dtype).reshape(b, c * s, self.heads, hd)
        k, v = k.reshape(b, -1, self.heads, hd), v.reshape(b, -1, self.heads, hd)
        bias = None if key_bias is None else key_bias[:, None, None, :]
        return linear(self.o, _attention(q, k, v, bias).reshape(b, c, s, d))


def _per_token(m, horizon: int):
    """[B, C, 2, k, D] (state, action) -> [B, C, 1 + H, k, D]."""
    b, c, _, k, d = m.shape
    return torch.cat([m[:, :, :1], m[:, :, 1:].expand(b, c, horizon, k, d)], dim=2)


class ActionBlock(nn.Module):
    def __init__(self, dim: int, ffn_dim: int, heads: int, context_dim: int, eps: float):
        super().__init__()
        self.eps = eps
        self.modulation = nn.Parameter(torch.zeros(1, 6, dim))
        self.self_attn = SelfAttention(dim, heads, eps)
        self.norm3 = LayerNorm(dim, eps)
        self.cross_attn = CrossAttention(dim, context_dim, heads, eps)
        self.ffn_0, self.ffn_2 = nn.Linear(dim, ffn_dim), nn.Linear(ffn_dim, dim)

    def kv(self, hidden):
        return self.cross_attn.kv(hidden)

    def forward(self, y, e0, rope, k, v, key_bias=None):
        """y [B, C, 1+H, D]; e0 [B, C, 2, 6, D] (state, action); k, v [B, N, D]."""
        dt = self.ffn_0.weight.dtype
        y = y.float()
        mod = _per_token(self.modulation.float()[None, None] + e0.float(), y.shape[2] - 1)  # [B, C, S, 6, D]
        shift_sa, scale_sa, gate_sa, shift_ff, scale_ff, gate_ff = mod.unbind(dim=-2)
        h = _norm(y, self.eps) * (1 + scale_sa) + shift_sa
        y = y + gate_sa * self.self_attn(h.to(dt), rope).float()
        y = y + self.cross_attn(self.norm3(y).to(dt), k, v, key_bias).float()
        h = _norm(y, self.eps) * (1 + scale_ff) + shift_ff
        h = F.gelu(linear(self.ffn_0, h), approximate="tanh")
        return y + gate_ff * linear(self.ffn_2, h).float()


class ActionHead(nn.Module):
    def __init__(self, dim: int, action_dim: int, eps: float):
        super().__init__()
        self.eps = eps
        self.modulation = nn.Parameter(torch.zeros(1, 2, dim))
        self.head = nn.Linear(dim, action_dim)

    def forward(self, y, e):  # y [B, C, H, D] action tokens; e [B, C, D]
        mod = self.modulation.float()[None] + e.float()[:, :, None]  # [B, C, 2, D]
        h = _norm(y, self.eps) * (1 + mod[:, :, None, 1]) + mod[:, :, None, 0]
        return linear(self.head, h).float()


class ActionBranch(nn.Module):
    """The action DiT: `num_layers` blocks (one per video block) reading video width `context_dim`.

    `config` is the ActionConfig dict of tau0_config.json (num_attention_heads,
    attention_head_dim, ffn_dim, horizon, action_dim, state_dim, freq_dim, eps, rope_theta).
    """

    def __init__(self, config: dict, num_layers: int, context_dim: int):
        super().__init__()
        self.config = dict(config)
        heads, hd = config["num_attention_heads"], config["attention_head_dim"]
        d, eps = heads * hd, config["eps"]
        self.dim = d
        self.action_embedding = nn.Linear(config["action_dim"], d)
        self.state_embedding = nn.Linear(2 * config["state_dim"], d)
        self.time_embedding_0 = nn.Linear(config["freq_dim"], d)
        self.time_embedding_2 = nn.Linear(d, d)
        self.time_projection_1 = nn.Linear(d, 6 * d)
        self.blocks = nn.ModuleList(
            ActionBlock(d, config["ffn_dim"], heads, context_dim, eps) for _ in range(num_layers)
        )
        self.head = ActionHead(d, config["action_dim"], eps)

    def check_inputs(self, actions, u_a, state, state_mask) -> None:
        c = self.config
        if state_mask is None:
            raise ValueError("state given without state_mask: pass state_mask [B, S]")
        if actions.ndim != 4 or tuple(actions.shape[2:]) != (c["horizon"], c["action_dim"]):
            raise ValueError(
                f"actions must be [B, C, H_a={c['horizon']}, A={c['action_dim']}], got {tuple(actions.shape)}"
            )
        b, n = actions.shape[:2]
        if tuple(u_a.shape) != (b, n):
            raise ValueError(f"u_a must be [B, C] = ({b}, {n}), got {tuple(u_a.shape)}")
        for name, x in (("state", state), ("state_mask", state_mask)):
            if tuple(x.shape) != (b, c["state_dim"]):
                raise ValueError(f"{name} must be [B, S] = ({b}, {c['state_dim']}), got {tuple(x.shape)}")

    def embed(self, actions, u_a, state, state_mask):
        """-> (y [B, C, 1+H, D], e [B, C, 2, D], e0 [B, C, 2, 6, D]); entry 0 = the state token (u = 0)."""
        self.check_inputs(actions, u_a, state, state_mask)
        b, c = u_a.shape
        a_tok = linear(self.action_embedding, actions).float()
        present = state_mask > 0
        s_in = torch.cat([torch.where(present, state.float(), 0.0), state_mask.float()], dim=-1)
        s_tok = linear(self.state_embedding, s_in).float()[:, None, None].expand(b, c, 1, self.dim)
        y = torch.cat([s_tok, a_tok], dim=2)
        u = torch.stack([torch.zeros_like(u_a), u_a], dim=-1).float()  # [B, C, 2]
        sinusoid = get_timestep_embedding(
            (1000.0 * u).flatten(), self.config["freq_dim"], flip_sin_to_cos=True, downscale_freq_shift=0
        ).reshape(b, c, 2, -1)
        e = linear32(self.time_embedding_2, F.silu(linear32(self.time_embedding_0, sinusoid)))
        e0 = linear32(self.time_projection_1, F.silu(e)).reshape(b, c, 2, 6, self.dim)
        return y, e, e0

    def rope(self, device=None):
        c = self.config
        return rope_1d(c["horizon"] + 1, c["attention_head_dim"], c["rope_theta"], device)

    def output(self, y, e):
        """Drop the state token: y [B, C, 1+H, D], e [B, C, 2, D] -> v̂_a [B, C, H, A] (fp32)."""
        return self.head(y[:, :, 1:], e[:, :, 1])

    def forward_from_kv(self, kv, key_bias, actions, u_a, state, state_mask):
        """v̂_a [B, C, H, A] from per-block video K/V: kv = [(k_i, v_i)] with k_i, v_i [B, N, D]."""
        y, e, e0 = self.embed(actions, u_a, state, state_mask)
        rope = self.rope(actions.device)
        for block, (k, v) in zip(self.blocks, kv, strict=True):
            y = block(y, e0, rope, k, v, key_bias)
        return self.output(y, e)
