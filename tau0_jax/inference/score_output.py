"""The scored table on disk: its Parquet parts and the `_score.json` resume record.

`PATH.parquet` is a Parquet dataset directory: `part-<i>.parquet` holds contexts
[i·part_size, (i+1)·part_size), one row per candidate with columns context_id (int64),
candidate_id (int32), candidate_kind (string), rcs_score (float64) and, with an ACVS model,
acvs_value (float64); `_score.json` records what produced it. `pyarrow.parquet.read_table
(PATH.parquet)` reads the whole table. A part is written to a temporary file and renamed
when complete, so a part file exists only when it holds all its rows.
"""

from __future__ import annotations

import json
import os
from collections.abc import Sequence
from pathlib import Path

import numpy as np
import pyarrow as pa
import pyarrow.parquet as pq

from tau0_jax.inference.score_input import KINDS

__all__ = ["META_FILE", "check_record", "part_path", "part_table", "read_table", "write_part"]

META_FILE = "_score.json"


def part_path(output: str | os.PathLike, i: int) -> Path:
    return Path(output) / f"part-{i:05d}.parquet"


def check_record(output: Path, record: dict, *, overwrite: bool = False) -> None:
    """Write `record` as the `_score.json` of a new output, or check that an existing output
    was written with the same settings, checkpoints and input (ValueError naming what
    changed otherwise). `overwrite`: a changed record starts a new table (the old parts are
    removed)."""
    f = output / META_FILE
    if f.exists():
        old = json.loads(f.read_text())
        diff = {k: (old.get(k), record.get(k)) for k in sorted(set(old) | set(record)) if old.get(k) != record.get(k)}
        if diff and not overwrite:
            raise ValueError(
                f"{output} was written with other settings, checkpoints or input; changed (old, new): {diff}. "
                "Resume with the same ones, use a new output path, or --overwrite to start a new table"
            )
        if not diff:
            return
        for part in output.glob("part-*.parquet"):
            part.unlink()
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
    return pa.table(cols)


def part_table(pieces: Sequence[tuple[dict, np.ndarray, np.ndarray | None]]) -> pa.Table:
    """The rows of one part from its scored batches: (input batch, rcs scores [c, N], ACVS
    values [c, N] or None) each."""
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
