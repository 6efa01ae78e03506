"""Trained models on a device mesh: a training checkpoint's (kind, model config, params)
restored into the params' LOGICAL_RULES shardings, or params in memory moved there."""

from __future__ import annotations

import os
from pathlib import Path
from typing import Any

import jax
import orbax.checkpoint as ocp
from etils import epath

from tau0_jax import configs
from tau0_jax.models import params as P
from tau0_jax.tasks import registry
from tau0_jax.train.checkpoint import restore_params

__all__ = ["load_model", "params_on_mesh", "step_dir"]


def step_dir(path: Path) -> Path:
    """A run dir, its checkpoints dir or one step dir -> the step dir (latest step)."""
    if (path / "checkpoints").is_dir():
        path = path / "checkpoints"
    if (path / "params").is_dir():
        return path
    steps = (
        [int(p.name) for p in path.iterdir() if p.name.isdigit() and (p / "params").is_dir()] if path.is_dir() else []
    )
    if not steps:
        raise FileNotFoundError(
            f"{path}: no checkpoint step with params (a run dir, its checkpoints/ dir, or a step dir)"
        )
    return path / str(max(steps))


def load_model(path: str | os.PathLike, mesh) -> tuple[str, Any, Any]:
    """(kind, model config, params restored into their shardings on `mesh`) of a training
    checkpoint (tau0_jax.train.checkpoint layout; the config item names the model)."""
    step = step_dir(Path(path).absolute())
    config = ocp.JsonCheckpointHandler().restore(epath.Path(step / "config"))
    kind = config.get("kind")
    if kind is None:
        raise KeyError(f"{step / 'config'}: the experiment config names no model kind")
    task = registry.trainable(kind)
    cfg = configs.from_dict(config["model"])
    abstract = P.abstract_params(task.init_boxed, cfg)
    shards = P.shardings(task.init_boxed, cfg, mesh)
    target = jax.tree.map(lambda a, s: jax.ShapeDtypeStruct(a.shape, a.dtype, sharding=s), abstract, shards)
    return kind, cfg, restore_params(step, target)


def params_on_mesh(kind: str, cfg, params, mesh):
    """params moved to their LOGICAL_RULES shardings on `mesh` (a no-op when already there)."""
    return jax.device_put(params, P.shardings(registry.trainable(kind).init_boxed, cfg, mesh))
