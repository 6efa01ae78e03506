"""The scored table on disk: its Parquet parts, the `_score.json` resume record and, for an
input with outcomes, the scores' rank correlation with them.

`PATH.parquet` is a Parquet dataset directory: `part-<i>.parquet` holds contexts
[i·part_size, (i+1)·part_size), one row per candidate with columns context_id (int64),
candidate_id (int32), candidate_kind (string), rcs_score (float64), with an ACVS model
acvs_value (float64), and when the input carries outcomes outcome (float64); `_score.json`
records what produced it. `pyarrow.parquet.read_table(PATH.parquet)` reads the whole table.
A part is written to a temporary file and renamed when complete, so a part file exists only
when it holds all its rows.

`rank_correlation(table)` -> `rank_correlation.json`: per score column, the mean
within-context Spearman ρ with the outcome over the contexts whose outcomes are not all
equal (average ranks for ties; a context whose scores all tie counts as ρ = 0), the number
of those contexts, the top-1 agreement (tau0_jax.base.stats.top1_agreement: score ties split the
pick, outcome ties widen the best set) and the chance level 1/N (docs/scoring.md).
"""

from __future__ import annotations

import json
import math
import os
from collections.abc import Callable, Sequence
from pathlib import Path

import numpy as np
import pyarrow as pa
import pyarrow.parquet as pq

from tau0_jax.base import stats
from tau0_jax.inference.score_input import KINDS

__all__ = [
    "META_FILE",
    "RANK_FILE",
    "SCORE_COLUMNS",
    "check_record",
    "part_path",
    "part_table",
    "rank_correlation",
    "read_table",
    "write_part",
    "write_rank_correlation",
]

META_FILE = "_score.json"
RANK_FILE = "rank_correlation.json"
SCORE_COLUMNS = ("rcs_score", "acvs_value")  # the columns ranked against `outcome` (those present)


def part_path(output: str | os.PathLike, i: int) -> Path:
    return Path(output) / f"part-{i:05d}.parquet"


def check_record(
    output: Path, record: dict, *, overwrite: bool = False, upgrade: Callable[[dict], dict] | None = None
) -> None:
    """Write `record` as the `_score.json` of a new output, or check that an existing output
    was written with the same settings, checkpoints and input (ValueError naming what
    changed otherwise). `overwrite`: a changed record starts a new table (the old parts are
    removed). `upgrade`: maps a record read from disk, possibly written by an older release,
    to the current names before the comparison (the file itself is left as it is)."""
    f = output / META_FILE
    if f.exists():
        old = json.loads(f.read_text())
        if upgrade is not None:
            old = upgrade(old)
        diff = {k: (old.get(k), record.get(k)) for k in sorted(set(old) | set(record)) if old.get(k) != record.get(k)}
        if diff and not overwrite:
            raise ValueError(
                f"{output} was written with other settings, checkpoints or input; changed (old, new): {diff}. "
                "Resume with the same ones, use a new output path, or overwrite (tau0 score --set overwrite=true) to "
                "start a new table"
            )
        if not diff:
            return
        for part in output.glob("part-*.parquet"):
            part.unlink()
        (output / RANK_FILE).unlink(missing_ok=True)
        f.unlink()
    if not f.exists():
        output.mkdir(parents=True, exist_ok=True)
        tmp = output / (META_FILE + ".tmp")
        tmp.write_text(json.dumps(record, indent=1))
        os.replace(tmp, f)


def _piece_table(batch: dict, scores: np.ndarray, values: np.ndarray | None) -> pa.Table:
    c, n = scores.shape
    cols = {
        "context_id": pa.array(np.repeat(batch["context_id"].astype(np.int64), n)),
        "candidate_id": pa.array(np.tile(np.arange(n, dtype=np.int32), c)),
        "candidate_kind": pa.array([KINDS[int(k)] for k in batch["candidate_kind"].reshape(-1)]),
        "rcs_score": pa.array(scores.reshape(-1)),
    }
    if values is not None:
        cols["acvs_value"] = pa.array(values.reshape(-1))
    if "outcome" in batch:
        cols["outcome"] = pa.array(np.asarray(batch["outcome"], np.float64).reshape(-1))
    return pa.table(cols)


