"""Wan2.2 DiT weights in and out: diffusers `WanTransformer3DModel` names, original Wan2.2
names, and our params tree (tau0_jax.models.wan), through one mapping table.

    params = from_diffusers(state_dict, cfg)        state_dict = to_diffusers(params, cfg)
    params = from_wan(state_dict, cfg)              state_dict = to_wan(params, cfg)
    params = load_checkpoint_dir(dir, cfg, "diffusers", shardings)   # safetensors, lazily
    save_params(out_dir, params, cfg);  params = load_params(out_dir, mesh=mesh)   # orbax

State-dict values may be numpy arrays, torch tensors or memory-mapped safetensors views.
Layouts: a torch Linear weight [out, in] is our kernel [in, out] ("linear"); the patch
Conv3d weight [D, C, pt, ph, pw] is our kernel [(pt, ph, pw, C), D] ("conv"); everything
else is copied as is ("copy"). Per-block names carry `{i}`; our block leaves are stacked
on a leading layer axis.
"""

from __future__ import annotations

import json
import os
from collections.abc import Callable, Mapping
from pathlib import Path
from typing import Any

import jax
import ml_dtypes
import numpy as np
import orbax.checkpoint as ocp

from tau0_jax.configs import VAEConfig, WanConfig, from_dict, to_dict
from tau0_jax.convert.safetensors_io import SafetensorsDir, count_nonfinite, is_float_dtype, place
from tau0_jax.models import params as P
from tau0_jax.models import wan

__all__ = [
    "BLOCK",
    "TOP",
    "ConversionError",
    "check_float_dtypes",
    "config_from_checkpoint_dir",
    "from_diffusers",
    "from_state_dict",
    "from_wan",
    "load_checkpoint_dir",
    "load_params",
    "nonfinite_problem",
    "raise_nonfinite",
    "save_params",
    "to_diffusers",
    "to_numpy",
    "to_state_dict",
    "to_wan",
]

LINEAR, CONV, COPY = "linear", "conv", "copy"
FORMATS = ("diffusers", "wan")


class ConversionError(ValueError):
    """Unknown, missing or mis-shaped checkpoint keys (all of them in one message), weights
    that are not floats, or weights that hold NaN / inf (each named with its file)."""


def _source(state_dict: Mapping[str, Any], name: str, default: str) -> str:
    """The file a tensor comes from (a SafetensorsDir knows it), else `default`."""
    file_of = getattr(state_dict, "file_of", None)
    return str(file_of(name)) if callable(file_of) else default


def _listing(title: str, problems: list[str], limit: int = 8) -> str:
    more = f"; and {len(problems) - limit} more" if len(problems) > limit else ""
    return f"{title} ({len(problems)}, not converted): " + "; ".join(problems[:limit]) + more


def check_float_dtypes(state_dict: Mapping[str, Any], names, source: str = "state dict") -> None:
    """ConversionError (one line) naming every tensor of `names` whose dtype is not a float type."""
    bad = []
    for name in names:
        dtype = to_numpy(state_dict[name]).dtype
        if not is_float_dtype(dtype):
            bad.append(f"{_source(state_dict, name, source)}: tensor {name!r} has dtype {dtype}")
    if bad:
        raise ConversionError(_listing("weights that are not floating point", bad))


def nonfinite_problem(state_dict: Mapping[str, Any], name: str, source: str = "state dict") -> str | None:
    """`<file>: tensor 'x' holds N NaN/inf value(s) of M` when it does, else None."""
    x = to_numpy(state_dict[name])
    n = count_nonfinite(x)
    return f"{_source(state_dict, name, source)}: tensor {name!r} holds {n} NaN/inf value(s) of {x.size}" if n else None


def raise_nonfinite(problems: list[str]) -> None:
    """ConversionError (one line) listing the `nonfinite_problem`s found, if any."""
    if problems:
        raise ConversionError(_listing("weights with NaN or inf values", problems))


def _dense(ours: str, diffusers: str, wan_name: str) -> list[tuple[str, str, str, str]]:
    return [
        (f"{ours}/kernel", f"{diffusers}.weight", f"{wan_name}.weight", LINEAR),
        (f"{ours}/bias", f"{diffusers}.bias", f"{wan_name}.bias", COPY),
    ]


def _attention(ours: str, diffusers: str) -> list[tuple[str, str, str, str]]:
    return [
        *_dense(f"{ours}/q", f"{diffusers}.to_q", f"{ours}.q"),
        *_dense(f"{ours}/k", f"{diffusers}.to_k", f"{ours}.k"),
        *_dense(f"{ours}/v", f"{diffusers}.to_v", f"{ours}.v"),
        *_dense(f"{ours}/o", f"{diffusers}.to_out.0", f"{ours}.o"),
        (f"{ours}/norm_q/scale", f"{diffusers}.norm_q.weight", f"{ours}.norm_q.weight", COPY),
        (f"{ours}/norm_k/scale", f"{diffusers}.norm_k.weight", f"{ours}.norm_k.weight", COPY),
    ]


