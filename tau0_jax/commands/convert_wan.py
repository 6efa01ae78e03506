"""`tau0 convert-wan`: a Wan2.2 DiT safetensors checkpoint (diffusers or original Wan2.2
layout, single file or shards + index) -> an orbax checkpoint of our params.

    tau0 convert-wan --from diffusers --in Wan2.2-TI2V-5B-Diffusers/transformer --out ckpt/wan_5b
    tau0 convert-wan --from wan --in Wan2.2-TI2V-5B --out ckpt/wan_5b --set mesh.fsdp=-1

The config comes from the input's config.json (or `--preset`), plus `--set` overrides.
Tensors are read one at a time from memory maps and placed straight into their shardings
on the given mesh. Restore with `tau0_jax.convert.wan.load_params(out_dir, mesh=...)`.
"""

from __future__ import annotations

import argparse

from tau0_jax.commands.options import add_mesh_aliases, add_set_option, split_mesh
from tau0_jax.configs.cli import resolved


def add_arguments(p: argparse.ArgumentParser) -> None:
    p.add_argument(
        "--from",
        dest="fmt",
        choices=("diffusers", "wan"),
        required=True,
        help="checkpoint naming: diffusers WanTransformer3DModel or original Wan2.2 WanModel",
    )
    p.add_argument("--in", dest="in_dir", required=True, help="directory with *.safetensors (and config.json)")
    p.add_argument("--out", dest="out_dir", required=True, help="output directory (orbax params + config.json)")
    p.add_argument(
        "--preset", default=None, help="WanConfig preset to use instead of the input's config.json (e.g. ti2v_5b)"
    )
    add_set_option(
        p,
        "WanConfig override, repeatable (e.g. --set param_dtype=bfloat16); mesh.<axis>=N sizes the mesh (1 each)",
    )
    add_mesh_aliases(p)


def run(args: argparse.Namespace) -> int:
    # loaded when the command runs: --help stays fast and JAX starts after the CLI set its environment
    import jax
    from tqdm import tqdm

    from tau0_jax.configs import WanConfig
    from tau0_jax.convert import wan as convert
    from tau0_jax.models import params as P
    from tau0_jax.models import sharding, wan

    if args.preset is not None:
        cfg, base_is = getattr(WanConfig, args.preset)(), f"the {args.preset!r} preset"
    else:
        cfg, base_is = convert.config_from_checkpoint_dir(args.in_dir, args.fmt), "the checkpoint's config.json"
    mesh_cfg, overrides = split_mesh(args, sharding.MeshConfig(data=1, fsdp=1, tensor=1), "tau0 convert-wan")
    cfg = resolved(cfg, overrides, "tau0 convert-wan", base_is)
    sizes = (mesh_cfg.data, mesh_cfg.fsdp, mesh_cfg.tensor)
    # a fixed mesh uses the first data·fsdp·tensor devices; one -1 axis takes them all
    devices = None if -1 in sizes else jax.devices()[: sizes[0] * sizes[1] * sizes[2]]
    mesh = sharding.make_mesh(mesh_cfg, devices)
    shardings = P.shardings(wan.init_boxed, cfg, mesh)
    leaves = len(jax.tree.leaves(P.abstract_params(wan.init_boxed, cfg)))
    print(
        f"converting {args.fmt} checkpoint {args.in_dir} ({cfg.num_layers} layers, dim {cfg.dim}) "
        f"on {sharding.describe(mesh)}"
    )
    with tqdm(total=leaves, unit="param", desc="convert-wan") as bar:

        def converted(name: str) -> None:
            bar.set_postfix_str(name)
            bar.update(1)

        params = convert.load_checkpoint_dir(args.in_dir, cfg, args.fmt, shardings, progress=converted)
    out = convert.save_params(args.out_dir, params, cfg)
    print(f"wrote {P.count(params):,} parameters to {out}")
    return 0
