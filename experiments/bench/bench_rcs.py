"""RCS and TTC costs (paper §6: RCS is a "negligible" overhead, ACVS runs only when needed).

Measured, with random weights (speed does not depend on them), after a warm-up call of
every jitted function, as the median of `repeats` timed calls (and, for RCS and sampling,
also the fastest call: rcs_over_sampling_best):

- candidates_per_s_vectorised / _loop / vectorised_over_loop: N candidates scored by ONE
  `rcs.rcs_scores` call (N·K evaluations batched against one cache) vs a Python loop of
  N·K single action-branch calls against the same cache;
- rcs_over_sampling: RCS (N = 8, K = 4) against the proposals' cache (as TTC runs it) as a
  fraction of one 8-candidate, 10-step action-only sampling call (`ttc.propose`, which
  includes its video pass); rcs_with_video_pass_over_sampling: RCS with its own video pass;
- analytic_5b: the same ratios in matmul FLOPs at the 5.5 B config (3 views of 16x16
  latents, n_context + H_v = 6 frames: 1,152 tokens), from the models' analytic counts (`analytic`);
- acvs_share_of_wall_time: over `decisions` TTC decisions on random contexts with γ set
  to the `quantile` of the best RCS of the same contexts (so ≈ that fraction takes the
  ACVS + LAR branch), the share of total wall time spent in ACVS rollouts + LAR
  (`decisions=0` leaves this part out).

Presets (`PRESETS`): tiny = VAMConfig.tiny() on 2 views of 4x4 latents (4 frames: 32 video
tokens); bench = VAMConfig.bench() (the DiT bench's Wan dim 512, 4 layers; action width
256, H_a = 30, A = S = 37) on the canvas of bench_wan / bench_vam_query: 1 context + 5
future latent frames x 16 x 64 (4 views of 16x16 latents), 6·8·32 = 1,536 video tokens,
64 text tokens. `make bench` runs both (run_all: "rcs" and "rcs_1536", the latter with
`decisions=0`: at 1,536 tokens N ACVS rollouts of full Wan passes per decision take minutes).

    .venv/bin/python experiments/bench/bench_rcs.py [tiny|bench] [decisions]
"""

from __future__ import annotations

import dataclasses
import json
import statistics
import sys
import time

import jax
import jax.numpy as jnp
import numpy as np

from tau0_jax.base.context import Context
from tau0_jax.configs import ACVSConfig, RewardHeadConfig, VAMConfig
from tau0_jax.inference import rcs, ttc
from tau0_jax.inference import vam as vam_inference
from tau0_jax.models import acvs, vam, wan
from tau0_jax.models.acvs import ACVS
from tau0_jax.models.vam import VAM


def _times(fn, repeats: int) -> list[float]:
    """Seconds of `repeats` calls after a warm-up (compiling) call."""
    jax.block_until_ready(fn())  # warm-up / compile
    times = []
    for _ in range(repeats):
        t0 = time.perf_counter()
        jax.block_until_ready(fn())
        times.append(time.perf_counter() - t0)
    return times


# preset -> (views, latent height, latent width per view) of the context canvas
PRESETS = {"tiny": (2, 4, 4), "bench": (4, 16, 16)}


