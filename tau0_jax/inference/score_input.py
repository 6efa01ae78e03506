"""The scoring input format: what a `tau0 score` input file holds, and reading and writing it.

Schema (version 1)
------------------
A set of C contexts, each with N candidate chunks (N fixed within a file), as either

- `*.array_record`: one record per context, an uncompressed `.npz` archive with an entry
  `__meta__` (UTF-8 JSON: {"kind": "score_context", "schema_version": 1, "context_id": int,
  plus free-form provenance such as "episode_id"}), the encoding of
  `data_pipeline.shards.encode_record`; or
- `*.npz`: the same arrays with a leading context dim, plus `context_id [C] int64` (read
  whole into memory: use ArrayRecord for large sets, it is read one batch at a time).

| array            | shape (per context)      | meaning                                              |
|------------------|--------------------------|------------------------------------------------------|
| context_latents  | [n_context, H, V·W, Cz]  | clean canvas latents: memory frames, then current    |
| text             | [L, D_text]              | instruction embedding, zero-padded to the VAM text_len |
| state, state_mask| [S]                      | normalised state and its mask                        |
| view_mask        | [V]                      | 1 where the camera view exists                       |
| action_mask      | [H_a, A]                 | 1 on the action dims of this embodiment              |
| candidates       | [N, H_a, A]              | normalised candidate chunks                          |
| candidate_kind   | [N] int8                 | index into KINDS ("logged", "sampled", "perturbed", "given") |
| outcome          | [N] float64, optional    | each candidate's true outcome, higher is better (e.g. the |
|                  |                          | simulator oracle's value): `tau0 score` then writes an    |
|                  |                          | `outcome` column and the scores' rank correlation with it |

The optional arrays (OPTIONAL_FIELDS) are in every context of a file or in none: an
ArrayRecord whose records differ in that is an error naming the record. Float arrays
(outcome included) holding NaN or inf are an error naming the context_id.
"""

from __future__ import annotations

import os
from pathlib import Path

import jax.numpy as jnp
import numpy as np
from array_record.python.array_record_module import ArrayRecordReader, ArrayRecordWriter

from data_pipeline.npz import NpzError, read_npz
from data_pipeline.shards import decode_record, encode_record
from tau0_jax.base.context import Context

__all__ = [
    "CONTEXT_FIELDS",
    "FIELDS",
    "KINDS",
    "OPTIONAL_FIELDS",
    "SCHEMA_VERSION",
    "ScoreInput",
    "batch_context",
    "write_input",
]

SCHEMA_VERSION = 1
KINDS = ("logged", "sampled", "perturbed", "given")
FIELDS = ("context_latents", "text", "state", "state_mask", "view_mask", "action_mask", "candidates", "candidate_kind")
OPTIONAL_FIELDS = ("outcome",)  # [N] per context, in every context of a file or in none
FLOAT_FIELDS = ("context_latents", "text", "state", "state_mask", "view_mask", "action_mask", "candidates", "outcome")
CONTEXT_FIELDS = ("context_latents", "text", "state", "state_mask", "view_mask", "action_mask")  # -> base.Context


