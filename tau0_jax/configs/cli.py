"""One config surface for every command line: a registered root config and `--set key=value`.

A command declares a `ConfigSurface` (its root config class, and the old flags it keeps for
scripts) and calls two methods:

    SURFACE.add_arguments(parser)        --set KEY=VALUE (repeatable), the old flags, and an
                                         epilog listing every field with its default and help
    cfg = SURFACE.resolve(args, prog)    defaults, then the old flags, then --set; prints the
                                         resolved config before the work starts

Field help comes from `dataclasses.field(metadata={"help": ...})` or, without one, from the
`# comment` after the field in the class source. Old flags (`Alias`) keep working: each use
prints one line on stderr naming its `--set key=` spelling, and an old flag and a `--set` of
the same key that disagree are refused, naming both.

The resolved config is printed compactly on stderr: one `key=value` line per field that
differs from the command's defaults (the defaults themselves are what `--help` lists;
nothing is printed when the config is the defaults), so a log says exactly what was
changed, while stdout keeps only the command's results (tables and JSON lines that scripts
parse) and an error stays the one line on stderr. Nothing here imports JAX: `--help` stays fast.
"""

from __future__ import annotations

import argparse
import dataclasses
import inspect
import json
import re
import sys
from collections.abc import Callable, Mapping
from typing import Any

from tau0_jax.configs.base import ConfigError, apply_overrides, parse_override, to_dict

__all__ = [
    "Alias",
    "ConfigSurface",
    "describe_fields",
    "field_help",
    "format_config",
    "resolved",
    "same_name",
    "set_args",
]


def set_args(*overrides: str) -> list[str]:
    """`("a=1", "b=2")` -> `["--set", "a=1", "--set", "b=2"]`: a command line for a subprocess."""
    return [x for text in overrides for x in ("--set", text)]


@dataclasses.dataclass(frozen=True)
class Alias:
    """An old flag kept as an alias of one config key: `Alias("--K", "rcs_times")` makes
    `--K 8` mean `--set rcs_times=8` (and warn).

    value: for a switch (a flag without an argument), the value it sets (`"false"` for
    `--no-progress`). nargs: argparse's, for a flag taking several values; append: a flag
    given once per value (`--view-size a=1x1 --view-size b=2x2`); several values are joined
    with commas.
    implies: per value of the flag, {key: value} set too unless the command line sets that key
    (`--guidance cfg` gives CFG its default scale unless a scale is given)."""

    flag: str
    key: str
    value: str | None = None
    nargs: str | None = None
    append: bool = False
    implies: Mapping[str, Mapping[str, str]] = dataclasses.field(default_factory=dict)

    @property
    def dest(self) -> str:
        return "alias" + self.flag.replace("-", "_")


def same_name(*flags: str) -> tuple[Alias, ...]:
    """Old flags whose config key is the flag's own name: `--max-steps` -> `max_steps`."""
    return tuple(Alias(flag, flag.removeprefix("--").replace("-", "_")) for flag in flags)


@dataclasses.dataclass(frozen=True)
class ConfigSurface:
    """The config surface of one command (module docstring).

    root: the registered root config class. default: a factory of the command's defaults
    (default `root()`). legacy_prefix: a sub-config whose fields `--set` used to take
    unprefixed (`tau0 eval --set rcs_times=8` is `--set ttc.rcs_times=8`): such a key is
    read with the prefix, with a warning."""

    root: type
    aliases: tuple[Alias, ...] = ()
    default: Callable[[], Any] | None = None
    legacy_prefix: str = ""

    def defaults(self) -> Any:
        return self.default() if self.default is not None else self.root()

    def add_arguments(self, p: argparse.ArgumentParser, note: str = "") -> None:
        """`--set`, the old flags (in a group of their own) and the epilog of fields."""
        p.add_argument(
            "--set",
            dest="overrides",
            action="append",
            default=[],
            metavar="KEY=VALUE",
            help=f"a field of {self.root.__name__}, repeatable (dotted keys reach nested configs); see below",
        )
        if self.aliases:
            old = p.add_argument_group("old flags (each is a --set KEY=VALUE and warns; they go in the next release)")
            for a in self.aliases:
                if a.value is not None:
                    old.add_argument(
                        a.flag, dest=a.dest, action="store_const", const=a.value, help=f"--set {a.key}={a.value}"
                    )
                else:
                    action = "append" if a.append else "store"
                    old.add_argument(
                        a.flag, dest=a.dest, nargs=a.nargs, action=action, metavar="V", help=f"--set {a.key}=V"
                    )
        p.formatter_class = argparse.RawDescriptionHelpFormatter
        header = f"{self.root.__name__} fields (--set key=value), with their defaults:"
        p.epilog = "\n".join([*([note, ""] if note else []), header, *describe_fields(self.defaults())])

    def resolve(self, args: argparse.Namespace, prog: str, base: Any = None) -> Any:
        """The command's config: `base` (default: the command's defaults), then the old
        flags, then `--set`; printed on stderr (module docstring) before it is returned."""
        start = self.defaults() if base is None else base
        sets = [self._prefixed(text, start, prog) for text in getattr(args, "overrides", [])]
        set_by_key = {".".join(parse_override(text)[0]): text for text in sets}
        from_aliases, implied = [], {}
        for a in self.aliases:
            given = getattr(args, a.dest, None)
            if given is None:
                continue
            value = ",".join(given) if isinstance(given, list) else str(given)
            text = f"{a.key}={value}"
            shown = a.flag if a.value is not None else f"{a.flag} {value}"
            print(
                f"{prog}: {a.flag} is deprecated, use --set {text} ({a.flag} goes in the next release)", file=sys.stderr
            )
            other = set_by_key.get(a.key)
            if other is not None and _value(start, other) != _value(start, text):
                raise ConfigError(f"{shown} and --set {other} disagree ({a.flag} is the old name of {a.key})")
            from_aliases.append(text)
            for key, v in a.implies.get(value, {}).items():
                implied.setdefault(key, f"{key}={v}")
        explicit = set(set_by_key) | {".".join(parse_override(t)[0]) for t in from_aliases}
        soft = [text for key, text in implied.items() if key not in explicit]
        return resolved(start, [*soft, *from_aliases, *sets], prog)

    def _prefixed(self, text: str, start: Any, prog: str) -> str:
        """`--set rcs_times=8` on a command whose legacy_prefix is `ttc`: `ttc.rcs_times=8` (warns)."""
        if not self.legacy_prefix:
            return text
        path, value = parse_override(text)
        names = {f.name for f in dataclasses.fields(start)}
        sub = getattr(start, self.legacy_prefix)
        if path[0] in names or path[0] not in {f.name for f in dataclasses.fields(sub)}:
            return text
        new = f"{self.legacy_prefix}.{'.'.join(path)}={value}"
        print(f"{prog}: --set {text} is deprecated, use --set {new} (a field of {type(sub).__name__})", file=sys.stderr)
        return new


