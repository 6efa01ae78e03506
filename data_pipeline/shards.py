"""ArrayRecord episode shards: the on-disk format and the reader API the loader uses.

CONTRACT READY  (schema version 1; the API below is final)

Layout of a shard set directory
-------------------------------
    <dir>/<source>-<slice>-of-<N>-<k>.array_record        episodes of one source
    <dir>/<source>-<slice>-of-<N>-<k>.array_record.json   its manifest (written last: the
                                                          shard is finished iff this exists)
    <dir>/index.json    merged index of all manifests (written by `finalize`)
    <dir>/stats.json    per-embodiment normalisation statistics (data_pipeline.stats)

`slice`/`N` are the `--shard-index`/`--num-shards` of the build job that wrote the file, so
N machines write disjoint files and their manifests merge into one index.

Records (each one ArrayRecord record = an uncompressed `.npz` archive, ArrayRecord-level zstd,
`group_size:1` for random access). A record has an entry `__meta__` (UTF-8 JSON) with `kind`:

- `kind="episode"` (the first record of an episode): control-clock arrays
  `timestamps [T_ctrl] f64`, `state`, `actions [T_ctrl, 37] f32`, `state_mask`,
  `action_mask [T_ctrl, 37] u8`, `rewards [T_ctrl] f32`, `reward_mask [T_ctrl] u8`,
  `latent_step [T_lat] i32`, and the latents of its first latent range,
  `latents/<view> [n, h, w, z]` (float16 by default). Meta: episode_id, source, embodiment,
  control_hz, video_fps, views, instruction, text_id, segments, outcome, origin, latent_range.
- `kind="latents"`: `latents/<view>` for a further latent range [a, b) of a long episode.
- `kind="text"`: `embedding [L, D]` of one instruction, meta: text_id, text, encoder.

Latents are stored ONCE per episode (the whole episode streamed through the causal VAE);
training windows are cut at load time and never duplicated on disk.

Index (index.json and each manifest)
------------------------------------
    {"schema_version": 1, "views": [...], "latent_shape": [h, w, z],
     "embodiments": {name: {"id", "slots", "action_kind", "units", "description"}},  # stable ids
     "episodes": [{"episode_id", "source", "embodiment", "shard", "records": [[record, a, b], ...],
                   "num_latents", "num_steps", "num_frames", "views", "text_id", "has_rewards",
                   "outcome", "duration_s", "control_hz", "video_fps", "origin"}, ...],
     "texts": {text_id: {"shard", "record", "length", "dim", "text"}},
     "inputs": [raw episode files consumed]}

Stats (stats.json)
------------------
    {"schema_version": 1, "dim_names": [37 names],
     "embodiments": {name: {"action": {"mean": [37], "std": [37], "q01": [37], "q99": [37],
                                       "count": [37], "nonfinite": [37]},
                            "state": {...same...}}}}
computed over the steps where the mask is 1 and the value is finite (`nonfinite` counts
the NaN/inf values left out); a dim with count 0 has mean 0, std 1,
q01 = q99 = 0 (the loader leaves masked dims at zero anyway).

Reader API
----------
    ss = ShardSet.open(dir)
    ss.episodes -> list[EpisodeRef]; ss.by_source("robot"); ss.views; ss.latent_shape
    ss.read_episode(ref, latent_range=None) -> schema.Episode   (latents float32, masks float32)
    ss.text_embedding(text_id) -> [L, D] float32;  ss.text_table() -> {text_id: [L, D]}
    ss.stats -> dict (stats.json) or None

Writing: `write_shard(path, episodes, texts)` writes one shard + manifest;
`write_shard_set(dir, episodes, texts)` writes a whole small set (+ index + stats) from
in-memory encoded episodes, e.g. for the loader's tests.
"""

from __future__ import annotations

import dataclasses
import io
import json
import os
from collections.abc import Iterable
from dataclasses import dataclass
from pathlib import Path

