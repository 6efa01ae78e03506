"""Ingested (not yet encoded) episodes on disk: one compressed `.npz` per episode.

`ingest` writes `<dir>/<source>/<episode_id>.npz`; `build` reads them. The archive holds the
same `__meta__` JSON and control-clock arrays as a shard's episode record (shards.py) plus
`frames/<view> [T_vid, H, W, 3] uint8`; rewards are not stored (labels are made at build).
"""

from __future__ import annotations

import io
import json
import os
from pathlib import Path

import numpy as np

from data_pipeline.shards import ShardError
from tau0_jax.base.schema import SCHEMA_VERSION, EmbodimentSpec, Episode, SchemaError, Segment, register_embodiment


def save_episode(directory: str | Path, ep: Episode) -> Path:
    """Write `<directory>/<source>/<episode_id>.npz` atomically; returns the path."""
    ep.validate()
    if ep.frames is None:
        raise SchemaError(f"episode {ep.episode_id}: no frames to save (episode files hold ingested video)")
    path = Path(directory) / ep.source / f"{ep.episode_id}.npz"
    path.parent.mkdir(parents=True, exist_ok=True)
    meta = {
        "schema_version": SCHEMA_VERSION,
        "episode_id": ep.episode_id,
        "source": ep.source,
        "embodiment": ep.embodiment,
        "control_hz": ep.control_hz,
        "video_fps": ep.video_fps,
        "views": list(ep.views),
        "instruction": ep.instruction,
        "segments": [s.to_json() for s in ep.segments],
        "outcome": ep.outcome,
        "origin": ep.origin,
        "meta": ep.meta,
    }
    arrays = {
        "timestamps": ep.timestamps,
        "state": ep.state,
        "state_mask": ep.state_mask.astype(np.uint8),
        "actions": ep.actions,
        "action_mask": ep.action_mask.astype(np.uint8),
        **{f"frames/{v}": ep.frames[v] for v in ep.views},
    }
    buf = io.BytesIO()
    np.savez_compressed(buf, __meta__=np.frombuffer(json.dumps(meta).encode(), np.uint8), **arrays)
    tmp = path.with_name(path.name + ".tmp")
    tmp.write_bytes(buf.getvalue())
    os.replace(tmp, path)
    return path


def load_episode(path: str | Path) -> Episode:
    try:
        with np.load(path, allow_pickle=False) as z:
            arrays = {k: z[k] for k in z.files}
    except Exception as e:
        raise ShardError(f"{path}: cannot read episode file ({type(e).__name__}: {e})") from e
    meta = json.loads(arrays.pop("__meta__").tobytes().decode())
    if meta.get("schema_version") != SCHEMA_VERSION:
        raise ShardError(f"{path}: schema version {meta.get('schema_version')} != {SCHEMA_VERSION}")
    declared = (meta.get("meta") or {}).get("embodiment_spec")
    if declared:  # an embodiment its topic map declared: known to this process from here on
        try:
            register_embodiment(EmbodimentSpec.from_json(declared, str(path)), str(path))
        except SchemaError as e:
            raise ShardError(str(e)) from e
    return Episode(
        episode_id=meta["episode_id"],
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
        frames={v: arrays[f"frames/{v}"] for v in meta["views"]},
        origin=meta["origin"],
        meta=meta["meta"],
    )


def list_episode_files(directory: str | Path) -> list[Path]:
    """Every `<source>/<id>.npz` under directory, sorted (the build's deterministic order)."""
    return sorted(p for p in Path(directory).glob("*/*.npz"))
