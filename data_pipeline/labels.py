"""Dense reward labels from subtask segments (paper §5.3, DESIGN.md §5).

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
c = `failure_value` (default 1.0).
"""

from __future__ import annotations

import numpy as np

from data_pipeline.schema import Episode, SchemaError, Segment

GAMMA = 0.98
FAILURE_VALUE = 1.0


def dense_rewards(
    segments: list[Segment],
    num_steps: int,
    outcome: str = "unknown",
    *,
    gamma: float = GAMMA,
    failure_value: float = FAILURE_VALUE,
) -> tuple[np.ndarray, np.ndarray]:
    """(rewards [T] float32, reward_mask [T] float32) from the segments (formula above)."""
    if not 0.0 < gamma <= 1.0:
        raise ValueError(f"gamma must be in (0, 1], got {gamma}")
    if failure_value <= 0:
        raise ValueError(f"failure_value must be > 0, got {failure_value}")
    rewards = np.zeros(num_steps, np.float64)
    mask = np.zeros(num_steps, np.float32)
    if not segments:
        if outcome == "unknown" or num_steps == 0:
            return rewards.astype(np.float32), mask
        segments = [Segment("episode", 0, num_steps, 1.0, outcome == "success")]
    baseline = 0.0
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


def label_episode(ep: Episode, **kw) -> Episode:
    """Fill ep.rewards / ep.reward_mask in place (and return ep)."""
    ep.rewards, ep.reward_mask = dense_rewards(ep.segments, ep.num_steps, ep.outcome, **kw)
    return ep
