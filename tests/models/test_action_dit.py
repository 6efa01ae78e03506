"""The action DiT branch: a float64 NumPy reference, fused QKV, RoPE, masks, candidates, errors."""

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from tau0_jax.configs import ActionConfig
from tau0_jax.models import action_dit as AD
from tau0_jax.models.layers import apply_rope

CFG = ActionConfig.tiny()
LAYERS, DV, B, C, N = 2, 24, 2, 3, 7


@pytest.fixture(scope="module")
def params():
    return jax.jit(lambda r: AD.init_params(CFG, r, num_layers=LAYERS, context_dim=DV))(jax.random.key(0))


def inputs(seed=1, b=B, c=C):
    r = jax.random.split(jax.random.key(seed), 6)
    hidden = jax.random.normal(r[0], (LAYERS, b, N, DV))
    actions = jax.random.normal(r[1], (b, c, CFG.horizon, CFG.action_dim))
    u_a = jax.random.uniform(r[2], (b, c))
    state = jax.random.normal(r[3], (b, CFG.state_dim))
    state_mask = (jax.random.uniform(r[4], (b, CFG.state_dim)) > 0.3).astype(jnp.float32)
    return hidden, actions, u_a, state, state_mask


def kv_of(params, hidden):
    return jax.vmap(lambda bp, h: AD.block_kv(CFG, bp, h))(params["blocks"], hidden)


def run(params, hidden, actions, u_a, state, state_mask, key_bias=None, fused=False):
    p = AD.fuse_qkv(params) if fused else params
    return AD.forward_from_kv(CFG, p, kv_of(params, hidden), key_bias, actions, u_a, state, state_mask, fused=fused)


# ----------------------------------------------------------------------------------------
# float64 NumPy reference of the whole branch (written from the module docstring)
# ----------------------------------------------------------------------------------------


def _np(t):
    return jax.tree.map(lambda x: np.asarray(x, np.float64), t)


def _dense(p, x):
    return x @ p["kernel"] + p["bias"]


def _ln(x, eps=CFG.eps):
    return (x - x.mean(-1, keepdims=True)) / np.sqrt(x.var(-1, keepdims=True) + eps)


def _rms(x, scale, eps=CFG.eps):
    return x / np.sqrt((x**2).mean(-1, keepdims=True) + eps) * scale


def _silu(x):
    return x / (1 + np.exp(-x))


def _gelu_tanh(x):
    return 0.5 * x * (1 + np.tanh(np.sqrt(2 / np.pi) * (x + 0.044715 * x**3)))


def _softmax(x):
    x = x - x.max(-1, keepdims=True)
    e = np.exp(x)
    return e / e.sum(-1, keepdims=True)


def _rope(x, pos):  # x [..., S, H, d], interleaved pairs
    d = x.shape[-1]
    freqs = 1.0 / CFG.rope_theta ** (np.arange(0, d, 2) / d)
    ang = pos[:, None] * freqs  # [S, d/2]
    c, s = np.cos(ang)[:, None], np.sin(ang)[:, None]
    x1, x2 = x[..., 0::2], x[..., 1::2]
    out = np.empty_like(x)
    out[..., 0::2] = x1 * c - x2 * s
    out[..., 1::2] = x1 * s + x2 * c
    return out