class ScoreInput:
    """Random access to an input file: `len(inp)` contexts, `inp.read(a, b)` -> stacked batch
    dict (FIELDS + context_id [b − a], and `outcome` when `inp.has_outcome`); validated
    against the first context's shapes."""

    def __init__(self, path: str | os.PathLike):
        self.path = Path(path)
        self._positions: dict[int, int] = {}  # context_id -> the position it was read at
        self._optional: tuple[str, ...] | None = None  # an ArrayRecord's optional arrays (record 0 decides)
        if not self.path.exists():
            raise FileNotFoundError(f"score input {self.path} does not exist")
        if self.path.name.endswith(".npz"):
            try:
                z = read_npz(self.path.read_bytes())
            except NpzError as e:
                raise ValueError(f"score input {self.path}: {e}") from None
            missing = [k for k in FIELDS + ("context_id",) if k not in z]
            if missing:
                raise ValueError(f"{self.path}: missing arrays {missing} (see tau0_jax.inference.score_input)")
            self._arrays = {k: z[k] for k in FIELDS + OPTIONAL_FIELDS + ("context_id",) if k in z}
            self._reader, self._len = None, int(self._arrays["context_id"].shape[0])
            self._check_ids(np.asarray(self._arrays["context_id"]), 0)
            if any(v.shape[0] != self._len for v in self._arrays.values()):
                raise ValueError(
                    f"{self.path}: arrays differ in their leading (context) dim: "
                    f"{ {k: v.shape for k, v in self._arrays.items()} }"
                )
        elif self.path.name.endswith(".array_record"):
            self._arrays = None
            try:
                self._reader = ArrayRecordReader(str(self.path), "readahead_buffer_size:0")
                self._len = int(self._reader.num_records())
            except (RuntimeError, ValueError, OSError) as e:
                raise ValueError(f"score input {self.path}: not a readable ArrayRecord file ({e})") from None
            if self._len == 0 and self.path.stat().st_size > 0:
                raise ValueError(
                    f"score input {self.path}: {self.path.stat().st_size} bytes but no readable record "
                    "(a truncated or foreign file, not an ArrayRecord of score contexts)"
                )
        else:
            raise ValueError(f"score input {self.path}: expected a .npz or .array_record file")
        if self._len == 0:
            raise ValueError(f"score input {self.path} holds no contexts")
        first = self.read(0, 1)
        self.shapes = {k: first[k].shape[1:] for k in self._fields}
        self.num_candidates = int(self.shapes["candidates"][0])
        if self.has_outcome and self.shapes["outcome"] != (self.num_candidates,):
            raise ValueError(
                f"{self.path}: outcome must be [N={self.num_candidates}] per context, got {self.shapes['outcome']}"
            )

    @property
    def has_outcome(self) -> bool:
        """The contexts carry each candidate's true `outcome` [N]."""
        return "outcome" in self._fields

    @property
    def _fields(self) -> tuple[str, ...]:
        """The arrays of every context: FIELDS, then the optional ones the file holds (the
        first context decides for an ArrayRecord)."""
        if self._arrays is not None:
            return FIELDS + tuple(k for k in OPTIONAL_FIELDS if k in self._arrays)
        if self._optional is None:
            self._optional = tuple(k for k in OPTIONAL_FIELDS if k in self._record(0))
        return FIELDS + self._optional

    def __len__(self) -> int:
        return self._len

    def _record(self, i: int) -> dict[str, np.ndarray]:
        assert self._reader is not None  # an .array_record input (read() reads .npz from self._arrays)
        meta, arrays = decode_record(self._reader.read([i])[0], f"{self.path} record {i}")
        if meta.get("kind") != "score_context" or meta.get("schema_version") != SCHEMA_VERSION:
            raise ValueError(
                f"{self.path} record {i}: not a score context of schema version {SCHEMA_VERSION} "
                f"(meta kind={meta.get('kind')!r}, version={meta.get('schema_version')!r})"
            )
        missing = [k for k in FIELDS if k not in arrays]
        if missing:
            raise ValueError(f"{self.path} record {i}: missing arrays {missing}")
        optional = self._optional  # None while record 0 decides
        if optional is not None and tuple(k for k in OPTIONAL_FIELDS if k in arrays) != optional:
            have = [k for k in OPTIONAL_FIELDS if k in arrays]
            raise ValueError(
                f"{self.path} record {i}: optional arrays {have}, but record 0 has {list(optional)} "
                "(an optional array is in every context of a file or in none)"
            )
        arrays["context_id"] = np.asarray(meta["context_id"], np.int64)
        return arrays

    def read(self, start: int, stop: int) -> dict[str, np.ndarray]:
        if not 0 <= start < stop <= self._len:
            raise IndexError(f"{self.path}: contexts [{start}, {stop}) outside [0, {self._len})")
        if self._arrays is not None:
            batch = {k: np.asarray(v[start:stop]) for k, v in self._arrays.items()}
        else:
            fields = self._fields
            recs = [self._record(i) for i in range(start, stop)]
            batch = {k: np.stack([r[k] for r in recs]) for k in fields + ("context_id",)}
        kinds = batch["candidate_kind"]
        if kinds.size and (kinds.min() < 0 or kinds.max() >= len(KINDS)):
            raise ValueError(
                f"{self.path}: contexts [{start}, {stop}) have candidate_kind values outside "
                f"[0, {len(KINDS)}) ({KINDS})"
            )
        if hasattr(self, "shapes"):  # unset while __init__ reads the first context to set it
            bad = {k: (batch[k].shape[1:], s) for k, s in self.shapes.items() if batch[k].shape[1:] != s}
            if bad:
                raise ValueError(f"{self.path}: contexts [{start}, {stop}) have shapes (got, expected) {bad}")
        self._check_ids(batch["context_id"], start)
        for k in (k for k in FLOAT_FIELDS if k in batch):
            finite = np.isfinite(batch[k]).reshape(len(batch[k]), -1).all(1)
            if not finite.all():
                ids = batch["context_id"][~finite].tolist()
                raise ValueError(f"{self.path}: {k} of context_id {ids} holds NaN or inf values")
        return batch

    def _check_ids(self, ids: np.ndarray, start: int) -> None:
        """A context_id seen at two positions is an error naming both (checked over every
        context this reader reads; an .npz input is checked whole when it is opened)."""
        for offset, cid in enumerate(ids.tolist()):
            first = self._positions.setdefault(cid, start + offset)
            if first != start + offset:
                raise ValueError(f"{self.path}: duplicate context_id {cid} (contexts {first} and {start + offset})")

    def close(self) -> None:
        if self._reader is not None:
            self._reader.close()


