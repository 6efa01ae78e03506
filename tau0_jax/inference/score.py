"""Offline batch scoring of candidate action chunks: RCS (and optionally the ACVS value).

Input schema (version 1)
------------------------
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

`build_input_from_shards` writes such a file from data-pipeline shard sets: per window, the
logged chunk, chunks sampled from VAM (action-only), and the logged chunk plus Gaussian noise.

Output
------
`PATH.parquet` is a Parquet dataset directory: `part-<i>.parquet` holds contexts
[i·part_size, (i+1)·part_size), one row per candidate with columns context_id (int64),
candidate_id (int32), candidate_kind (string), rcs_score (float64) and, with an ACVS model,
acvs_value (float64); `_score.json` records what produced it. `pyarrow.parquet.read_table
(PATH.parquet)` reads the whole table.

Data parallel: each batch of contexts is sharded over the mesh's (data, fsdp) axes; with
several processes, process p scores parts p, p + P, p + 2P, … on its local devices.
Resumable: a part is written to a temporary file and renamed when complete, and existing
parts are skipped, so an interrupted run restarted with the same arguments writes each
candidate exactly once. Every context gets the same K times and noises (one rng for the
whole run), so the table does not depend on batch size, mesh or process count.
"""

from __future__ import annotations

import dataclasses
import json
import os
from pathlib import Path
from typing import Any, Callable

import jax
import jax.numpy as jnp
import numpy as np

from tau0_jax import sharding
from tau0_jax.configs import ACVSConfig, VAMConfig
from tau0_jax.inference import rcs, ttc
from tau0_jax.inference.rcs import Context

__all__ = ["SCHEMA_VERSION", "KINDS", "FIELDS", "ScoreInput", "write_input", "build_input_from_shards",
           "ScoreSpec", "score", "load_model", "read_table", "part_path"]

SCHEMA_VERSION = 1
KINDS = ("logged", "sampled", "perturbed", "given")
FIELDS = ("context_latents", "text", "state", "state_mask", "view_mask", "action_mask", "candidates",
          "candidate_kind")
META_FILE = "_score.json"


# ----------------------------------------------------------------------------------------
# Input
# ----------------------------------------------------------------------------------------


class ScoreInput:
    """Random access to an input file: `len(inp)` contexts, `inp.read(a, b)` -> stacked batch
    dict (FIELDS + context_id [b − a]); validated against the first context's shapes."""

    def __init__(self, path: str | os.PathLike):
        self.path = Path(path)
        if not self.path.exists():
            raise FileNotFoundError(f"score input {self.path} does not exist")
        if self.path.name.endswith(".npz"):
            z = np.load(self.path, allow_pickle=False)
            missing = [k for k in FIELDS + ("context_id",) if k not in z.files]
            if missing:
                raise ValueError(f"{self.path}: missing arrays {missing} (see tau0_jax.inference.score)")
            self._arrays = {k: z[k] for k in FIELDS + ("context_id",)}
            self._reader, self._len = None, int(self._arrays["context_id"].shape[0])
            if any(v.shape[0] != self._len for v in self._arrays.values()):
                raise ValueError(f"{self.path}: arrays differ in their leading (context) dim: "
                                 f"{ {k: v.shape for k, v in self._arrays.items()} }")
        elif self.path.name.endswith(".array_record"):
            from array_record.python.array_record_module import ArrayRecordReader

            self._arrays = None
            self._reader = ArrayRecordReader(str(self.path), "readahead_buffer_size:0")
            self._len = int(self._reader.num_records())
        else:
            raise ValueError(f"score input {self.path}: expected a .npz or .array_record file")
        if self._len == 0:
            raise ValueError(f"score input {self.path} holds no contexts")
        first = self.read(0, 1)
        self.shapes = {k: first[k].shape[1:] for k in FIELDS}
        self.num_candidates = int(self.shapes["candidates"][0])

    def __len__(self) -> int:
        return self._len

    def _record(self, i: int) -> dict[str, np.ndarray]:
        from data_pipeline.shards import decode_record

        meta, arrays = decode_record(self._reader.read([i])[0], f"{self.path} record {i}")
        if meta.get("kind") != "score_context" or meta.get("schema_version") != SCHEMA_VERSION:
            raise ValueError(f"{self.path} record {i}: not a score context of schema version {SCHEMA_VERSION} "
                             f"(meta kind={meta.get('kind')!r}, version={meta.get('schema_version')!r})")
        missing = [k for k in FIELDS if k not in arrays]
        if missing:
            raise ValueError(f"{self.path} record {i}: missing arrays {missing}")
        arrays["context_id"] = np.int64(meta["context_id"])
        return arrays

    def read(self, start: int, stop: int) -> dict[str, np.ndarray]:
        if not 0 <= start < stop <= self._len:
            raise IndexError(f"{self.path}: contexts [{start}, {stop}) outside [0, {self._len})")
        if self._arrays is not None:
            batch = {k: np.asarray(v[start:stop]) for k, v in self._arrays.items()}
        else:
            recs = [self._record(i) for i in range(start, stop)]
            batch = {k: np.stack([r[k] for r in recs]) for k in FIELDS + ("context_id",)}
        kinds = batch["candidate_kind"]
        if kinds.size and (kinds.min() < 0 or kinds.max() >= len(KINDS)):
            raise ValueError(f"{self.path}: contexts [{start}, {stop}) have candidate_kind values outside "
                             f"[0, {len(KINDS)}) ({KINDS})")
        if hasattr(self, "shapes"):
            bad = {k: (batch[k].shape[1:], s) for k, s in self.shapes.items() if batch[k].shape[1:] != s}
            if bad:
                raise ValueError(f"{self.path}: contexts [{start}, {stop}) have shapes (got, expected) {bad}")
        return batch

    def close(self) -> None:
        if self._reader is not None:
            self._reader.close()


