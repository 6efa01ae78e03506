"""What is trained: kind -> (model module, loss function, config class, batch layout).

The train step, the loop, `tau0 plan` and the checkpoints are the same code for every kind;
a task only says which model and loss to use and what a batch looks like. Add a kind by
adding one entry to `TASKS`. `b` below is the experiment's `BatchConfig`.

    loss(model_cfg, params, batch: dict, rng) -> (loss scalar, metrics dict[str, scalar])
    batch_shapes(model_cfg, b, batch_size) -> {field: shape}        (float32 but fields.INT_FIELDS)
    synthetic_batch(model_cfg, b, np_rng, batch_size) -> {field: np.ndarray}   deterministic in np_rng
    tokens_per_sample(model_cfg, b) -> int          the throughput unit (video + action tokens)
    train_flops_per_sample(model_cfg, b) -> float   analytic model FLOPs of fwd + bwd (3 x fwd)
"""

from __future__ import annotations

import dataclasses
import importlib
from typing import Any, Callable

import jax
import jax.numpy as jnp
import numpy as np

from data_pipeline import fields


@dataclasses.dataclass(frozen=True)
class Task:
    kind: str
    model_module: str
    loss_path: str  # "module:function"
    config_path: str  # "module:Class"
    batch_shapes: Callable[[Any, Any, int], dict]
    synthetic_batch: Callable[[Any, Any, np.random.Generator, int], dict]
    tokens_per_sample: Callable[[Any, Any], int]
    train_flops_per_sample: Callable[[Any, Any], float]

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

    def batch_spec(self, cfg: Any, b: Any, batch_size: int) -> dict:
        """Abstract batch: {field: ShapeDtypeStruct}."""
        return {k: jax.ShapeDtypeStruct(s, jnp.int32 if k in fields.INT_FIELDS else jnp.float32)
                for k, s in self.batch_shapes(cfg, b, batch_size).items()}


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


def _mlp_shapes(cfg, b, batch_size: int) -> dict:
    return {"x": (batch_size, cfg.features), "y": (batch_size, cfg.features)}


def _mlp_synthetic(cfg, b, rng: np.random.Generator, batch_size: int) -> dict:
    teacher = np.random.default_rng(1234).standard_normal((cfg.features, cfg.features)) / np.sqrt(cfg.features)
    x = rng.standard_normal((batch_size, cfg.features)).astype(np.float32)
    return {"x": x, "y": np.tanh(x @ teacher).astype(np.float32)}


def _mlp_flops(cfg, b) -> float:
    return 3 * 2 * 2 * cfg.features * cfg.hidden  # two F·H matmuls, 2 FLOPs/MAC, bwd = 2 x fwd


# ----------------------------------------------------------------------------------------
# vam / acvs: batches of data_pipeline.fields
# ----------------------------------------------------------------------------------------


def _geometry(kind: str, cfg) -> dict:
    """Frames / horizon / dims of a fields batch that the model config fixes."""
    from data_pipeline.schema import STATE_DIM

    if kind == "vam":
        return dict(frames=cfg.num_frames, n_context=cfg.n_context, channels=cfg.video.in_channels,
                    text_dim=cfg.video.text_dim, state_dim=cfg.action.state_dim,
                    action_horizon=cfg.action.horizon, action_dim=cfg.action.action_dim)
    return dict(frames=cfg.num_frames, n_context=cfg.n_context, channels=cfg.video.in_channels,
                text_dim=cfg.video.text_dim, state_dim=STATE_DIM, action_horizon=cfg.action_horizon,
                action_dim=cfg.action_dim)


def _fields_shapes(kind: str):
    def shapes(cfg, b, batch_size: int) -> dict:
        g = _geometry(kind, cfg)
        return fields.batch_shapes(batch=batch_size, frames=g["frames"], height=b.latent_height,
                                   width=b.latent_width, views=b.views, channels=g["channels"],
                                   text_len=b.text_len, text_dim=g["text_dim"], state_dim=g["state_dim"],
                                   action_horizon=g["action_horizon"], action_dim=g["action_dim"])

    return shapes