# (our params path, diffusers name, Wan2.2 name, layout)
TOP: list[tuple[str, str, str, str]] = [
    ("patch_embedding/kernel", "patch_embedding.weight", "patch_embedding.weight", CONV),
    ("patch_embedding/bias", "patch_embedding.bias", "patch_embedding.bias", COPY),
    *_dense("text_embedding_0", "condition_embedder.text_embedder.linear_1", "text_embedding.0"),
    *_dense("text_embedding_2", "condition_embedder.text_embedder.linear_2", "text_embedding.2"),
    *_dense("time_embedding_0", "condition_embedder.time_embedder.linear_1", "time_embedding.0"),
    *_dense("time_embedding_2", "condition_embedder.time_embedder.linear_2", "time_embedding.2"),
    *_dense("time_projection_1", "condition_embedder.time_proj", "time_projection.1"),
    *_dense("head/head", "proj_out", "head.head"),
    ("head/modulation", "scale_shift_table", "head.modulation", COPY),
]

# Per block: our path under blocks/, names under blocks.{i}.
BLOCK: list[tuple[str, str, str, str]] = [
    ("modulation", "scale_shift_table", "modulation", COPY),
    *_attention("self_attn", "attn1"),
    *_attention("cross_attn", "attn2"),
    # the cross-attention LayerNorm (affine): Wan's norm3 is diffusers' norm2
    ("norm3/scale", "norm2.weight", "norm3.weight", COPY),
    ("norm3/bias", "norm2.bias", "norm3.bias", COPY),
    *_dense("ffn_0", "ffn.net.0.proj", "ffn.0"),
    *_dense("ffn_2", "ffn.net.2", "ffn.2"),
]


def _rows(cfg: WanConfig, fmt: str) -> list[tuple[str, str, bool, str]]:
    """(our path, checkpoint name pattern, per-block?, layout) for this config and format."""
    if fmt not in FORMATS:
        raise ValueError(f"unknown checkpoint format {fmt!r}; expected one of {FORMATS}")
    col = 1 if fmt == "diffusers" else 2
    rows = [(r[0], r[col], False, r[3]) for r in TOP]
    for r in BLOCK:
        if r[0].startswith("norm3/") and not cfg.cross_attn_norm:
            continue
        rows.append(("blocks/" + r[0], "blocks.{i}." + r[col], True, r[3]))
    return rows


# ----------------------------------------------------------------------------------------
# Layouts
# ----------------------------------------------------------------------------------------


def _torch_shape(ours: tuple[int, ...], layout: str, cfg: WanConfig) -> tuple[int, ...]:
    if layout == LINEAR:
        return tuple(reversed(ours))
    if layout == CONV:
        return (ours[1], cfg.in_channels, *cfg.patch_size)
    return tuple(ours)


def _to_ours(x: np.ndarray, layout: str) -> np.ndarray:
    if layout == LINEAR:
        return x.T
    if layout == CONV:  # [D, C, pt, ph, pw] -> [(pt, ph, pw, C), D]
        return x.transpose(2, 3, 4, 1, 0).reshape(-1, x.shape[0])
    return x


def _to_torch(x: np.ndarray, layout: str, cfg: WanConfig) -> np.ndarray:
    if layout == LINEAR:
        return np.ascontiguousarray(x.T)
    if layout == CONV:  # [(pt, ph, pw, C), D] -> [D, C, pt, ph, pw]
        return np.ascontiguousarray(x.reshape(*cfg.patch_size, cfg.in_channels, -1).transpose(4, 3, 0, 1, 2))
    return np.array(x)  # a writable copy


def to_numpy(value: Any) -> np.ndarray:
    """numpy view of a numpy array / memmap / torch tensor (bf16 kept as ml_dtypes.bfloat16)."""
    if isinstance(value, np.ndarray):
        return value
    if type(value).__module__.startswith("torch"):
        # torch is the optional [torch] extra; a torch tensor here means it is already loaded
        import torch

        value = value.detach().cpu()
        if value.dtype == torch.bfloat16:
            return value.view(torch.int16).numpy().view(ml_dtypes.bfloat16)
        return value.numpy()
    return np.asarray(value)


# ----------------------------------------------------------------------------------------
# In
# ----------------------------------------------------------------------------------------


