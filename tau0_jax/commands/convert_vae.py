"""`tau0 convert-vae --in DIR --out DIR`: Wan2.2 VAE weights (a diffusers `vae/` directory,
a safetensors file, or the original `Wan2.2_VAE.pth`) -> an orbax checkpoint of our params
plus `config.json`, read one tensor at a time. Load it with
`tau0_jax.convert.vae.load_params(out_dir)`."""

from __future__ import annotations

import argparse

from tau0_jax.commands.options import add_set_option
from tau0_jax.configs.cli import resolved


def add_arguments(p: argparse.ArgumentParser) -> None:
    p.add_argument(
        "--in",
        dest="src",
        required=True,
        help="diffusers vae dir (config.json + safetensors), a .safetensors file, or Wan2.2_VAE.pth",
    )
    p.add_argument("--out", required=True, help="output directory (orbax params/ + config.json)")
    p.add_argument(
        "--format",
        choices=("auto", "diffusers", "wan"),
        default="auto",
        help="checkpoint naming (auto: from the tensor names)",
    )
    p.add_argument(
        "--preset",
        default=None,
        help="VAEConfig preset (wan22, tiny); default: the checkpoint's config.json, else wan22",
    )
    add_set_option(p, "VAEConfig override, repeatable (e.g. --set dtype=bfloat16)")


def run(args: argparse.Namespace) -> int:
    # loaded when the command runs: --help stays fast and JAX starts after the CLI set its environment
    from tqdm import tqdm

    from tau0_jax.convert import vae as convert
    from tau0_jax.models import params as P
    from tau0_jax.models import vae
    from tau0_jax.tasks import registry

    if args.preset is not None:
        cfg, base_is = registry.config("vae", args.preset, ()), f"the {args.preset!r} preset"
    else:
        cfg, base_is = convert.config_for_checkpoint(args.src), "the checkpoint's config"
    cfg = resolved(cfg, args.overrides, "tau0 convert-vae", base_is)
    total = len(P.flatten(P.abstract_params(vae.init_boxed, cfg)))
    with tqdm(total=total, desc="convert-vae", unit="tensor") as bar:

        def converted(_name: str) -> None:
            bar.update(1)

        params, cfg = convert.load_checkpoint(
            args.src, cfg, None if args.format == "auto" else args.format, progress=converted
        )
    out = convert.save_params(args.out, params, cfg)
    print(f"wrote {out} ({P.count(params):,} parameters, VAEConfig z_dim={cfg.z_dim})")
    return 0
