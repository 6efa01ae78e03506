"""Dense reward labels from subtask segments (paper §5.3, docs/data.md "Reward labels").

A task is split into subtask segments k = 1..K, each a half-open control-step range
[s_k, e_k) with a progress breakpoint p_k in [0, 1] (the task progress once the segment has
succeeded) and a success flag. Let b_k be the progress before segment k: b_1 = 0 and
b_{k+1} = p_k if segment k succeeded, else b_k (a failure does not advance progress).

Successful segment k (Monte-Carlo propagation of the subtask's terminal reward): the
increment Δ_k = p_k − b_k is "received" at the segment's last step e_k − 1, and the label
at step t ∈ [s_k, e_k) is the baseline plus its discounted return

    r_t = b_k + γ^(e_k − 1 − t) · Δ_k ,

so the label rises towards the segment's end value and equals p_k at its last step. A
single-step segment therefore gets r = p_k.

Failed segment k: r_t = −c for every t ∈ [s_k, e_k) (c = `failure_value` > 0), including a
failure in the first segment.

Steps covered by no segment get reward_mask 0. An episode with no segments but a known
outcome is one segment over the whole episode (progress 1 on success, failed otherwise);
an episode with no segments and outcome "unknown" has no labels: reward_mask is all 0.

Parameters: γ = `gamma` per control step (default 0.98, i.e. a ~1.7 s horizon at 30 Hz),
c = `failure_value` (default 1.0), b_1 = `baseline` (the progress before the first
segment, default 0).

The label shape is a loader setting (`tau0_jax.configs.RewardLabelConfig`, in
`LoaderConfig.rewards`): the loader recomputes the labels of every window from the segments
the shards store (`labels_for`), with the discount given per second,
γ = discount_per_second^(1 / control_hz), so one shape means the same horizon at every
control rate and changing it needs no rebuild. The `rewards` arrays the build writes into
the shards are the default shape's labels, kept for inspection.
"""

from __future__ import annotations

import numpy as np

from tau0_jax.base.schema import Episode, SchemaError, Segment

GAMMA = 0.98
FAILURE_VALUE = 1.0
DISCOUNT_PER_SECOND = GAMMA**30  # the default shape: γ = 0.98 per step at 30 Hz (0.545 per second)


def dense_rewards(
    segments: list[Segment],
    num_steps: int,
    outcome: str = "unknown",
    *,
    gamma: float = GAMMA,
    failure_value: float = FAILURE_VALUE,
    baseline: float = 0.0,
) -> tuple[np.ndarray, np.ndarray]:
    """(rewards [T] float32, reward_mask [T] float32) from the segments (formula above)."""
    if not 0.0 < gamma <= 1.0:
        raise ValueError(f"gamma must be in (0, 1], got {gamma}")
    if failure_value <= 0:
        raise ValueError(f"failure_value must be > 0, got {failure_value}")
    if not 0.0 <= baseline < 1.0:
        raise ValueError(f"baseline must be in [0, 1), got {baseline}")
    rewards = np.zeros(num_steps, np.float64)
    mask = np.zeros(num_steps, np.float32)
    if not segments:
        if outcome == "unknown" or num_steps == 0:
            return rewards.astype(np.float32), mask
        segments = [Segment("episode", 0, num_steps, 1.0, outcome == "success")]
    for seg in sorted(segments, key=lambda s: s.start):
        if not 0 <= seg.start < seg.end <= num_steps:
            raise SchemaError(f"segment {seg.name!r} [{seg.start}, {seg.end}) outside [0, {num_steps})")
        if mask[seg.start : seg.end].any():
            raise SchemaError(f"segment {seg.name!r} [{seg.start}, {seg.end}) overlaps an earlier segment")
        t = np.arange(seg.start, seg.end)
        if seg.success:
            rewards[t] = baseline + gamma ** (seg.end - 1 - t) * (seg.progress - baseline)
            baseline = seg.progress
        else:
            rewards[t] = -failure_value
        mask[t] = 1.0
    return rewards.astype(np.float32), mask


def step_discount(discount_per_second: float, control_hz: float) -> float:
    """γ per control step of a per-second discount: discount_per_second^(1 / control_hz)."""
    if not 0.0 < discount_per_second <= 1.0:
        raise ValueError(f"discount_per_second must be in (0, 1], got {discount_per_second}")
    if control_hz <= 0:
        raise ValueError(f"control_hz must be > 0, got {control_hz}")
    return float(discount_per_second ** (1.0 / control_hz))


def labels_for(
    ep: Episode,
    *,
    discount_per_second: float = DISCOUNT_PER_SECOND,
    failure_value: float = FAILURE_VALUE,
    baseline: float = 0.0,
) -> tuple[np.ndarray, np.ndarray]:
    """(rewards [T], reward_mask [T]) of an episode under one label shape (module docstring)."""
    gamma = step_discount(discount_per_second, ep.control_hz)
    return dense_rewards(
        ep.segments, ep.num_steps, ep.outcome, gamma=gamma, failure_value=failure_value, baseline=baseline
    )


def label_episode(ep: Episode, **kw) -> Episode:
    """Fill ep.rewards / ep.reward_mask in place (and return ep) with `labels_for`'s shape."""
    ep.rewards, ep.reward_mask = labels_for(ep, **kw)
    return ep
