"""VAM / ACVS checkpoints to PyTorch (`tau0 export-torch`) and back (weights fine-tuned in PyTorch).

    ckpt = load_checkpoint("runs/vam/checkpoints")             # params + model config + stats of a training run
    export_checkpoint(ckpt, "export/vam", dtype="bfloat16")      # -> directory of tau0_jax.torch_models.layout
    model = tau0_jax.torch_models.from_pretrained("export/vam")  # PyTorch (no JAX needed)
    exported = load_export("export/vam")                         # PyTorch -> JAX params (bit-exact round trip)
    import_to_orbax("export/vam", "ckpt/vam_from_torch")         # for `train.init_from`

Names. The Wan trees (the video backbone, and the ACVS reward head, which is a small Wan
DiT) go through the one JAX <-> diffusers table of `tau0_jax.convert.wan`. Our own trees
(the VAM action branch, ACVS ψ_D/ψ_6D) use one rule instead of a table, which the PyTorch
modules in `tau0_jax.torch_models` are built to match:

    JAX path                               PyTorch name
    <module>/kernel [in, out]          ->  <module>.weight [out, in]      (Dense -> nn.Linear)
    <module>/scale                     ->  <module>.weight                (norms)
    <module>/bias, <module>/<other>    ->  <module>.bias, <module>.<other>
    blocks/<rest> [L, ...]             ->  blocks.{i}.<rest> [...]        (stacked layers split)

with "/" -> ".". Every direction checks the complete key set and every shape against the
model config and names what is missing, unexpected or mis-shaped.
"""

from __future__ import annotations

import dataclasses
import importlib.metadata
import json
import shutil
from collections.abc import Callable, Mapping
from pathlib import Path
from typing import Any

import jax
import ml_dtypes
import numpy as np
import orbax.checkpoint as ocp

from tau0_jax.base import canvas, schema
from tau0_jax.configs import ConfigError, VAEConfig, WanConfig, from_dict, to_dict
from tau0_jax.convert import vae as vae_convert
from tau0_jax.convert import wan as wan_convert
from tau0_jax.convert.safetensors_io import SafetensorsDir, write_dir
from tau0_jax.models import params as P
from tau0_jax.models import reward_head
from tau0_jax.tasks import registry
from tau0_jax.torch_models import layout
from tau0_jax.train.checkpoint import restore_params

__all__ = [
    "KINDS",
    "ExportError",
    "ExportedModel",
    "TrainingCheckpoint",
    "action_schema",
    "diffusers_config",
    "export_checkpoint",
    "export_params",
    "import_to_orbax",
    "load_checkpoint",
    "load_export",
    "num_tensors",
    "state_dicts",
    "tree_from_torch",
    "tree_to_torch",
    "vae_diffusers_config",
    "write_policy_assets",
]

KINDS = ("vam", "acvs")
_NP_DTYPES = {"float32": np.dtype(np.float32), "bfloat16": np.dtype(ml_dtypes.bfloat16)}


class ExportError(ValueError):
    """A checkpoint or export of the wrong kind, or one whose tensors do not fit its config."""


def _task(kind: str) -> registry.ModelKind:
    if kind not in KINDS:
        raise ExportError(f"kind {kind!r} cannot be exported to PyTorch; exportable kinds: {list(KINDS)}")
    return registry.get(kind)


# ----------------------------------------------------------------------------------------
# Names: the Wan table (convert.wan) for Wan trees, one rule for our own trees
# ----------------------------------------------------------------------------------------


def diffusers_config(cfg: WanConfig) -> dict:
    """A diffusers `WanTransformer3DModel` config.json for `cfg` (inverse of
    WanConfig.from_diffusers_config)."""
    try:
        version = importlib.metadata.version("diffusers")
    except importlib.metadata.PackageNotFoundError:
        version = "0.43.0"
    return {
        "_class_name": "WanTransformer3DModel",
        "_diffusers_version": version,
        "patch_size": list(cfg.patch_size),
        "num_attention_heads": cfg.num_attention_heads,
        "attention_head_dim": cfg.attention_head_dim,
        "in_channels": cfg.in_channels,
        "out_channels": cfg.out_channels,
        "text_dim": cfg.text_dim,
        "freq_dim": cfg.freq_dim,
        "ffn_dim": cfg.ffn_dim,
        "num_layers": cfg.num_layers,
        "cross_attn_norm": cfg.cross_attn_norm,
        "qk_norm": cfg.qk_norm,
        "eps": cfg.eps,
        "image_dim": None,
        "added_kv_proj_dim": None,
        "rope_max_seq_len": cfg.rope_max_seq_len,
        "pos_embed_seq_len": None,
    }


