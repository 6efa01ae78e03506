"""`tau0 export-torch`: a VAM or ACVS training checkpoint -> a PyTorch export directory.

    tau0 export-torch --checkpoint runs/vam_posttrain --out export/vam --dtype bfloat16

`--checkpoint` is a run dir, its checkpoints/ dir or one step dir (latest step unless
`--step`). The output (layout: tau0_jax.torch_models.layout) holds `transformer/`, a
diffusers `WanTransformer3DModel` directory, the action branch (VAM) or ψ_D/ψ_6D and the
reward head (ACVS) as safetensors, and `tau0_config.json` with the model config, the
action/state schema and the normalisation statistics. Load it in PyTorch with
`tau0_jax.torch_models.from_pretrained(OUT)`; back to JAX with
`tau0_jax.export.torch_export.load_export(OUT)` / `import_to_orbax(OUT, DIR)`.
"""

from __future__ import annotations

import argparse
import re


def _size(text: str) -> int:
    m = re.fullmatch(r"\s*(\d+(?:\.\d+)?)\s*([KMG]?B?)\s*", text.upper())
    if not m:
        raise argparse.ArgumentTypeError(f"size {text!r} is not like 5GB, 500MB or 1000000")
    unit = {"": 1, "B": 1, "K": 2**10, "KB": 2**10, "M": 2**20, "MB": 2**20, "G": 2**30, "GB": 2**30}[m.group(2)]
    return int(float(m.group(1)) * unit)


def add_arguments(p: argparse.ArgumentParser) -> None:
    p.add_argument("--checkpoint", required=True, help="training run dir, its checkpoints/ dir, or one step dir")
    p.add_argument("--out", required=True, help="output directory (created; its components are replaced)")
    p.add_argument("--dtype", choices=("float32", "bfloat16"), default="float32", help="dtype of the exported tensors")
    p.add_argument("--step", type=int, default=None, help="checkpoint step (default: the latest)")
    p.add_argument("--kind", choices=("vam", "acvs"), default=None, help="fail unless the checkpoint is of this kind")
    p.add_argument(
        "--max-shard-size",
        type=_size,
        default=_size("5GB"),
        help="shard a component's safetensors above this size (e.g. 5GB, 200MB)",
    )


def run(args: argparse.Namespace) -> int:
    # loaded when the command runs: --help stays fast and JAX starts after the CLI set its environment
    from tqdm import tqdm

    from tau0_jax.export import torch_export
    from tau0_jax.models import params as P

    ckpt = torch_export.load_checkpoint(args.checkpoint, step=args.step, kind=args.kind)
    cfg = ckpt.model_config
    print(
        f"exporting {ckpt.kind} checkpoint {ckpt.path} (step {ckpt.step}, {P.count(ckpt.params):,} parameters) "
        f"as {args.dtype}"
    )
    with tqdm(total=torch_export.num_tensors(ckpt.kind, cfg), unit="tensor", desc="export-torch") as bar:

        def exported(name: str) -> None:
            bar.set_postfix_str(name[-40:])
            bar.update(1)

        out = torch_export.export_checkpoint(
            ckpt, args.out, dtype=args.dtype, max_shard_bytes=args.max_shard_size, progress=exported
        )
    print(f"wrote {out} (load with tau0_jax.torch_models.from_pretrained)")
    return 0
