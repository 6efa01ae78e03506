"""`python -m data_pipeline ingest|build|finalize|inspect|synthetic` (see data_pipeline.pipeline).

python -m data_pipeline synthetic --out raw/ --robot 8 --failure 2 --umi 2 --ego 2
python -m data_pipeline ingest raw/ --out episodes/ --topic-map franka_dual --workers 2
python -m data_pipeline build episodes/ --out shards/ --encoder vae-tiny --text-encoder hash
python -m data_pipeline build episodes/ --out shards/ --num-shards 4 --shard-index 2   # one of 4 jobs
python -m data_pipeline finalize shards/        # after all slices: index.json + stats.json
python -m data_pipeline inspect shards/
"""

from __future__ import annotations

import argparse
import json
import logging
import os
import sys

import jax

from data_pipeline import pipeline, shards, synthetic
from tau0_jax.base.errors import add_debug_flag, report_errors
from tau0_jax.models import sharding


def _slice_args(p):
    p.add_argument("--num-shards", type=int, default=1, help="number of parallel jobs (disjoint slices)")
    p.add_argument("--shard-index", type=int, default=0, help="this job's slice, in [0, num-shards)")
    p.add_argument("--no-progress", action="store_true", help="no progress bars")


def _view_sizes(items):
    out = {}
    for item in items or []:
        view, _, size = item.partition("=")
        h, _, w = size.partition("x")
        out[view] = (int(h), int(w))
    return out


def build_parser() -> argparse.ArgumentParser:
    parser = argparse.ArgumentParser(
        prog="python -m data_pipeline", description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter
    )
    sub = parser.add_subparsers(dest="command", required=True)

    p = sub.add_parser("ingest", help="raw MCAP/MP4 files -> episode files")
    p.add_argument("inputs", nargs="+", help="files or directories (searched for .mcap and .mp4)")
    p.add_argument("--out", required=True, help="episodes directory")
    p.add_argument(
        "--topic-map", default=None, help="topic map YAML or example name (a topic_map.yaml next to a log wins)"
    )
    p.add_argument(
        "--workers", type=int, default=1, help="parallel worker processes (they exit when this command dies)"
    )
    p.add_argument("--video-fps", type=float, default=20.0, help="video clock for MP4 clips")
    p.add_argument("--control-hz", type=float, default=30.0, help="control clock for MP4 clips")
    p.add_argument(
        "--nonfinite",
        choices=("mask", "split", "skip"),
        default="mask",
        help="NaN/inf state or action samples: mask those steps (default), split the episode around them, "
        "or skip the episode; each case is named in the summary",
    )
    p.add_argument(
        "--strict",
        action="store_true",
        help="exit with code 1 when any input is skipped (a truncated or corrupt file, a missing topic, bad "
        "labels, ...); by default only a run whose every input is skipped exits 1",
    )
    _slice_args(p)

    p = sub.add_parser("build", help="episode files -> encoded, labelled ArrayRecord shards")
    p.add_argument("episodes", help="episodes directory written by ingest")
    p.add_argument("--out", required=True, help="shard set directory")
    p.add_argument(
        "--encoder",
        default="vae-tiny",
        help="vae-tiny[:seed] | pixel-pool[:z] | vae:<dir> (a `tau0 convert-vae` output, e.g. Wan2.2)",
    )
    p.add_argument("--text-encoder", default="hash", help="hash[:dim] | umt5-tiny[:dim] | umt5:<dir>")
    p.add_argument("--episodes-per-shard", type=int, default=64)
    p.add_argument("--latents-per-record", type=int, default=64, help="latent frames per record of long episodes")
    p.add_argument("--encode-batch", type=int, default=8, help="clips per VAE call (padded to the device count)")
    p.add_argument("--view-size", action="append", metavar="VIEW=HxW", help="resize a view before encoding")
    p.add_argument(
        "--jax-distributed",
        action="store_true",
        help="initialise jax.distributed and use process index/count as shard index/count",
    )
    p.add_argument("--no-finalize", action="store_true", help="do not merge index/stats at the end")
    p.add_argument(
        "--compile-cache",
        default=None,
        help="persistent XLA compilation cache directory (default: <out>/_xla_cache; 'none' to disable)",
    )
    _slice_args(p)

    p = sub.add_parser("finalize", help="merge shard manifests into index.json and compute stats.json")
    p.add_argument("directory")

    p = sub.add_parser("inspect", help="summary of a shard set")
    p.add_argument("directory")
    p.add_argument("--json", action="store_true", help="print JSON")

    p = sub.add_parser("synthetic", help="write SYNTHETIC raw logs (MCAP: ROS 2 + Foxglove; MP4 ego clips)")
    p.add_argument("--out", required=True)
    for name, default in (("robot", 4), ("failure", 2), ("umi", 2), ("ego", 2)):
        p.add_argument(f"--{name}", type=int, default=default, help=f"number of {name} episodes")
    p.add_argument("--seed", type=int, default=0)
    for subparser in sub.choices.values():
        add_debug_flag(subparser)
    return parser