def _rule(abstract) -> list[tuple[str, str, bool, bool, tuple[int, ...]]]:
    """(JAX path, PyTorch name pattern, per block?, transpose?, PyTorch shape) of every leaf."""
    rows, names = [], set()
    for path, leaf in P.flatten(abstract).items():
        *module, last = path.split("/")
        per_block = bool(module) and module[0] == "blocks"
        transpose = last == "kernel"
        parts = (["blocks", "{i}", *module[1:]] if per_block else module) + [
            "weight" if last in ("kernel", "scale") else last
        ]
        shape = tuple(leaf.shape[1:] if per_block else leaf.shape)
        if transpose and len(shape) != 2:
            raise ExportError(f"{path}: a kernel of shape {shape} is not a 2-D Dense kernel")
        name = ".".join(parts)
        if name in names:
            raise ExportError(f"{path}: two parameters map to the PyTorch name {name!r}")
        names.add(name)
        rows.append((path, name, per_block, transpose, tuple(reversed(shape)) if transpose else shape))
    return rows


def tree_to_torch(tree) -> dict[str, np.ndarray]:
    """Our own params tree (action branch, ψ) -> {PyTorch name: numpy array in torch layout}."""
    flat = P.flatten(tree)
    out = {}
    for path, name, per_block, transpose, _ in _rule(tree):
        leaf = np.asarray(jax.device_get(flat[path]))
        for i, x in enumerate(leaf) if per_block else [(None, leaf)]:
            out[name.format(i=i)] = np.ascontiguousarray(x.T) if transpose else np.array(x)
    return out


def tree_from_torch(state_dict: Mapping[str, Any], abstract, where: str):
    """Inverse of `tree_to_torch` for a model whose abstract params are `abstract`: checks the
    complete key set and shapes (ExportError naming `where` and every bad key), casts each
    leaf to its abstract dtype."""
    rows = _rule(abstract)
    flat = P.flatten(abstract)
    num_layers = {p: leaf.shape[0] for p, leaf in flat.items() if p.startswith("blocks/")}
    expected = {}
    for path, name, per_block, _, shape in rows:
        for i in range(num_layers[path]) if per_block else [None]:
            expected[name.format(i=i)] = shape
    _check_names(state_dict, expected, where)
    out = {}
    for path, name, per_block, transpose, _ in rows:
        names = [name.format(i=i) for i in range(num_layers[path])] if per_block else [name]
        arrays = [np.asarray(state_dict[n]) for n in names]
        if transpose:
            arrays = [a.T for a in arrays]
        x = np.stack(arrays) if per_block else arrays[0]
        out[path] = jax.device_put(np.asarray(x, flat[path].dtype))
    return P.unflatten(out)


def _check_names(state_dict: Mapping[str, Any], expected: dict[str, tuple[int, ...]], where: str) -> None:
    mismatch = layout.tensor_mismatch({k: tuple(v.shape) for k, v in state_dict.items()}, expected, "config")
    if mismatch:
        raise ExportError(f"{where}: tensors do not fit the model config:\n{mismatch}")


def _wan_configs(kind: str, cfg) -> dict[str, WanConfig]:
    """component -> WanConfig of the components stored as diffusers WanTransformer3DModel dirs."""
    out = {"transformer": cfg.video}
    if kind == "acvs":
        out["reward_head"] = reward_head.dit_config(cfg)
    return out


_OWN_TREES = {"vam": {"action_branch": "action"}, "acvs": {"action_conditioning": "action_cond"}}
_WAN_TREES = {"transformer": "video", "reward_head": "reward_head"}