def _value(cfg: Any, text: str) -> Any:
    """The value override `text` gives its key (parsed by the field's type)."""
    node = apply_overrides(cfg, [text])
    for part in parse_override(text)[0]:
        node = getattr(node, part)
    return node


def _leaves(d: dict, prefix: str = "") -> dict[str, Any]:
    out: dict[str, Any] = {}
    for k, v in d.items():
        if k == "__class__":
            continue
        if isinstance(v, dict) and "__class__" in v:
            out.update(_leaves(v, f"{prefix}{k}."))
        else:
            out[prefix + k] = v
    return out


def resolved(base: Any, overrides: list[str] | tuple[str, ...], prog: str, base_is: str = "") -> Any:
    """`base` with `key=value` overrides, printed on stderr as `format_config` writes it.
    base_is: what `base` is, for a command whose config comes from elsewhere (an experiment
    file, a checkpoint); default: the command's defaults, which `--help` lists."""
    cfg = apply_overrides(base, overrides)
    text = format_config(cfg, base, prog, base_is)
    if text:
        print(text, file=sys.stderr, flush=True)
    return cfg


def format_config(cfg: Any, base: Any, prog: str, base_is: str = "") -> str:
    """What `resolve` prints: the root class and one `key=value` line per field that differs
    from `base` (described by `base_is`); "" when none does."""
    base_is = base_is or f"the defaults `{prog} --help` lists"
    now, before = _leaves(to_dict(cfg)), _leaves(to_dict(base))
    changed = [f"  {k}={json.dumps(v, default=str)}" for k, v in now.items() if before.get(k, object()) != v]
    if not changed:
        return ""
    return "\n".join([f"{prog}: config {type(cfg).__name__}, the fields set (the others are {base_is}):", *changed])


def field_help(cls: type) -> dict[str, str]:
    """One line of help per field of config class `cls`: its `metadata["help"]`, else the
    `# comment` after the field in the source of the class (or of the base that declares it)."""
    helps: dict[str, str] = {}
    for klass in reversed(cls.__mro__):  # a subclass's comment wins over its base's
        if not dataclasses.is_dataclass(klass):
            continue
        try:
            source = inspect.getsource(klass)
        except (OSError, TypeError):
            continue
        for line in source.splitlines():
            m = re.match(r"\s+(\w+)\s*:[^#]*#\s*(.+)$", line)
            if m:
                helps[m[1]] = m[2].strip()
    for f in dataclasses.fields(cls):
        if f.metadata.get("help"):
            helps[f.name] = f.metadata["help"]
    return helps


def describe_fields(cfg: Any, prefix: str = "") -> list[str]:
    """`--help` lines of every field of config instance `cfg`, nested configs walked:
    `  key = default` and, indented below it, the field's help."""
    helps = field_help(type(cfg))
    lines = []
    for f in dataclasses.fields(cfg):
        value, key = getattr(cfg, f.name), prefix + f.name
        if dataclasses.is_dataclass(value) and not isinstance(value, type):
            doc = (inspect.getdoc(type(value)) or "").split("\n")[0]
            lines.append(f"  {key}.*  ({type(value).__name__}) {helps.get(f.name, doc)}")
            lines += describe_fields(value, key + ".")
            continue
        lines.append(f"  {key} = {value!r}")
        if f.name in helps:
            lines.append(f"      {helps[f.name]}")
    return lines
