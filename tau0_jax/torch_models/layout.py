"""The on-disk layout of a τ0 PyTorch export (written by `tau0 export-torch`), and its readers.

    OUT/
      tau0_config.json          {"format": "tau0-torch-export", "format_version": 1, "kind": "vam"|"acvs",
                                 "dtype", "model_config" (tau0_jax.configs.to_dict of VAMConfig/ACVSConfig),
                                 "components" {name: sub-directory}, "wan_configs" {component: the WanConfig
                                 dict of each diffusers directory}, "action_schema", "normalization"
                                 (tau0_jax.torch_models.normalization), "source" {checkpoint, step}}
      transformer/              diffusers WanTransformer3DModel directory: config.json +
                                diffusion_pytorch_model.safetensors (or -0000i-of-0000n shards + .index.json)
      action_branch/            VAM only: model.safetensors (or shards + model.safetensors.index.json),
                                keys of `tau0_jax.torch_models.action_branch.ActionBranch`
      action_conditioning/      ACVS only: ψ_D/ψ_6D, keys of `tau0_jax.torch_models.acvs.ActionConditioning`
      reward_head/              ACVS only: the reward head, itself a diffusers WanTransformer3DModel directory

Key names of our own components follow one rule from the JAX params path (see
`tau0_jax.export.torch_export`): "/" becomes ".", a Dense `kernel [in, out]` is the torch
Linear `weight [out, in]`, a norm `scale` is `weight`, stacked block leaves are split into
`blocks.{i}.`. Example: `blocks/cross_attn/norm_k/scale` of layer 3 is `blocks.3.cross_attn.norm_k.weight`.

Only torch, safetensors, diffusers and json are imported here: this package runs on a robot
GPU box without JAX. torch is imported inside the functions that need it, so the JAX-side
exporter can read the constants and `read_config` without it.
"""

from __future__ import annotations

import json
from pathlib import Path
from typing import Any

__all__ = [
    "COMPONENTS",
    "CONFIG_FILE",
    "DIFFUSERS_BASENAME",
    "DTYPES",
    "FORMAT",
    "FORMAT_VERSION",
    "WEIGHTS_BASENAME",
    "ExportFormatError",
    "check_transformer_config",
    "keep_in_fp32",
    "load_strict",
    "load_transformer",
    "read_config",
    "read_tensors",
    "torch_dtype",
    "write_tensors",
]

FORMAT = "tau0-torch-export"
FORMAT_VERSION = 1
CONFIG_FILE = "tau0_config.json"
WEIGHTS_BASENAME = "model"  # our components: model.safetensors / model-0000i-of-0000n.safetensors
DIFFUSERS_BASENAME = "diffusion_pytorch_model"  # what WanTransformer3DModel.from_pretrained looks for
# kind -> {component: sub-directory}
COMPONENTS: dict[str, dict[str, str]] = {
    "vam": {"transformer": "transformer", "action_branch": "action_branch"},
    "acvs": {"transformer": "transformer", "action_conditioning": "action_conditioning", "reward_head": "reward_head"},
}
DTYPES = ("float32", "bfloat16", "float16")


class ExportFormatError(ValueError):
    """An export directory that is not what the caller asked for (wrong kind, mismatched
    config, missing or unexpected tensors); the message names the file and the field."""


def torch_dtype(name):
    """torch dtype of a dtype name ("float32", "bfloat16", "float16"); a torch.dtype passes through."""
    # torch loads on first use, so this module's config checks run without it (and JAX-side callers need no torch)
    import torch

    if isinstance(name, torch.dtype):
        return name
    if name not in DTYPES:
        raise ExportFormatError(f"dtype {name!r} is not one of {list(DTYPES)}")
    return getattr(torch, name)