import numpy as np
from array_record.python.array_record_module import ArrayRecordReader, ArrayRecordWriter

from data_pipeline import stats as stats_lib
from data_pipeline.npz import read_npz
from tau0_jax.base.schema import (
    SCHEMA_VERSION,
    VIEW_NAMES,
    Episode,
    SchemaError,
    Segment,
    embodiment_table,
    register_table,
)

WRITER_OPTIONS = "group_size:1,zstd:3"
SHARD_SUFFIX = ".array_record"
MANIFEST_SUFFIX = ".array_record.json"


class ShardError(RuntimeError):
    """A malformed shard set; the message names the file."""


# ----------------------------------------------------------------------------------------
# Record encoding
# ----------------------------------------------------------------------------------------


def encode_record(meta: dict, arrays: dict[str, np.ndarray]) -> bytes:
    buf = io.BytesIO()
    payload = {"__meta__": np.frombuffer(json.dumps(meta).encode(), np.uint8)}
    payload.update({k: np.ascontiguousarray(v) for k, v in arrays.items()})
    np.savez(buf, allow_pickle=False, **payload)
    return buf.getvalue()


def decode_record(data: bytes, where: str = "record") -> tuple[dict, dict[str, np.ndarray]]:
    """(meta, arrays) of one record. Decoded by data_pipeline.npz, which builds no Python AST
    (np.load does, and that races across threads on CPython 3.11 before 3.11.8), so the
    loader's read threads can decode in parallel; records of every version read alike."""
    try:
        arrays = read_npz(data)
        meta = json.loads(arrays.pop("__meta__").tobytes().decode())
    except Exception as e:  # a corrupt record is a data error, name it
        raise ShardError(f"{where}: cannot decode record ({type(e).__name__}: {e})") from e
    return meta, arrays


def shard_name(source: str, shard_index: int, num_shards: int, k: int) -> str:
    return f"{source}-{shard_index:05d}-of-{num_shards:05d}-{k:04d}{SHARD_SUFFIX}"


# ----------------------------------------------------------------------------------------
# Writing
# ----------------------------------------------------------------------------------------


def _episode_records(ep: Episode, latents_per_record: int, latent_dtype) -> tuple[list[bytes], list[tuple[int, int]]]:
    """The episode's records and the latent range [a, b) each holds."""
    latents, rewards, reward_mask, latent_step = ep.latents, ep.rewards, ep.reward_mask, ep.latent_step
    if not latents:
        raise SchemaError(f"episode {ep.episode_id}: cannot shard an episode without latents")
    if rewards is None or reward_mask is None:
        raise SchemaError(f"episode {ep.episode_id}: rewards not labelled (data_pipeline.labels)")
    if latent_step is None:
        raise SchemaError(f"episode {ep.episode_id}: no latent_step (latents set on an episode without clocks)")
    ep.validate()
    n_lat = ep.num_latents
    ranges = [(a, min(a + latents_per_record, n_lat)) for a in range(0, n_lat, latents_per_record)]

    def lat(a, b):
        return {f"latents/{v}": latents[v][a:b].astype(latent_dtype) for v in ep.views}

    meta = {
        "kind": "episode",
        "schema_version": SCHEMA_VERSION,
        "episode_id": ep.episode_id,
        "source": ep.source,
        "embodiment": ep.embodiment,
        "control_hz": ep.control_hz,
        "video_fps": ep.video_fps,
        "views": list(ep.views),
        "instruction": ep.instruction,
        "text_id": ep.text_id,
        "segments": [s.to_json() for s in ep.segments],
        "outcome": ep.outcome,
        "origin": ep.origin,
        "latent_range": list(ranges[0]),
        "meta": ep.meta,
    }
    arrays = {
        "timestamps": ep.timestamps.astype(np.float64),
        "state": ep.state.astype(np.float32),
        "state_mask": (ep.state_mask > 0).astype(np.uint8),
        "actions": ep.actions.astype(np.float32),
        "action_mask": (ep.action_mask > 0).astype(np.uint8),
        "rewards": rewards.astype(np.float32),
        "reward_mask": (reward_mask > 0).astype(np.uint8),
        "latent_step": latent_step.astype(np.int32),
        **lat(*ranges[0]),
    }
    records = [encode_record(meta, arrays)]
    for a, b in ranges[1:]:
        records.append(
            encode_record({"kind": "latents", "episode_id": ep.episode_id, "latent_range": [a, b]}, lat(a, b))
        )
    return records, ranges


