"""Batch layouts of the trainable model kinds: the shapes of a batch and a deterministic
synthetic batch with those shapes (what `tau0 train` runs on with `data_source=synthetic`,
and what `tau0 plan` compiles against). `b` is the experiment's `BatchConfig`.

    mlp_shapes / fields_shapes(model_cfg, b, batch_size) -> {field: shape}
    mlp_synthetic / fields_synthetic(model_cfg, b, np_rng, batch_size) -> {field: np.ndarray}
"""

from __future__ import annotations

import numpy as np

from tau0_jax.base import fields
from tau0_jax.base.masks import supervision_masks
from tau0_jax.base.schema import STATE_DIM
from tau0_jax.configs import ACVSConfig, BatchConfig, MLPConfig, VAMConfig

__all__ = ["fields_shapes", "fields_synthetic", "mlp_shapes", "mlp_synthetic"]


# ----------------------------------------------------------------------------------------
# mlp: regression of a fixed nonlinear teacher, the smallest real training task
# ----------------------------------------------------------------------------------------


def mlp_shapes(cfg: MLPConfig, b: BatchConfig, batch_size: int) -> dict:
    return {"x": (batch_size, cfg.features), "y": (batch_size, cfg.features)}


def mlp_synthetic(cfg: MLPConfig, b: BatchConfig, rng: np.random.Generator, batch_size: int) -> dict:
    teacher = np.random.default_rng(1234).standard_normal((cfg.features, cfg.features)) / np.sqrt(cfg.features)
    x = rng.standard_normal((batch_size, cfg.features)).astype(np.float32)
    return {"x": x, "y": np.tanh(x @ teacher).astype(np.float32)}


# ----------------------------------------------------------------------------------------
# vam / acvs: batches of tau0_jax.base.fields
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


def fields_shapes(cfg: VAMConfig | ACVSConfig, b: BatchConfig, batch_size: int) -> dict:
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


def fields_synthetic(cfg: VAMConfig | ACVSConfig, b: BatchConfig, rng: np.random.Generator, batch_size: int) -> dict:
    """Random latents/text/actions/state/rewards; sample i comes from source i mod 4 with the
    supervision masks of tau0_jax.base.masks (every view, dim and label present)."""
    g = _geometry(cfg)
    shapes = fields_shapes(cfg, b, batch_size)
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
