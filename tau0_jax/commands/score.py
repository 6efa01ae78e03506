"""`tau0 score --checkpoint DIR --input PATH --output PATH.parquet [--acvs CHECKPOINT]`: score
every candidate action chunk of an input file (schema: tau0_jax.inference.score_input) with RCS,
and with `--acvs` also its ACVS rollout value. Resumable: rerun the same command and the
parts already written are skipped. Multi-host: start the same command on every host (see
`tau0 train`); each process scores its share of the parts on its local devices."""

from __future__ import annotations

import argparse
import json
from pathlib import Path


def add_arguments(p: argparse.ArgumentParser) -> None:
    p.add_argument("--checkpoint", required=True, help="VAM training checkpoint (run dir, checkpoints/ or a step dir)")
    p.add_argument("--input", required=True, help="contexts + candidates (.array_record or .npz)")
    p.add_argument("--output", required=True, help="output Parquet dataset directory (PATH.parquet)")
    p.add_argument("--acvs", default=None, help="ACVS checkpoint: also write acvs_value (max predicted reward)")
    p.add_argument("--K", type=int, default=4, help="RCS flow times per candidate")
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


def run(args: argparse.Namespace) -> int:
    # Imported here, not at the top: the CLI imports this module for `tau0 score --help`,
    # which should not wait for JAX and the models to load (about 10 s).
    from tau0_jax import sharding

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
        K=args.K, seed=args.seed, grid=args.grid, part_size=args.part_size, acvs_num_steps=args.acvs_steps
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
    print("score: " + json.dumps(stats), flush=True)
    return 0