def write_shard(
    path: str | os.PathLike,
    episodes: Iterable[Episode],
    texts: dict[str, tuple[str, np.ndarray]],
    *,
    inputs: Iterable[str] = (),
    latents_per_record: int = 64,
    latent_dtype=np.float16,
    encoder_name: str = "",
) -> dict:
    """Write one shard file and then its manifest (atomically: tmp file + rename).

    texts: text_id -> (instruction text, embedding [L, D]) for the episodes' text ids.
    Returns the manifest dict.
    """
    path = Path(path)
    tmp = path.with_name(path.name + ".tmp")
    writer = ArrayRecordWriter(str(tmp), WRITER_OPTIONS)
    entries, views, latent_shape = [], set(), None
    record = 0
    used_texts: dict[str, dict] = {}
    try:
        for ep in episodes:
            recs, ranges = _episode_records(ep, latents_per_record, latent_dtype)
            assert ep.latents and ep.reward_mask is not None  # _episode_records raised otherwise
            shape = list(next(iter(ep.latents.values())).shape[1:])
            if latent_shape is not None and shape != latent_shape:
                raise SchemaError(
                    f"episode {ep.episode_id}: latent shape {shape} differs from {latent_shape} in shard {path.name}"
                )
            latent_shape = shape
            refs = []
            for rec, (a, b) in zip(recs, ranges, strict=True):
                writer.write(rec)
                refs.append([record, a, b])
                record += 1
            views.update(ep.views)
            entries.append(
                {
                    "episode_id": ep.episode_id,
                    "source": ep.source,
                    "embodiment": ep.embodiment,
                    "shard": path.name,
                    "records": refs,
                    "num_latents": ep.num_latents,
                    "num_steps": ep.num_steps,
                    "num_frames": ep.num_frames,
                    "views": list(ep.views),
                    "text_id": ep.text_id,
                    "has_rewards": bool(np.any(ep.reward_mask > 0)),
                    "outcome": ep.outcome,
                    "duration_s": ep.duration_s,
                    "control_hz": ep.control_hz,
                    "video_fps": ep.video_fps,
                    "origin": ep.origin,
                }
            )
            if ep.text_id and ep.text_id not in used_texts:
                if ep.text_id not in texts:
                    raise SchemaError(f"episode {ep.episode_id}: text id {ep.text_id} has no embedding")
                text, emb = texts[ep.text_id]
                writer.write(
                    encode_record(
                        {"kind": "text", "text_id": ep.text_id, "text": text, "encoder": encoder_name},
                        {"embedding": emb.astype(np.float32)},
                    )
                )
                used_texts[ep.text_id] = {
                    "shard": path.name,
                    "record": record,
                    "length": int(emb.shape[0]),
                    "dim": int(emb.shape[1]),
                    "text": text,
                }
                record += 1
    finally:
        writer.close()
    os.replace(tmp, path)
    manifest = {
        "schema_version": SCHEMA_VERSION,
        "views": [v for v in VIEW_NAMES if v in views],
        "latent_shape": latent_shape,
        "embodiments": embodiment_table(e["embodiment"] for e in entries),
        "episodes": entries,
        "texts": used_texts,
        "inputs": sorted(inputs),
    }
    _write_json(path.with_name(path.name[: -len(SHARD_SUFFIX)] + MANIFEST_SUFFIX), manifest)
    return manifest


def _write_json(path: Path, obj) -> None:
    tmp = path.with_name(path.name + ".tmp")
    tmp.write_text(json.dumps(obj, indent=1))
    os.replace(tmp, path)


