"""Config machinery: the `register` decorator, `key=value` overrides, and dict round trips.

Every config is a frozen dataclass declared with `@register`. Presets are classmethods (`WanConfig.tiny()`,
`WanConfig.ti2v_5b()`, ...). Every CLI takes `--set model.video.num_layers=2`: the dotted
path walks nested dataclasses and the value is parsed by the field's declared type.

Turning a config into parameters, shardings and abstract shapes happens in one place:
`tau0_jax.models.params` (openpi's config-as-factory pattern).
"""

from __future__ import annotations

import ast
import dataclasses
import types
import typing
from collections.abc import Iterable
from typing import Any, Literal

__all__ = ["ConfigError", "apply_overrides", "from_dict", "parse_override", "register", "to_dict"]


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
            items = [_coerce(str(p), a, key) for p, a in zip(parsed, args, strict=True)]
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


def _apply_tree(cfg: Any, tree: dict[str, Any], prefix: str) -> Any:
    """Replace the fields named in `tree` ({name: value string | subtree}) in one
    `dataclasses.replace` per nested config, so that linked fields checked in
    `__post_init__` (e.g. a horizon and the frames it must divide into) can change together."""
    if not dataclasses.is_dataclass(cfg) or isinstance(cfg, type):
        raise ConfigError(f"unknown config key {prefix.rstrip('.')!r}: {type(cfg).__name__} has no fields")
    names = {f.name for f in dataclasses.fields(cfg)}
    hints = typing.get_type_hints(type(cfg))
    changes = {}
    for head, sub in tree.items():
        key = prefix + head
        if head not in names:
            raise ConfigError(
                f"unknown config key {key!r}: {type(cfg).__name__} has no field {head!r} "
                f"(fields: {', '.join(sorted(names))})"
            )
        current = getattr(cfg, head)
        if isinstance(sub, dict):
            changes[head] = _apply_tree(current, sub, key + ".")
        elif dataclasses.is_dataclass(current):
            raise ConfigError(f"{key!r} is a nested config; set one of its fields instead")
        else:
            changes[head] = _coerce(sub, hints[head], key)
    try:
        return dataclasses.replace(cfg, **changes)
    except ConfigError as e:
        raise ConfigError(f"overrides of {prefix.rstrip('.') or type(cfg).__name__}: {e}") from None


def apply_overrides(cfg: Any, overrides: Iterable[str]) -> Any:
    """Apply `key=value` strings (dotted keys walk nested configs) to a frozen config.

    All overrides are applied together (a later one for the same key wins), so fields that
    are validated against each other can be changed in one command line."""
    tree: dict[str, Any] = {}
    for text in overrides:
        path, value = parse_override(text)
        node = tree
        for i, part in enumerate(path[:-1]):
            nxt = node.setdefault(part, {})
            if not isinstance(nxt, dict):
                raise ConfigError(f"override {text!r}: {'.'.join(path[: i + 1])!r} was also set to a value")
            node = nxt
        if isinstance(node.get(path[-1]), dict):
            raise ConfigError(f"override {text!r}: {'.'.join(path)!r} is a nested config; set one of its fields")
        node[path[-1]] = value
    return _apply_tree(cfg, tree, "") if tree else cfg


def to_dict(cfg: Any) -> dict:
    """A JSON-able dict of a (nested) config, with the class name of each level.

    Properties a class lists in `__derived__` (e.g. `ExperimentConfig.kind`) are written
    too, so the JSON describes itself; `from_dict` checks them instead of storing them."""
    out: dict[str, Any] = {"__class__": type(cfg).__name__}
    for f in dataclasses.fields(cfg):
        v = getattr(cfg, f.name)
        out[f.name] = to_dict(v) if dataclasses.is_dataclass(v) else (list(v) if isinstance(v, tuple) else v)
    for name in getattr(type(cfg), "__derived__", ()):
        out[name] = getattr(cfg, name)
    return out


def from_dict(d: dict) -> Any:
    """Inverse of `to_dict` for every registered config class.

    A derived key (see `to_dict`) that disagrees with the value the loaded config derives
    is an error naming both."""
    d = dict(d)
    cls = _REGISTRY.get(d.pop("__class__", ""))
    if cls is None:
        raise ConfigError(f"unknown config class in dict: {d!r:.200}")
    derived = {name: d.pop(name) for name in getattr(cls, "__derived__", ()) if name in d}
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
    cfg = cls(**kwargs)
    for name, stored in derived.items():
        if getattr(cfg, name) != stored:
            raise ConfigError(
                f"{cls.__name__}: stored {name}={stored!r} disagrees with the config, "
                f"which gives {name}={getattr(cfg, name)!r}"
            )
    return cfg


def _lists_to_tuples(v):
    return tuple(_lists_to_tuples(x) for x in v) if isinstance(v, list) else v


_REGISTRY: dict[str, type] = {}

_T = typing.TypeVar("_T")


@typing.dataclass_transform(frozen_default=True, field_specifiers=(dataclasses.field, dataclasses.Field))
def register(cls: type[_T]) -> type[_T]:
    """Class decorator: make a config class a frozen dataclass known to `from_dict`.

    Declared with `dataclass_transform`, so type checkers see the fields and the frozen
    `__init__` exactly as for `@dataclasses.dataclass(frozen=True)`."""
    cls = dataclasses.dataclass(frozen=True)(cls)
    known = _REGISTRY.get(cls.__name__)
    if known is not None and (known.__module__, known.__qualname__) != (cls.__module__, cls.__qualname__):
        raise ConfigError(f"two config classes are named {cls.__name__!r}; from_dict needs unique names")
    _REGISTRY[cls.__name__] = cls
    return cls
