"""Every benchmark side by side in one process, and one table of the ratios that matter.

    .venv/bin/python experiments/bench/run_all.py [--only wan,rcs] [--skip ingest] [--out runs/bench/BENCH.md]
    make bench

Runs the `main()` of each experiments/bench/bench_<name>.py (names: BENCHES) in this
process, one after the other on the same devices, then prints one Markdown table of ratios

    JAX DiT fwd+bwd vs diffusers            bench_wan        time ratio, both times
    achieved vs measured peak FLOP/s        bench_wan, bench_train   analytic FLOPs / matmul peak
    action-query K/V cache speed-up         bench_vam_query  recompute-video time / cached time
    RCS vectorised vs loop, RCS vs sampling bench_rcs        one batched call vs N·K calls; RCS / sampling
    RCS vs sampling at 1,536 tokens         bench_rcs (rcs_1536: the "bench" preset)   goal ≤ 0.5
    loader vs train-step consumption        bench_loader, bench_train   samples/s over samples/s
    loader at the paper window vs the pod   bench_loader (paper)   loader per host / pod step demand per host, goal ≥ 5
    ingest / encode throughput              bench_ingest     frames/s

and saves it (with every raw number as JSON) as `--out` (default runs/bench/BENCH.md, JSON
next to it). A benchmark that fails is reported in the table with its error and the run
exits non-zero after the others have run. Defaults: CPU (JAX_PLATFORMS=cpu unless set).
"""

from __future__ import annotations

import argparse
import importlib
import json
import os
import platform
import sys
import time
import traceback
from pathlib import Path

os.environ.setdefault("JAX_PLATFORMS", "cpu")  # before JAX is imported (by the benchmarks)

HERE = Path(__file__).resolve().parent
REPO = HERE.parent.parent
BENCHES = ("wan", "vam_query", "rcs", "rcs_1536", "loader", "train", "ingest")
# benchmarks that run another one's main() (with their own CALLS entry): name -> bench_<module>.py
MODULES = {"rcs_1536": "rcs"}
# how each benchmark's main() is called (the rest use their defaults). rcs_1536: the bench_wan /
# bench_vam_query video size (1,536 tokens) without the TTC decisions (minutes of ACVS rollouts there)
CALLS = {
    "train": lambda main: main([]),
    "rcs": lambda main: main("tiny"),
    "rcs_1536": lambda main: main("bench", decisions=0, repeats=3),
}
GOAL_LOADER_OVER_POD = 5.0  # goal: the loader must supply >= 5x what the pod step consumes per host
GOAL_DIT_PEAK = 0.6  # goal: the DiT fwd+bwd at >= 0.6 of the measured matmul peak on CPU
GOAL_RCS_OVER_SAMPLING = 0.5  # goal: RCS at most half of one N-candidate sampling call


def load_main(name: str):
    """`main` of experiments/bench/bench_<module>.py (module = MODULES.get(name, name)), imported
    as `experiments.bench.bench_<module>`."""
    module = MODULES.get(name, name)
    path = HERE / f"bench_{module}.py"
    if not path.exists():
        raise FileNotFoundError(f"{path} does not exist (benchmarks: {', '.join(BENCHES)})")
    return importlib.import_module(f"experiments.bench.bench_{module}").main


def run_benchmarks(names: list[str]) -> dict[str, dict]:
    """{name: result dict | {"error": ...}} plus each run's wall time as result["_seconds"]."""
    results = {}
    for name in names:
        print(f"[bench] {name} ...", flush=True)
        t0 = time.perf_counter()
        try:
            main = load_main(name)
            out = CALLS.get(name, lambda m: m())(main)
            results[name] = dict(out)
        except Exception as e:  # noqa: BLE001 keep going: one broken benchmark must not hide the others
            traceback.print_exc()
            results[name] = {"error": f"{type(e).__name__}: {e}"}
        results[name]["_seconds"] = time.perf_counter() - t0
        print(f"[bench] {name} done in {results[name]['_seconds']:.1f} s", flush=True)
    return results


def _get(results: dict, name: str, key: str):
    r = results.get(name, {})
    return None if "error" in r else r.get(key)


def _ratio(a, b):
    return None if a is None or b is None or b == 0 else a / b