def reference(p, hidden, actions, u_a, state, state_mask, key_bias=None):
    p, hidden, actions, u_a, state, sm = _np((p, hidden, actions, u_a, state, state_mask))
    nh, hd, D, H = CFG.num_attention_heads, CFG.attention_head_dim, CFG.dim, CFG.horizon
    b, c = u_a.shape
    s_in = np.concatenate([np.where(sm > 0, state, 0), sm], -1)
    s_tok = _dense(p["state_embedding"], s_in)[:, None, None]  # [B,1,1,D]
    y = np.concatenate([np.broadcast_to(s_tok, (b, c, 1, D)), _dense(p["action_embedding"], actions)], 2)
    u = np.stack([np.zeros_like(u_a), u_a], -1) * 1000.0  # [B,C,2]
    half = CFG.freq_dim // 2
    f = np.exp(-np.log(10000.0) * np.arange(half) / half)
    sinus = np.concatenate([np.cos(u[..., None] * f), np.sin(u[..., None] * f)], -1)
    e = _dense(p["time_embedding_2"], _silu(_dense(p["time_embedding_0"], sinus)))  # [B,C,2,D]
    e0 = _dense(p["time_projection_1"], _silu(e)).reshape(b, c, 2, 6, D)
    pos = np.arange(H + 1, dtype=np.float64)
    for i in range(LAYERS):
        bp = jax.tree.map(lambda x, i=i: x[i], p["blocks"])
        m = bp["modulation"][None, None] + e0  # [B,C,2,6,D]
        m = np.concatenate([m[:, :, :1], np.repeat(m[:, :, 1:], H, axis=2)], 2)  # [B,C,S,6,D]
        sa = bp["self_attn"]
        h = _ln(y) * (1 + m[..., 1, :]) + m[..., 0, :]
        q = _rope(_rms(_dense(sa["q"], h), sa["norm_q"]["scale"]).reshape(b, c, H + 1, nh, hd), pos)
        k = _rope(_rms(_dense(sa["k"], h), sa["norm_k"]["scale"]).reshape(b, c, H + 1, nh, hd), pos)
        v = _dense(sa["v"], h).reshape(b, c, H + 1, nh, hd)
        att = _softmax(np.einsum("bcqhd,bckhd->bchqk", q, k) / np.sqrt(hd))
        o = np.einsum("bchqk,bckhd->bcqhd", att, v).reshape(b, c, H + 1, D)
        y = y + m[..., 2, :] * _dense(sa["o"], o)
        ca = bp["cross_attn"]
        hn = _ln(y) * bp["norm3"]["scale"] + bp["norm3"]["bias"]
        q = _rms(_dense(ca["q"], hn), ca["norm_q"]["scale"]).reshape(b, c, H + 1, nh, hd)
        kk = _rms(_dense(ca["k"], hidden[i]), ca["norm_k"]["scale"]).reshape(b, N, nh, hd)
        vv = _dense(ca["v"], hidden[i]).reshape(b, N, nh, hd)
        logits = np.einsum("bcqhd,bkhd->bchqk", q, kk) / np.sqrt(hd)
        if key_bias is not None:
            logits = logits + np.asarray(key_bias, np.float64)[:, None, None, None, :]
        o = np.einsum("bchqk,bkhd->bcqhd", _softmax(logits), vv).reshape(b, c, H + 1, D)
        y = y + _dense(ca["o"], o)
        h = _ln(y) * (1 + m[..., 4, :]) + m[..., 3, :]
        y = y + m[..., 5, :] * _dense(bp["ffn_2"], _gelu_tanh(_dense(bp["ffn_0"], h)))
    hm = p["head"]["modulation"][None] + e[:, :, 1][:, :, None]  # [B,C,2,D]
    h = _ln(y[:, :, 1:]) * (1 + hm[:, :, None, 1]) + hm[:, :, None, 0]
    return _dense(p["head"]["head"], h)


def test_matches_float64_numpy_reference(params):
    hidden, actions, u_a, state, state_mask = inputs()
    key_bias = jnp.where(jnp.arange(N)[None] < 5, 0.0, AD.MISSING_KEY_BIAS) * jnp.ones((B, 1))
    out = run(params, hidden, actions, u_a, state, state_mask, key_bias)
    ref = reference(params, hidden, actions, u_a, state, state_mask, key_bias)
    assert out.shape == (B, C, CFG.horizon, CFG.action_dim)
    np.testing.assert_allclose(out, ref, atol=2e-5, rtol=1e-4)
    assert float(jnp.std(out)) > 0.1


def test_fused_qkv_equals_unfused(params):
    args = inputs(2)
    fused = AD.fuse_qkv(params)
    assert "qkv" in fused["blocks"]["self_attn"] and "q" not in fused["blocks"]["self_attn"]
    assert "q" in params["blocks"]["self_attn"]  # stored params stay unfused
    np.testing.assert_allclose(run(params, *args, fused=True), run(params, *args), atol=1e-5)


