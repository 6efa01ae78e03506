"""Options every `tau0` subcommand with a config spells the same way."""

from __future__ import annotations

import argparse
import sys

MESH_AXES = ("data", "fsdp", "tensor")


def add_set_option(p: argparse.ArgumentParser, help: str) -> None:
    """`--set KEY=VALUE`, repeatable, collected in `args.overrides` (tau0_jax.configs.apply_overrides)."""
    p.add_argument("--set", dest="overrides", action="append", default=[], metavar="KEY=VALUE", help=help)


def add_mesh_aliases(p: argparse.ArgumentParser) -> None:
    """The old `--data / --fsdp / --tensor N` flags of a command whose mesh is `--set mesh.<axis>=N`."""
    group = p.add_argument_group("old flags (each warns; use --set mesh.<axis>=N)")
    for axis in MESH_AXES:
        group.add_argument(f"--{axis}", dest=f"mesh_{axis}", type=int, default=None, help=f"--set mesh.{axis}=N")


def split_mesh(args: argparse.Namespace, default, prog: str):
    """(the MeshConfig of `--set mesh.<axis>=N` and the old flags over `default`, the other
    `--set` overrides). An old flag warns; an old flag and a `--set` that disagree are refused."""
    # the configs are light (dataclasses only): importing them here keeps `--help` from loading JAX
    from tau0_jax.configs import ConfigError, apply_overrides

    mesh_sets = {o.split("=", 1)[0].removeprefix("mesh."): o for o in args.overrides if o.startswith("mesh.")}
    rest = [o for o in args.overrides if not o.startswith("mesh.")]
    overrides = [o.removeprefix("mesh.") for o in mesh_sets.values()]
    for axis in MESH_AXES:
        value = getattr(args, f"mesh_{axis}", None)
        if value is None:
            continue
        print(
            f"{prog}: --{axis} is deprecated, use --set mesh.{axis}={value} (--{axis} goes in the next release)",
            file=sys.stderr,
        )
        if axis in mesh_sets and mesh_sets[axis].split("=", 1)[1].strip() != str(value):
            raise ConfigError(f"--{axis} {value} and --set {mesh_sets[axis]} disagree (--{axis} is the old name)")
        overrides.append(f"{axis}={value}")
    return apply_overrides(default, overrides), rest
