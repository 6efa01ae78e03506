"""Wan2.2 VAE weights in and out: diffusers `AutoencoderKLWan` names, original Wan2.2
`vae2_2.py` names, and our params tree (tau0_jax.models.vae), through one mapping table.

    params = from_diffusers(state_dict, cfg)        state_dict = to_diffusers(params, cfg)
    params = from_wan(state_dict, cfg)              state_dict = to_wan(params, cfg)
    params = load_checkpoint(path, cfg, fmt)        # safetensors dir/file or Wan2.2_VAE.pth, lazily
    save_params(out_dir, params, cfg);  params = load_params(out_dir)    # orbax

A checkpoint name is built from our path in three steps: the block prefix (`BLOCKS`, first
match wins; `{R}` is `num_res_blocks`), the layer inside a residual block / resampler /
attention (`LAYERS`), the leaf (`kernel` -> `weight`). Example:

    encoder/down_blocks_1/resnets_0/conv1/kernel
      diffusers  encoder.down_blocks.1.resnets.0.conv1.weight
      Wan2.2     encoder.downsamples.1.downsamples.0.residual.2.weight

Layouts (ours <-> torch): Conv3d kernel [kt, kh, kw, in, out] <-> [out, in, kt, kh, kw];
Conv2d [kh, kw, in, out] <-> [out, in, kh, kw]; the attention 1x1 convs [in, out] <->
[out, in, 1, 1]; RMS-norm gamma [C] <-> [C, 1, 1, 1] ([C, 1, 1] in the attention block);
biases as they are.
"""

from __future__ import annotations

import json
import os
import re
from collections.abc import Callable, Mapping
from pathlib import Path
from typing import Any

import jax
import numpy as np
import orbax.checkpoint as ocp

from tau0_jax.configs import VAEConfig, from_dict
from tau0_jax.convert.safetensors_io import SafetensorsDir, place
from tau0_jax.convert.wan import (
    ConversionError,
    check_float_dtypes,
    nonfinite_problem,
    raise_nonfinite,
    save_params,
    to_numpy,
)
from tau0_jax.models import params as P
from tau0_jax.models import vae

__all__ = [
    "BLOCKS",
    "LAYERS",
    "ConversionError",
    "checkpoint_name",
    "config_for_checkpoint",
    "detect_format",
    "from_diffusers",
    "from_state_dict",
    "from_wan",
    "load_checkpoint",
    "load_config",
    "load_params",
    "save_params",
    "to_diffusers",
    "to_state_dict",
    "to_wan",
]

FORMATS = ("diffusers", "wan")

# (our block prefix, diffusers, Wan2.2 vae2_2.py); regexes over the path, first match wins.
BLOCKS: list[tuple[str, str, str]] = [
    (r"(encoder|decoder)/conv_in", r"\1.conv_in", r"\1.conv1"),
    (r"(encoder|decoder)/norm_out", r"\1.norm_out", r"\1.head.0"),
    (r"(encoder|decoder)/conv_out", r"\1.conv_out", r"\1.head.2"),
    (r"quant_conv", "quant_conv", "conv1"),
    (r"post_quant_conv", "post_quant_conv", "conv2"),
    (r"(encoder|decoder)/mid_block/resnets_0", r"\1.mid_block.resnets.0", r"\1.middle.0"),
    (r"(encoder|decoder)/mid_block/attentions_0", r"\1.mid_block.attentions.0", r"\1.middle.1"),
    (r"(encoder|decoder)/mid_block/resnets_1", r"\1.mid_block.resnets.1", r"\1.middle.2"),
    (
        r"encoder/down_blocks_(\d+)/resnets_(\d+)",
        r"encoder.down_blocks.\1.resnets.\2",
        r"encoder.downsamples.\1.downsamples.\2",
    ),
    (
        r"encoder/down_blocks_(\d+)/downsampler",
        r"encoder.down_blocks.\1.downsampler",
        r"encoder.downsamples.\1.downsamples.{R}",
    ),
    (
        r"decoder/up_blocks_(\d+)/resnets_(\d+)",
        r"decoder.up_blocks.\1.resnets.\2",
        r"decoder.upsamples.\1.upsamples.\2",
    ),
    (r"decoder/up_blocks_(\d+)/upsampler", r"decoder.up_blocks.\1.upsampler", r"decoder.upsamples.\1.upsamples.{R+1}"),
]