def _check_keys(state_dict: Mapping[str, Any], cfg: WanConfig, fmt: str, abstract: dict) -> None:
    expected: dict[str, tuple[int, ...]] = {}
    for ours, name, per_block, layout in _rows(cfg, fmt):
        shape = tuple(abstract[ours].shape)
        if per_block:
            for i in range(cfg.num_layers):
                expected[name.format(i=i)] = _torch_shape(shape[1:], layout, cfg)
        else:
            expected[name] = _torch_shape(shape, layout, cfg)
    missing = sorted(set(expected) - set(state_dict))
    unknown = sorted(set(state_dict) - set(expected))
    misshaped = [
        f"{k}: {tuple(state_dict[k].shape)} (expected {expected[k]})"
        for k in sorted(set(expected) & set(state_dict))
        if tuple(state_dict[k].shape) != expected[k]
    ]
    if missing or unknown or misshaped:
        parts = [
            (
                f"{fmt} checkpoint does not fit WanConfig(dim={cfg.dim}, num_layers={cfg.num_layers}, "
                f"in_channels={cfg.in_channels}, ffn_dim={cfg.ffn_dim}, text_dim={cfg.text_dim}):"
            )
        ]
        for title, items in (("missing", missing), ("unknown", unknown), ("mis-shaped", misshaped)):
            if items:
                parts.append(f"  {len(items)} {title}: " + ", ".join(items))
        raise ConversionError("\n".join(parts))


def from_state_dict(
    state_dict: Mapping[str, Any],
    cfg: WanConfig,
    fmt: str,
    shardings: Any = None,
    progress: Callable[[str], None] | None = None,
    source: str = "state dict",
):
    """Params from a `fmt` ("diffusers" or "wan") state dict; each leaf is built from only the
    slices its devices need and placed into `shardings` (a params-shaped tree of Shardings,
    e.g. tau0_jax.models.params.shardings(wan.init_boxed, cfg, mesh); None: default device).
    Leaves are cast to cfg.param_dtype. `progress(path)` is called after each leaf.

    Refused with a ConversionError: keys that do not fit the config, tensors that are not
    floating point, tensors holding NaN / inf (each tensor is scanned before it is placed;
    every bad one is named with its file, or `source` for a plain state dict)."""
    abstract = P.flatten(P.abstract_params(wan.init_boxed, cfg))
    _check_keys(state_dict, cfg, fmt, abstract)
    rows = _rows(cfg, fmt)
    check_float_dtypes(
        state_dict,
        [n.format(i=i) for _, n, per_block, _ in rows for i in (range(cfg.num_layers) if per_block else [0])],
        source,
    )
    flat_shardings = P.flatten(shardings) if shardings is not None else {}
    dtype = np.dtype(cfg.param_dtype)
    out = {}
    bad: list[str] = []
    for ours, name, per_block, layout in rows:
        names = [name.format(i=i) for i in range(cfg.num_layers)] if per_block else [name]
        bad += [p for n in names if (p := nonfinite_problem(state_dict, n, source)) is not None]
        if bad:
            continue  # refused below; the remaining tensors are only scanned, to name them all
        if per_block:

            def read(index, name=name, layout=layout):
                layers = range(cfg.num_layers)[index[0]]
                return np.stack([_to_ours(to_numpy(state_dict[name.format(i=i)]), layout)[index[1:]] for i in layers])
        else:

            def read(index, name=name, layout=layout):
                return _to_ours(to_numpy(state_dict[name]), layout)[index]

        out[ours] = place(tuple(abstract[ours].shape), dtype, flat_shardings.get(ours), read)
        if progress is not None:
            progress(ours)
    raise_nonfinite(bad)
    return P.unflatten(out)


def from_diffusers(state_dict: Mapping[str, Any], cfg: WanConfig, shardings: Any = None):
    """Params from a diffusers `WanTransformer3DModel` state dict (numpy or torch values)."""
    return from_state_dict(state_dict, cfg, "diffusers", shardings)


def from_wan(state_dict: Mapping[str, Any], cfg: WanConfig, shardings: Any = None):
    """Params from an original Wan2.2 `WanModel` state dict (numpy or torch values)."""
    return from_state_dict(state_dict, cfg, "wan", shardings)


# ----------------------------------------------------------------------------------------
# Out
# ----------------------------------------------------------------------------------------


def to_state_dict(params, cfg: WanConfig, fmt: str) -> dict[str, np.ndarray]:
    """{name: numpy array in the params' dtype} in the `fmt` naming and torch layouts."""
    flat = P.flatten(params)
    rows = _rows(cfg, fmt)
    used = {r[0] for r in rows}
    if set(flat) != used:
        raise ConversionError(
            f"params do not fit the mapping table: missing {sorted(used - set(flat))}, "
            f"unknown {sorted(set(flat) - used)}"
        )
    out = {}
    for ours, name, per_block, layout in rows:
        leaf = np.asarray(jax.device_get(flat[ours]))
        if per_block:
            for i in range(leaf.shape[0]):
                out[name.format(i=i)] = _to_torch(leaf[i], layout, cfg)
        else:
            out[name] = _to_torch(leaf, layout, cfg)
    return out


