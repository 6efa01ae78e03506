"""Configuration: frozen dataclasses with named presets, and `key=value` overrides.

Every config is a frozen dataclass. Presets are classmethods (`WanConfig.tiny()`,
`WanConfig.ti2v_5b()`, ...). Every CLI takes `--set model.video.num_layers=2`: the dotted
path walks nested dataclasses and the value is parsed by the field's declared type.

Turning a config into parameters, shardings and abstract shapes happens in one place:
`tau0_jax.params` (openpi's config-as-factory pattern).
"""

from __future__ import annotations

import ast
import dataclasses
import types
import typing
from typing import Any, Iterable, Literal

__all__ = [
    "ConfigError",
    "apply_overrides",
    "parse_override",
    "to_dict",
    "from_dict",
    "WanConfig",
]


class ConfigError(ValueError):
    """A bad override or config value; the message names the key."""


# ----------------------------------------------------------------------------------------
# Overrides
# ----------------------------------------------------------------------------------------


def parse_override(text: str) -> tuple[list[str], str]:
    """`'model.video.num_layers=2'` -> (['model', 'video', 'num_layers'], '2')."""
    if "=" not in text:
        raise ConfigError(f"override {text!r} is not of the form key=value")
    key, value = text.split("=", 1)
    key = key.strip()
    if not key or any(not part for part in key.split(".")):
        raise ConfigError(f"override {text!r} has an empty key part")
    return key.split("."), value.strip()


def _coerce(value: str, annotation: Any, key: str) -> Any:
    """Parse a string into a value of the annotated type."""
    origin = typing.get_origin(annotation)
    args = typing.get_args(annotation)
    if annotation is Any:
        try:
            return ast.literal_eval(value)
        except (ValueError, SyntaxError):
            return value
    if origin in (typing.Union, types.UnionType):
        if value.lower() in ("none", "null") and type(None) in args:
            return None
        errors = []
        for arg in args:
            if arg is type(None):
                continue
            try:
                return _coerce(value, arg, key)
            except ConfigError as e:
                errors.append(str(e))
        raise ConfigError(f"{key}: cannot parse {value!r} as {annotation}: {errors}")
    if origin is Literal:
        for choice in args:
            if str(choice) == value:
                return choice
        raise ConfigError(f"{key}: {value!r} is not one of {list(args)}")
    if annotation is bool:
        low = value.lower()
        if low in ("1", "true", "yes", "on"):
            return True
        if low in ("0", "false", "no", "off"):
            return False
        raise ConfigError(f"{key}: cannot parse {value!r} as bool")
    if annotation in (int, float, str):
        try:
            return annotation(value)
        except ValueError:
            raise ConfigError(f"{key}: cannot parse {value!r} as {annotation.__name__}") from None
    if origin in (tuple, list):
        try:
            parsed = ast.literal_eval(value)
        except (ValueError, SyntaxError):
            parsed = [v.strip() for v in value.strip("()[]").split(",") if v.strip()]
        if not isinstance(parsed, (tuple, list)):
            parsed = [parsed]
        if args and args[-1] is not Ellipsis and len(args) == len(parsed):
            items = [_coerce(str(p), a, key) for p, a in zip(parsed, args)]
        elif args:
            items = [_coerce(str(p), args[0], key) for p in parsed]
        else:
            items = list(parsed)
        return tuple(items) if origin is tuple else items
    if origin is dict or annotation is dict:
        try:
            parsed = ast.literal_eval(value)
        except (ValueError, SyntaxError):
            raise ConfigError(f"{key}: cannot parse {value!r} as a dict") from None
        if not isinstance(parsed, dict):
            raise ConfigError(f"{key}: {value!r} is not a dict")
        return parsed
    raise ConfigError(f"{key}: fields of type {annotation} cannot be set from the command line")


def _set_path(cfg: Any, path: list[str], value: str, full_key: str) -> Any:
    if not dataclasses.is_dataclass(cfg):
        raise ConfigError(f"unknown config key {full_key!r}: {type(cfg).__name__} has no fields")
    names = {f.name for f in dataclasses.fields(cfg)}
    head = path[0]
    if head not in names:
        raise ConfigError(
            f"unknown config key {full_key!r}: {type(cfg).__name__} has no field {head!r} "
            f"(fields: {', '.join(sorted(names))})"
        )
    current = getattr(cfg, head)
    if len(path) > 1:
        return dataclasses.replace(cfg, **{head: _set_path(current, path[1:], value, full_key)})
    if dataclasses.is_dataclass(current):
        raise ConfigError(f"{full_key!r} is a nested config; set one of its fields instead")
    hints = typing.get_type_hints(type(cfg))
    return dataclasses.replace(cfg, **{head: _coerce(value, hints[head], full_key)})


def apply_overrides(cfg: Any, overrides: Iterable[str]) -> Any:
    """Apply `key=value` strings (dotted keys walk nested configs) to a frozen config."""
    for text in overrides:
        path, value = parse_override(text)
        cfg = _set_path(cfg, path, value, ".".join(path))
    return cfg


