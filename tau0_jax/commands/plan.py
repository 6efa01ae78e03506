"""`tau0 plan --config experiments/<name>.py --devices N`: compile the train step ahead of time
for a mesh of N devices with abstract inputs and print per-device parameter, optimizer-state,
activation/temporary memory and FLOPs per step.

When this process has fewer than N devices, the plan runs in a subprocess on N simulated CPU
host devices (XLA_FLAGS=--xla_force_host_platform_device_count=N). The CPU backend's memory
figure is an estimate of what a TPU/GPU compile of the same program needs (other backends
fuse, rematerialise and lay out buffers differently); on N real accelerators the figure is
the real compile's."""

from __future__ import annotations

import argparse
import dataclasses
import os
import subprocess
import sys
from pathlib import Path

from tau0_jax.commands.options import add_set_option
from tau0_jax.configs.cli import resolved

_CHILD_ENV = "TAU0_PLAN_CHILD"


def add_arguments(p: argparse.ArgumentParser) -> None:
    p.formatter_class = argparse.RawDescriptionHelpFormatter
    p.description = (
        "Compile the train step ahead of time for a mesh of N devices with abstract inputs "
        "and print per-device parameter, optimizer-state, activation/temporary memory and "
        "FLOPs per step.\n\n" + (__doc__.split("\n\n", 1)[1] if __doc__ else "")
    )
    p.add_argument("--config", required=True, help="experiment file defining config() -> ExperimentConfig")
    p.add_argument("--devices", type=int, required=True, help="number of devices of the mesh to plan for")
    p.add_argument(
        "--no-split",
        action="store_true",
        help="skip the memory split (two or three more compiles: attention xla and blockwise, half the layers)",
    )
    add_set_option(p, "config override, repeatable")


def _spawn(args: argparse.Namespace) -> int:
    env = dict(os.environ)
    flags = [f for f in env.get("XLA_FLAGS", "").split() if "xla_force_host_platform_device_count" not in f]
    env["XLA_FLAGS"] = " ".join(flags + [f"--xla_force_host_platform_device_count={args.devices}"])
    env["JAX_PLATFORMS"] = "cpu"
    env[_CHILD_ENV] = "1"
    cmd = [
        sys.executable,
        "-m",
        "tau0_jax.commands.cli",
        "plan",
        "--config",
        args.config,
        "--devices",
        str(args.devices),
    ]
    cmd += ["--no-split"] if args.no_split else []
    for o in args.overrides:
        cmd += ["--set", o]
    return subprocess.call(cmd, env=env)


def run(args: argparse.Namespace) -> int:
    # loaded when the command runs: --help stays fast, and a plan for more devices than this
    # process has re-runs in a child whose XLA_FLAGS are set before JAX starts (_spawn)
    import jax

    if jax.device_count() < args.devices:
        if os.environ.get(_CHILD_ENV):
            raise SystemExit(
                f"tau0 plan: asked for {args.devices} devices but the simulated CPU platform "
                f"has {jax.device_count()} (XLA_FLAGS={os.environ.get('XLA_FLAGS')!r})"
            )
        return _spawn(args)

    # the train step and its models load only once this process is the one that plans
    from tau0_jax.models import sharding
    from tau0_jax.train.experiment import load_experiment
    from tau0_jax.train.plan import format_report, format_split, memory_split, plan

    cfg = resolved(load_experiment(args.config), args.overrides, "tau0 plan", f"{args.config}'s config()")
    mesh = sharding.make_mesh(cfg.mesh, jax.devices()[: args.devices])
    print(f"plan: {cfg.name} (kind={cfg.kind}) on {args.devices} x {jax.devices()[0].platform}", flush=True)
    print(f"plan: {check_views(cfg)}", flush=True)
    report = plan(cfg, mesh)
    for line in format_report(report):
        print(line, flush=True)
    if not args.no_split:
        for line in format_split(memory_split(cfg, mesh, report)):
            print(line, flush=True)
    return 0


def check_views(cfg) -> str:
    """The canvas check of `tau0 train` (the shard sets' view slots vs batch.views) when the
    experiment's shards are here; skipped (and said so) when they are not: the plan itself
    needs only abstract shapes."""
    # the config and loader modules load only when a plan runs (`tau0 plan --help` stays fast)
    from tau0_jax.configs import LoaderConfig

    if cfg.data_source != "loader" or not isinstance(cfg.data, LoaderConfig):
        return "canvas: synthetic data, no shard views to check"
    missing = [d for d in cfg.data.shard_dirs if not (Path(d) / "index.json").exists()]
    if missing or not cfg.data.shard_dirs:
        return f"canvas check skipped: shard sets not here ({', '.join(missing) or 'none configured'})"
    # the loader (grain, array_record) loads only when the shards are here to check
    from data_pipeline.loader import Loader
    from tau0_jax.train.data import check_canvas

    ld = Loader(dataclasses.replace(cfg.data, num_workers=0), process_index=0, process_count=1)
    check_canvas(ld, cfg.batch.views)
    return f"canvas: {list(ld.layout.views)} from {ld.describe_views()}"
