"""Candidate scores per context as a PNG bar chart (matplotlib, Agg backend: no display).

    plot_scores(table, path, *, column="rcs_score", max_contexts=8) -> Path

`table`: the scored table (`tau0_jax.inference.score_output.read_table(...)`, a pyarrow Table, or
its `to_pydict()`), one row per candidate. One panel per context, one bar per candidate,
coloured by candidate kind (logged / sampled / perturbed / given); the best bar is outlined.
"""

from __future__ import annotations

import os
from pathlib import Path

import numpy as np

__all__ = ["KIND_COLORS", "plot_scores"]

KIND_COLORS = {"logged": "#2b7bba", "sampled": "#f28e2b", "perturbed": "#9c9c9c", "given": "#59a14f"}


def plot_scores(table, path: str | os.PathLike, *, column: str = "rcs_score", max_contexts: int = 8) -> Path:
    # matplotlib loads only when a plot is drawn, and its Agg backend must be chosen before pyplot loads
    import matplotlib

    matplotlib.use("Agg")
    # pyplot only now, after the backend is chosen
    import matplotlib.pyplot as plt
    from matplotlib.patches import Rectangle

    cols = table.to_pydict() if hasattr(table, "to_pydict") else dict(table)
    for k in ("context_id", "candidate_id", column):
        if k not in cols:
            raise ValueError(f"plot_scores: the table has no column {k!r} (columns: {sorted(cols)})")
    ctx = np.asarray(cols["context_id"])
    cand = np.asarray(cols["candidate_id"])
    vals = np.asarray(cols[column], np.float64)
    kinds = np.asarray(cols.get("candidate_kind", ["given"] * len(ctx)))
    ids = list(dict.fromkeys(ctx.tolist()))[:max_contexts]
    if not ids:
        raise ValueError("plot_scores: the table is empty")
    cols_n = min(4, len(ids))
    rows_n = -(-len(ids) // cols_n)
    fig, axes = plt.subplots(rows_n, cols_n, figsize=(3.2 * cols_n, 2.6 * rows_n), squeeze=False)
    for ax, cid in zip(axes.flat, ids, strict=False):  # the grid may have more cells than contexts
        sel = np.flatnonzero(ctx == cid)
        sel = sel[np.argsort(cand[sel])]
        bars = ax.bar(cand[sel], vals[sel], color=[KIND_COLORS.get(k, "#59a14f") for k in kinds[sel]])
        bars[int(np.argmax(vals[sel]))].set_edgecolor("black")
        bars[int(np.argmax(vals[sel]))].set_linewidth(2.0)
        ax.set_title(f"context {cid}", fontsize=9)
        ax.set_xlabel("candidate", fontsize=8)
        ax.set_ylabel(column, fontsize=8)
        ax.tick_params(labelsize=7)
    for ax in list(axes.flat)[len(ids) :]:
        ax.axis("off")
    handles = [Rectangle((0, 0), 1, 1, color=c) for k, c in KIND_COLORS.items() if k in set(kinds.tolist())]
    labels = [k for k in KIND_COLORS if k in set(kinds.tolist())]
    if handles:
        fig.legend(handles, labels, loc="upper right", fontsize=8)
    return save_png(fig, path)


def save_png(fig, path: str | os.PathLike) -> Path:
    """tight_layout, write `path` (parents made) as a 100-dpi PNG, close the figure."""
    import matplotlib.pyplot as plt  # the caller chose the backend before making `fig`

    fig.tight_layout()
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    fig.savefig(path, format="png", dpi=100)
    plt.close(fig)
    return path
