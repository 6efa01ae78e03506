"""`python -m data_pipeline ingest|build|finalize|inspect|synthetic` (see data_pipeline.pipeline).

python -m data_pipeline synthetic --out raw/ --set robot=8 --set failure=2
python -m data_pipeline ingest raw/ --out episodes/ --set topic_map=franka_dual --set workers=2
python -m data_pipeline build episodes/ --out shards/ --set encoder=vae-tiny --set text_encoder=hash
python -m data_pipeline build episodes/ --out shards/ --set num_shards=4 --set shard_index=2   # one of 4 jobs
python -m data_pipeline finalize shards/        # after all slices: index.json + stats.json
python -m data_pipeline inspect shards/

Every knob is a field of the subcommand's config (tau0_jax.configs: IngestConfig, BuildConfig,
InspectConfig, SyntheticConfig), a `--set key=value`; `python -m data_pipeline build --help`
lists them with their defaults.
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
from tau0_jax.configs import BuildConfig, IngestConfig, InspectConfig, SyntheticConfig
from tau0_jax.configs.cli import Alias, ConfigSurface, same_name
from tau0_jax.models import sharding

# the flags every sliced job took (ingest, build): now --set num_shards= / shard_index= / progress=
_SLICE = (*same_name("--num-shards", "--shard-index"), Alias("--no-progress", "progress", value="false"))

# subcommand -> its config surface (None: a subcommand without knobs)
SURFACES: dict[str, ConfigSurface | None] = {
    "ingest": ConfigSurface(
        IngestConfig,
        aliases=(
            *same_name("--topic-map", "--workers", "--video-fps", "--control-hz", "--nonfinite"),
            Alias("--strict", "strict", value="true"),
            *_SLICE,
        ),
    ),
    "build": ConfigSurface(
        BuildConfig,
        aliases=(
            *same_name("--encoder", "--text-encoder", "--episodes-per-shard", "--latents-per-record"),
            *same_name("--encode-batch", "--compile-cache"),
            Alias("--view-size", "view_sizes", append=True),
            Alias("--jax-distributed", "jax_distributed", value="true"),
            Alias("--no-finalize", "finalize", value="false"),
            *_SLICE,
        ),
    ),
    "finalize": None,
    "inspect": ConfigSurface(InspectConfig, aliases=(Alias("--json", "json", value="true"),)),
    "synthetic": ConfigSurface(
        SyntheticConfig,
        aliases=same_name("--robot", "--failure", "--umi", "--ego", "--seed"),
    ),
}


def build_parser() -> argparse.ArgumentParser:
    parser = argparse.ArgumentParser(
        prog="python -m data_pipeline", description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter
    )
    sub = parser.add_subparsers(dest="command", required=True)

    p = sub.add_parser("ingest", help="raw MCAP/MP4 files -> episode files")
    p.add_argument("inputs", nargs="+", help="files or directories (searched for .mcap and .mp4)")
    p.add_argument("--out", required=True, help="episodes directory")

    p = sub.add_parser("build", help="episode files -> encoded, labelled ArrayRecord shards")
    p.add_argument("episodes", help="episodes directory written by ingest")
    p.add_argument("--out", required=True, help="shard set directory")

    p = sub.add_parser("finalize", help="merge shard manifests into index.json and compute stats.json")
    p.add_argument("directory")

    p = sub.add_parser("inspect", help="summary of a shard set")
    p.add_argument("directory")

    p = sub.add_parser("synthetic", help="write SYNTHETIC raw logs (MCAP: ROS 2 + Foxglove; MP4 ego clips)")
    p.add_argument("--out", required=True)
    for name, subparser in sub.choices.items():
        surface = SURFACES[name]
        if surface is not None:
            surface.add_arguments(subparser)
        add_debug_flag(subparser)
    return parser


def main(argv: list[str] | None = None) -> int:
    args = build_parser().parse_args(argv)
    return report_errors(f"python -m data_pipeline {args.command}", lambda: run(args), debug=args.debug)


def run(args: argparse.Namespace) -> int:
    prog = f"python -m data_pipeline {args.command}"
    surface = SURFACES[args.command]
    cfg = None if surface is None else surface.resolve(args, prog)
    logging.basicConfig(level=logging.INFO, format="%(levelname)s %(name)s: %(message)s")
    logging.getLogger("jax").setLevel(logging.WARNING)
    if isinstance(cfg, IngestConfig):
        s = pipeline.run_ingest(
            args.inputs,
            args.out,
            topic_map=cfg.topic_map,
            workers=cfg.workers,
            num_shards=cfg.num_shards,
            shard_index=cfg.shard_index,
            video_fps=cfg.video_fps,
            control_hz=cfg.control_hz,
            nonfinite=cfg.nonfinite,
            progress=cfg.progress,
        )
        print(s.text())
        if s.files_read and len(s.files_skipped) == s.files_read:
            print(f"every one of the {s.files_read} inputs read was skipped (reasons above)", file=sys.stderr)
            return 1
        if cfg.strict and s.files_skipped:
            n, verb = len(s.files_skipped), "was" if len(s.files_skipped) == 1 else "were"
            print(f"--strict: {n} of the {s.files_read} inputs read {verb} skipped (reasons above)", file=sys.stderr)
            return 1
    elif isinstance(cfg, BuildConfig):
        num, idx = cfg.num_shards, cfg.shard_index
        # JAX is configured here, before the build compiles anything (and before the
        # distributed runtime starts, which must precede any computation)
        if cfg.encoder.startswith("vae") and (cfg.compile_cache or "").lower() != "none":
            # a resumed or repeated build reuses the VAE programs instead of recompiling them
            jax.config.update("jax_compilation_cache_dir", cfg.compile_cache or os.path.join(args.out, "_xla_cache"))
        if cfg.jax_distributed:
            sharding.initialize_distributed()
            num, idx = jax.process_count(), jax.process_index()
        s = pipeline.run_build(
            args.episodes,
            args.out,
            encoder=cfg.encoder,
            text_encoder=cfg.text_encoder,
            episodes_per_shard=cfg.episodes_per_shard,
            latents_per_record=cfg.latents_per_record,
            num_shards=num,
            shard_index=idx,
            view_sizes=cfg.view_size_map(),
            encode_batch=cfg.encode_batch,
            finalize=cfg.finalize,
            progress=cfg.progress,
        )
        print(s.text())
        if num > 1 and cfg.finalize is not False:
            print(f"slice {idx} of {num} done; after all slices run: python -m data_pipeline finalize {args.out}")
    elif args.command == "finalize":
        index = shards.finalize(args.directory)
        print(f"{args.directory}: index.json with {len(index['episodes'])} episodes, stats.json written")
    elif isinstance(cfg, InspectConfig):
        info = pipeline.inspect(args.directory)
        print(json.dumps(info, indent=1) if cfg.json else pipeline.format_inspect(info))
    elif isinstance(cfg, SyntheticConfig):
        paths = synthetic.write_raw_corpus(
            args.out, n_robot=cfg.robot, n_failure=cfg.failure, n_umi=cfg.umi, n_ego=cfg.ego, seed=cfg.seed
        )
        print(f"wrote {len(paths)} SYNTHETIC raw files under {args.out}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