def state_dicts(kind: str, cfg, params) -> dict[str, dict[str, np.ndarray]]:
    """component -> {PyTorch name: numpy array}, for the components of `layout.COMPONENTS[kind]`."""
    _task(kind)
    out = {
        comp: wan_convert.to_diffusers(params[_WAN_TREES[comp]], wcfg) for comp, wcfg in _wan_configs(kind, cfg).items()
    }
    out.update({comp: tree_to_torch(params[tree]) for comp, tree in _OWN_TREES[kind].items()})
    return {comp: out[comp] for comp in layout.COMPONENTS[kind]}


# ----------------------------------------------------------------------------------------
# Training checkpoints in
# ----------------------------------------------------------------------------------------


@dataclasses.dataclass
class TrainingCheckpoint:
    kind: str  # "vam" | "acvs"
    model_config: Any  # VAMConfig | ACVSConfig
    params: Any
    stats: dict  # the checkpoint's `stats` item (normalisation statistics; {} for synthetic data)
    normalization: str | None  # the loader's normalisation mode ("mean_std" / "quantile"), None: no loader
    step: int | None
    path: Path  # the step directory


def _step_dir(path: Path, step: int | None) -> Path:
    """A run dir, its checkpoints/ dir or one step dir -> the step dir (latest unless `step`)."""
    if not path.exists():
        raise FileNotFoundError(f"checkpoint {path} does not exist")
    if (path / "checkpoints").is_dir():
        path = path / "checkpoints"
    if (path / "params").is_dir():
        return path
    reader = ocp.CheckpointManager(path, options=ocp.CheckpointManagerOptions(read_only=True))
    steps = list(reader.all_steps())
    reader.close()
    if not steps:
        raise FileNotFoundError(f"{path}: no complete training checkpoint (expected <run>/checkpoints/<step>/)")
    if step is not None and step not in steps:
        raise FileNotFoundError(f"{path}: no checkpoint of step {step}; steps: {sorted(steps)}")
    return path / str(max(steps) if step is None else step)


def _model_config(config: dict, where: Path, expected_kind: str | None):
    kind = config.get("kind")
    if expected_kind is not None and kind != expected_kind:
        raise ExportError(f"{where}: the checkpoint is of kind {kind!r}, not the requested {expected_kind!r}")
    if kind not in KINDS:
        raise ExportError(f"{where}: the checkpoint is of kind {kind!r}; export-torch exports {list(KINDS)}")
    model = config.get("model")
    expected_class = _task(kind).config_class.__name__
    if not isinstance(model, dict) or model.get("__class__") != expected_class:
        got = model.get("__class__") if isinstance(model, dict) else type(model).__name__
        raise ExportError(f"{where}: config kind {kind!r} needs a {expected_class} model config, found {got!r}")
    try:
        return kind, from_dict(model)
    except (ConfigError, TypeError) as e:
        raise ExportError(f"{where}: model config does not load as {expected_class}: {e}") from None


def _check_params_metadata(params_dir: Path, abstract, kind: str, cfg) -> None:
    """Compare the stored array shapes with the config's params before restoring anything."""
    metadata = ocp.StandardCheckpointer().metadata(params_dir).item_metadata
    if metadata is None:
        raise ExportError(f"{params_dir}: the params item has no array metadata")
    stored = P.flatten(metadata.tree)
    wanted = P.flatten(abstract)
    missing = sorted(set(wanted) - set(stored))
    unexpected = sorted(set(stored) - set(wanted))
    misshaped = [
        f"{k}: checkpoint {tuple(stored[k].shape)} vs config {tuple(wanted[k].shape)}"
        for k in sorted(set(wanted) & set(stored))
        if tuple(stored[k].shape) != tuple(wanted[k].shape)
    ]
    if missing or unexpected or misshaped:
        parts = [f"{params_dir}: the params do not match the checkpoint's {type(cfg).__name__} ({kind}) config:"]
        for title, items in (("missing", missing), ("unexpected", unexpected), ("mis-shaped", misshaped)):
            if items:
                parts.append(f"  {len(items)} {title}: " + ", ".join(items[:20]) + (" ..." if len(items) > 20 else ""))
        raise ExportError("\n".join(parts))


