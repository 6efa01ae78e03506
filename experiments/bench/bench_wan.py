"""Wan DiT forward+backward: our JAX port vs diffusers' WanTransformer3DModel, same CPU, one run.

Config `WanConfig.bench()` (dim 512, 4 layers, 8 heads × 64, ffn 2048, 48 channels), latents
of 6 frames × 16 × 64 (6·8·32 = 1,536 tokens), 64 text tokens, batch 1, fp32, both with
random weights (the same ones: ours are converted from the diffusers model). Loss = mean
squared velocity. Achieved FLOP/s use the analytic count `wan.forward_flops` (fwd+bwd =
3× forward) against a square fp32 matmul measured in the same run, for JAX and torch.

Attention (tau0_jax.models.attention): the JAX step is timed with the einsum attention (`xla`,
today's default on CPU) and with `blockwise` (the memory-efficient kernel: the pod's),
`blockwise_over_einsum_time_ratio` < 1 meaning the blockwise step is faster; and where the
time goes: the self-attention's fwd+bwd alone ([1, N, H, Dh], both kernels) times the
layer count, as a share of the step.

    .venv/bin/python experiments/bench/bench_wan.py
"""

from __future__ import annotations

import dataclasses
import json

import jax
import jax.numpy as jnp
import numpy as np

from experiments.bench.timing import best_of, jax_matmul_peak
from tau0_jax.configs import WanConfig
from tau0_jax.convert import wan as convert
from tau0_jax.models import wan
from tau0_jax.models.attention import attention


def matmul_peaks(n: int = 2048, repeats: int = 3) -> dict:
    """fp32 FLOP/s of an n×n @ n×n matmul in JAX and in torch."""
    import torch  # the `torch` extra: loads only for the diffusers comparison

    ta = torch.randn(n, n)
    return {"jax": jax_matmul_peak(n, repeats), "torch": 2.0 * n**3 / best_of(lambda: ta @ ta, repeats)}


def attention_fwd_bwd_s(cfg: WanConfig, tokens: int, impl: str, repeats: int) -> float:
    """Best time of one self-attention's forward + backward at the step's shape [1, N, H, Dh]."""

    r = jax.random.split(jax.random.key(0), 3)
    q, k, v = (jax.random.normal(x, (1, tokens, cfg.num_attention_heads, cfg.attention_head_dim)) for x in r)
    f = jax.jit(jax.value_and_grad(lambda q, k, v: jnp.sum(attention(q, k, v, impl=impl) ** 2), (0, 1, 2)))
    return best_of(lambda: jax.block_until_ready(f(q, k, v)), repeats)


