"""What is trained: kind -> (model module, loss function, config class, batch layout).

The train step, the loop, `tau0 plan` and the checkpoints are the same code for every kind;
a task only says which model and loss to use and what a batch looks like. Add a kind by
adding one entry to `TASKS`.

    loss(model_cfg, params, batch: dict, rng) -> (loss scalar, metrics dict[str, scalar])
    batch_spec(model_cfg, batch_size) -> {field: ShapeDtypeStruct}
    synthetic_batch(model_cfg, np_rng, batch_size) -> {field: np.ndarray}   (deterministic given np_rng)
    tokens_per_sample(model_cfg) -> int          the throughput unit (video+action tokens)
    train_flops_per_sample(model_cfg) -> float   analytic model FLOPs of fwd+bwd for one sample
"""

from __future__ import annotations

import dataclasses
import importlib
from typing import Any, Callable

import jax
import jax.numpy as jnp
import numpy as np


@dataclasses.dataclass(frozen=True)
class Task:
    kind: str
    model_module: str
    loss_path: str  # "module:function"
    config_path: str  # "module:Class"
    batch_spec: Callable[[Any, int], dict]
    synthetic_batch: Callable[[Any, np.random.Generator, int], dict]
    tokens_per_sample: Callable[[Any], int]
    train_flops_per_sample: Callable[[Any], float]

    @property
    def module(self):
        return importlib.import_module(self.model_module)

    @property
    def loss(self) -> Callable:
        return _resolve(self.loss_path)

    @property
    def config_class(self) -> type:
        return _resolve(self.config_path)

    def init_boxed(self, cfg: Any, rng: jax.Array) -> Any:
        return self.module.init_boxed(cfg, rng)


def _resolve(path: str) -> Any:
    module, name = path.split(":")
    return getattr(importlib.import_module(module), name)


# ----------------------------------------------------------------------------------------
# mlp: regression of a fixed nonlinear teacher, the smallest real training task
# ----------------------------------------------------------------------------------------


def mlp_regression_loss(cfg, params, batch: dict, rng: jax.Array) -> tuple[jax.Array, dict]:
    """mean((MLP(x) − y)²) over the batch. `rng` is unused (the loss is deterministic)."""
    from tau0_jax.models import mlp

    del rng
    pred = mlp.forward(cfg, params, batch["x"])
    loss = jnp.mean(jnp.square(pred.astype(jnp.float32) - batch["y"]))
    return loss, {"mse": loss}


def _mlp_batch_spec(cfg, batch_size: int) -> dict:
    shape = (batch_size, cfg.features)
    return {"x": jax.ShapeDtypeStruct(shape, jnp.float32), "y": jax.ShapeDtypeStruct(shape, jnp.float32)}


def _mlp_synthetic_batch(cfg, rng: np.random.Generator, batch_size: int) -> dict:
    teacher = np.random.default_rng(1234).standard_normal((cfg.features, cfg.features)) / np.sqrt(cfg.features)
    x = rng.standard_normal((batch_size, cfg.features)).astype(np.float32)
    return {"x": x, "y": np.tanh(x @ teacher).astype(np.float32)}


def _mlp_train_flops(cfg) -> float:
    # two matmuls of F·H MACs each; 2 FLOPs per MAC; backward = 2x forward
    return 3 * 2 * 2 * cfg.features * cfg.hidden


TASKS: dict[str, Task] = {
    "mlp": Task(
        kind="mlp",
        model_module="tau0_jax.models.mlp",
        loss_path="tau0_jax.train.tasks:mlp_regression_loss",
        config_path="tau0_jax.models.mlp:MLPConfig",
        batch_spec=_mlp_batch_spec,
        synthetic_batch=_mlp_synthetic_batch,
        tokens_per_sample=lambda cfg: 1,
        train_flops_per_sample=_mlp_train_flops,
    ),
}


def get(kind: str) -> Task:
    if kind not in TASKS:
        raise KeyError(f"unknown training kind {kind!r}; known: {', '.join(sorted(TASKS))}")
    return TASKS[kind]