def manifest_path(shard_path: str | os.PathLike) -> Path:
    p = Path(shard_path)
    return p.with_name(p.name[: -len(SHARD_SUFFIX)] + MANIFEST_SUFFIX)


def is_finished(shard_path: str | os.PathLike) -> bool:
    """A shard is finished iff its manifest exists (it is written after the shard is closed)."""
    return manifest_path(shard_path).exists() and Path(shard_path).exists()


def merge_manifests(manifests: list[dict], where: str = "") -> dict:
    """One index from several manifests; duplicate episode ids are an error, texts dedup."""
    episodes, texts, views, inputs, shape = [], {}, set(), [], None
    seen: dict[str, str] = {}
    table: dict[str, dict] = {}
    for m in manifests:
        if m.get("schema_version") != SCHEMA_VERSION:
            raise ShardError(f"{where}: manifest schema version {m.get('schema_version')} != {SCHEMA_VERSION}")
        if m["latent_shape"] is not None:
            if shape is not None and list(m["latent_shape"]) != list(shape):
                raise ShardError(f"{where}: latent shapes differ across shards: {shape} vs {m['latent_shape']}")
            shape = m["latent_shape"]
        for e in m["episodes"]:
            if e["episode_id"] in seen:
                raise ShardError(
                    f"{where}: episode {e['episode_id']} is in both {seen[e['episode_id']]} and {e['shard']}"
                )
            seen[e["episode_id"]] = e["shard"]
            episodes.append(e)
        for k, v in m["texts"].items():
            texts.setdefault(k, v)
        for name, spec in (m.get("embodiments") or {}).items():
            if table.setdefault(name, spec) != spec:
                raise ShardError(
                    f"{where}: embodiment {name!r} is recorded differently across shards: {table[name]} vs {spec}"
                )
        views.update(m["views"])
        inputs.extend(m.get("inputs", []))
    episodes.sort(key=lambda e: (e["source"], e["episode_id"]))
    return {
        "schema_version": SCHEMA_VERSION,
        "views": [v for v in VIEW_NAMES if v in views],
        "latent_shape": shape,
        "embodiments": dict(sorted(table.items())),
        "episodes": episodes,
        "texts": dict(sorted(texts.items())),
        "inputs": sorted(inputs),
    }


def read_manifests(directory: str | os.PathLike) -> list[dict]:
    out = []
    for p in sorted(Path(directory).glob("*" + MANIFEST_SUFFIX)):
        try:
            out.append(json.loads(p.read_text()))
        except json.JSONDecodeError as e:
            raise ShardError(f"{p}: corrupt manifest ({e})") from e
    return out


BUILD_FILE = "build.json"


def check_build_record(directory: str | os.PathLike, record: dict) -> None:
    """Record what encodes the shards of `directory` (the VAE and text encoder specs, the
    encoder weights' identity, each view's pixel size) in `build.json`, or check that a
    rerun into it uses the same: a build that would mix encoders fails naming both."""
    path = Path(directory) / BUILD_FILE
    if path.exists():
        old = json.loads(path.read_text())
        if old != record:
            changed = {
                k: (old.get(k), record.get(k)) for k in sorted(set(old) | set(record)) if old.get(k) != record.get(k)
            }
            raise ShardError(
                f"{directory}: its shards were encoded otherwise; changed (built with, asked for now): {changed}. "
                "Build into a fresh directory: one shard set never mixes encoders"
            )
        return
    _write_json(path, record)


def finalize(directory: str | os.PathLike) -> dict:
    """Merge every manifest into index.json (with the build record of `build.json`, when
    there is one: what encoded the shards) and compute stats.json. Returns the index."""
    directory = Path(directory)
    index = merge_manifests(read_manifests(directory), str(directory))
    if (directory / BUILD_FILE).exists():
        index["build"] = json.loads((directory / BUILD_FILE).read_text())
    _write_json(directory / "index.json", index)
    ss = ShardSet(directory, index)
    _write_json(
        directory / "stats.json", stats_lib.compute_stats(ss.read_episode(r, latent_range=(0, 0)) for r in ss.episodes)
    )
    return index


