"""VAM action-only query: the per-block K/V cache vs recomputing the video pass every step.

Config `VAMConfig.bench()`: the DiT bench's `WanConfig.bench()` (dim 512, 4 layers, 8 heads
× 64, ffn 2048, 48 channels) plus a matching action branch (dim 256, 4 heads, ffn 1024,
one block per video block, H_a = 30, A = S = 37); canvas latents of 1 context + 5 future
frames × 16 × 64 (6·8·32 = 1,536 tokens, as the DiT bench), 64 text tokens, batch 1, fp32,
10 Euler steps, random weights. Both samplers compute the text K/V once; the cached one
runs the video branch once and then only the action branch per step
(`tau0_jax.inference.vam.sample_actions`), the other runs the joint model every step
(`sample_actions_uncached`). They return the same actions (checked here, and in
tests/inference/test_vam_sampling.py). FLOPs are the analytic matmul counts of
`tau0_jax.inference.vam.query_flops`.

    .venv/bin/python experiments/bench/bench_vam_query.py
"""

from __future__ import annotations

import dataclasses
import functools
import json

import jax
import jax.numpy as jnp
import numpy as np

from experiments.bench.timing import best_of
from tau0_jax.base.context import Context
from tau0_jax.configs import VAMConfig
from tau0_jax.inference import vam as iv
from tau0_jax.models import vam
from tau0_jax.models.vam import VAM


def main(
    repeats: int = 3, num_steps: int = 10, candidates: int = 1, height: int = 16, width: int = 64, text_tokens: int = 64
) -> dict:
    base = VAMConfig.bench()
    cfg = dataclasses.replace(base, video=dataclasses.replace(base.video, remat="none", text_len=text_tokens))
    a = cfg.action
    params = vam.init_params(cfg, jax.random.key(0))
    kernel = params["video"]["head"]["head"]["kernel"]  # Wan zero-initialises its head
    params["video"]["head"]["head"]["kernel"] = 0.02 * jax.random.normal(jax.random.key(1), kernel.shape)

    rng = np.random.default_rng(0)
    c = cfg.video.in_channels
    ctx = Context(
        context_latents=jnp.asarray(rng.standard_normal((1, cfg.n_context, height, width, c)), jnp.float32),
        text=jnp.asarray(rng.standard_normal((1, text_tokens, cfg.video.text_dim)), jnp.float32),
        state=jnp.asarray(rng.standard_normal((1, a.state_dim)), jnp.float32),
        state_mask=jnp.ones((1, a.state_dim), jnp.float32),
    )
    action_noise = jnp.asarray(rng.standard_normal((1, candidates, a.horizon, a.action_dim)), jnp.float32)
    future_noise = jnp.asarray(rng.standard_normal((1, cfg.future_frames, height, width, c)), jnp.float32)
    model = VAM(cfg, params)
    cached_fn = jax.jit(functools.partial(iv.sample_actions, num_steps=num_steps))
    uncached_fn = jax.jit(functools.partial(iv.sample_actions_uncached, num_steps=num_steps))
    out_cached = cached_fn(model, ctx, action_noise, future_noise)
    out_uncached = uncached_fn(model, ctx, action_noise, future_noise)
    max_diff = float(jnp.max(jnp.abs(out_cached - out_uncached)))
    t_cached = best_of(lambda: jax.block_until_ready(cached_fn(model, ctx, action_noise, future_noise)), repeats)
    t_uncached = best_of(lambda: jax.block_until_ready(uncached_fn(model, ctx, action_noise, future_noise)), repeats)

    frames = cfg.num_frames
    tokens = frames * (height // cfg.video.patch_size[1]) * (width // cfg.video.patch_size[2])
    text_keys = text_tokens  # text_len == text_tokens: no padding key
    f_cached = iv.query_flops(cfg, tokens, text_keys, num_steps=num_steps, candidates=candidates, cached=True)
    f_uncached = iv.query_flops(cfg, tokens, text_keys, num_steps=num_steps, candidates=candidates, cached=False)
    return {
        "config": f"VAMConfig.bench(): video dim {cfg.video.dim}, {cfg.video.num_layers} layers; action dim {a.dim}, "
        f"ffn {a.ffn_dim}, H_a {a.horizon}, A {a.action_dim}; latents [1, {frames}, {height}, {width}, {c}] "
        f"= {tokens} tokens, {text_tokens} text tokens, {candidates} candidate(s), {num_steps} steps, fp32",
        "devices": f"{jax.device_count()} x {jax.devices()[0].platform} ({jax.devices()[0].device_kind})",
        "cached_query_s": round(t_cached, 4),
        "recompute_video_query_s": round(t_uncached, 4),
        "speedup_recompute_over_cached": round(t_uncached / t_cached, 2),
        "max_abs_diff_actions": max_diff,
        "analytic_query_gflop_cached": round(f_cached / 1e9, 3),
        "analytic_query_gflop_recompute": round(f_uncached / 1e9, 3),
        "analytic_flop_ratio": round(f_uncached / f_cached, 2),
        "cached_achieved_gflops": round(f_cached / t_cached / 1e9, 1),
        "recompute_achieved_gflops": round(f_uncached / t_uncached / 1e9, 1),
    }


if __name__ == "__main__":
    print(json.dumps(main(), indent=1))
