"""Experiment files: `experiments/<name>.py` defines `config() -> ExperimentConfig`; or a
function of an importable module named `package.module:function` (the demo's experiments,
`tau0_jax.demo.configs:vam_tiny_demo`).

Every field can be overridden on the command line, e.g. `--set train.steps=10` or
`--set model.video.num_layers=2` (dotted paths walk the nested configs; the config classes
themselves live in tau0_jax.configs).
"""

from __future__ import annotations

import importlib.util
import os
import sys

from tau0_jax.configs import ConfigError, ExperimentConfig, apply_overrides


def load_experiment(path: str, overrides: tuple[str, ...] | list[str] = ()) -> ExperimentConfig:
    """Import `experiments/<name>.py` (or `package.module:function`), call its `config()`
    (or that function), apply `key=value` overrides."""
    if not os.path.isfile(path) and ":" in path and not path.endswith(".py"):
        return apply_overrides(_checked(path, _config_function(path)()), overrides)
    if not os.path.isfile(path):
        raise ConfigError(f"experiment file {path!r} does not exist")
    folder = os.path.dirname(os.path.abspath(path))
    spec = importlib.util.spec_from_file_location(f"tau0_experiment_{os.path.basename(path)[:-3]}", path)
    if spec is None or spec.loader is None:  # not a file name Python can import (no .py suffix)
        raise ConfigError(f"experiment file {path!r} is not a Python module")
    module = importlib.util.module_from_spec(spec)
    sys.path.insert(0, folder)  # an experiment may build on a sibling file (vam_posttrain on vam_pretrain)
    try:
        spec.loader.exec_module(module)
    finally:
        sys.path.remove(folder)
    if not hasattr(module, "config"):
        raise ConfigError(f"experiment file {path!r} defines no config() function")
    return apply_overrides(_checked(path, module.config()), overrides)


def _config_function(spec: str):
    module_name, _, function = spec.partition(":")
    try:
        module = importlib.import_module(module_name)
    except ImportError as e:
        raise ConfigError(f"experiment {spec!r}: cannot import module {module_name!r} ({e})") from e
    if not callable(getattr(module, function, None)):
        raise ConfigError(f"experiment {spec!r}: module {module_name!r} has no function {function!r}")
    return getattr(module, function)


def _checked(path: str, cfg) -> ExperimentConfig:
    if not isinstance(cfg, ExperimentConfig):
        raise ConfigError(f"{path}: config() returned {type(cfg).__name__}, expected ExperimentConfig")
    return cfg