def load_checkpoint(path: str | Path, *, step: int | None = None, kind: str | None = None) -> TrainingCheckpoint:
    """Params, model config and normalisation statistics of a VAM/ACVS training checkpoint
    (tau0_jax.train.checkpoint layout: a run dir, its checkpoints/ dir or one step dir).

    Raises ExportError when the checkpoint is of another kind than `kind` (or not VAM/ACVS
    at all, e.g. a `tau0 convert-wan` output), or when its params do not fit its config."""
    step_dir = _step_dir(Path(path).absolute(), step)
    if not (step_dir / "config").is_dir():
        if (step_dir / "config.json").is_file():
            cls = json.loads((step_dir / "config.json").read_text()).get("__class__")
            raise ExportError(
                f"{step_dir}: this is a converted {cls} params checkpoint (tau0 convert-wan / "
                f"convert-vae), not a VAM or ACVS training checkpoint"
            )
        raise ExportError(f"{step_dir}: no config/ item; not a tau0 training checkpoint step")
    reader = ocp.CheckpointManager(step_dir.parent, options=ocp.CheckpointManagerOptions(read_only=True))
    try:
        items = reader.restore(
            int(step_dir.name), args=ocp.args.Composite(config=ocp.args.JsonRestore(), stats=ocp.args.JsonRestore())
        )
    finally:
        reader.close()
    config, stats = items["config"], items["stats"] or {}
    kind, cfg = _model_config(config, step_dir, kind)
    task = _task(kind)
    abstract = P.abstract_params(task.init_boxed, cfg)
    _check_params_metadata(step_dir / "params", abstract, kind, cfg)
    device = jax.sharding.SingleDeviceSharding(jax.devices()[0])
    target = jax.tree.map(lambda a: jax.ShapeDtypeStruct(a.shape, a.dtype, sharding=device), abstract)
    params = restore_params(step_dir, target)
    data = config.get("data")
    normalization = (
        data.get("normalization") if config.get("data_source") == "loader" and isinstance(data, dict) else None
    )
    return TrainingCheckpoint(
        kind=kind,
        model_config=cfg,
        params=params,
        stats=stats,
        normalization=normalization,
        step=int(step_dir.name),
        path=step_dir,
    )


# ----------------------------------------------------------------------------------------
# Export out
# ----------------------------------------------------------------------------------------


def action_schema() -> dict:
    """The unified action/state vector of tau0_jax.base.schema, as JSON."""
    return {
        "schema_version": schema.SCHEMA_VERSION,
        "action_dim": schema.ACTION_DIM,
        "state_dim": schema.STATE_DIM,
        "slots": [{"name": n, "offset": schema.SLOT_OFFSET[n], "width": w} for n, w in schema.SLOTS],
        "dim_names": list(schema.DIM_NAMES),
        "views": list(schema.VIEW_NAMES),
        "embodiments": {  # built in and declared (schema.register_embodiment): every one this process knows
            e.name: {**e.to_json(), "mask": e.mask().astype(int).tolist()} for e in schema.EMBODIMENT.values()
        },
    }


def _normalization(mode: str | None, stats: dict) -> dict | None:
    """How actions/state were normalised in training (undo it on the robot: x = x_n·scale + shift)."""
    if mode is None or not stats:
        return None
    return {
        "mode": mode,
        "eps": canvas.NORM_EPS,
        "formula": "x_normalised = (x - shift) / scale; mean_std: shift = mean, scale = std + eps; "
        "quantile: shift = (q01 + q99) / 2, scale = (q99 - q01) / 2 + eps "
        "(per embodiment, per dim; statistics under stats.stats.embodiments; "
        "tau0_jax.torch_models.normalization.Normalizer applies it)",
        "stats": stats,
    }


def _clear(directory: Path) -> None:
    if directory.exists():
        shutil.rmtree(directory)