def _goal(value, goal: float, at_least: bool) -> str:
    """'goal ≥ 5: met' / 'goal ≤ 0.5: not met' (or 'not measured')."""
    sign = "≥" if at_least else "≤"
    if value is None:
        return f"goal {sign} {goal:g}: not measured"
    met = value >= goal if at_least else value <= goal
    return f"goal {sign} {goal:g}: {'met' if met else 'NOT met'}"


def ratio_rows(results: dict) -> list[tuple[str, float | None, str, str]]:
    """(what, ratio, how it is defined, the numbers behind it) for each benchmark that ran."""
    g = lambda n, k: _get(results, n, k)
    ran = lambda n: n in results and "error" not in results[n]  # failed ones are listed under the table
    rows = []
    if ran("wan"):
        rows.append(
            (
                "JAX DiT fwd+bwd speed vs diffusers",
                _ratio(g("wan", "diffusers_fwd_bwd_s"), g("wan", "jax_fwd_bwd_s")),
                "diffusers time / JAX time (>1: JAX faster)",
                (
                    f"JAX {g('wan', 'jax_fwd_bwd_s')} s, diffusers {g('wan', 'diffusers_fwd_bwd_s')} s, "
                    f"JAX remat=full {g('wan', 'jax_fwd_bwd_remat_full_s')} s"
                ),
            )
        )
        peak = g("wan", "jax_fraction_of_jax_peak")
        share = g("wan", "self_attention_share_of_step")
        rows.append(
            (
                f"JAX DiT achieved / measured peak FLOP/s (goal ≥ {GOAL_DIT_PEAK:g})",
                peak,
                "analytic fwd+bwd FLOPs/s over a JAX fp32 matmul's FLOP/s",
                (
                    f"{_goal(peak, GOAL_DIT_PEAK, at_least=True)}; {g('wan', 'jax_achieved_gflops')} of "
                    f"{g('wan', 'jax_matmul_peak_gflops')} GFLOP/s; where the time goes: the self-attention's "
                    f"fwd+bwd alone is {_fmt(share, 3)} of the step (einsum), "
                    f"{_fmt(g('wan', 'self_attention_share_of_step_blockwise'), 3)} (blockwise)"
                ),
            )
        )
        ratio = g("wan", "blockwise_over_einsum_time_ratio")
        rows.append(
            (
                "JAX DiT fwd+bwd, blockwise vs einsum attention (goal ≤ 1)",
                ratio,
                "step time with attention=blockwise / with attention=xla (<1: blockwise faster)",
                (
                    f"{_goal(ratio, 1.0, at_least=False)}; blockwise {g('wan', 'jax_fwd_bwd_blockwise_s')} s, "
                    f"einsum {g('wan', 'jax_fwd_bwd_s')} s; self-attention fwd+bwd alone "
                    f"{g('wan', 'self_attention_fwd_bwd_s')} s"
                ),
            )
        )
        rows.append(
            (
                "diffusers DiT achieved / measured peak FLOP/s",
                g("wan", "diffusers_fraction_of_torch_peak"),
                "analytic fwd+bwd FLOPs/s over a torch fp32 matmul's FLOP/s",
                f"{g('wan', 'diffusers_achieved_gflops')} of {g('wan', 'torch_matmul_peak_gflops')} GFLOP/s",
            )
        )
    if ran("train"):
        rows.append(
            (
                "VAM train step MFU (bench config)",
                g("train", "bench_vam_mfu"),
                "analytic train FLOPs/s over the measured matmul peak",
                (
                    f"{_fmt(g('train', 'bench_vam_tokens_per_s'))} tokens/s, "
                    f"step {_fmt(g('train', 'bench_vam_step_s'))} s"
                ),
            )
        )
    if ran("vam_query"):
        rows.append(
            (
                "action query: K/V cache speed-up",
                g("vam_query", "speedup_recompute_over_cached"),
                "recompute-video-every-step time / cached time",
                (
                    f"cached {g('vam_query', 'cached_query_s')} s, "
                    f"recompute {g('vam_query', 'recompute_video_query_s')} s, "
                    f"analytic FLOP ratio {g('vam_query', 'analytic_flop_ratio')}"
                ),
            )
        )
    if ran("rcs"):
        rows.append(
            (
                "RCS: one batched call vs a loop",
                g("rcs", "vectorised_over_loop"),
                "loop of N·K action calls time / one rcs_scores call time",
                (
                    f"{_fmt(g('rcs', 'candidates_per_s_vectorised'))} vs {_fmt(g('rcs', 'candidates_per_s_loop'))} "
                    f"candidates/s (N={g('rcs', 'N')}, K={g('rcs', 'K')})"
                ),
            )
        )
        rows.append(
            (
                "RCS cost vs action sampling",
                g("rcs", "rcs_over_sampling"),
                "RCS (on the proposals' cache) time / N-candidate sampling time",
                (
                    f"RCS {_fmt(g('rcs', 'rcs_s'))} s, with its own video pass "
                    f"{_fmt(g('rcs', 'rcs_with_video_pass_over_sampling'))}x sampling"
                ),
            )
        )
    if ran("rcs_1536"):
        ratio = g("rcs_1536", "rcs_over_sampling_best")  # fastest over fastest, as bench_wan / bench_vam_query
        analytic = g("rcs_1536", "analytic") or {}
        tokens = g("rcs_1536", "video_tokens")
        tokens = f"{tokens:,}" if isinstance(tokens, int) else _fmt(tokens)
        rows.append(
            (
                f"RCS vs sampling at {tokens} tokens (goal ≤ {GOAL_RCS_OVER_SAMPLING:g})",
                ratio,
                (
                    f"RCS (N={g('rcs_1536', 'N')}, K={g('rcs_1536', 'K')}, on the proposals' cache) time / "
                    f"{g('rcs_1536', 'N')}-candidate {g('rcs_1536', 'num_steps')}-step sampling time, "
                    f"fastest of {g('rcs_1536', 'repeats')} calls each, VAMConfig.bench()"
                ),
                (
                    f"{_goal(ratio, GOAL_RCS_OVER_SAMPLING, at_least=False)}; "
                    f"RCS {_fmt(g('rcs_1536', 'rcs_best_s'))} s, "
                    f"sampling {_fmt(g('rcs_1536', 'sampling_best_s'))} s ({g('rcs_1536', 'canvas')}); medians "
                    f"{_fmt(g('rcs_1536', 'rcs_s'))} / {_fmt(g('rcs_1536', 'sampling_s'))} s = "
                    f"{_fmt(g('rcs_1536', 'rcs_over_sampling'), 3)}; "
                    f"analytic FLOP ratio {_fmt(analytic.get('rcs_over_sampling_flops'))}; with its own video pass "
                    f"{_fmt(g('rcs_1536', 'rcs_with_video_pass_over_sampling'))}x sampling"
                ),
            )
        )
    if ran("rcs"):
        rows.append(
            (
                "TTC: ACVS + LAR share of wall time",
                g("rcs", "acvs_share_of_wall_time"),
                f"at γ = the {g('rcs', 'gamma_quantile')} quantile of best RCS",
                f"{g('rcs', 'lar_decisions')} of {g('rcs', 'decisions')} decisions took ACVS + LAR",
            )
        )
    if ran("loader"):
        step = g("train", "vam_tiny_samples_per_s")
        for key, label in (
            ("in_process_samples_per_s", "in process"),
            ("mp_prefetch_2_workers_samples_per_s", "2 mp_prefetch workers"),
        ):
            rows.append(
                (
                    f"loader ({label}) vs tiny VAM step consumption",
                    _ratio(g("loader", key), step),
                    "loader samples/s / train-step samples/s (>1: the loader keeps up)",
                    f"{_fmt(g('loader', key))} vs {_fmt(step)} samples/s",
                )
            )
        if g("loader", "paper_samples_per_s_per_core") is not None:
            ratio = g("loader", "loader_over_demand_pod_workers")
            workers = g("loader", "pod_loader_workers")
            rows.append(
                (
                    f"loader at the paper window vs pod per-host demand (goal ≥ {GOAL_LOADER_OVER_POD:g})",
                    ratio,
                    (
                        f"loader samples/s per host ({workers} worker cores x samples per CPU-second of one core) / "
                        f"the pod step's samples/s per host ({g('loader', 'pod_demand_assumes')})"
                    ),
                    (
                        f"{_goal(ratio, GOAL_LOADER_OVER_POD, at_least=True)} with {workers} cores "
                        f"({_goal(g('loader', 'loader_over_demand_1_core'), GOAL_LOADER_OVER_POD, at_least=True)} "
                        f"with 1 core: {_fmt(g('loader', 'loader_over_demand_1_core'), 3)}); "
                        f"{_fmt(g('loader', 'paper_samples_per_s_per_core'))} samples/s per core vs "
                        f"{_fmt(g('loader', 'pod_demand_samples_per_s_per_host'))} per host "
                        f"({g('loader', 'pod_demand_experiment')}); loader cores per host for the goal: "
                        f"{g('loader', 'loader_cores_for_goal')}; window: {g('loader', 'paper_window')}"
                    ),
                )
            )
    if ran("ingest"):
        rows.append(
            (
                "ingest vs tiny-VAE encode throughput",
                _ratio(g("ingest", "ingest_frames_per_s"), g("ingest", "vae_tiny_frames_per_s")),
                "ingest video frames/s / tiny-VAE encode frames/s",
                (
                    f"ingest {_fmt(g('ingest', 'ingest_frames_per_s'))}, "
                    f"VAE {_fmt(g('ingest', 'vae_tiny_frames_per_s'))}, "
                    f"end to end {_fmt(g('ingest', 'end_to_end_frames_per_s'))} frames/s; "
                    f"{_fmt(g('ingest', 'bytes_on_disk_per_latent_frame_per_view'))} B per latent frame per view"
                ),
            )
        )
    return rows