# Layer inside a block: ours -> (diffusers, Wan2.2).
LAYERS: dict[str, tuple[str, str]] = {
    "norm1": ("norm1", "residual.0"),
    "conv1": ("conv1", "residual.2"),
    "norm2": ("norm2", "residual.3"),
    "conv2": ("conv2", "residual.6"),
    "conv_shortcut": ("conv_shortcut", "shortcut"),
    "resample": ("resample.1", "resample.1"),  # index 0 is the parameter-free pad/upsample
    "time_conv": ("time_conv", "time_conv"),
    "norm": ("norm", "norm"),
    "to_qkv": ("to_qkv", "to_qkv"),
    "proj": ("proj", "proj"),
}

LEAVES: dict[str, str] = {"kernel": "weight", "bias": "bias", "gamma": "gamma"}


def checkpoint_name(path: str, cfg: VAEConfig, fmt: str) -> str:
    """Our params path (`a/b/kernel`) -> the `fmt` checkpoint name; raises on an unmapped path."""
    if fmt not in FORMATS:
        raise ValueError(f"unknown checkpoint format {fmt!r}; expected one of {FORMATS}")
    col = 1 if fmt == "diffusers" else 2
    for row in BLOCKS:
        m = re.match(row[0] + r"(?:/|$)", path)
        if m is None:
            continue
        block = m.expand(row[col]).replace("{R}", str(cfg.num_res_blocks))
        block = block.replace("{R+1}", str(cfg.num_res_blocks + 1))
        rest = path[m.end() :].split("/")
        *layers, leaf = rest
        if len(layers) > 1 or leaf not in LEAVES or (layers and layers[0] not in LAYERS):
            break
        inner = [LAYERS[layers[0]][col - 1]] if layers else []
        return ".".join([block, *inner, LEAVES[leaf]])
    raise ConversionError(f"params path {path!r} has no row in the VAE mapping table")


def _torch_shape(path: str, ours: tuple[int, ...]) -> tuple[int, ...]:
    if path.endswith("/gamma"):
        return (ours[0], 1, 1) if "/attentions_" in path else (ours[0], 1, 1, 1)
    if path.endswith("/kernel"):
        if len(ours) == 2:  # attention 1x1 conv
            return (ours[1], ours[0], 1, 1)
        return (ours[-1], ours[-2], *ours[:-2])
    return tuple(ours)


def _to_ours(x: np.ndarray, path: str) -> np.ndarray:
    if path.endswith("/gamma"):
        return x.reshape(x.shape[0])
    if path.endswith("/kernel"):
        if x.ndim == 4 and x.shape[2:] == (1, 1) and "/attentions_" in path:
            return x[:, :, 0, 0].T
        return x.transpose(*range(2, x.ndim), 1, 0)  # [out, in, *k] -> [*k, in, out]
    return x


def _to_torch(x: np.ndarray, path: str) -> np.ndarray:
    shape = _torch_shape(path, tuple(x.shape))
    if path.endswith("/kernel"):
        if x.ndim == 2:
            return np.ascontiguousarray(x.T).reshape(shape)
        return np.ascontiguousarray(x.transpose(x.ndim - 1, x.ndim - 2, *range(x.ndim - 2)))
    return np.ascontiguousarray(x).reshape(shape)


# ----------------------------------------------------------------------------------------
# In
# ----------------------------------------------------------------------------------------


def _expected(cfg: VAEConfig, fmt: str, abstract: dict) -> dict[str, tuple[str, tuple[int, ...]]]:
    """{checkpoint name: (our path, torch shape)} for this config."""
    return {checkpoint_name(p, cfg, fmt): (p, _torch_shape(p, tuple(a.shape))) for p, a in abstract.items()}