def test_rope_table_is_relative():
    cos, sin = AD.rope_table(CFG)
    assert cos.shape == (CFG.horizon + 1, CFG.attention_head_dim // 2)
    np.testing.assert_allclose(cos[0], 1.0)
    np.testing.assert_allclose(sin[0], 0.0)
    r = jax.random.split(jax.random.key(3), 2)
    q = jnp.broadcast_to(jax.random.normal(r[0], (1, 1, 1, CFG.attention_head_dim)), (1, CFG.horizon + 1, 1, 8))
    k = jnp.broadcast_to(jax.random.normal(r[1], (1, 1, 1, CFG.attention_head_dim)), (1, CFG.horizon + 1, 1, 8))
    qr, kr = apply_rope(q, (cos, sin)), apply_rope(k, (cos, sin))
    dots = jnp.einsum("bqhd,bkhd->qk", qr, kr)
    np.testing.assert_allclose(dots[1, 3], dots[4, 6], rtol=1e-5)  # depends on i - j only
    np.testing.assert_allclose(dots[5, 2], dots[3, 0], rtol=1e-5)
    assert abs(float(dots[1, 3] - dots[1, 4])) > 1e-4


def test_masked_keys_state_and_bidirectionality(params):
    hidden, actions, u_a, state, state_mask = inputs(4)
    base = run(params, hidden, actions, u_a, state, state_mask)
    # key_bias: keys of masked tokens are excluded == those tokens absent
    bias = jnp.zeros((B, N)).at[:, 4:].set(AD.MISSING_KEY_BIAS)
    out = run(params, hidden, actions, u_a, state, state_mask, bias)
    out_cut = run(params, hidden[:, :, :4], actions, u_a, state, state_mask)
    np.testing.assert_allclose(out, out_cut, atol=1e-5)
    # state dims with mask 0 do not matter; the mask itself does
    junk = jnp.where(state_mask > 0, state, 1e3)
    np.testing.assert_allclose(run(params, hidden, actions, u_a, junk, state_mask), base, atol=1e-5)
    absent = run(params, hidden, actions, u_a, jnp.zeros_like(state), jnp.zeros_like(state_mask))
    zero_present = run(params, hidden, actions, u_a, jnp.zeros_like(state), jnp.ones_like(state_mask))
    assert float(jnp.max(jnp.abs(absent - zero_present))) > 1e-3
    # bidirectional: the last action influences the first output
    later = run(params, hidden, actions.at[:, :, -1].add(3.0), u_a, state, state_mask)
    assert float(jnp.max(jnp.abs(later[:, :, 0] - base[:, :, 0]))) > 1e-4


def test_candidates_are_independent(params):
    hidden, actions, u_a, state, state_mask = inputs(5)
    full = run(params, hidden, actions, u_a, state, state_mask)
    for c in range(C):
        one = run(params, hidden, actions[:, c : c + 1], u_a[:, c : c + 1], state, state_mask)
        np.testing.assert_allclose(full[:, c : c + 1], one, atol=1e-5)


def test_bad_inputs_raise_named_errors(params):
    hidden, actions, u_a, state, state_mask = inputs(6)
    kv = kv_of(params, hidden)
    call = lambda *a: AD.forward_from_kv(CFG, params, kv, None, *a)
    with pytest.raises(AD.ActionInputError, match=r"action dim 4 != ActionConfig\.action_dim=5"):
        call(actions[..., :4], u_a, state, state_mask)
    with pytest.raises(AD.ActionInputError, match=r"horizon 7 != ActionConfig\.horizon=8"):
        call(actions[:, :, :7], u_a, state, state_mask)
    with pytest.raises(AD.ActionInputError, match="without state_mask"):
        call(actions, u_a, state, None)
    with pytest.raises(AD.ActionInputError, match="state must be"):
        call(actions, u_a, state[:, :3], state_mask)
    with pytest.raises(AD.ActionInputError, match="u_a must be"):
        call(actions, u_a[:, 0], state, state_mask)
