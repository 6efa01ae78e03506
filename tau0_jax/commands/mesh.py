"""`tau0 mesh`: build a model's parameters directly into their shardings on a device mesh
and print the mesh, each parameter's logical axes and sharding, and the parameter count."""

from __future__ import annotations

import argparse

from tau0_jax.commands.options import add_mesh_aliases, add_set_option, split_mesh
from tau0_jax.configs.cli import resolved


def add_arguments(p: argparse.ArgumentParser) -> None:
    p.add_argument("--model", default="mlp", help="registered model name (tau0_jax.tasks.registry)")
    p.add_argument("--preset", default="tiny", help="config preset (classmethod of the config)")
    add_mesh_aliases(p)
    add_set_option(p, "model config override, repeatable (e.g. --set num_layers=2); mesh.<axis>=N sizes the mesh")
    p.add_argument(
        "--abstract", action="store_true", help="only trace shapes (jax.eval_shape): for configs too big to allocate"
    )
    p.add_argument("--max-rows", type=int, default=40, help="parameters to list (0: all)")


def run(args: argparse.Namespace) -> int:
    # loaded when the command runs: --help stays fast and JAX starts after the CLI set its environment
    import jax

    from tau0_jax.models import params as P
    from tau0_jax.models import sharding
    from tau0_jax.tasks import registry

    kind = registry.get(args.model)
    mesh_cfg, overrides = split_mesh(args, sharding.MeshConfig(data=1, fsdp=-1, tensor=1), "tau0 mesh")
    cfg = resolved(kind.preset(args.preset, ()), overrides, "tau0 mesh", f"the {args.preset!r} preset")
    mesh = sharding.make_mesh(mesh_cfg)
    print(f"devices: {jax.device_count()} x {jax.devices()[0].platform}")
    print(f"mesh:    {sharding.describe(mesh)}")
    print(f"model:   {args.model} ({type(cfg).__name__}.{args.preset})")
    logical = P.flatten(P.logical_axes(kind.init_boxed, cfg))
    shards = P.flatten(P.shardings(kind.init_boxed, cfg, mesh))
    if args.abstract:
        tree = P.abstract_params(kind.init_boxed, cfg)
    else:
        tree = P.init_sharded(kind.init_boxed, cfg, mesh, jax.random.key(0))
    flat = P.flatten(tree)
    print(f"{'parameter':<48} {'shape':<22} {'logical axes':<34} mesh spec")
    rows = list(flat.items())
    for i, (name, leaf) in enumerate(rows):
        if args.max_rows and i >= args.max_rows:
            print(f"... {len(rows) - i} more")
            break
        print(f"{name:<48} {tuple(leaf.shape)!s:<22} {tuple(logical[name])!s:<34} {tuple(shards[name].spec)}")
    print(f"parameters: {P.count(tree):,}")
    return 0