def _check_keys(state_dict: Mapping[str, Any], cfg: VAEConfig, fmt: str, expected: dict) -> None:
    missing = sorted(set(expected) - set(state_dict))
    unknown = sorted(set(state_dict) - set(expected))
    misshaped = [
        f"{k}: {tuple(state_dict[k].shape)} (expected {expected[k][1]})"
        for k in sorted(set(expected) & set(state_dict))
        if tuple(state_dict[k].shape) != expected[k][1]
    ]
    if missing or unknown or misshaped:
        parts = [
            (
                f"{fmt} VAE checkpoint does not fit VAEConfig(base_dim={cfg.base_dim}, "
                f"decoder_base_dim={cfg.decoder_base_dim}, z_dim={cfg.z_dim}, dim_mult={cfg.dim_mult}, "
                f"num_res_blocks={cfg.num_res_blocks}):"
            )
        ]
        for title, items in (("missing", missing), ("unknown", unknown), ("mis-shaped", misshaped)):
            if items:
                parts.append(f"  {len(items)} {title}: " + ", ".join(items))
        raise ConversionError("\n".join(parts))


def from_state_dict(
    state_dict: Mapping[str, Any],
    cfg: VAEConfig,
    fmt: str,
    shardings: Any = None,
    progress: Callable[[str], None] | None = None,
    source: str = "state dict",
):
    """Params from a `fmt` ("diffusers" or "wan") state dict, one tensor at a time, each
    placed into `shardings` (a params-shaped tree, e.g. tau0_jax.models.params.shardings(
    vae.init_boxed, cfg, mesh); None: default device). Leaves are float32 (the master
    dtype; `cfg.dtype` is the compute dtype). `progress(path)` is called after each leaf.
    Keys that do not fit, non-float tensors and tensors holding NaN / inf are refused with a
    ConversionError naming them (and their file, or `source`), as in tau0_jax.convert.wan."""
    abstract = P.flatten(P.abstract_params(vae.init_boxed, cfg))
    expected = _expected(cfg, fmt, abstract)
    _check_keys(state_dict, cfg, fmt, expected)
    check_float_dtypes(state_dict, list(expected), source)
    flat_shardings = P.flatten(shardings) if shardings is not None else {}
    out = {}
    bad: list[str] = []
    for name, (ours, _) in expected.items():
        problem = nonfinite_problem(state_dict, name, source)
        if problem is not None or bad:
            bad += [problem] if problem is not None else []
            continue  # refused below; the remaining tensors are only scanned, to name them all

        def read(index, name=name, ours=ours):
            return _to_ours(to_numpy(state_dict[name]), ours)[index]

        leaf = abstract[ours]
        out[ours] = place(tuple(leaf.shape), leaf.dtype, flat_shardings.get(ours), read)
        if progress is not None:
            progress(ours)
    raise_nonfinite(bad)
    return P.unflatten(out)


def from_diffusers(state_dict: Mapping[str, Any], cfg: VAEConfig, shardings: Any = None):
    """Params from a diffusers `AutoencoderKLWan` state dict (numpy or torch values)."""
    return from_state_dict(state_dict, cfg, "diffusers", shardings)


def from_wan(state_dict: Mapping[str, Any], cfg: VAEConfig, shardings: Any = None):
    """Params from an original Wan2.2 `WanVAE_` (vae2_2.py) state dict."""
    return from_state_dict(state_dict, cfg, "wan", shardings)


# ----------------------------------------------------------------------------------------
# Out
# ----------------------------------------------------------------------------------------


def to_state_dict(params, cfg: VAEConfig, fmt: str) -> dict[str, np.ndarray]:
    """{name: numpy array} in the `fmt` naming and torch layouts."""
    flat = P.flatten(params)
    abstract = P.flatten(P.abstract_params(vae.init_boxed, cfg))
    if set(flat) != set(abstract):
        raise ConversionError(
            f"params do not fit {cfg}: missing {sorted(set(abstract) - set(flat))}, "
            f"unknown {sorted(set(flat) - set(abstract))}"
        )
    return {checkpoint_name(p, cfg, fmt): _to_torch(np.asarray(jax.device_get(x)), p) for p, x in flat.items()}


def to_diffusers(params, cfg: VAEConfig) -> dict[str, np.ndarray]:
    """diffusers `AutoencoderKLWan` state dict (load with torch.from_numpy per value)."""
    return to_state_dict(params, cfg, "diffusers")


def to_wan(params, cfg: VAEConfig) -> dict[str, np.ndarray]:
    """Original Wan2.2 vae2_2.py `WanVAE_` state dict."""
    return to_state_dict(params, cfg, "wan")


# ----------------------------------------------------------------------------------------
# Checkpoint files and directories
# ----------------------------------------------------------------------------------------