def _fmt(x, digits: int = 4) -> str:
    if x is None:
        return "–"
    return f"{x:.{digits}g}" if isinstance(x, float) else str(x)


def markdown(results: dict) -> str:
    import jax  # not at the top: JAX must load after JAX_PLATFORMS is set, above

    dev = jax.devices()[0]
    lines = [
        "# Benchmarks (experiments/bench/run_all.py)",
        "",
        (
            f"{time.strftime('%Y-%m-%d %H:%M UTC', time.gmtime())}; {jax.device_count()} x {dev.platform} "
            f"({dev.device_kind}), {os.cpu_count()} CPU cores, {platform.processor() or platform.machine()}; "
            f"JAX {jax.__version__}. One process, benchmarks run one after another."
        ),
        "",
        "| what | ratio | definition | numbers |",
        "|---|---|---|---|",
    ]
    for what, ratio, how, numbers in ratio_rows(results):
        lines.append(f"| {what} | {_fmt(ratio, 3)} | {how} | {numbers} |")
    failed = {k: v["error"] for k, v in results.items() if "error" in v}
    if failed:
        lines += ["", "Failed:", ""] + [f"- `bench_{k}`: {e}" for k, e in failed.items()]
    lines += ["", "| benchmark | seconds |", "|---|---|"]
    lines += [f"| bench_{k} | {v['_seconds']:.1f} |" for k, v in results.items()]
    lines += ["", "Raw numbers: the JSON file next to this one."]
    return "\n".join(lines) + "\n"


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(
        description=(__doc__ or "").split("\n\n")[0], epilog=f"benchmarks: {', '.join(BENCHES)}"
    )
    p.add_argument("--only", default="", help="comma-separated benchmarks to run (default: all)")
    p.add_argument("--skip", default="", help="comma-separated benchmarks to leave out")
    p.add_argument("--out", default=str(REPO / "runs" / "bench" / "BENCH.md"), help="Markdown table path")
    args = p.parse_args(argv)
    only = [x for x in args.only.split(",") if x] or list(BENCHES)
    skip = {x for x in args.skip.split(",") if x}
    unknown = [x for x in [*only, *skip] if x not in BENCHES]
    if unknown:
        p.error(f"unknown benchmarks {unknown}; choose from {', '.join(BENCHES)}")
    results = run_benchmarks([n for n in only if n not in skip])
    text = markdown(results)
    out = Path(args.out)
    out.parent.mkdir(parents=True, exist_ok=True)
    out.write_text(text)
    out.with_suffix(".json").write_text(json.dumps(results, indent=1, default=str))
    print("\n" + text)
    print(f"saved {out} and {out.with_suffix('.json')}")
    return 1 if any("error" in v for v in results.values()) else 0


if __name__ == "__main__":
    sys.exit(main())