def to_diffusers(params, cfg: WanConfig) -> dict[str, np.ndarray]:
    """diffusers `WanTransformer3DModel` state dict (load with torch.from_numpy per value)."""
    return to_state_dict(params, cfg, "diffusers")


def to_wan(params, cfg: WanConfig) -> dict[str, np.ndarray]:
    """Original Wan2.2 `WanModel` state dict."""
    return to_state_dict(params, cfg, "wan")


# ----------------------------------------------------------------------------------------
# Checkpoint directories
# ----------------------------------------------------------------------------------------


def config_from_wan(d: dict, **ours) -> WanConfig:
    """WanConfig from an original Wan2.2 `config.json` (dim, num_heads, in_dim, out_dim, ...)."""
    heads = d["num_heads"]
    if d["dim"] % heads:
        raise ValueError(f"Wan config: dim={d['dim']} is not divisible by num_heads={heads}")
    kwargs = {
        "num_attention_heads": heads,
        "attention_head_dim": d["dim"] // heads,
        "in_channels": d.get("in_dim", 48),
        "out_channels": d.get("out_dim", 48),
        "text_dim": d.get("text_dim", 4096),
        "freq_dim": d.get("freq_dim", 256),
        "ffn_dim": d["ffn_dim"],
        "num_layers": d["num_layers"],
        "eps": d.get("eps", 1e-6),
        "text_len": d.get("text_len", 512),
        "cross_attn_norm": d.get("cross_attn_norm", True),
    }
    if "patch_size" in d:
        kwargs["patch_size"] = tuple(d["patch_size"])
    kwargs.update(ours)
    return WanConfig(**kwargs)


def config_from_checkpoint_dir(path: str | os.PathLike, fmt: str, **ours) -> WanConfig:
    """WanConfig from the `config.json` of a diffusers or Wan2.2 checkpoint directory."""
    file = Path(path) / "config.json"
    if not file.is_file():
        raise FileNotFoundError(f"{file}: no config.json; pass a preset instead")
    d = json.loads(file.read_text())
    return WanConfig.from_diffusers_config(d, **ours) if fmt == "diffusers" else config_from_wan(d, **ours)


def load_checkpoint_dir(
    path: str | os.PathLike,
    cfg: WanConfig,
    fmt: str,
    shardings: Any = None,
    progress: Callable[[str], None] | None = None,
):
    """Params from a safetensors checkpoint directory (single file or shards + index), read
    lazily from memory maps and placed leaf by leaf into `shardings`: no full host copy."""
    return from_state_dict(SafetensorsDir(path), cfg, fmt, shardings, progress)


def save_params(out_dir: str | os.PathLike, params, cfg: WanConfig | VAEConfig) -> Path:
    """Write `out_dir/params` (orbax StandardCheckpointer) and `out_dir/config.json` (the
    converted DiT's or VAE's config; `tau0 convert-vae` saves through this too)."""
    out = Path(out_dir).absolute()
    out.mkdir(parents=True, exist_ok=True)
    (out / "config.json").write_text(json.dumps(to_dict(cfg), indent=2))
    ckptr = ocp.StandardCheckpointer()
    ckptr.save(out / "params", params, force=True)
    ckptr.wait_until_finished()
    return out


def load_params(ckpt_dir: str | os.PathLike, cfg: WanConfig | None = None, mesh=None):
    """Restore params written by `save_params` / `tau0 convert-wan`.

    cfg defaults to the saved `config.json`; with a `mesh` every leaf is restored straight
    into its sharding from tau0_jax.models.sharding.LOGICAL_RULES, otherwise onto the default
    device. Example:

        params = load_params("ckpt/wan_ti2v_5b", mesh=make_mesh(MeshConfig(fsdp=-1)))
    """
    ckpt = Path(ckpt_dir).absolute()
    if cfg is None:
        cfg = from_dict(json.loads((ckpt / "config.json").read_text()))
    abstract = P.abstract_params(wan.init_boxed, cfg)
    if mesh is not None:
        shard = P.shardings(wan.init_boxed, cfg, mesh)
    else:
        device = jax.sharding.SingleDeviceSharding(jax.devices()[0])
        shard = jax.tree.map(lambda _: device, abstract)
    target = jax.tree.map(lambda a, s: jax.ShapeDtypeStruct(a.shape, a.dtype, sharding=s), abstract, shard)
    return ocp.StandardCheckpointer().restore(ckpt / "params", target)