def export_params(
    out_dir: str | Path,
    kind: str,
    cfg,
    params,
    *,
    dtype: str = "float32",
    stats: dict | None = None,
    normalization: str | None = None,
    source: dict | None = None,
    max_shard_bytes: int = 5 * 2**30,
    progress: Callable[[str], None] | None = None,
) -> Path:
    """Write the export directory (tau0_jax.torch_models.layout) of a VAM/ACVS params tree.

    Tensors are cast to `dtype` ("float32" or "bfloat16"); component directories above
    `max_shard_bytes` are sharded with an index, as `save_pretrained` does. `progress(name)`
    is called per tensor."""
    if dtype not in _NP_DTYPES:
        raise ExportError(f"dtype {dtype!r} is not one of {sorted(_NP_DTYPES)}")
    out = Path(out_dir).absolute()
    out.mkdir(parents=True, exist_ok=True)
    np_dtype = _NP_DTYPES[dtype]
    comps = layout.COMPONENTS[kind]
    wan_configs = _wan_configs(kind, cfg)
    for comp, tensors in state_dicts(kind, cfg, params).items():
        cast = {}
        for name, x in tensors.items():
            cast[name] = x.astype(np_dtype)
            if progress is not None:
                progress(f"{comp}/{name}")
        target = out / comps[comp]
        _clear(target)
        basename = layout.DIFFUSERS_BASENAME if comp in wan_configs else layout.WEIGHTS_BASENAME
        write_dir(cast, target, basename=basename, max_shard_bytes=max_shard_bytes)
        if comp in wan_configs:
            (target / "config.json").write_text(json.dumps(diffusers_config(wan_configs[comp]), indent=2))
    config = {
        "format": layout.FORMAT,
        "format_version": layout.FORMAT_VERSION,
        "kind": kind,
        "dtype": dtype,
        "model_config": to_dict(cfg),
        "components": comps,
        "wan_configs": {comp: to_dict(wcfg) for comp, wcfg in wan_configs.items()},  # what each diffusers dir holds
        "action_schema": action_schema(),
        "normalization": _normalization(normalization, stats or {}),
        "source": source or {},
    }
    (out / layout.CONFIG_FILE).write_text(json.dumps(config, indent=1))
    return out


def export_checkpoint(
    ckpt: TrainingCheckpoint,
    out_dir: str | Path,
    *,
    dtype: str = "float32",
    max_shard_bytes: int = 5 * 2**30,
    progress: Callable[[str], None] | None = None,
) -> Path:
    """`export_params` of a loaded training checkpoint, with its stats and provenance."""
    return export_params(
        out_dir,
        ckpt.kind,
        ckpt.model_config,
        ckpt.params,
        dtype=dtype,
        stats=ckpt.stats,
        normalization=ckpt.normalization,
        source={"checkpoint": str(ckpt.path), "step": ckpt.step},
        max_shard_bytes=max_shard_bytes,
        progress=progress,
    )


def vae_diffusers_config(cfg: VAEConfig) -> dict:
    """A diffusers `AutoencoderKLWan` config.json for `cfg` (inverse of VAEConfig.from_diffusers_config)."""
    try:
        version = importlib.metadata.version("diffusers")
    except importlib.metadata.PackageNotFoundError:
        version = "0.43.0"
    return {
        "_class_name": "AutoencoderKLWan",
        "_diffusers_version": version,
        "base_dim": cfg.base_dim,
        "decoder_base_dim": cfg.decoder_base_dim,
        "z_dim": cfg.z_dim,
        "dim_mult": list(cfg.dim_mult),
        "num_res_blocks": cfg.num_res_blocks,
        "attn_scales": [],
        "temperal_downsample": list(cfg.temperal_downsample),
        "dropout": 0.0,
        "latents_mean": list(cfg.latents_mean),
        "latents_std": list(cfg.latents_std),
        "is_residual": True,
        "in_channels": cfg.in_channels,
        "out_channels": cfg.out_channels,
        "patch_size": cfg.patch_size,
        "scale_factor_spatial": cfg.spatial_compression,
        "scale_factor_temporal": cfg.temporal_compression,
    }


POLICY_VAE_DIR = "vae"  # policy exports: the camera encoder, a diffusers AutoencoderKLWan directory
POLICY_TEXT_DIR = "text_embeddings"  # policy exports: cached instruction embeddings, one tensor per text_id


