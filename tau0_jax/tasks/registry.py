"""The one registry of model kinds: what each model is and, for the trainable ones, how it trains.

A `ModelKind` holds real references (no import strings): the config class, `init_boxed`
and, for a kind that `tau0 train` can train, the loss, the batch layout (`tasks.batches`)
and the FLOP count (`tasks.flops`). The train step,
the loop, `tau0 plan`, the checkpoints, `tau0 mesh` and the exporters are the same code for
every kind; they look the kind up here by name (`ExperimentConfig.kind`, the model config
class's `kind`). Add a model by writing its module and adding one `ModelKind` to `KINDS`.
`b` below is the experiment's `BatchConfig`.

    loss(model_cfg, params, batch: dict, rng) -> (loss scalar, metrics dict[str, scalar])
    batch_shapes(model_cfg, b, batch_size) -> {field: shape}        (float32 but fields.INT_FIELDS)
    synthetic_batch(model_cfg, b, np_rng, batch_size) -> {field: np.ndarray}   deterministic in np_rng
    tokens_per_sample(model_cfg, b) -> int          the throughput unit (video + action tokens)
    train_flops_per_sample(model_cfg, b) -> float   analytic model FLOPs of fwd + bwd (3 x fwd)
"""

from __future__ import annotations

import dataclasses
from collections.abc import Callable
from typing import Any

import jax
import jax.numpy as jnp
import numpy as np

from tau0_jax.base import fields
from tau0_jax.configs import (
    ACVSConfig,
    BatchConfig,
    ConfigError,
    MLPConfig,
    VAEConfig,
    VAMConfig,
    WanConfig,
    apply_overrides,
)
from tau0_jax.models import acvs, mlp, vae, vam, wan
from tau0_jax.tasks import batches, flops, losses

__all__ = ["KINDS", "ModelKind", "config", "get", "trainable"]


@dataclasses.dataclass(frozen=True)
class ModelKind:
    """One model: its config class and initialiser, plus how it trains (None: not trainable)."""

    name: str
    config_class: type
    init_boxed: Callable[[Any, jax.Array], Any]
    loss: Callable[[Any, Any, dict, jax.Array], tuple[jax.Array, dict]] | None = None
    batch_shapes: Callable[[Any, BatchConfig, int], dict] | None = None
    synthetic_batch: Callable[[Any, BatchConfig, np.random.Generator, int], dict] | None = None
    tokens_per_sample: Callable[[Any, BatchConfig], int] | None = None
    train_flops_per_sample: Callable[[Any, BatchConfig], float] | None = None

    @property
    def is_trainable(self) -> bool:
        return self.loss is not None

    def batch_spec(self, cfg: Any, b: BatchConfig, batch_size: int) -> dict:
        """Abstract batch: {field: ShapeDtypeStruct}."""
        shapes = _required(self, "batch_shapes", self.batch_shapes)(cfg, b, batch_size)
        return {
            k: jax.ShapeDtypeStruct(s, jnp.int32 if k in fields.INT_FIELDS else jnp.float32) for k, s in shapes.items()
        }

    def preset(self, name: str = "tiny", overrides: tuple[str, ...] = ()) -> Any:
        """`config_class.<name>()` with `key=value` overrides applied."""
        presets = sorted(
            n for n, v in vars(self.config_class).items() if isinstance(v, classmethod) and not n.startswith("from_")
        )
        if name not in presets:
            raise ConfigError(f"{self.config_class.__name__} has no preset {name!r}; presets: {', '.join(presets)}")
        return apply_overrides(getattr(self.config_class, name)(), overrides)


def _required(kind: ModelKind, what: str, fn):
    if fn is None:
        raise ConfigError(f"model kind {kind.name!r} is not trainable: it has no {what}")
    return fn


KINDS: dict[str, ModelKind] = {
    k.name: k
    for k in (
        ModelKind(
            "mlp",
            MLPConfig,
            mlp.init_boxed,
            loss=losses.mlp_regression_loss,
            batch_shapes=batches.mlp_shapes,
            synthetic_batch=batches.mlp_synthetic,
            tokens_per_sample=lambda cfg, b: 1,
            train_flops_per_sample=flops.mlp_flops,
        ),
        ModelKind("wan", WanConfig, wan.init_boxed),
        ModelKind("vae", VAEConfig, vae.init_boxed),
        ModelKind(
            "vam",
            VAMConfig,
            vam.init_boxed,
            loss=losses.vam_loss,
            batch_shapes=batches.fields_shapes,
            synthetic_batch=batches.fields_synthetic,
            tokens_per_sample=flops.vam_tokens,
            train_flops_per_sample=flops.vam_flops,
        ),
        ModelKind(
            "acvs",
            ACVSConfig,
            acvs.init_boxed,
            loss=losses.acvs_loss,
            batch_shapes=batches.fields_shapes,
            synthetic_batch=batches.fields_synthetic,
            tokens_per_sample=flops.acvs_tokens,
            train_flops_per_sample=flops.acvs_flops,
        ),
    )
}

# every trainable kind is named by its config class, and the names agree
for _kind in KINDS.values():
    assert not _kind.is_trainable or getattr(_kind.config_class, "kind", None) == _kind.name, _kind.name


def get(name: str) -> ModelKind:
    """The registered model kind `name` ("mlp", "wan", "vae", "vam", "acvs")."""
    if name not in KINDS:
        raise KeyError(f"unknown model kind {name!r}; known: {', '.join(sorted(KINDS))}")
    return KINDS[name]


def trainable(name: str) -> ModelKind:
    """Like `get`, for the kinds `tau0 train` trains; a clear error for the others."""
    kind = get(name)
    if not kind.is_trainable:
        trainable_kinds = sorted(k for k, v in KINDS.items() if v.is_trainable)
        raise KeyError(f"model kind {name!r} is not trainable; trainable kinds: {', '.join(trainable_kinds)}")
    return kind


def config(name: str, preset: str = "tiny", overrides: tuple[str, ...] = ()) -> Any:
    """The preset config of kind `name` with overrides (`tau0 mesh --model NAME --preset P`)."""
    return get(name).preset(preset, overrides)