def to_dict(cfg: Any) -> dict:
    """A JSON-able dict of a (nested) config, with the class name of each level."""
    out: dict[str, Any] = {"__class__": type(cfg).__name__}
    for f in dataclasses.fields(cfg):
        v = getattr(cfg, f.name)
        out[f.name] = to_dict(v) if dataclasses.is_dataclass(v) else (list(v) if isinstance(v, tuple) else v)
    return out


def from_dict(d: dict) -> Any:
    """Inverse of `to_dict` for the config classes of this module (and registered ones)."""
    d = dict(d)
    cls = _REGISTRY.get(d.pop("__class__", ""), None)
    if cls is None:
        raise ConfigError(f"unknown config class in dict: {d!r:.200}")
    hints = typing.get_type_hints(cls)
    kwargs = {}
    names = {f.name for f in dataclasses.fields(cls)}
    unknown = set(d) - names
    if unknown:
        raise ConfigError(f"{cls.__name__}: unknown keys {sorted(unknown)}")
    for name, v in d.items():
        if isinstance(v, dict) and "__class__" in v:
            v = from_dict(v)
        elif isinstance(v, list) and typing.get_origin(hints[name]) in (tuple, typing.Union, types.UnionType):
            v = _lists_to_tuples(v)
        kwargs[name] = v
    return cls(**kwargs)


def _lists_to_tuples(v):
    return tuple(_lists_to_tuples(x) for x in v) if isinstance(v, list) else v


_REGISTRY: dict[str, type] = {}


def register(cls):
    """Class decorator: make a config class frozen and known to `from_dict`."""
    cls = dataclasses.dataclass(frozen=True)(cls)
    _REGISTRY[cls.__name__] = cls
    return cls


# ----------------------------------------------------------------------------------------
# Wan2.2 video DiT
# ----------------------------------------------------------------------------------------


@register
class WanConfig:
    """The Wan2.2 video DiT. Field names follow diffusers' `WanTransformer3DModel` config."""

    patch_size: tuple[int, int, int] = (1, 2, 2)
    num_attention_heads: int = 24
    attention_head_dim: int = 128
    in_channels: int = 48
    out_channels: int = 48
    text_dim: int = 4096
    freq_dim: int = 256
    ffn_dim: int = 14336
    num_layers: int = 30
    cross_attn_norm: bool = True
    qk_norm: str = "rms_norm_across_heads"
    eps: float = 1e-6
    rope_max_seq_len: int = 1024
    # ours
    text_len: int = 512  # text is zero-padded to this length, as Wan does
    dtype: str = "float32"  # compute dtype; norms, softmax and time embedding stay fp32
    param_dtype: str = "float32"  # master weights
    attention: Literal["xla", "cudnn"] = "xla"
    remat: Literal["none", "full", "dots_saveable", "nothing_saveable"] = "full"

    @property
    def dim(self) -> int:
        return self.num_attention_heads * self.attention_head_dim

    @classmethod
    def ti2v_5b(cls) -> "WanConfig":
        return cls()

    @classmethod
    def tiny(cls) -> "WanConfig":
        return cls(
            num_attention_heads=2,
            attention_head_dim=16,
            in_channels=8,
            out_channels=8,
            text_dim=24,
            freq_dim=32,
            ffn_dim=64,
            num_layers=2,
            text_len=16,
        )

    @classmethod
    def bench(cls) -> "WanConfig":
        """The DiT benchmark config: dim 512, 4 layers, 8 heads, 48 channels."""
        return cls(
            num_attention_heads=8,
            attention_head_dim=64,
            ffn_dim=2048,
            num_layers=4,
            text_len=64,
        )

    @classmethod
    def from_diffusers_config(cls, d: dict, **ours) -> "WanConfig":
        """Build from a diffusers `WanTransformer3DModel` `config.json` dict."""
        names = {f.name for f in dataclasses.fields(cls)}
        kwargs = {}
        for k, v in d.items():
            if k.startswith("_") or k not in names:
                continue
            kwargs[k] = tuple(v) if isinstance(v, list) else v
        for k in ("image_dim", "added_kv_proj_dim", "pos_embed_seq_len"):
            if d.get(k) is not None:
                raise ConfigError(f"diffusers config has {k}={d[k]!r}: image/added-KV conditioning "
                                  "(Wan I2V-14B style) is not part of Wan2.2-TI2V and not supported")
        if d.get("qk_norm") not in (None, "rms_norm_across_heads"):
            raise ConfigError(f"qk_norm={d.get('qk_norm')!r}: only 'rms_norm_across_heads' is supported")
        kwargs.update(ours)
        return cls(**kwargs)


# Sections below are added by the issues that own them (VAE, action branch, VAM, ACVS,
# data geometry, training). Keep each config next to its presets.
