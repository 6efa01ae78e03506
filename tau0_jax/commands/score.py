"""`tau0 score --checkpoint DIR --input PATH --output PATH.parquet [--acvs CHECKPOINT] [--set key=value ...]`:
score every candidate action chunk of an input file (schema: tau0_jax.inference.score_input)
with RCS, and with `--acvs` also its ACVS rollout value. The knobs are the fields of
`ScoreConfig` (tau0_jax.configs; the RCS ones named as in TTCConfig: `--set rcs_times=16
--set rcs_weighting=x0`); `--help` lists them with their defaults, and the command prints the
fields it was given before it starts. Resumable: rerun the same command and the
parts already written are skipped. Multi-host: start the same command on every host (see
`tau0 train`); each process scores its share of the parts on its local devices. An input
carrying each candidate's true `outcome` also gets the scores' rank correlation with it,
printed and written to OUTPUT/rank_correlation.json (docs/scoring.md)."""

from __future__ import annotations

import argparse
import json
from pathlib import Path

# the config modules are light (dataclasses only): `tau0 score --help` lists the fields without loading JAX
from tau0_jax.configs import ScoreConfig
from tau0_jax.configs.cli import Alias, ConfigSurface, same_name

SURFACE = ConfigSurface(
    ScoreConfig,
    aliases=(
        *same_name("--rcs-times", "--rcs-weighting", "--seed", "--part-size", "--batch-size", "--max-parts"),
        Alias("--K", "rcs_times"),
        Alias("--grid", "rcs_grid"),
        Alias("--acvs-steps", "acvs_num_steps"),
        Alias("--data", "mesh.data"),
        Alias("--fsdp", "mesh.fsdp"),
        Alias("--tensor", "mesh.tensor"),
        Alias("--no-progress", "progress", value="false"),
        Alias("--overwrite", "overwrite", value="true"),
    ),
)


def add_arguments(p: argparse.ArgumentParser) -> None:
    p.add_argument("--checkpoint", required=True, help="VAM training checkpoint (run dir, checkpoints/ or a step dir)")
    p.add_argument("--input", required=True, help="contexts + candidates (.array_record or .npz)")
    p.add_argument("--output", required=True, help="output Parquet dataset directory (PATH.parquet)")
    p.add_argument("--acvs", default=None, help="ACVS checkpoint: also write acvs_value (max predicted reward)")
    SURFACE.add_arguments(p)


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
    cfg = SURFACE.resolve(args, "tau0 score")  # before JAX loads: a bad setting is named at once
    # Imported here, not at the top: the CLI imports this module for `tau0 score --help`,
    # which should not wait for JAX and the models to load (about 10 s).
    from tau0_jax.models import sharding

    sharding.initialize_distributed()  # before anything touches a JAX backend

    # after initialize_distributed: a JAX backend started before it would see only this host
    import jax

    from tau0_jax.inference import checkpoints, score

    mesh = sharding.make_mesh(cfg.mesh, devices=jax.local_devices())
    kind, vam_cfg, vam_params = checkpoints.load_model(args.checkpoint, mesh)
    if kind != "vam":
        raise SystemExit(f"--checkpoint {args.checkpoint} holds a {kind!r} model; RCS needs a VAM checkpoint")
    acvs_cfg = acvs_params = None
    if args.acvs:
        kind, acvs_cfg, acvs_params = checkpoints.load_model(args.acvs, mesh)
        if kind != "acvs":
            raise SystemExit(f"--acvs {args.acvs} holds a {kind!r} model, not an ACVS checkpoint")
    stats = score.score(
        args.input,
        args.output,
        vam_cfg=vam_cfg,
        vam_params=vam_params,
        acvs_cfg=acvs_cfg,
        acvs_params=acvs_params,
        spec=score.ScoreSpec.of(cfg),
        batch_size=cfg.batch_size,
        mesh=mesh,
        max_parts=cfg.max_parts,
        progress=cfg.progress,
        provenance={
            "vam_checkpoint": str(checkpoints.step_dir(Path(args.checkpoint).absolute())),
            "acvs_checkpoint": str(checkpoints.step_dir(Path(args.acvs).absolute())) if args.acvs else None,
        },
        overwrite=cfg.overwrite,
    )
    report = stats.pop("rank_correlation", None)
    print("score: " + json.dumps(stats), flush=True)
    if report is not None:
        _print_rank_correlation(report, Path(args.output) / score.RANK_FILE)
    return 0