def main(argv: list[str] | None = None) -> int:
    args = build_parser().parse_args(argv)
    return report_errors(f"python -m data_pipeline {args.command}", lambda: run(args), debug=args.debug)


def run(args: argparse.Namespace) -> int:
    logging.basicConfig(level=logging.INFO, format="%(levelname)s %(name)s: %(message)s")
    logging.getLogger("jax").setLevel(logging.WARNING)
    if args.command == "ingest":
        s = pipeline.run_ingest(
            args.inputs,
            args.out,
            topic_map=args.topic_map,
            workers=args.workers,
            num_shards=args.num_shards,
            shard_index=args.shard_index,
            video_fps=args.video_fps,
            control_hz=args.control_hz,
            nonfinite=args.nonfinite,
            progress=not args.no_progress,
        )
        print(s.text())
        if s.files_read and len(s.files_skipped) == s.files_read:
            print(f"every one of the {s.files_read} inputs read was skipped (reasons above)", file=sys.stderr)
            return 1
        if args.strict and s.files_skipped:
            n, verb = len(s.files_skipped), "was" if len(s.files_skipped) == 1 else "were"
            print(f"--strict: {n} of the {s.files_read} inputs read {verb} skipped (reasons above)", file=sys.stderr)
            return 1
    elif args.command == "build":
        num, idx = args.num_shards, args.shard_index
        # JAX is configured here, before the build compiles anything (and before the
        # distributed runtime starts, which must precede any computation)
        if args.encoder.startswith("vae") and (args.compile_cache or "").lower() != "none":
            # a resumed or repeated build reuses the VAE programs instead of recompiling them
            jax.config.update("jax_compilation_cache_dir", args.compile_cache or os.path.join(args.out, "_xla_cache"))
        if args.jax_distributed:
            sharding.initialize_distributed()
            num, idx = jax.process_count(), jax.process_index()
        s = pipeline.run_build(
            args.episodes,
            args.out,
            encoder=args.encoder,
            text_encoder=args.text_encoder,
            episodes_per_shard=args.episodes_per_shard,
            latents_per_record=args.latents_per_record,
            num_shards=num,
            shard_index=idx,
            view_sizes=_view_sizes(args.view_size),
            encode_batch=args.encode_batch,
            finalize=False if args.no_finalize else None,
            progress=not args.no_progress,
        )
        print(s.text())
        if num > 1 and not args.no_finalize:
            print(f"slice {idx} of {num} done; after all slices run: python -m data_pipeline finalize {args.out}")
    elif args.command == "finalize":
        index = shards.finalize(args.directory)
        print(f"{args.directory}: index.json with {len(index['episodes'])} episodes, stats.json written")
    elif args.command == "inspect":
        info = pipeline.inspect(args.directory)
        print(json.dumps(info, indent=1) if args.json else pipeline.format_inspect(info))
    elif args.command == "synthetic":
        paths = synthetic.write_raw_corpus(
            args.out, n_robot=args.robot, n_failure=args.failure, n_umi=args.umi, n_ego=args.ego, seed=args.seed
        )
        print(f"wrote {len(paths)} SYNTHETIC raw files under {args.out}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