def write_policy_assets(
    out_dir: str | Path,
    policy: dict,
    *,
    vae: tuple[VAEConfig, Any] | None = None,
    text_embeddings: Mapping[str, np.ndarray] | None = None,
) -> Path:
    """Make a VAM export (written by `export_params`) start from pixels: `policy` (a
    `tau0_jax.policy.PolicySpec.to_json()`) goes into tau0_config.json under "policy", the
    VAE that encoded the training shards into `vae/` as a diffusers `AutoencoderKLWan`
    directory (fp32; none for a parameter-free encoder), the instruction embeddings of the
    training shards into `text_embeddings/model.safetensors` (keys: text ids of policy["texts"]).
    policy["assets"] names the two directories."""
    out = Path(out_dir).absolute()
    config = layout.read_config(out, expected_kind="vam")
    assets: dict[str, str | None] = {"vae": None, "text_embeddings": None}
    if vae is not None:
        vae_cfg, vae_params = vae
        target = out / POLICY_VAE_DIR
        _clear(target)
        tensors = {
            k: np.ascontiguousarray(v, np.float32) for k, v in vae_convert.to_diffusers(vae_params, vae_cfg).items()
        }
        write_dir(tensors, target, basename=layout.DIFFUSERS_BASENAME)
        (target / "config.json").write_text(json.dumps(vae_diffusers_config(vae_cfg), indent=2))
        assets["vae"] = POLICY_VAE_DIR
    if text_embeddings:
        target = out / POLICY_TEXT_DIR
        _clear(target)
        write_dir({k: np.ascontiguousarray(v, np.float32) for k, v in text_embeddings.items()}, target)
        assets["text_embeddings"] = POLICY_TEXT_DIR
    config["policy"] = {**policy, "assets": assets}
    (out / layout.CONFIG_FILE).write_text(json.dumps(config, indent=1))
    return out


def num_tensors(kind: str, cfg) -> int:
    """How many tensors an export of this model writes (for progress bars): one per leaf,
    one per layer for stacked block leaves (true of the Wan table and of our rule alike)."""
    abstract = P.abstract_params(_task(kind).init_boxed, cfg)
    return sum(leaf.shape[0] if path.split("/")[1] == "blocks" else 1 for path, leaf in P.flatten(abstract).items())


# ----------------------------------------------------------------------------------------
# PyTorch -> JAX
# ----------------------------------------------------------------------------------------


@dataclasses.dataclass
class ExportedModel:
    kind: str
    model_config: Any
    params: Any
    config: dict  # the tau0_config.json dict (normalisation, schema, provenance)


def load_export(path: str | Path, *, kind: str | None = None) -> ExportedModel:
    """JAX params of an export directory (written by `export_params` or by the PyTorch
    models' `save_pretrained` after fine-tuning), cast to the config's param dtype. Every
    component is checked against the model config in tau0_config.json (ExportError /
    layout.ExportFormatError / convert.wan.ConversionError name the file and key)."""
    path = Path(path).absolute()
    config = layout.read_config(path, expected_kind=kind)
    model_kind: str = config["kind"]
    cfg = from_dict(config["model_config"])
    abstract = P.abstract_params(_task(model_kind).init_boxed, cfg)
    comps = config["components"]
    params = {}
    for comp, wcfg in _wan_configs(model_kind, cfg).items():
        directory = path / comps[comp]
        file = directory / "config.json"
        if not file.is_file():
            raise ExportError(f"{file}: missing")
        layout.check_transformer_config(json.loads(file.read_text()), to_dict(wcfg), str(directory))
        stored = config.get("wan_configs", {}).get(comp)
        if stored is not None:
            layout.check_transformer_config(stored, to_dict(wcfg), f"{path / layout.CONFIG_FILE} wan_configs.{comp}")
        params[_WAN_TREES[comp]] = wan_convert.load_checkpoint_dir(directory, wcfg, "diffusers")
    for comp, tree in _OWN_TREES[model_kind].items():
        directory = path / comps[comp]
        params[tree] = tree_from_torch(SafetensorsDir(directory), abstract[tree], str(directory))
    return ExportedModel(kind=model_kind, model_config=cfg, params=params, config=config)


def import_to_orbax(export_dir: str | Path, out_dir: str | Path) -> Path:
    """An export directory -> `out_dir/params` (orbax) + `out_dir/config.json`; point
    `train.init_from` at `out_dir` to continue training from PyTorch-fine-tuned weights."""
    exported = load_export(export_dir)
    out = Path(out_dir).absolute()
    out.mkdir(parents=True, exist_ok=True)
    (out / "config.json").write_text(
        json.dumps(
            {
                "kind": exported.kind,
                "model": to_dict(exported.model_config),
                "normalization": exported.config.get("normalization"),
            },
            indent=1,
        )
    )
    with ocp.StandardCheckpointer() as ckptr:
        ckptr.save(out / "params", exported.params, force=True)
    return out
