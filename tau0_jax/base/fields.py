"""The training sample schema: every field the loader emits and the models/losses consume.

This is the one contract between `data_pipeline.loader` and `tau0_jax.train` /
`tau0_jax.tasks.losses`. The masks follow the source rules of `tau0_jax.base.masks` (docs/data.md
"Supervision masks per source"); the time geometry of latents/actions/rewards is
`tau0_jax.configs.WindowGeometry`. A batch is a dict of arrays with a leading batch dim B.
Masks are float32 weights in [0, 1] (a UMI action mask may carry a down-weight < 1); a loss
term is the mask-weighted mean over its mask, and zero when the mask is empty (never NaN).

Canvas latents: each camera view is VAE-encoded separately and the V views are concatenated
along W, so `latents` is `[B, T, H, V*W, C]` (docs/design.md "Multi-view canvas"). The first
`n_context` latent frames are clean context (memory frames + the current observation); the
rest are the `H_v` future frames. A missing view is zeros with `view_mask = 0`.

| field            | shape             | dtype   | meaning                                                            |
|------------------|-------------------|---------|--------------------------------------------------------------------|
| latents          | [B, T, H, V*W, C] | float32 | canvas latents, context frames first                               |
| view_mask        | [B, V]            | float32 | 1 where the camera view exists                                     |
| video_mask       | [B, T, V]         | float32 | loss weight per latent frame and view; 0 on context, missing views |
| text             | [B, L, D_text]    | float32 | instruction embedding, zero-padded to L                            |
| text_mask        | [B, L]            | float32 | 1 on real text tokens                                              |
| state            | [B, S]            | float32 | normalised robot state (zeros where absent)                        |
| state_mask       | [B, S]            | float32 | 1 on state dims this embodiment provides                           |
| actions          | [B, H_a, A]       | float32 | normalised action chunk (zeros where absent)                       |
| action_mask      | [B, H_a, A]       | float32 | 1 where the action value is observed (ACVS input validity)         |
| action_loss_mask | [B, H_a, A]       | float32 | VAM imitation weight: 0 for ego and failure, UMI only on its slots |
| rewards          | [B, H_a]          | float32 | dense reward labels (paper §5.3)                                   |
| reward_mask      | [B, H_a]          | float32 | 1 where a reward label exists                                      |
| source           | [B]               | int32   | index into SOURCES                                                 |
| embodiment       | [B]               | int32   | index into the embodiment table of the schema                      |
| sample_id        | [B, 2]            | int32   | (global batch index, position in the global batch): the sample's   |
|                  |                   |         | place in the run's sample stream (see below)                       |

`sample_id` keys each sample's training randomness (`tau0_jax.tasks.losses.sample_keys`: noise
and flow times are `fold_in(step key, sample_id)`), so the draws of a sample do not depend
on how many processes assemble the batch or how micro-batches split it. Batch b of a run
holds the mixture positions b·B_global … (b+1)·B_global − 1; sample_id is (b, position −
b·B_global), two int32 words so neither overflows before 2^31 steps or a 2^31-sample
batch. The loader and `tau0_jax.train.data.SyntheticSource` write it; a batch without it
(hand-made batches, old inputs) is still accepted by `check_batch` and the losses fall back
to the sample's index in the array (documented there), but the train step requires it.

Extra field of `data_pipeline.loader` batches (not in ALL_FIELDS; models ignore it):
`window` [B, 4] int32 = (source id, shard set, episode index in the set, current latent),
the provenance of each sample for debugging and per-episode metrics.
"""

from __future__ import annotations

import numpy as np

SOURCES: tuple[str, ...] = ("robot", "umi", "ego", "failure")
SOURCE_ID = {name: i for i, name in enumerate(SOURCES)}

FLOAT_FIELDS = (
    "latents",
    "view_mask",
    "video_mask",
    "text",
    "text_mask",
    "state",
    "state_mask",
    "actions",
    "action_mask",
    "action_loss_mask",
    "rewards",
    "reward_mask",
)
INT_FIELDS = ("source", "embodiment", "sample_id")
ALL_FIELDS = FLOAT_FIELDS + INT_FIELDS
OPTIONAL_FIELDS = ("sample_id",)  # only training needs it (see the module docstring)


def sample_ids(batch_index: int, positions) -> np.ndarray:
    """[n, 2] int32 sample ids (batch_index, position) for positions [n] of global batch `batch_index`."""
    positions = np.asarray(positions, np.int64)
    if not 0 <= batch_index < 2**31 or (positions.size and not (0 <= positions.min() and positions.max() < 2**31)):
        raise ValueError(f"sample id ({batch_index}, {positions}) does not fit two int32 words")
    return np.stack([np.full(positions.shape, batch_index, np.int64), positions], axis=-1).astype(np.int32)


def batch_shapes(
    *,
    batch: int,
    frames: int,
    height: int,
    width: int,
    views: int,
    channels: int,
    text_len: int,
    text_dim: int,
    state_dim: int,
    action_horizon: int,
    action_dim: int,
) -> dict[str, tuple[int, ...]]:
    """Shapes of every field for a batch of `batch` samples (width is per view)."""
    B, T, V = batch, frames, views
    return {
        "latents": (B, T, height, V * width, channels),
        "view_mask": (B, V),
        "video_mask": (B, T, V),
        "text": (B, text_len, text_dim),
        "text_mask": (B, text_len),
        "state": (B, state_dim),
        "state_mask": (B, state_dim),
        "actions": (B, action_horizon, action_dim),
        "action_mask": (B, action_horizon, action_dim),
        "action_loss_mask": (B, action_horizon, action_dim),
        "rewards": (B, action_horizon),
        "reward_mask": (B, action_horizon),
        "source": (B,),
        "embodiment": (B,),
        "sample_id": (B, 2),
    }


def check_batch(batch: dict, expected: dict[str, tuple[int, ...]] | None = None) -> None:
    """Raise a ValueError naming the field when a batch is missing a field or mis-shaped."""
    missing = [k for k in ALL_FIELDS if k not in batch and k not in OPTIONAL_FIELDS]
    if missing:
        raise ValueError(f"batch is missing fields {missing}")
    if expected is not None:
        bad = {k: (tuple(batch[k].shape), v) for k, v in expected.items() if k in batch and tuple(batch[k].shape) != v}
        if bad:
            raise ValueError(
                "batch fields with wrong shapes (got, expected): "
                + ", ".join(f"{k}: {g} vs {e}" for k, (g, e) in bad.items())
            )
