"""`tau0 score --checkpoint DIR --input PATH --output PATH.parquet [--acvs CHECKPOINT]`: score
every candidate action chunk of an input file (schema: tau0_jax.inference.score_input) with RCS,
and with `--acvs` also its ACVS rollout value. Resumable: rerun the same command and the
parts already written are skipped. Multi-host: start the same command on every host (see
`tau0 train`); each process scores its share of the parts on its local devices. An input
carrying each candidate's true `outcome` also gets the scores' rank correlation with it,
printed and written to OUTPUT/rank_correlation.json (docs/scoring.md)."""

from __future__ import annotations

import argparse
import json
import sys
from pathlib import Path

RCS_TIMES = 4  # ScoreSpec.rcs_times' default (not imported: `tau0 score --help` should not load JAX)


def add_arguments(p: argparse.ArgumentParser) -> None:
    p.add_argument("--checkpoint", required=True, help="VAM training checkpoint (run dir, checkpoints/ or a step dir)")
    p.add_argument("--input", required=True, help="contexts + candidates (.array_record or .npz)")
    p.add_argument("--output", required=True, help="output Parquet dataset directory (PATH.parquet)")
    p.add_argument("--acvs", default=None, help="ACVS checkpoint: also write acvs_value (max predicted reward)")
    p.add_argument("--rcs-times", type=int, default=None, help=f"RCS flow times K per candidate (default {RCS_TIMES})")
    p.add_argument("--K", type=int, default=None, help="deprecated alias of --rcs-times")
    p.add_argument(
        "--rcs-weighting",
        default="velocity",
        choices=("velocity", "x0"),
        help="how the K re-denoising errors are averaged: velocity (the paper's plain mean) or x0 (u²-weighted)",
    )
    p.add_argument("--grid", default="stratified", choices=("stratified", "midpoint", "iid"), help="RCS time grid")
    p.add_argument("--seed", type=int, default=0, help="seed of the shared RCS times/noises and ACVS noise")
    p.add_argument("--part-size", type=int, default=64, help="contexts per output part (the unit of resumption)")
    p.add_argument("--batch-size", type=int, default=8, help="contexts per device batch (rounded to the mesh)")
    p.add_argument("--acvs-steps", type=int, default=10, help="ACVS rollout sampling steps")
    p.add_argument("--data", type=int, default=-1, help="mesh 'data' axis size over local devices (-1: fill)")
    p.add_argument("--fsdp", type=int, default=1, help="mesh 'fsdp' axis size (params sharded)")
    p.add_argument("--tensor", type=int, default=1, help="mesh 'tensor' axis size")
    p.add_argument("--max-parts", type=int, default=None, help="stop after writing this many parts (rerun to continue)")
    p.add_argument("--no-progress", action="store_true", help="no progress bar")
    p.add_argument(
        "--overwrite",
        action="store_true",
        help="when --output was written with other settings, checkpoints or input, start a new table there",
    )


def rcs_times_of(args: argparse.Namespace) -> int:
    """--rcs-times, or the deprecated --K (a one-line warning on stderr)."""
    if args.K is None:
        return RCS_TIMES if args.rcs_times is None else args.rcs_times
    print("tau0 score: --K is deprecated, use --rcs-times (--K goes in the next release)", file=sys.stderr)
    if args.rcs_times is not None and args.rcs_times != args.K:
        raise SystemExit(f"tau0 score: --K {args.K} and --rcs-times {args.rcs_times} disagree (--K is the old name)")
    return args.K


def _print_rank_correlation(report: dict, path: Path) -> None:
    chance = next(iter(report["columns"].values()), {}).get("chance")
    print(
        f"rank correlation with the outcome over {report['distinct_outcome_contexts']} of {report['contexts']} "
        f"contexts whose outcomes differ ({path}):",
        flush=True,
    )
    fmt = lambda x: "n/a" if x is None else f"{x:.3f}"
    for col, r in report["columns"].items():
        print(
            f"  {col}: Spearman {fmt(r['spearman'])} over {r['contexts']} contexts, "
            f"top-1 {fmt(r['top1'])} (chance 1/N = {fmt(chance)}, with outcome ties {fmt(r['top1_chance'])})",
            flush=True,
        )


def run(args: argparse.Namespace) -> int:
    rcs_times = rcs_times_of(args)  # before JAX loads: a bad flag is named at once
    # Imported here, not at the top: the CLI imports this module for `tau0 score --help`,
    # which should not wait for JAX and the models to load (about 10 s).
    from tau0_jax.models import sharding

    sharding.initialize_distributed()  # before anything touches a JAX backend

    # after initialize_distributed: a JAX backend started before it would see only this host
    import jax

    from tau0_jax.inference import checkpoints, score

    mesh = sharding.make_mesh(sharding.MeshConfig(args.data, args.fsdp, args.tensor), devices=jax.local_devices())
    kind, vam_cfg, vam_params = checkpoints.load_model(args.checkpoint, mesh)
    if kind != "vam":
        raise SystemExit(f"--checkpoint {args.checkpoint} holds a {kind!r} model; RCS needs a VAM checkpoint")
    acvs_cfg = acvs_params = None
    if args.acvs:
        kind, acvs_cfg, acvs_params = checkpoints.load_model(args.acvs, mesh)
        if kind != "acvs":
            raise SystemExit(f"--acvs {args.acvs} holds a {kind!r} model, not an ACVS checkpoint")
    spec = score.ScoreSpec(
        rcs_times=rcs_times,
        seed=args.seed,
        grid=args.grid,
        part_size=args.part_size,
        acvs_num_steps=args.acvs_steps,
        weighting=args.rcs_weighting,
    )
    stats = score.score(
        args.input,
        args.output,
        vam_cfg=vam_cfg,
        vam_params=vam_params,
        acvs_cfg=acvs_cfg,
        acvs_params=acvs_params,
        spec=spec,
        batch_size=args.batch_size,
        mesh=mesh,
        max_parts=args.max_parts,
        progress=False if args.no_progress else None,
        provenance={
            "vam_checkpoint": str(checkpoints.step_dir(Path(args.checkpoint).absolute())),
            "acvs_checkpoint": str(checkpoints.step_dir(Path(args.acvs).absolute())) if args.acvs else None,
        },
        overwrite=args.overwrite,
    )
    report = stats.pop("rank_correlation", None)
    print("score: " + json.dumps(stats), flush=True)
    if report is not None:
        _print_rank_correlation(report, Path(args.output) / score.RANK_FILE)
    return 0