def read_config(path: str | Path, expected_kind: str | None = None) -> dict:
    """The export's tau0_config.json, checked for format, version and (optionally) kind."""
    file = Path(path) / CONFIG_FILE
    if not file.is_file():
        raise ExportFormatError(f"{file}: no {CONFIG_FILE}; is {path} a `tau0 export-torch` output directory?")
    cfg = json.loads(file.read_text())
    if cfg.get("format") != FORMAT:
        raise ExportFormatError(f"{file}: format {cfg.get('format')!r} is not {FORMAT!r}")
    if cfg.get("format_version") != FORMAT_VERSION:
        raise ExportFormatError(
            f"{file}: format_version {cfg.get('format_version')!r}; this code reads version {FORMAT_VERSION}"
        )
    kind = cfg.get("kind")
    if kind not in COMPONENTS:
        raise ExportFormatError(f"{file}: kind {kind!r} is not one of {sorted(COMPONENTS)}")
    if expected_kind is not None and kind != expected_kind:
        raise ExportFormatError(
            f"{file}: this export holds a {kind!r} model, not a {expected_kind!r} model "
            f"(load it with tau0_jax.torch_models.from_pretrained, which picks the class)"
        )
    return cfg


def _files(directory: Path) -> list[Path]:
    indexes = sorted(directory.glob("*.safetensors.index.json"))
    if len(indexes) > 1:
        raise ExportFormatError(f"{directory}: several index files {[p.name for p in indexes]}")
    if indexes:
        weight_map = json.loads(indexes[0].read_text())["weight_map"]
        files = [directory / n for n in sorted(set(weight_map.values()))]
        missing = [f.name for f in files if not f.is_file()]
        if missing:
            raise ExportFormatError(f"{indexes[0]} names shard files that are missing: {missing}")
        return files
    files = sorted(directory.glob("*.safetensors"))
    if len(files) != 1:
        raise ExportFormatError(
            f"{directory}: expected one *.safetensors file or an index, found {[f.name for f in files]}"
        )
    return files


def read_tensors(directory: str | Path) -> dict:
    """All tensors of a component directory (one file, or shards + index), as torch tensors."""
    # safetensors.torch needs torch, which loads on first use
    from safetensors.torch import load_file

    directory = Path(directory)
    if not directory.is_dir():
        raise ExportFormatError(f"{directory}: component directory is missing")
    out = {}
    for file in _files(directory):
        out.update(load_file(str(file)))
    return out


def write_tensors(tensors: dict, directory: str | Path) -> Path:
    """Write one component's torch tensors as `directory/model.safetensors` (save_pretrained)."""
    # safetensors.torch needs torch, which loads on first use
    from safetensors.torch import save_file

    directory = Path(directory)
    directory.mkdir(parents=True, exist_ok=True)
    for old in list(directory.glob("*.safetensors")) + list(directory.glob("*.safetensors.index.json")):
        old.unlink()
    path = directory / f"{WEIGHTS_BASENAME}.safetensors"
    save_file({k: v.detach().contiguous().cpu() for k, v in tensors.items()}, str(path))
    return path


def tensor_mismatch(got: dict[str, tuple[int, ...]], expected: dict[str, tuple[int, ...]], expected_name: str) -> str:
    """The missing / unexpected / mis-shaped tensor names of `got` against `expected` (name ->
    shape), one indented line per kind; "" when they fit."""
    missing = sorted(set(expected) - set(got))
    unexpected = sorted(set(got) - set(expected))
    misshaped = [
        f"{k}: {got[k]} ({expected_name} {expected[k]})"
        for k in sorted(set(expected) & set(got))
        if got[k] != expected[k]
    ]
    lines = [
        f"  {len(items)} {title}: " + ", ".join(items)
        for title, items in (("missing", missing), ("unexpected", unexpected), ("mis-shaped", misshaped))
        if items
    ]
    return "\n".join(lines)


def load_strict(module, directory: str | Path) -> None:
    """module.load_state_dict(tensors of `directory`, strict=True), with an error that names
    the directory and every missing / unexpected / mis-shaped key."""
    tensors = read_tensors(directory)
    expected = {k: tuple(v.shape) for k, v in module.state_dict().items()}
    mismatch = tensor_mismatch({k: tuple(v.shape) for k, v in tensors.items()}, expected, "model")
    if mismatch:
        raise ExportFormatError(f"{directory}: tensors do not fit {type(module).__name__}:\n{mismatch}")
    module.load_state_dict(tensors, strict=True)