def write_input(path: str | os.PathLike, batch: dict[str, np.ndarray], meta: list[dict] | None = None) -> Path:
    """Write contexts (a batch dict of FIELDS + context_id [C]) as .array_record or .npz.

    meta: optional per-context provenance dicts stored in the ArrayRecord `__meta__`."""
    from data_pipeline.shards import encode_record

    path = Path(path)
    missing = [k for k in FIELDS + ("context_id",) if k not in batch]
    if missing:
        raise ValueError(f"write_input({path}): missing arrays {missing}")
    c = int(np.shape(batch["context_id"])[0])
    arrays = {k: np.asarray(batch[k], np.int8 if k == "candidate_kind" else
                            np.int64 if k == "context_id" else np.float32) for k in FIELDS + ("context_id",)}
    if len(np.unique(arrays["context_id"])) != c:
        raise ValueError(f"write_input({path}): context_id values are not unique")
    path.parent.mkdir(parents=True, exist_ok=True)
    tmp = path.with_name(path.name + ".tmp")
    if path.name.endswith(".npz"):
        with open(tmp, "wb") as f:
            np.savez(f, **arrays)
    elif path.name.endswith(".array_record"):
        from array_record.python.array_record_module import ArrayRecordWriter

        writer = ArrayRecordWriter(str(tmp), "group_size:1")
        for i in range(c):
            m = {"kind": "score_context", "schema_version": SCHEMA_VERSION, "context_id": int(arrays["context_id"][i]),
                 **(meta[i] if meta else {})}
            writer.write(encode_record(m, {k: arrays[k][i] for k in FIELDS}))
        writer.close()
    else:
        raise ValueError(f"score input {path}: expected a .npz or .array_record file name")
    os.replace(tmp, path)
    return path


def _batch_context(batch: dict) -> Context:
    return Context(jnp.asarray(batch["context_latents"]), jnp.asarray(batch["text"]), jnp.asarray(batch["state"]),
                   jnp.asarray(batch["state_mask"]), jnp.asarray(batch["view_mask"]),
                   jnp.asarray(batch["action_mask"]))


