"""Per-sample supervision masks: which inputs are observed and which losses are active.

The source rules (paper §3, "unified supervision"; docs/data.md "Supervision masks per source"), as one table:

| source  | video loss | action input (ACVS) | action target (VAM)         | state input | reward loss     |
|---------|------------|---------------------|-----------------------------|-------------|-----------------|
| robot   | yes        | observed dims       | observed dims               | yes         | where labelled  |
| umi     | yes        | EE pose + gripper   | EE pose + gripper, x weight | EE + gripper| no              |
| ego     | yes        | no                  | no                          | no          | no              |
| failure | yes        | observed dims       | never                       | yes         | where labelled  |

"Observed" is what the episode itself provides (the per-dimension masks stored in the
shard, which cover only the slots its embodiment maps onto); a rule can only switch
supervision off, never invent it. The video loss is on future latent frames of present
views only; context frames (memory + current) are clean inputs. A UMI action target may be
down-weighted (`umi_action_weight` in (0, 1]); masks are float32 weights for that reason.
Values under a zero mask are zeroed by `zero_unmasked`, so a missing view / dim is zeros
with mask 0 whatever the shard holds there.
"""

from __future__ import annotations

import dataclasses

import numpy as np

from tau0_jax.base.fields import SOURCES

__all__ = ["SOURCE_RULES", "SourceRule", "supervision_masks", "zero_unmasked"]


@dataclasses.dataclass(frozen=True)
class SourceRule:
    """What one data source supervises (see the module table)."""

    video: bool
    action_input: bool
    action_target: bool
    state: bool
    reward: bool
    device_slots_only: bool = False  # restrict actions/state to the device's slots (UMI)


SOURCE_RULES: dict[str, SourceRule] = {
    "robot": SourceRule(video=True, action_input=True, action_target=True, state=True, reward=True),
    "umi": SourceRule(
        video=True, action_input=True, action_target=True, state=True, reward=False, device_slots_only=True
    ),
    "ego": SourceRule(video=True, action_input=False, action_target=False, state=False, reward=False),
    "failure": SourceRule(video=True, action_input=True, action_target=False, state=True, reward=True),
}
assert tuple(SOURCE_RULES) == SOURCES, "SOURCE_RULES must list fields.SOURCES in order"


def supervision_masks(
    source: str,
    *,
    n_context: int,
    num_frames: int,
    view_present: np.ndarray,
    state_present: np.ndarray,
    action_observed: np.ndarray,
    reward_labelled: np.ndarray,
    umi_action_slots: np.ndarray,
    umi_state_slots: np.ndarray,
    umi_action_weight: float = 1.0,
) -> dict[str, np.ndarray]:
    """The mask fields of fields.py for one sample.

    Args (shapes of one sample):
      view_present [V], state_present [S], action_observed [H_a, A], reward_labelled [H_a]:
        what the episode window provides (bool or 0/1).
      umi_action_slots [A], umi_state_slots [S]: the unified-vector dims a UMI device
        provides (end-effector pose + gripper), from the action-space schema.
    Returns float32 arrays: view_mask [V], video_mask [T, V], state_mask [S],
      action_mask [H_a, A], action_loss_mask [H_a, A], reward_mask [H_a].
    """
    if source not in SOURCE_RULES:
        raise ValueError(f"unknown source {source!r}; expected one of {SOURCES}")
    if not 0.0 < umi_action_weight <= 1.0:
        raise ValueError(f"umi_action_weight must be in (0, 1], got {umi_action_weight}")
    rule = SOURCE_RULES[source]
    f32 = np.float32
    view_mask = np.asarray(view_present, bool).astype(f32)
    future = (np.arange(num_frames) >= n_context).astype(f32)
    video_mask = future[:, None] * view_mask[None, :] * f32(rule.video)  # [T, V]

    action_obs = np.asarray(action_observed, bool)
    state_obs = np.asarray(state_present, bool)
    if rule.device_slots_only:
        action_obs = action_obs & np.asarray(umi_action_slots, bool)[None, :]
        state_obs = state_obs & np.asarray(umi_state_slots, bool)
    action_mask = action_obs.astype(f32) * f32(rule.action_input)
    target_weight = umi_action_weight if source == "umi" else 1.0
    action_loss_mask = action_obs.astype(f32) * f32(rule.action_target) * f32(target_weight)
    state_mask = state_obs.astype(f32) * f32(rule.state)
    reward_mask = np.asarray(reward_labelled, bool).astype(f32) * f32(rule.reward)
    return {
        "view_mask": view_mask,
        "video_mask": video_mask,
        "state_mask": state_mask,
        "action_mask": action_mask,
        "action_loss_mask": action_loss_mask,
        "reward_mask": reward_mask,
    }


def zero_unmasked(sample: dict[str, np.ndarray], views: int) -> dict[str, np.ndarray]:
    """Zero every value whose mask is 0 (NaN-safe); returns the sample with new arrays.

    actions under action_mask (ACVS input validity: a UMI chunk keeps only its slots),
    state under state_mask, rewards under reward_mask, and the canvas columns of missing
    views in latents [T, H, V*W, C] under view_mask."""
    for value, mask in (("actions", "action_mask"), ("state", "state_mask"), ("rewards", "reward_mask")):
        sample[value] = np.where(sample[mask] > 0, sample[value], 0).astype(np.float32)  # NaN-safe
    lat = sample["latents"]
    width = lat.shape[2] // views
    col = np.repeat(sample["view_mask"] > 0, width)  # [V*W]
    sample["latents"] = np.where(col[None, None, :, None], lat, 0).astype(np.float32)
    return sample