def _open(path: Path) -> Mapping[str, Any]:
    """A lazy name -> tensor mapping of a safetensors dir/file or a torch `.pth`/`.pt` file."""
    if path.is_dir():
        if not list(path.glob("*.safetensors")):
            pths = sorted(path.glob("*.pth")) + sorted(path.glob("*.pt"))
            if len(pths) == 1:
                return _open(pths[0])
            raise FileNotFoundError(
                f"{path}: no *.safetensors and not exactly one *.pth file (found {[p.name for p in pths]})"
            )
        return SafetensorsDir(path)
    if path.suffix in (".pth", ".pt"):
        # torch is the optional [torch] extra: needed only to read the original .pth release
        import torch

        # mmap: tensors stay on disk until each one is read.
        try:
            sd = torch.load(path, map_location="cpu", mmap=True, weights_only=True)
        except (RuntimeError, EOFError, OSError, ValueError) as e:  # a truncated or foreign file
            raise ConversionError(f"{path}: not a readable torch checkpoint ({type(e).__name__}: {e})") from e
        if not isinstance(sd, Mapping):
            raise ConversionError(f"{path}: expected a state dict, got {type(sd).__name__}")
        return sd
    return SafetensorsDir(path)


def detect_format(state_dict: Mapping[str, Any], where: str = "checkpoint") -> str:
    if "encoder.conv_in.weight" in state_dict:
        return "diffusers"
    if "encoder.conv1.weight" in state_dict:
        return "wan"
    raise ConversionError(
        f"{where}: neither diffusers (encoder.conv_in.weight) nor Wan2.2 "
        f"(encoder.conv1.weight) VAE names; first keys: {sorted(state_dict)[:5]}"
    )


def config_for_checkpoint(path: str | os.PathLike, **ours) -> VAEConfig:
    """VAEConfig from a diffusers `config.json` next to the weights, else the Wan2.2 preset
    (the original release ships `Wan2.2_VAE.pth` without a config)."""
    path = Path(path)
    file = (path if path.is_dir() else path.parent) / "config.json"
    if file.is_file():
        return VAEConfig.from_diffusers_config(json.loads(file.read_text()), **ours)
    return VAEConfig(**ours)


def load_checkpoint(
    path: str | os.PathLike,
    cfg: VAEConfig | None = None,
    fmt: str | None = None,
    shardings: Any = None,
    progress: Callable[[str], None] | None = None,
):
    """(params, cfg) from a checkpoint: a diffusers `vae/` directory (config.json +
    safetensors), a safetensors file, or the original `Wan2.2_VAE.pth`; tensors are read
    one at a time from memory maps. `fmt` defaults to what the names say."""
    path = Path(path)
    state_dict = _open(path)
    fmt = fmt or detect_format(state_dict, str(path))
    cfg = cfg or config_for_checkpoint(path)
    return from_state_dict(state_dict, cfg, fmt, shardings, progress, source=str(path)), cfg


def load_config(ckpt_dir: str | os.PathLike) -> VAEConfig:
    """The VAEConfig saved next to the params by `save_params` / `tau0 convert-vae`."""
    return from_dict(json.loads((Path(ckpt_dir) / "config.json").read_text()))


def load_params(ckpt_dir: str | os.PathLike, cfg: VAEConfig | None = None, mesh=None):
    """Restore params written by `save_params` / `tau0 convert-vae` (cfg defaults to its
    config.json); with a `mesh` every leaf goes straight into its sharding from LOGICAL_RULES.

        cfg = load_config("ckpt/wan22_vae");  params = load_params("ckpt/wan22_vae", cfg)
    """
    ckpt = Path(ckpt_dir).absolute()
    cfg = cfg or load_config(ckpt)
    abstract = P.abstract_params(vae.init_boxed, cfg)
    if mesh is not None:
        shard = P.shardings(vae.init_boxed, cfg, mesh)
    else:
        device = jax.sharding.SingleDeviceSharding(jax.devices()[0])
        shard = jax.tree.map(lambda _: device, abstract)
    target = jax.tree.map(lambda a, s: jax.ShapeDtypeStruct(a.shape, a.dtype, sharding=s), abstract, shard)
    return ocp.StandardCheckpointer().restore(ckpt / "params", target)