def build_input_from_shards(path: str | os.PathLike, loader_cfg, *, vam_cfg: VAMConfig, vam_params,
                            num_contexts: int, num_sampled: int = 2, num_perturbed: int = 2,
                            perturb_scale: float = 1.0, num_steps: int = 10, seed: int = 0,
                            first_context: int = 0) -> Path:
    """Score input from data-pipeline shards: per window, candidates = [logged chunk,
    `num_sampled` VAM action-only samples, `num_perturbed` × (logged + perturb_scale·N(0, 1))].

    loader_cfg: a data_pipeline.loader.LoaderConfig whose geometry matches vam_cfg (e.g. the
    training experiment's, with `shard_dirs` pointing at held-out shards and `weights`
    choosing the sources); windows `first_context .. first_context + num_contexts − 1` of its
    (shuffled, mixed) sample stream become the contexts. Noise only touches observed dims.
    """
    from data_pipeline.loader import Loader
    from data_pipeline.schema import ACTION_DIM, STATE_DIM

    n_ctx, g = vam_cfg.n_context, loader_cfg.geometry
    if (g.n_context, g.future_frames, g.action_horizon) != (n_ctx, vam_cfg.future_frames, vam_cfg.action.horizon) \
            or (vam_cfg.action.action_dim, vam_cfg.action.state_dim) != (ACTION_DIM, STATE_DIM):
        raise ValueError(f"loader geometry (n_context={g.n_context}, H_v={g.future_frames}, H_a={g.action_horizon}, "
                         f"A={ACTION_DIM}, S={STATE_DIM}) does not match the VAM (n_context={n_ctx}, "
                         f"H_v={vam_cfg.future_frames}, H_a={vam_cfg.action.horizon}, A={vam_cfg.action.action_dim}, "
                         f"S={vam_cfg.action.state_dim})")
    samples = Loader(loader_cfg, process_index=0, process_count=1).samples()
    rng = np.random.default_rng(seed)
    key = jax.random.key(seed)
    rows, meta = [], []
    for i in range(first_context, first_context + num_contexts):
        s = samples[i]
        mask = s["action_mask"].astype(np.float32)
        logged = np.where(mask > 0, s["actions"], 0.0).astype(np.float32)
        row = {"context_latents": s["latents"][:n_ctx], "text": s["text"], "state": s["state"],
               "state_mask": s["state_mask"], "view_mask": s["view_mask"], "action_mask": mask}
        perturbed = logged[None] + perturb_scale * rng.standard_normal((num_perturbed,) + logged.shape) * mask
        sampled = np.zeros((0,) + logged.shape, np.float32)
        if num_sampled:
            one = {k: v[None] for k, v in row.items()}
            sampled, _ = ttc.propose(vam_cfg, vam_params, _batch_context(one), jax.random.fold_in(key, i),
                                     num_candidates=num_sampled, num_steps=num_steps)
            sampled = np.asarray(sampled[0])
        row["candidates"] = np.concatenate([logged[None], sampled, perturbed.astype(np.float32)])
        row["candidate_kind"] = np.array([0] + [1] * num_sampled + [2] * num_perturbed, np.int8)
        row["context_id"] = np.int64(i)
        rows.append(row)
        meta.append({"window": [int(x) for x in s["window"]], "source": int(s["source"])})
    batch = {k: np.stack([r[k] for r in rows]) for k in rows[0]}
    return write_input(path, batch, meta)


# ----------------------------------------------------------------------------------------
# Models from checkpoints
# ----------------------------------------------------------------------------------------


def _step_dir(path: Path) -> Path:
    """A run dir, its checkpoints dir or one step dir -> the step dir (latest step)."""
    if (path / "checkpoints").is_dir():
        path = path / "checkpoints"
    if (path / "params").is_dir():
        return path
    steps = [int(p.name) for p in path.iterdir() if p.name.isdigit() and (p / "params").is_dir()] \
        if path.is_dir() else []
    if not steps:
        raise FileNotFoundError(f"{path}: no checkpoint step with params (a run dir, its checkpoints/ dir, "
                                "or a step dir)")
    return path / str(max(steps))


