"""`tau0 train --config experiments/<name>.py [--set key=value ...]`: run (or resume) an
experiment. The command prints (on stderr) the fields the `--set` overrides changed from the
experiment's config; the run directory's checkpoints record the whole config. Multi-host:
set TAU0_COORDINATOR / TAU0_NUM_PROCESSES / TAU0_PROCESS_ID (or run under SLURM / on a TPU
pod slice) and start the same command on every host."""

from __future__ import annotations

import argparse
import json

from tau0_jax.commands.options import add_set_option
from tau0_jax.configs.cli import resolved


def add_arguments(p: argparse.ArgumentParser) -> None:
    p.add_argument("--config", required=True, help="experiment file defining config() -> ExperimentConfig")
    add_set_option(p, "config override, repeatable (e.g. --set train.steps=10 --set model.video.num_layers=2)")
    p.add_argument(
        "--allow-config-change",
        action="store_true",
        help="resume even when the config changes what the run computes (model, batch, geometry, seeds, "
        "optimiser) or the shard sets were rebuilt otherwise; such changes are refused otherwise. A parameter "
        "shape change never resumes",
    )


def run(args: argparse.Namespace) -> int:
    # loaded when the command runs: --help stays fast and JAX starts after the CLI set its environment
    from tau0_jax.models import sharding

    sharding.initialize_distributed()  # before anything touches a JAX backend

    # after initialize_distributed: a JAX backend started before it would see only this host
    import jax

    from tau0_jax.train.experiment import load_experiment
    from tau0_jax.train.loop import train

    cfg = resolved(load_experiment(args.config), args.overrides, "tau0 train", f"{args.config}'s config()")
    summary = train(cfg, allow_config_change=args.allow_config_change)
    if jax.process_index() == 0:
        print("summary: " + json.dumps(summary), flush=True)
    return 0
