"""A PyTorch export that starts from pixels: `export_policy(vam_run, out_dir)`.

The directory is a plain `tau0 export-torch` VAM export (tau0_jax.torch_models.layout) plus

    tau0_config.json "policy"   the run's PolicySpec (cameras, image size, clocks, text length,
                                normalisation statistics, encoder specs, instruction -> text_id)
                                and "assets" naming the two directories below
    vae/                        the VAE that encoded the training shards, a diffusers
                                AutoencoderKLWan directory (absent for the parameter-free pixel-pool)
    text_embeddings/            every training instruction's embedding (model.safetensors, keys = text ids)

`VAMPolicy.from_export(out_dir)` runs it with torch, diffusers and NumPy. An instruction that
is not cached is encoded with the recorded text encoder when it can be built there (hash,
umt5-tiny, or `umt5:<dir>` / `text_encoder=` with the weights on that machine).
"""

from __future__ import annotations

from collections.abc import Sequence
from pathlib import Path

from data_pipeline.shards import ShardSet
from tau0_jax.export import torch_export
from tau0_jax.policy.encoders import vae_weights
from tau0_jax.policy.spec import spec_from_checkpoint

__all__ = ["export_policy"]


def export_policy(
    vam_run: str | Path,
    out_dir: str | Path,
    *,
    dtype: str = "float32",
    shard_dirs: Sequence[str] | None = None,
    encoder: str | None = None,
    text_encoder: str | None = None,
) -> Path:
    """Export a VAM training run for deployment from pixels (module docstring); returns out_dir.
    shard_dirs / encoder / text_encoder: see `tau0_jax.policy.spec.spec_from_checkpoint`."""
    spec = spec_from_checkpoint(vam_run, shard_dirs=shard_dirs, encoder=encoder, text_encoder=text_encoder)
    ckpt = torch_export.load_checkpoint(vam_run, kind="vam")
    out = torch_export.export_checkpoint(ckpt, out_dir, dtype=dtype)
    dirs = shard_dirs if shard_dirs is not None else ckpt.stats.get("shard_sets") or []
    embeddings = {}
    for d in dirs:
        ss = ShardSet.open(d)
        try:
            for tid in ss.texts:
                if tid in spec.texts.values() and tid not in embeddings:
                    embeddings[tid] = ss.text_embedding(tid)
        finally:
            ss.close()
    return torch_export.write_policy_assets(
        out, spec.to_json(), vae=vae_weights(spec.encoder), text_embeddings=embeddings
    )