def load_model(path: str | os.PathLike, mesh) -> tuple[str, Any, Any]:
    """(kind, model config, params restored into their shardings on `mesh`) of a training
    checkpoint (tau0_jax.train.checkpoint layout; the config item names the model)."""
    import orbax.checkpoint as ocp

    from data_pipeline import loader  # noqa: F401  (registers LoaderConfig for from_dict)
    from tau0_jax import configs
    from tau0_jax import params as P
    from tau0_jax.train import tasks
    from tau0_jax.train.checkpoint import restore_params

    step = _step_dir(Path(path).absolute())
    config = ocp.JsonCheckpointHandler().restore(step / "config")
    kind = config.get("kind")
    task = tasks.get(kind)
    cfg = configs.from_dict(config["model"])
    abstract = P.abstract_params(task.init_boxed, cfg)
    shards = P.shardings(task.init_boxed, cfg, mesh)
    target = jax.tree.map(lambda a, s: jax.ShapeDtypeStruct(a.shape, a.dtype, sharding=s), abstract, shards)
    return kind, cfg, restore_params(step, target)


# ----------------------------------------------------------------------------------------
# Scoring
# ----------------------------------------------------------------------------------------


@dataclasses.dataclass(frozen=True)
class ScoreSpec:
    """What determines the table (stored in `_score.json`; a resumed run must match it)."""

    K: int = 4
    seed: int = 0
    grid: str = "stratified"
    part_size: int = 64
    acvs_num_steps: int = 10

    def to_json(self) -> dict:
        return dataclasses.asdict(self)


def part_path(output: str | os.PathLike, i: int) -> Path:
    return Path(output) / f"part-{i:05d}.parquet"


def _check_meta(output: Path, meta: dict) -> None:
    f = output / META_FILE
    if f.exists():
        old = json.loads(f.read_text())
        diff = {k: (old.get(k), v) for k, v in meta.items() if old.get(k) != v}
        if diff:
            raise ValueError(f"{output} was written with different settings (old, new): {diff}; "
                             "use a new output path or the same arguments to resume")
    else:
        output.mkdir(parents=True, exist_ok=True)
        tmp = output / (META_FILE + ".tmp")
        tmp.write_text(json.dumps(meta, indent=1))
        os.replace(tmp, f)


def _on_mesh(kind: str, cfg, params, mesh):
    """params moved to their LOGICAL_RULES shardings on `mesh` (a no-op when already there)."""
    from tau0_jax import params as P
    from tau0_jax.train import tasks

    return jax.device_put(params, P.shardings(tasks.get(kind).init_boxed, cfg, mesh))


def _pad(batch: dict, size: int) -> dict:
    """Pad the leading dim to `size` by repeating the last context (rows are dropped after)."""
    n = batch["context_id"].shape[0]
    if n == size:
        return batch
    return {k: np.concatenate([v, np.repeat(v[-1:], size - n, axis=0)]) for k, v in batch.items()}


def _score_batch(vam_cfg, vam_params, acvs_cfg, acvs_params, batch: dict, mesh, spec: ScoreSpec):
    put = lambda x: jax.device_put(np.asarray(x), sharding.batch_sharding(mesh, np.ndim(x)))
    context = Context(*(put(batch[k]) for k in ("context_latents", "text", "state", "state_mask", "view_mask",
                                                 "action_mask")))
    candidates = put(batch["candidates"].astype(np.float32))
    key = jax.random.key(spec.seed)
    with sharding.use_mesh(mesh):
        scores = rcs.rcs_scores(vam_cfg, vam_params, context, candidates, K=spec.K, rng=key, grid=spec.grid)
        values = None
        if acvs_cfg is not None:
            _, _, values = ttc.rollout_values(acvs_cfg, acvs_params, context, candidates, jax.random.fold_in(key, 1),
                                              vam_cfg=vam_cfg, num_steps=spec.acvs_num_steps)
    return np.asarray(scores, np.float64), None if values is None else np.asarray(values, np.float64)


def _part_table(batch: dict, scores: np.ndarray, values: np.ndarray | None):
    import pyarrow as pa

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