def write_shard_set(
    directory: str | os.PathLike,
    episodes: list[Episode],
    texts: dict[str, tuple[str, np.ndarray]],
    *,
    episodes_per_shard: int = 8,
    latents_per_record: int = 64,
) -> ShardSet:
    """Write encoded, labelled in-memory episodes as a finished shard set (per source), then
    index.json and stats.json. For tests and small demos; `build` is the corpus path."""
    directory = Path(directory)
    directory.mkdir(parents=True, exist_ok=True)
    by_source: dict[str, list[Episode]] = {}
    for ep in episodes:
        by_source.setdefault(ep.source, []).append(ep)
    for source, eps in sorted(by_source.items()):
        for k in range(0, len(eps), episodes_per_shard):
            write_shard(
                directory / shard_name(source, 0, 1, k // episodes_per_shard),
                eps[k : k + episodes_per_shard],
                texts,
                latents_per_record=latents_per_record,
            )
    finalize(directory)
    return ShardSet.open(directory)


# ----------------------------------------------------------------------------------------
# Reading
# ----------------------------------------------------------------------------------------


@dataclass(frozen=True)
class EpisodeRef:
    episode_id: str
    source: str
    embodiment: str
    shard: str
    records: tuple[tuple[int, int, int], ...]  # (record, latent_start, latent_end)
    num_latents: int
    num_steps: int
    num_frames: int
    views: tuple[str, ...]
    text_id: str
    has_rewards: bool
    outcome: str
    duration_s: float
    control_hz: float
    video_fps: float
    origin: str = ""

    @classmethod
    def from_json(cls, d: dict) -> EpisodeRef:
        names = {f.name for f in dataclasses.fields(cls)}
        kw = {k: v for k, v in d.items() if k in names}
        kw["records"] = tuple(tuple(r) for r in d["records"])
        kw["views"] = tuple(d["views"])
        return cls(**kw)


class ShardSet:
    """Read access to a finished shard set (see the module docstring)."""

    def __init__(self, directory: str | os.PathLike, index: dict):
        self.directory = Path(directory)
        self.index = index
        # the set's embodiment table: declared embodiments become known to this process
        register_table(index.get("embodiments"), str(self.directory / "index.json"))
        self.embodiments: dict[str, dict] = index.get("embodiments") or {}
        self.episodes: list[EpisodeRef] = [EpisodeRef.from_json(e) for e in index["episodes"]]
        self.views: tuple[str, ...] = tuple(index["views"])
        self.latent_shape: tuple[int, ...] | None = tuple(index["latent_shape"]) if index["latent_shape"] else None
        self.texts: dict[str, dict] = index["texts"]
        self._readers: dict[str, ArrayRecordReader] = {}
        stats_path = self.directory / "stats.json"
        self.stats: dict | None = json.loads(stats_path.read_text()) if stats_path.exists() else None

    @classmethod
    def open(cls, directory: str | os.PathLike) -> ShardSet:
        """Open index.json, or merge the manifests when no index was written yet."""
        directory = Path(directory)
        if not directory.is_dir():
            raise ShardError(f"{directory}: not a directory")
        index_path = directory / "index.json"
        if index_path.exists():
            index = json.loads(index_path.read_text())
        else:
            manifests = read_manifests(directory)
            if not manifests:
                raise ShardError(f"{directory}: no index.json and no shard manifests")
            index = merge_manifests(manifests, str(directory))
        if index.get("schema_version") != SCHEMA_VERSION:
            raise ShardError(f"{index_path}: schema version {index.get('schema_version')} != {SCHEMA_VERSION}")
        return cls(directory, index)

    def __getstate__(self):  # picklable for grain worker processes: readers reopen lazily
        state = dict(self.__dict__)
        state["_readers"] = {}
        return state

    def by_source(self, source: str) -> list[EpisodeRef]:
        return [e for e in self.episodes if e.source == source]

    def _reader(self, shard: str) -> ArrayRecordReader:
        if shard not in self._readers:
            path = self.directory / shard
            if not path.exists():
                raise ShardError(f"{path}: shard listed in the index is missing")
            self._readers[shard] = ArrayRecordReader(str(path), "readahead_buffer_size:0")
        return self._readers[shard]

    def _read(self, shard: str, record: int) -> tuple[dict, dict[str, np.ndarray]]:
        data = self._reader(shard).read([record])[0]
        return decode_record(data, f"{self.directory / shard} record {record}")

    def read_episode(self, ref: EpisodeRef, latent_range: tuple[int, int] | None = None) -> Episode:
        """The episode with control arrays in full and latents for `latent_range` [a, b)
        (all latents by default; (0, 0) reads none beyond what the first record holds and
        returns latents as empty arrays)."""
        a, b = latent_range if latent_range is not None else (0, ref.num_latents)
        if not 0 <= a <= b <= ref.num_latents:
            raise ShardError(f"episode {ref.episode_id}: latent range [{a}, {b}) outside [0, {ref.num_latents})")
        meta, arrays = self._read(ref.shard, ref.records[0][0])
        if meta.get("episode_id") != ref.episode_id:
            raise ShardError(
                f"{ref.shard} record {ref.records[0][0]}: holds {meta.get('episode_id')}, index says {ref.episode_id}"
            )
        parts: dict[str, list[np.ndarray]] = {v: [] for v in ref.views}
        for rec, ra, rb in ref.records:
            if rb <= a or ra >= b:
                continue
            rec_arrays = arrays if rec == ref.records[0][0] else self._read(ref.shard, rec)[1]
            for v in ref.views:
                parts[v].append(rec_arrays[f"latents/{v}"][max(a, ra) - ra : min(b, rb) - ra])
        shape = tuple(self.latent_shape or (0, 0, 0))
        latents = {
            v: (np.concatenate(p).astype(np.float32) if p else np.zeros((0,) + shape, np.float32))
            for v, p in parts.items()
        }
        ep = Episode(
            episode_id=ref.episode_id,
            source=meta["source"],
            embodiment=meta["embodiment"],
            control_hz=meta["control_hz"],
            video_fps=meta["video_fps"],
            timestamps=arrays["timestamps"],
            state=arrays["state"],
            state_mask=arrays["state_mask"].astype(np.float32),
            actions=arrays["actions"],
            action_mask=arrays["action_mask"].astype(np.float32),
            views=tuple(meta["views"]),
            instruction=meta["instruction"],
            segments=[Segment.from_json(s) for s in meta["segments"]],
            outcome=meta["outcome"],
            latents=latents,
            rewards=arrays["rewards"],
            reward_mask=arrays["reward_mask"].astype(np.float32),
            text_id=meta["text_id"],
            origin=meta["origin"],
            meta=dict(meta.get("meta", {})),
            latent_step=arrays["latent_step"],
        )
        ep.meta["latent_range"] = [a, b]
        return ep

    def text_embedding(self, text_id: str) -> np.ndarray:
        """[L, D] float32 at its true length."""
        if text_id not in self.texts:
            raise ShardError(f"{self.directory}: text id {text_id!r} not in the index")
        t = self.texts[text_id]
        meta, arrays = self._read(t["shard"], t["record"])
        if meta.get("text_id") != text_id:
            raise ShardError(f"{t['shard']} record {t['record']}: holds text {meta.get('text_id')}, not {text_id}")
        return arrays["embedding"].astype(np.float32)

    def text_table(self) -> dict[str, np.ndarray]:
        return {k: self.text_embedding(k) for k in self.texts}

    def close(self) -> None:
        for r in self._readers.values():
            r.close()
        self._readers.clear()
