"""`tau0 export-torch`: a VAM or ACVS training checkpoint -> a PyTorch export directory.

    tau0 export-torch --checkpoint runs/vam_posttrain --out export/vam --set dtype=bfloat16

`--checkpoint` is a run dir, its checkpoints/ dir or one step dir (latest step unless
`--set step=N`); the other knobs are the fields of `ExportConfig` (`--help` lists them).
The output (layout: tau0_jax.torch_models.layout) holds `transformer/`, a diffusers
`WanTransformer3DModel` directory, the action branch (VAM) or ψ_D/ψ_6D and the reward
head (ACVS) as safetensors, and `tau0_config.json` with the model config, the action/state
schema and the normalisation statistics. Load it in PyTorch with
`tau0_jax.torch_models.from_pretrained(OUT)`; back to JAX with
`tau0_jax.export.torch_export.load_export(OUT)` / `import_to_orbax(OUT, DIR)`.
"""

from __future__ import annotations

import argparse

# the config modules are light (dataclasses only): `--help` lists the fields without loading JAX
from tau0_jax.configs import ExportConfig
from tau0_jax.configs.cli import ConfigSurface, same_name

SURFACE = ConfigSurface(ExportConfig, aliases=same_name("--dtype", "--step", "--kind", "--max-shard-size"))


def add_arguments(p: argparse.ArgumentParser) -> None:
    p.add_argument("--checkpoint", required=True, help="training run dir, its checkpoints/ dir, or one step dir")
    p.add_argument("--out", required=True, help="output directory (created; its components are replaced)")
    SURFACE.add_arguments(p)


def run(args: argparse.Namespace) -> int:
    export = SURFACE.resolve(args, "tau0 export-torch")  # before JAX loads: a bad setting is named at once
    # loaded when the command runs: --help stays fast and JAX starts after the CLI set its environment
    from tqdm import tqdm

    from tau0_jax.export import torch_export
    from tau0_jax.models import params as P

    ckpt = torch_export.load_checkpoint(args.checkpoint, step=export.step, kind=export.kind)
    cfg = ckpt.model_config
    print(
        f"exporting {ckpt.kind} checkpoint {ckpt.path} (step {ckpt.step}, {P.count(ckpt.params):,} parameters) "
        f"as {export.dtype}"
    )
    with tqdm(total=torch_export.num_tensors(ckpt.kind, cfg), unit="tensor", desc="export-torch") as bar:

        def exported(name: str) -> None:
            bar.set_postfix_str(name[-40:])
            bar.update(1)

        out = torch_export.export_checkpoint(
            ckpt, args.out, dtype=export.dtype, max_shard_bytes=export.max_shard_bytes, progress=exported
        )
    print(f"wrote {out} (load with tau0_jax.torch_models.from_pretrained)")
    return 0