# WanConfig field (tau0_config.json) -> diffusers config.json field; both use diffusers' names.
_WAN_FIELDS = (
    "patch_size",
    "num_attention_heads",
    "attention_head_dim",
    "in_channels",
    "out_channels",
    "text_dim",
    "freq_dim",
    "ffn_dim",
    "num_layers",
    "cross_attn_norm",
    "qk_norm",
    "eps",
)


def check_transformer_config(diffusers_config: dict[str, Any], expected: dict[str, Any], where: str) -> None:
    """Raise ExportFormatError naming the first fields where a diffusers config.json and the
    WanConfig dict stored in tau0_config.json disagree."""
    bad = []
    for name in _WAN_FIELDS:
        ours, theirs = expected.get(name), diffusers_config.get(name)
        if isinstance(ours, (list, tuple)):
            ours, theirs = list(ours), list(theirs) if theirs is not None else None
        if ours != theirs:
            bad.append(f"{name}: config.json {theirs!r} vs tau0_config.json {ours!r}")
    if bad:
        raise ExportFormatError(
            f"{where}/config.json does not match the model config in {CONFIG_FILE}: " + "; ".join(bad)
        )


def keep_in_fp32(model, name: str) -> bool:
    """Whether diffusers keeps parameter `name` in fp32 when loading in another dtype
    (`_keep_in_fp32_modules`: rope, time_embedder, scale_shift_table, norm1/2/3)."""
    keep = getattr(model, "_keep_in_fp32_modules", None) or []
    return any(module in name.split(".") for module in keep)


def load_transformer(directory: str | Path, expected: dict[str, Any], dtype):
    """A `WanTransformer3DModel` from a diffusers directory, in `dtype` with diffusers' fp32
    modules kept in fp32, as `from_pretrained(directory, torch_dtype=dtype)` gives it.

    Built with `from_config` + a strict `load_state_dict` (every tensor of the directory
    present, none unexpected, shapes equal) after checking config.json against `expected`
    (a WanConfig dict). `from_pretrained` itself needs `accelerate` for this model class in
    diffusers 0.43 (its low-memory path), which a robot box may lack; this does not."""
    # diffusers (with torch) loads on first use, so this module's config checks run without it
    from diffusers.models.transformers.transformer_wan import WanTransformer3DModel

    directory = Path(directory)
    file = directory / "config.json"
    if not file.is_file():
        raise ExportFormatError(f"{file}: missing")
    config = json.loads(file.read_text())  # what WanTransformer3DModel.load_config(directory) returns
    check_transformer_config(config, expected, str(directory))
    model = WanTransformer3DModel.from_config(config)
    assert isinstance(model, WanTransformer3DModel)  # not the (model, unused kwargs) pair of return_unused_kwargs
    load_strict(model, directory)
    dtype = torch_dtype(dtype)
    for name, param in model.named_parameters():
        if not keep_in_fp32(model, name):
            param.data = param.data.to(dtype)
    return model.eval()


class Exported:
    """`from_pretrained` of an exported model class: it reads the config of an export
    directory of the class's `kind`, loads the video transformer and hands both to the class's
    `_from_parts(path, config, dtype, transformer)`, which loads the rest (strictly)."""

    kind = ""

    @classmethod
    def from_pretrained(cls, path: str | Path, *, dtype=None, device="cpu"):
        """Load an export directory of this kind; `dtype` overrides the stored one (strict: every
        tensor present, none unexpected)."""
        path = Path(path)
        config = read_config(path, expected_kind=cls.kind)
        torch_type = torch_dtype(config["dtype"] if dtype is None else dtype)
        video = config["model_config"]["video"]
        transformer = load_transformer(path / config["components"]["transformer"], video, torch_type)
        return cls._from_parts(path, config, torch_type, transformer).to(device)

    @classmethod
    def _from_parts(cls, path: Path, config: dict, dtype, transformer):
        raise NotImplementedError(f"{cls.__name__} does not say how to load its parts")
