"""Per-embodiment normalisation statistics of actions and state (format: data_pipeline.shards).

For each embodiment and each of the 37 dims, over the control steps where the mask is 1:
mean and std are exact (float64 running sums); q01/q99 are the 1st/99th percentiles of a
uniform "bottom-k" row sample (each row gets a deterministic pseudo-random key from its
episode id and step; the k rows with the smallest keys are kept), which is exact while an
embodiment has at most `max_rows` steps and mergeable across machines otherwise.

Non-finite values (a NaN joint reading, an inf action) are left out of every statistic, as
if masked, and counted (`nonfinite`; `nonfinite_values` is the rule, `describe_nonfinite`
names them per episode for the build summary); statistics that still come out non-finite
(values so large that their squares overflow) are refused with `StatsError`, never written.
"""

from __future__ import annotations

import hashlib
from collections.abc import Iterable

import numpy as np

from tau0_jax.base.schema import ACTION_DIM, DIM_NAMES, SCHEMA_VERSION, Episode

MAX_ROWS = 200_000


class StatsError(ValueError):
    """Statistics that cannot be written (non-finite); the message names embodiment and dims."""


def nonfinite_values(values: np.ndarray, mask: np.ndarray) -> np.ndarray:
    """[T, D] bool: the present values (mask > 0) that are NaN or inf, which every statistic
    leaves out and `nonfinite` counts."""
    return (mask > 0) & ~np.isfinite(values)


def describe_nonfinite(ep: Episode) -> str | None:
    """The values of an episode that the statistics leave out as non-finite, per stream, e.g.
    `state: 3 NaN/inf value(s) at 2 control step(s) in left_ee_pos[0]`; None when there are none."""
    parts = []
    for stream, values, mask in (("state", ep.state, ep.state_mask), ("action", ep.actions, ep.action_mask)):
        bad = nonfinite_values(values, mask)
        if bad.any():
            dims = ", ".join(DIM_NAMES[d] for d in np.flatnonzero(bad.any(0)))
            parts.append(
                f"{stream}: {int(bad.sum())} NaN/inf value(s) at {int(bad.any(1).sum())} control step(s) in {dims}"
            )
    return "; ".join(parts) or None


def _row_keys(episode_id: str, n: int) -> np.ndarray:
    seed = int.from_bytes(hashlib.sha256(episode_id.encode()).digest()[:8], "little")
    return np.random.default_rng(seed).random(n)


class _Accumulator:
    def __init__(self, max_rows: int):
        self.max_rows = max_rows
        self.count = np.zeros(ACTION_DIM, np.float64)
        self.sum = np.zeros(ACTION_DIM, np.float64)
        self.sumsq = np.zeros(ACTION_DIM, np.float64)
        self.keys = np.zeros(0)
        self.rows = np.zeros((0, ACTION_DIM))
        self.row_masks = np.zeros((0, ACTION_DIM), bool)
        self.nonfinite = np.zeros(ACTION_DIM, np.int64)  # present values left out as NaN / inf

    def add(self, values: np.ndarray, mask: np.ndarray, keys: np.ndarray) -> None:
        bad = nonfinite_values(values, mask)
        self.nonfinite += bad.sum(0)
        m = (mask > 0) & ~bad
        v = np.where(m, values.astype(np.float64), 0.0)
        self.count += m.sum(0)
        self.sum += v.sum(0)
        self.sumsq += (v * v).sum(0)
        keep = m.any(1)
        self.keys = np.concatenate([self.keys, keys[keep]])
        self.rows = np.concatenate([self.rows, v[keep]])
        self.row_masks = np.concatenate([self.row_masks, m[keep]])
        if self.keys.shape[0] > 2 * self.max_rows:
            self._trim()

    def _trim(self) -> None:
        order = np.argsort(self.keys, kind="stable")[: self.max_rows]
        self.keys, self.rows, self.row_masks = self.keys[order], self.rows[order], self.row_masks[order]

    def result(self) -> dict:
        self._trim()
        n = np.maximum(self.count, 1)
        mean = self.sum / n
        std = np.sqrt(np.maximum(self.sumsq / n - mean**2, 0.0))
        q01, q99 = np.zeros(ACTION_DIM), np.zeros(ACTION_DIM)
        for d in range(ACTION_DIM):
            vals = self.rows[self.row_masks[:, d], d]
            if vals.size:
                q01[d], q99[d] = np.quantile(vals, [0.01, 0.99])
        empty = self.count == 0
        mean[empty], std[empty] = 0.0, 1.0
        return {
            "mean": mean.tolist(),
            "std": std.tolist(),
            "q01": q01.tolist(),
            "q99": q99.tolist(),
            "count": self.count.astype(int).tolist(),
            "nonfinite": self.nonfinite.astype(int).tolist(),
        }


def compute_stats(episodes: Iterable[Episode], max_rows: int = MAX_ROWS) -> dict:
    """The stats.json dict over `episodes` (only their control arrays are read)."""
    # overflow shows up as a non-finite statistic, which check_finite names: no warnings
    with np.errstate(over="ignore", invalid="ignore"):
        out = _accumulate(episodes, max_rows)
    check_finite(out)
    return out


def _accumulate(episodes: Iterable[Episode], max_rows: int) -> dict:
    acc: dict[str, dict[str, _Accumulator]] = {}
    for ep in episodes:
        a = acc.setdefault(ep.embodiment, {"action": _Accumulator(max_rows), "state": _Accumulator(max_rows)})
        keys = _row_keys(ep.episode_id, ep.num_steps)
        a["action"].add(ep.actions, ep.action_mask, keys)
        a["state"].add(ep.state, ep.state_mask, keys)
    return {
        "schema_version": SCHEMA_VERSION,
        "dim_names": list(DIM_NAMES),
        "embodiments": {name: {k: v.result() for k, v in d.items()} for name, d in sorted(acc.items())},
    }


def check_finite(stats: dict) -> None:
    """Raise StatsError naming every embodiment / stream / statistic / dim that is not finite."""
    bad = [
        f"{name}.{stream}.{key}[{DIM_NAMES[d]}]={value}"
        for name, streams in stats["embodiments"].items()
        for stream, table in streams.items()
        for key in ("mean", "std", "q01", "q99")
        for d, value in enumerate(table[key])
        if not np.isfinite(value)
    ]
    if bad:
        raise StatsError(f"non-finite normalisation statistics (not written): {', '.join(bad[:12])}")