def video_tokens(cfg: VAMConfig, preset: str) -> int:
    """Video tokens of one query at the preset's canvas (context + future latent frames)."""
    views, h, w = PRESETS[preset]
    _, ph, pw = cfg.video.patch_size
    return cfg.num_frames * views * (h // ph) * (w // pw)


def _configs(preset: str):
    vam_cfg = getattr(VAMConfig, preset)()
    acvs_cfg = ACVSConfig(
        video=vam_cfg.video,
        reward=RewardHeadConfig.tiny(),
        memory_frames=vam_cfg.n_context - 1,
        future_frames=vam_cfg.future_frames,
        action_horizon=vam_cfg.action.horizon,
        action_dim=vam_cfg.action.action_dim,
        psi_d_hidden=64,
        psi_6d_hidden=64,
    )
    if preset != "tiny":
        acvs_cfg = dataclasses.replace(
            acvs_cfg,
            reward=RewardHeadConfig(
                width=64, num_heads=2, ffn_dim=128, read_blocks=(vam_cfg.video.num_layers - 1,), freq_dim=32
            ),
        )
    return vam_cfg, acvs_cfg


def _context(cfg: VAMConfig, rng, views=2, h=4, w=4) -> Context:
    ks = jax.random.split(rng, 3)
    a = cfg.action
    return Context(
        jax.random.normal(ks[0], (1, cfg.n_context, h, views * w, cfg.video.in_channels)),
        jax.random.normal(ks[1], (1, cfg.video.text_len, cfg.video.text_dim)),
        jax.random.normal(ks[2], (1, a.state_dim)),
        jnp.ones((1, a.state_dim)),
        jnp.ones((1, views)),
        jnp.ones((1, a.horizon, a.action_dim)),
    )


def analytic(
    cfg: VAMConfig,
    *,
    N: int = 8,
    K: int = 4,
    num_steps: int = 10,
    views: int = 3,
    latent_hw: tuple[int, int] = (16, 16),
) -> dict:
    """Matmul-FLOP ratios per decision (tau0_jax.models.vam's analytic counts): RCS against the
    cached video pass vs one N-candidate `num_steps` action-only sampling call (video pass
    included), and N ACVS rollouts of `num_steps` full Wan passes vs that sampling call."""
    _, ph, pw = cfg.video.patch_size
    frames = cfg.n_context + cfg.future_frames
    tokens = frames * views * (latent_hw[0] // ph) * (latent_hw[1] // pw)
    text = cfg.video.text_len + 1  # Wan's folded padding key
    sampling = vam_inference.query_flops(cfg, tokens, text, num_steps=num_steps, candidates=N, cached=True)
    rcs_flops = vam.action_step_flops(cfg, tokens, candidates=N * K)
    acvs_flops = N * num_steps * wan.forward_flops(cfg.video, tokens, text)
    return {
        "video_tokens": tokens,
        "rcs_over_sampling_flops": rcs_flops / sampling,
        "acvs_rollouts_over_sampling_flops": acvs_flops / sampling,
    }


def main(
    preset: str = "tiny",
    *,
    N: int = 8,
    K: int = 4,
    num_steps: int = 10,
    repeats: int = 5,
    decisions: int = 12,
    quantile: float = 0.25,
) -> dict:
    vam_cfg, acvs_cfg = _configs(preset)
    views, h, w = PRESETS[preset]
    vam_params = jax.jit(vam.init_params, static_argnums=0)(vam_cfg, jax.random.key(0))
    context = _context(vam_cfg, jax.random.key(2), views, h, w)
    rng = jax.random.key(3)

    model = VAM(vam_cfg, vam_params)
    candidates, cache = ttc.propose(model, context, rng, num_candidates=N, num_steps=num_steps)
    ts_sample = _times(lambda: ttc.propose(model, context, rng, num_candidates=N, num_steps=num_steps), repeats)
    ts_rcs = _times(lambda: rcs.rcs_scores(model, context, candidates, K=K, rng=rng, cache=cache), repeats)
    t_sample, t_rcs_cached = statistics.median(ts_sample), statistics.median(ts_rcs)
    t_rcs_full = statistics.median(_times(lambda: rcs.rcs_scores(model, context, candidates, K=K, rng=rng), repeats))

    # the loop baseline: one (candidate, time) evaluation per call, same cache
    u = rcs.rcs_times(vam_cfg, rng, K)
    eps = rcs.rcs_noise(vam_cfg, rng, K)
    one = jax.jit(lambda x, uk: vam_inference.action_velocity_from_cache(model, cache, context, x, uk))

    def loop():
        out = []
        for n in range(N):
            for k in range(K):
                x = (1 - u[k]) * candidates[:, n : n + 1] + u[k] * eps[k][None, None]
                v = one(x, jnp.full((1, 1), u[k]))
                out.append(jnp.mean(jnp.square(v - (eps[k] - candidates[:, n : n + 1]))))
        return jnp.stack(out)

    t_loop = statistics.median(_times(loop, repeats))

    out = {
        "preset": preset,
        "device": str(jax.devices()[0].platform),
        "video_tokens": video_tokens(vam_cfg, preset),
        "canvas": f"{vam_cfg.num_frames} latent frames x {views} views x {h}x{w} latents",
        "N": N,
        "K": K,
        "num_steps": num_steps,
        "repeats": repeats,
        "candidates_per_s_vectorised": N / t_rcs_cached,
        "candidates_per_s_loop": N / t_loop,
        "vectorised_over_loop": t_loop / t_rcs_cached,
        "rcs_s": t_rcs_cached,
        "rcs_with_video_pass_s": t_rcs_full,
        "sampling_s": t_sample,
        "rcs_over_sampling": t_rcs_cached / t_sample,
        # fastest call over fastest call: the least disturbed by other jobs on a shared machine
        "rcs_best_s": min(ts_rcs),
        "sampling_best_s": min(ts_sample),
        "rcs_over_sampling_best": min(ts_rcs) / min(ts_sample),
        "rcs_with_video_pass_over_sampling": t_rcs_full / t_sample,
        "analytic": analytic(vam_cfg, N=N, K=K, num_steps=num_steps, views=views, latent_hw=(h, w)),
        "analytic_5b": analytic(VAMConfig.tau0_5p5b(), N=N, K=K, num_steps=num_steps),
    }
    if decisions > 0:
        out.update(_ttc_share(vam_cfg, acvs_cfg, vam_params, (views, h, w), N, K, num_steps, decisions, quantile))
    return out


def _ttc_share(vam_cfg, acvs_cfg, vam_params, canvas, N, K, num_steps, decisions, quantile) -> dict:
    """acvs_share_of_wall_time over `decisions` TTC decisions (module docstring)."""
    acvs_params = jax.jit(acvs.init_params, static_argnums=0)(acvs_cfg, jax.random.key(1))
    vam_model, acvs_model = VAM(vam_cfg, vam_params), ACVS(acvs_cfg, acvs_params)
    # TTC decisions: γ at the quantile of the best RCS of these contexts
    contexts = [_context(vam_cfg, jax.random.key(100 + i), *canvas) for i in range(decisions)]
    ttc_cfg = ttc.TTCConfig(num_candidates=N, rcs_times=K, num_steps=num_steps, acvs_num_steps=num_steps)
    best = []
    for i, c in enumerate(contexts):
        _, rec = ttc.select_action(vam_model, c, jax.random.key(i), ttc=ttc_cfg)
        best.append(rec.scores.max())
    ttc_cfg = dataclasses.replace(ttc_cfg, gamma=ttc.calibrate_gamma(np.array(best), quantile))
    ttc.select_action(
        vam_model, contexts[int(np.argmin(best))], jax.random.key(0), ttc=ttc_cfg, acvs=acvs_model
    )  # compile the ACVS + LAR branch
    total = branch = 0.0
    lar = 0
    for i, c in enumerate(contexts):
        _, rec = ttc.select_action(vam_model, c, jax.random.key(i), ttc=ttc_cfg, acvs=acvs_model)
        total += rec.timings["total"]
        branch += rec.timings.get("acvs", 0.0) + rec.timings.get("lar", 0.0)
        lar += rec.branch == "lar"

    return {
        "gamma_quantile": quantile,
        "decisions": decisions,
        "lar_decisions": int(lar),
        "acvs_share_of_wall_time": branch / total,
    }


if __name__ == "__main__":
    args = sys.argv[1:3]
    print(json.dumps(main(*args[:1], **({"decisions": int(args[1])} if len(args) > 1 else {})), indent=1))