def main(repeats: int = 3, frames: int = 6, height: int = 16, width: int = 64, text_tokens: int = 64) -> dict:
    # torch and diffusers (the `torch` extra) load only when this benchmark runs
    import torch
    from diffusers.models.transformers.transformer_wan import WanTransformer3DModel

    cfg = dataclasses.replace(WanConfig.bench(), remat="none", text_len=text_tokens)
    torch.manual_seed(0)
    model = WanTransformer3DModel(
        patch_size=cfg.patch_size,
        num_attention_heads=cfg.num_attention_heads,
        attention_head_dim=cfg.attention_head_dim,
        in_channels=cfg.in_channels,
        out_channels=cfg.out_channels,
        text_dim=cfg.text_dim,
        freq_dim=cfg.freq_dim,
        ffn_dim=cfg.ffn_dim,
        num_layers=cfg.num_layers,
    ).float()
    params = convert.from_diffusers(model.state_dict(), cfg)

    rng = np.random.default_rng(0)
    latents = rng.standard_normal((1, frames, height, width, cfg.in_channels)).astype(np.float32)
    u = np.array([[0.0] + [0.7] * (frames - 1)], np.float32)
    text = rng.standard_normal((1, text_tokens, cfg.text_dim)).astype(np.float32)
    tokens = frames * (height // cfg.patch_size[1]) * (width // cfg.patch_size[2])

    loss = lambda p, x, u, c: jnp.mean(wan.forward(cfg, p, x, u, c) ** 2)
    step = jax.jit(jax.value_and_grad(loss))
    x, uu, c = jnp.asarray(latents), jnp.asarray(u), jnp.asarray(text)
    t_jax = best_of(lambda: jax.block_until_ready(step(params, x, uu, c)), repeats)

    blockwise_cfg = dataclasses.replace(cfg, attention="blockwise")
    step_blockwise = jax.jit(
        jax.value_and_grad(lambda p, x, u, c: jnp.mean(wan.forward(blockwise_cfg, p, x, u, c) ** 2))
    )
    t_jax_blockwise = best_of(lambda: jax.block_until_ready(step_blockwise(params, x, uu, c)), repeats)
    t_attention = {impl: attention_fwd_bwd_s(cfg, tokens, impl, repeats) for impl in ("xla", "blockwise")}

    remat_cfg = dataclasses.replace(cfg, remat="full")
    step_remat = jax.jit(jax.value_and_grad(lambda p, x, u, c: jnp.mean(wan.forward(remat_cfg, p, x, u, c) ** 2)))
    t_jax_remat = best_of(lambda: jax.block_until_ready(step_remat(params, x, uu, c)), repeats)

    tx = torch.from_numpy(np.ascontiguousarray(latents.transpose(0, 4, 1, 2, 3)))
    tokens_per_frame = tokens // frames
    tt = torch.from_numpy(np.repeat(1000.0 * u, tokens_per_frame, axis=1))
    tc = torch.from_numpy(text)

    def torch_step():
        model.zero_grad(set_to_none=True)
        out = model(tx, tt, tc, return_dict=False)[0]
        out.pow(2).mean().backward()

    t_torch = best_of(torch_step, repeats)

    peaks = matmul_peaks()
    flops = 3.0 * wan.forward_flops(cfg, tokens, text_tokens)
    result = {
        "config": f"WanConfig.bench(): dim {cfg.dim}, {cfg.num_layers} layers, {cfg.num_attention_heads} heads, "
        f"ffn {cfg.ffn_dim}, {cfg.in_channels} ch; latents [1, {frames}, {height}, {width}, "
        f"{cfg.in_channels}] = {tokens} tokens, {text_tokens} text tokens, fp32",
        "devices": f"{jax.device_count()} x {jax.devices()[0].platform}, torch threads {torch.get_num_threads()}",
        "jax_fwd_bwd_s": round(t_jax, 4),
        "jax_fwd_bwd_remat_full_s": round(t_jax_remat, 4),
        "jax_fwd_bwd_blockwise_s": round(t_jax_blockwise, 4),
        "blockwise_over_einsum_time_ratio": round(t_jax_blockwise / t_jax, 3),
        "self_attention_fwd_bwd_s": {k: round(v, 4) for k, v in t_attention.items()},
        "self_attention_share_of_step": round(cfg.num_layers * t_attention["xla"] / t_jax, 3),
        "self_attention_share_of_step_blockwise": round(cfg.num_layers * t_attention["blockwise"] / t_jax_blockwise, 3),
        "diffusers_fwd_bwd_s": round(t_torch, 4),
        "jax_over_diffusers_time_ratio": round(t_jax / t_torch, 3),
        "analytic_fwd_bwd_gflop": round(flops / 1e9, 2),
        "jax_achieved_gflops": round(flops / t_jax / 1e9, 1),
        "diffusers_achieved_gflops": round(flops / t_torch / 1e9, 1),
        "jax_matmul_peak_gflops": round(peaks["jax"] / 1e9, 1),
        "torch_matmul_peak_gflops": round(peaks["torch"] / 1e9, 1),
        "jax_fraction_of_jax_peak": round(flops / t_jax / peaks["jax"], 3),
        "diffusers_fraction_of_torch_peak": round(flops / t_torch / peaks["torch"], 3),
    }
    return result


if __name__ == "__main__":
    print(json.dumps(main(), indent=1))