def score(input_path: str | os.PathLike, output: str | os.PathLike, *, vam_cfg: VAMConfig, vam_params,
          acvs_cfg: ACVSConfig | None = None, acvs_params=None, spec: ScoreSpec = ScoreSpec(),
          batch_size: int = 8, mesh=None, process_index: int | None = None, process_count: int | None = None,
          max_parts: int | None = None, progress: bool | None = None,
          on_part: Callable[[int], None] | None = None) -> dict:
    """Score every candidate of `input_path` into the Parquet dataset `output`.

    mesh: default every local device on the batch axes. batch_size is rounded up to a
    multiple of the mesh's batch shards. max_parts: stop after writing that many parts
    (a time-boxed job; rerun to continue). Returns {"parts", "written", "skipped", "rows"}.
    """
    import pyarrow.parquet as pq
    from tqdm import tqdm

    output = Path(output)
    inp = ScoreInput(input_path)
    process_index = jax.process_index() if process_index is None else process_index
    process_count = jax.process_count() if process_count is None else process_count
    if mesh is None:
        mesh = sharding.make_mesh(sharding.MeshConfig(data=-1, fsdp=1, tensor=1), devices=jax.local_devices())
    shards = int(np.prod([mesh.shape[a] for a in sharding.BATCH_AXES]))
    batch_size = -(-max(batch_size, 1) // shards) * shards
    expect_ctx = (vam_cfg.n_context,)
    if inp.shapes["context_latents"][:1] != expect_ctx or inp.shapes["candidates"][1:] != \
            (vam_cfg.action.horizon, vam_cfg.action.action_dim):
        raise ValueError(f"{inp.path}: context_latents {inp.shapes['context_latents']} / candidates "
                         f"{inp.shapes['candidates']} do not match the VAM (n_context={vam_cfg.n_context}, "
                         f"H_a={vam_cfg.action.horizon}, A={vam_cfg.action.action_dim})")
    vam_params = _on_mesh("vam", vam_cfg, vam_params, mesh)
    if acvs_cfg is not None:
        acvs_params = _on_mesh("acvs", acvs_cfg, acvs_params, mesh)
    num_parts = -(-len(inp) // spec.part_size)
    _check_meta(output, {"input": str(Path(input_path).absolute()), "contexts": len(inp),
                         "candidates": inp.num_candidates, "acvs": acvs_cfg is not None, **spec.to_json()})
    mine = [i for i in range(num_parts) if i % process_count == process_index]
    todo = [i for i in mine if not part_path(output, i).exists()]
    stats = {"parts": len(mine), "written": 0, "skipped": len(mine) - len(todo), "rows": 0}
    bar = tqdm(total=len(mine), initial=stats["skipped"], unit="part", desc="tau0 score",
               disable=not (progress if progress is not None else os.isatty(1)))
    try:
        for i in todo:
            if max_parts is not None and stats["written"] >= max_parts:
                break
            start, stop = i * spec.part_size, min((i + 1) * spec.part_size, len(inp))
            pieces = []
            for a in range(start, stop, batch_size):
                b = min(a + batch_size, stop)
                batch = inp.read(a, b)
                scores, values = _score_batch(vam_cfg, vam_params, acvs_cfg, acvs_params, _pad(batch, batch_size),
                                              mesh, spec)
                pieces.append((batch, scores[:b - a], None if values is None else values[:b - a]))
            table = _concat([_part_table(*p) for p in pieces])
            tmp = output / f".part-{i:05d}.parquet.tmp-{process_index}"
            pq.write_table(table, tmp)
            os.replace(tmp, part_path(output, i))  # the part exists only when complete
            stats["written"] += 1
            stats["rows"] += table.num_rows
            bar.update(1)
            if on_part is not None:
                on_part(i)
    finally:
        bar.close()
        inp.close()
    return stats


def _concat(tables):
    import pyarrow as pa

    return pa.concat_tables(tables)


def read_table(output: str | os.PathLike):
    """The whole scored table (all parts), sorted by (context_id, candidate_id)."""
    import pyarrow.parquet as pq

    parts = sorted(Path(output).glob("part-*.parquet"))
    if not parts:
        raise FileNotFoundError(f"{output}: no part-*.parquet files")
    return _concat([pq.read_table(p) for p in parts]).sort_by([("context_id", "ascending"),
                                                              ("candidate_id", "ascending")])
