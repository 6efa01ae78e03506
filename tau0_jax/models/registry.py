"""Model name -> (module with `init_boxed`, config class path). Used by CLIs that take
`--model NAME --preset PRESET`. Add a model by adding one line."""

from __future__ import annotations

import importlib
from typing import Any

MODELS: dict[str, tuple[str, str]] = {
    "mlp": ("tau0_jax.models.mlp", "tau0_jax.models.mlp:MLPConfig"),
    "wan": ("tau0_jax.models.wan", "tau0_jax.configs:WanConfig"),
    "vam": ("tau0_jax.models.vam", "tau0_jax.configs:VAMConfig"),
    "vae": ("tau0_jax.models.vae", "tau0_jax.configs:VAEConfig"),
    "acvs": ("tau0_jax.models.acvs", "tau0_jax.configs:ACVSConfig"),
}


def _resolve(path: str) -> Any:
    module, name = path.split(":")
    return getattr(importlib.import_module(module), name)


def get(name: str):
    """(model module, config class) for a registered model name."""
    if name not in MODELS:
        raise KeyError(f"unknown model {name!r}; known: {', '.join(sorted(MODELS))}")
    module, cfg_path = MODELS[name]
    return importlib.import_module(module), _resolve(cfg_path)


def config(name: str, preset: str = "tiny", overrides: tuple[str, ...] = ()) -> Any:
    from tau0_jax.configs import apply_overrides

    _, cls = get(name)
    if not hasattr(cls, preset):
        presets = sorted(n for n, v in vars(cls).items() if isinstance(v, classmethod) and not n.startswith('from_'))
        raise KeyError(f"{cls.__name__} has no preset {preset!r}; presets: {', '.join(presets)}")
    return apply_overrides(getattr(cls, preset)(), overrides)