def _fields_synthetic(kind: str):
    """Random latents/text/actions/state/rewards; sample i comes from source i mod 4 with the
    supervision masks of data_pipeline.masks (every view, dim and label present)."""
    from data_pipeline.masks import supervision_masks

    def synthetic(cfg, b, rng: np.random.Generator, batch_size: int) -> dict:
        g = _geometry(kind, cfg)
        shapes = _fields_shapes(kind)(cfg, b, batch_size)
        out = {k: rng.standard_normal(shapes[k]).astype(np.float32)
               for k in ("latents", "text", "state", "actions")}
        out["rewards"] = rng.uniform(-1, 1, shapes["rewards"]).astype(np.float32)
        out["text_mask"] = np.ones(shapes["text_mask"], np.float32)
        out["source"] = (np.arange(batch_size) % len(fields.SOURCES)).astype(np.int32)
        out["embodiment"] = np.zeros(batch_size, np.int32)
        H, A, S = g["action_horizon"], g["action_dim"], g["state_dim"]
        masks = [supervision_masks(fields.SOURCES[s], n_context=g["n_context"], num_frames=g["frames"],
                                   view_present=np.ones(b.views), state_present=np.ones(S),
                                   action_observed=np.ones((H, A)), reward_labelled=np.ones(H),
                                   umi_action_slots=np.arange(A) < max(A // 2, 1),
                                   umi_state_slots=np.arange(S) < max(S // 2, 1))
                 for s in out["source"]]
        for k in masks[0]:
            out[k] = np.stack([m[k] for m in masks])
        return out

    return synthetic


def _video_tokens(cfg, b) -> int:
    pt, ph, pw = cfg.video.patch_size
    return (cfg.num_frames // pt) * (b.latent_height // ph) * (b.views * b.latent_width // pw)


def _vam_flops(cfg, b) -> float:
    from tau0_jax.models import vam

    return 3 * vam.forward_flops(cfg, _video_tokens(cfg, b), b.text_len + 1)


def _acvs_flops(cfg, b) -> float:
    """The Wan backbone's FLOPs; ψ_D/ψ_6D and the reward head (< 2% at 5B) are not counted."""
    from tau0_jax.models import acvs, wan

    if hasattr(acvs, "forward_flops"):
        return 3 * acvs.forward_flops(cfg, _video_tokens(cfg, b), b.text_len + 1)
    return 3 * wan.forward_flops(cfg.video, _video_tokens(cfg, b), b.text_len + 1)


TASKS: dict[str, Task] = {
    "mlp": Task(
        kind="mlp", model_module="tau0_jax.models.mlp", loss_path="tau0_jax.train.tasks:mlp_regression_loss",
        config_path="tau0_jax.models.mlp:MLPConfig", batch_shapes=_mlp_shapes, synthetic_batch=_mlp_synthetic,
        tokens_per_sample=lambda cfg, b: 1, train_flops_per_sample=_mlp_flops),
    "vam": Task(
        kind="vam", model_module="tau0_jax.models.vam", loss_path="tau0_jax.losses:vam_loss",
        config_path="tau0_jax.configs:VAMConfig", batch_shapes=_fields_shapes("vam"),
        synthetic_batch=_fields_synthetic("vam"),
        tokens_per_sample=lambda cfg, b: _video_tokens(cfg, b) + cfg.action.horizon + 1,
        train_flops_per_sample=_vam_flops),
    "acvs": Task(
        kind="acvs", model_module="tau0_jax.models.acvs", loss_path="tau0_jax.losses:acvs_loss",
        config_path="tau0_jax.configs:ACVSConfig", batch_shapes=_fields_shapes("acvs"),
        synthetic_batch=_fields_synthetic("acvs"),
        tokens_per_sample=lambda cfg, b: _video_tokens(cfg, b) + cfg.action_horizon,
        train_flops_per_sample=_acvs_flops),
}


def get(kind: str) -> Task:
    if kind not in TASKS:
        raise KeyError(f"unknown training kind {kind!r}; known: {', '.join(sorted(TASKS))}")
    return TASKS[kind]