def part_table(pieces: Sequence[tuple[dict, np.ndarray, np.ndarray | None]]) -> pa.Table:
    """The rows of one part from its scored batches: (input batch, rcs scores [c, N], ACVS
    values [c, N] or None) each; the batch's `outcome` [c, N], when it has one, becomes the
    `outcome` column."""
    return pa.concat_tables([_piece_table(*p) for p in pieces])


def write_part(output: Path, i: int, table: pa.Table, *, process_index: int) -> None:
    """Write part i via a temporary file of this process, renamed when complete."""
    tmp = output / f".part-{i:05d}.parquet.tmp-{process_index}"
    pq.write_table(table, tmp)
    os.replace(tmp, part_path(output, i))


def read_table(output: str | os.PathLike) -> pa.Table:
    """The whole scored table (all parts), sorted by (context_id, candidate_id)."""
    parts = sorted(Path(output).glob("part-*.parquet"))
    if not parts:
        raise FileNotFoundError(f"{output}: no part-*.parquet files")
    return pa.concat_tables([pq.read_table(p) for p in parts]).sort_by(
        [("context_id", "ascending"), ("candidate_id", "ascending")]
    )


def _mean(xs: Sequence[float]) -> float | None:
    return float(np.mean(xs)) if len(xs) else None  # None (JSON null) over no contexts


def rank_correlation(table: pa.Table) -> dict:
    """How well each score column of `table` (SCORE_COLUMNS present) ranks the candidates of
    a context by their `outcome` (higher is better for both), over every context of the table.

    Only contexts whose outcomes are not all equal count (`contexts`): there a ranking can
    be right or wrong. Per column: `spearman` the mean over them of the within-context
    Spearman ρ (tau0_jax.base.stats.spearman, average ranks for ties; a context whose scores all
    tie counts as 0 and is counted in `constant_score_contexts`; one with a non-finite score
    is left out and counted in `non_finite_contexts`), `top1` the mean top-1 agreement
    (tau0_jax.base.stats.top1_agreement), `top1_chance` its mean for a uniformly random pick
    (|best outcomes| / N) and `chance` = 1/N. Means over no context are None."""
    if "outcome" not in table.column_names:
        raise ValueError("the table has no outcome column (the input carried no outcomes)")
    table = table.sort_by([("context_id", "ascending"), ("candidate_id", "ascending")])
    _, counts = np.unique(table["context_id"].to_numpy(), return_counts=True)
    n = int(counts[0]) if counts.size else 0
    if not (counts == n).all():
        raise ValueError(f"contexts hold different numbers of candidates ({sorted(set(counts.tolist()))})")
    outcome = table["outcome"].to_numpy().astype(np.float64).reshape(-1, max(n, 1))
    distinct = np.flatnonzero(~(outcome == outcome[:, :1]).all(axis=1))
    report: dict = {
        "contexts": int(counts.size),
        "candidates": n,
        "distinct_outcome_contexts": int(distinct.size),
        "columns": {},
    }
    for col in (c for c in SCORE_COLUMNS if c in table.column_names):
        score = table[col].to_numpy().astype(np.float64).reshape(outcome.shape)
        rhos, tops, chances, constant, non_finite = [], [], [], 0, 0
        for i in distinct:
            if not np.isfinite(score[i]).all():
                non_finite += 1
                continue
            rho = stats.spearman(score[i], outcome[i])
            if math.isnan(rho):  # the outcomes differ, so the scores all tie: no ranking
                rho, constant = 0.0, constant + 1
            top = stats.top1_agreement(score[i], outcome[i])
            rhos.append(rho)
            tops.append(top.agreement)
            chances.append(top.chance)
        report["columns"][col] = {
            "spearman": _mean(rhos),
            "contexts": len(rhos),
            "top1": _mean(tops),
            "chance": 1.0 / n if n else None,
            "top1_chance": _mean(chances),
            "constant_score_contexts": constant,
            "non_finite_contexts": non_finite,
        }
    return report


def write_rank_correlation(output: str | os.PathLike, report: dict) -> Path:
    """Write `report` (rank_correlation) as OUT/rank_correlation.json via a temporary file."""
    f = Path(output) / RANK_FILE
    tmp = f.with_name(RANK_FILE + ".tmp")
    tmp.write_text(json.dumps(report, indent=1) + "\n")
    os.replace(tmp, f)
    return f