def write_input(path: str | os.PathLike, batch: dict[str, np.ndarray], meta: list[dict] | None = None) -> Path:
    """Write contexts (a batch dict of FIELDS + context_id [C], optionally `outcome` [C, N])
    as .array_record or .npz.

    meta: optional per-context provenance dicts stored in the ArrayRecord `__meta__`."""
    path = Path(path)
    missing = [k for k in FIELDS + ("context_id",) if k not in batch]
    if missing:
        raise ValueError(f"write_input({path}): missing arrays {missing}")
    c = int(np.shape(batch["context_id"])[0])
    fields = FIELDS + tuple(k for k in OPTIONAL_FIELDS if k in batch)
    dtypes = {"candidate_kind": np.int8, "context_id": np.int64, "outcome": np.float64}  # else float32
    arrays = {k: np.asarray(batch[k], dtypes.get(k, np.float32)) for k in fields + ("context_id",)}
    if "outcome" in arrays and arrays["outcome"].shape != arrays["candidates"].shape[:2]:
        raise ValueError(
            f"write_input({path}): outcome must be [C, N] = {arrays['candidates'].shape[:2]}, "
            f"got {arrays['outcome'].shape}"
        )
    if len(np.unique(arrays["context_id"])) != c:
        raise ValueError(f"write_input({path}): context_id values are not unique")
    path.parent.mkdir(parents=True, exist_ok=True)
    tmp = path.with_name(path.name + ".tmp")
    if path.name.endswith(".npz"):
        with open(tmp, "wb") as f:
            np.savez(f, allow_pickle=False, **arrays)  # numeric arrays only: read back with allow_pickle=False
    elif path.name.endswith(".array_record"):
        writer = ArrayRecordWriter(str(tmp), "group_size:1")
        for i in range(c):
            m = {
                "kind": "score_context",
                "schema_version": SCHEMA_VERSION,
                "context_id": int(arrays["context_id"][i]),
                **(meta[i] if meta else {}),
            }
            writer.write(encode_record(m, {k: arrays[k][i] for k in fields}))
        writer.close()
    else:
        raise ValueError(f"score input {path}: expected a .npz or .array_record file name")
    os.replace(tmp, path)
    return path


def batch_context(batch: dict, put=jnp.asarray) -> Context:
    """The Context of a batch dict (CONTEXT_FIELDS), each array passed through `put`."""
    return Context(*(put(batch[k]) for k in CONTEXT_FIELDS))
