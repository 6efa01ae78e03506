"""The one registry of model kinds: what each model is and, for the trainable ones, how it trains.

A `ModelKind` holds real references (no import strings): the config class, `init_boxed`
and, for a kind that `tau0 train` can train, the loss and the batch layout. The train step,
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

from data_pipeline import fields
from data_pipeline.masks import supervision_masks
from data_pipeline.schema import STATE_DIM
from tau0_jax import losses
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


# ----------------------------------------------------------------------------------------
# mlp: regression of a fixed nonlinear teacher, the smallest real training task
# ----------------------------------------------------------------------------------------


def _mlp_shapes(cfg: MLPConfig, b: BatchConfig, batch_size: int) -> dict:
    return {"x": (batch_size, cfg.features), "y": (batch_size, cfg.features)}


def _mlp_synthetic(cfg: MLPConfig, b: BatchConfig, rng: np.random.Generator, batch_size: int) -> dict:
    teacher = np.random.default_rng(1234).standard_normal((cfg.features, cfg.features)) / np.sqrt(cfg.features)
    x = rng.standard_normal((batch_size, cfg.features)).astype(np.float32)
    return {"x": x, "y": np.tanh(x @ teacher).astype(np.float32)}


def _mlp_flops(cfg: MLPConfig, b: BatchConfig) -> float:
    return 3 * 2 * 2 * cfg.features * cfg.hidden  # two F·H matmuls, 2 FLOPs/MAC, bwd = 2 x fwd


# ----------------------------------------------------------------------------------------
# vam / acvs: batches of data_pipeline.fields
# ----------------------------------------------------------------------------------------


def _geometry(cfg: VAMConfig | ACVSConfig) -> dict:
    """Frames / horizon / dims of a fields batch that the model config fixes."""
    common = {
        "frames": cfg.num_frames,
        "n_context": cfg.n_context,
        "channels": cfg.video.in_channels,
        "text_dim": cfg.video.text_dim,
    }
    if isinstance(cfg, VAMConfig):
        return dict(
            common, state_dim=cfg.action.state_dim, action_horizon=cfg.action.horizon, action_dim=cfg.action.action_dim
        )
    return dict(common, state_dim=STATE_DIM, action_horizon=cfg.action_horizon, action_dim=cfg.action_dim)


def _fields_shapes(cfg: VAMConfig | ACVSConfig, b: BatchConfig, batch_size: int) -> dict:
    g = _geometry(cfg)
    return fields.batch_shapes(
        batch=batch_size,
        frames=g["frames"],
        height=b.latent_height,
        width=b.latent_width,
        views=b.views,
        channels=g["channels"],
        text_len=b.text_len,
        text_dim=g["text_dim"],
        state_dim=g["state_dim"],
        action_horizon=g["action_horizon"],
        action_dim=g["action_dim"],
    )


def _fields_synthetic(cfg: VAMConfig | ACVSConfig, b: BatchConfig, rng: np.random.Generator, batch_size: int) -> dict:
    """Random latents/text/actions/state/rewards; sample i comes from source i mod 4 with the
    supervision masks of data_pipeline.masks (every view, dim and label present)."""
    g = _geometry(cfg)
    shapes = _fields_shapes(cfg, b, batch_size)
    out = {k: rng.standard_normal(shapes[k]).astype(np.float32) for k in ("latents", "text", "state", "actions")}
    out["rewards"] = rng.uniform(-1, 1, shapes["rewards"]).astype(np.float32)
    out["text_mask"] = np.ones(shapes["text_mask"], np.float32)
    out["source"] = (np.arange(batch_size) % len(fields.SOURCES)).astype(np.int32)
    out["embodiment"] = np.zeros(batch_size, np.int32)
    out["sample_id"] = fields.sample_ids(0, np.arange(batch_size))  # SyntheticSource sets the batch index
    H, A, S = g["action_horizon"], g["action_dim"], g["state_dim"]
    masks = [
        supervision_masks(
            fields.SOURCES[s],
            n_context=g["n_context"],
            num_frames=g["frames"],
            view_present=np.ones(b.views),
            state_present=np.ones(S),
            action_observed=np.ones((H, A)),
            reward_labelled=np.ones(H),
            umi_action_slots=np.arange(A) < max(A // 2, 1),
            umi_state_slots=np.arange(S) < max(S // 2, 1),
        )
        for s in out["source"]
    ]
    for k in masks[0]:
        out[k] = np.stack([m[k] for m in masks])
    return out


def _video_tokens(cfg: VAMConfig | ACVSConfig, b: BatchConfig) -> int:
    pt, ph, pw = cfg.video.patch_size
    return (cfg.num_frames // pt) * (b.latent_height // ph) * (b.views * b.latent_width // pw)


def _vam_flops(cfg: VAMConfig, b: BatchConfig) -> float:
    return 3 * vam.forward_flops(cfg, _video_tokens(cfg, b), b.text_len + 1)


def _acvs_flops(cfg: ACVSConfig, b: BatchConfig) -> float:
    """The Wan backbone's FLOPs; ψ_D/ψ_6D and the reward head (< 2% at 5B) are not counted."""
    return 3 * wan.forward_flops(cfg.video, _video_tokens(cfg, b), b.text_len + 1)


KINDS: dict[str, ModelKind] = {
    k.name: k
    for k in (
        ModelKind(
            "mlp",
            MLPConfig,
            mlp.init_boxed,
            loss=losses.mlp_regression_loss,
            batch_shapes=_mlp_shapes,
            synthetic_batch=_mlp_synthetic,
            tokens_per_sample=lambda cfg, b: 1,
            train_flops_per_sample=_mlp_flops,
        ),
        ModelKind("wan", WanConfig, wan.init_boxed),
        ModelKind("vae", VAEConfig, vae.init_boxed),
        ModelKind(
            "vam",
            VAMConfig,
            vam.init_boxed,
            loss=losses.vam_loss,
            batch_shapes=_fields_shapes,
            synthetic_batch=_fields_synthetic,
            tokens_per_sample=lambda cfg, b: _video_tokens(cfg, b) + cfg.action.horizon + 1,
            train_flops_per_sample=_vam_flops,
        ),
        ModelKind(
            "acvs",
            ACVSConfig,
            acvs.init_boxed,
            loss=losses.acvs_loss,
            batch_shapes=_fields_shapes,
            synthetic_batch=_fields_synthetic,
            tokens_per_sample=lambda cfg, b: _video_tokens(cfg, b) + cfg.action_horizon,
            train_flops_per_sample=_acvs_flops,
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
