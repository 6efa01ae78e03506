"""LeRobot datasets (format v2.1 and v3.0, local directories) -> `Episode`s.

A LeRobot dataset is a directory with `meta/info.json` (the format version, `fps`, the
features with their dtype, shape and names, the path templates of the data and video files).
Each episode's frames are rows of a Parquet table (read with pyarrow: the state and action
vectors, the timestamp, frame / episode / task indices, optional reward and flag columns) and
each camera is an MP4 (AV1 by default; decoded with PyAV):

- v2.1: `meta/episodes.jsonl` ({episode_index, tasks, length} per line), `meta/tasks.jsonl`,
  one Parquet file per episode (`data/chunk-XXX/episode_XXXXXX.parquet`) and one MP4 per
  episode and camera (`videos/chunk-XXX/<camera>/episode_XXXXXX.mp4`).
- v3.0: `meta/episodes/chunk-XXX/file-XXX.parquet` (one row per episode: tasks, length, the
  data file and row range, and per camera the video file and its [from, to) seconds),
  `meta/tasks.parquet`; Parquet and MP4 files hold many episodes each, concatenated.

Ingest takes one episode at a time (an input `<root>/#episode-000012`, so an interrupted run
resumes per episode, as MCAP logs resume per file). The mapping is a topic map
(data_pipeline.topic_maps) whose "topics" are the dataset's feature keys:

    embodiment: {name: so100, slots: {left_joints: 5, left_gripper: 1}, action_kind: absolute}
    source: robot
    video_fps: 10                        # the video clock (default 20); frames are resampled
    cameras: {head: observation.images.front, left_wrist: observation.images.wrist}
    state:                               # joint_state selects the feature's named dims
      - {topic: observation.state, type: joint_state, slot: left_joints,
         joints: [shoulder_pan, shoulder_lift, elbow_flex, wrist_flex, wrist_roll]}
      - {topic: observation.state, type: joint_state, slot: left_gripper, joints: [gripper],
         scale: 0.01}                    # value * scale + offset, as for MCAP streams
    actions:                             # json_array takes the feature's dims in order
      - {topic: action, type: json_array, layout: ["left_joints:5", "left_gripper:1"]}
    lerobot:                             # optional labels from per-frame features
      progress: next.reward              # progress in [0, 1] of every frame: one-step segments
      success: next.success              # a true value at any frame: outcome success, else failure
      outcome: success                   # the outcome of every episode when there is no success feature

The control clock is the dataset's `fps` (one action per frame), so a LeRobot map has no
`control_hz`; `instruction` and `annotations` do not apply (the instruction is the episode's
task). A clip is 4n + 1 video frames: the steps after the last such frame are dropped and
noted. A non-finite state or action value masks that stream's dims at those steps
(`nonfinite: mask`, as for MCAP logs) or skips the episode (`skip`), each named; `split` is
refused for LeRobot episodes.
"""

from __future__ import annotations

import functools
import json
import re
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np
import pyarrow as pa
import pyarrow.parquet as pq

from data_pipeline import ego
from data_pipeline.ego import IngestError
from data_pipeline.topic_maps import Stream, TopicMap, TopicMapError
from tau0_jax.base.schema import ACTION_DIM, OUTCOMES, VIEW_NAMES, Episode, SchemaError, Segment

__all__ = [
    "EPISODE_PREFIX",
    "LABEL_KEYS",
    "SUPPORTED_VERSIONS",
    "check_map",
    "dataset_root",
    "episode_files",
    "episode_inputs",
    "find_datasets",
    "ingest_episode",
    "is_episode_input",
    "looks_like_hub_id",
    "read_info",
]

SUPPORTED_VERSIONS = ("v2.1", "v3.0")
EPISODE_PREFIX = "#episode-"  # an input names one episode of a dataset: <root>/#episode-000012
LABEL_KEYS = ("progress", "success", "outcome")  # of a map's `lerobot:` section
_HUB_ID = re.compile(r"^[A-Za-z0-9][\w.-]*/[\w.-]+$")


# ------------------------------------------------------------------ finding datasets


def is_dataset(path: Path) -> bool:
    return (path / "meta" / "info.json").is_file()


def find_datasets(directory: Path) -> list[Path]:
    """Every LeRobot dataset root at or under `directory`."""
    if is_dataset(directory):
        return [directory]
    return sorted(
        q.parent.parent for q in directory.rglob("info.json") if q.parent.name == "meta" and is_dataset(q.parent.parent)
    )


def looks_like_hub_id(text: str) -> bool:
    """`lerobot/pusht`: an owner/name that is not a local path."""
    return bool(_HUB_ID.match(text)) and not Path(text).exists()


def is_episode_input(path: Path) -> bool:
    return path.name.startswith(EPISODE_PREFIX)


def dataset_root(path: Path) -> Path:
    return path.parent


def episode_index(path: Path) -> int:
    return int(path.name.removeprefix(EPISODE_PREFIX))


def read_info(root: Path) -> dict[str, Any]:
    """meta/info.json, its format version checked (IngestError naming the file)."""
    file = root / "meta" / "info.json"
    try:
        info = json.loads(file.read_text())
    except (OSError, json.JSONDecodeError) as e:
        raise IngestError(f"{file}: cannot read the dataset's info ({e})") from e
    version = info.get("codebase_version")
    if version not in SUPPORTED_VERSIONS:
        raise IngestError(
            f"{file}: LeRobot format {version!r} is not supported (supported: {', '.join(SUPPORTED_VERSIONS)}); "
            "LeRobot's own converter upgrades older datasets"
        )
    for key in ("fps", "features", "data_path", "video_path"):
        if key not in info:
            raise IngestError(f"{file}: has no {key!r}")
    return info


def _metadata_identity(root: Path) -> tuple:
    """(path, size, mtime) of every metadata file: what the episodes table is read from."""
    files = sorted(q for q in (root / "meta").rglob("*") if q.is_file())
    return tuple((str(q), q.stat().st_size, q.stat().st_mtime_ns) for q in files)


def episodes_table(root: Path, info: dict[str, Any]) -> dict[int, dict[str, Any]]:
    """episode_index -> its row of the episodes metadata (tasks, length; v3.0: file offsets).
    Read once per process while the metadata files are unchanged (every episode input of a
    dataset asks for it)."""
    return _episodes_table(root, info["codebase_version"], _metadata_identity(root))


@functools.lru_cache(maxsize=8)
def _episodes_table(root: Path, version: str, identity: tuple) -> dict[int, dict[str, Any]]:
    del identity  # the cache key: a changed metadata file is read again
    rows: list[dict[str, Any]] = []
    if version == "v2.1":
        file = root / "meta" / "episodes.jsonl"
        try:
            rows = [json.loads(line) for line in file.read_text().splitlines() if line.strip()]
        except (OSError, json.JSONDecodeError) as e:
            raise IngestError(f"{file}: cannot read the episodes metadata ({e})") from e
    else:
        files = sorted((root / "meta" / "episodes").rglob("*.parquet"))
        if not files:
            raise IngestError(f"{root / 'meta' / 'episodes'}: no episodes metadata (Parquet files)")
        for file in files:
            try:
                rows += pq.read_table(file).to_pylist()
            except (OSError, pa.ArrowException) as e:
                raise IngestError(f"{file}: cannot read the episodes metadata ({e})") from e
    return {int(r["episode_index"]): r for r in rows}


def episode_inputs(root: Path) -> list[Path]:
    """One input per episode of the dataset at `root`."""
    info = read_info(root)
    return [root / f"{EPISODE_PREFIX}{i:06d}" for i in sorted(episodes_table(root, info))]


# ------------------------------------------------------------------ the map


def check_map(tm: TopicMap, root: Path, info: dict[str, Any] | None = None) -> None:
    """The map against the dataset (`info`: its meta/info.json, read when not given): every
    feature it names exists (cameras are videos, state and action features are vectors,
    named dims exist), labels keys are known. A TopicMapError names the map, the key and the
    dataset's features."""
    info = read_info(root) if info is None else info
    features: dict[str, Any] = info["features"]
    where = f"{tm.name or 'topic map'} for {root}"

    def need(key: str, what: str) -> dict[str, Any]:
        if key not in features:
            raise TopicMapError(
                f"{where}: {what} {key!r} is not a feature of the dataset (features: {sorted(features)})"
            )
        return features[key]

    if "control_hz" in tm.given and tm.control_hz != float(info["fps"]):
        raise TopicMapError(
            f"{where}: control_hz {tm.control_hz:g}: a LeRobot dataset's control clock is its fps "
            f"({info['fps']:g}, meta/info.json); leave control_hz out"
        )
    if tm.instruction or tm.annotations:
        raise TopicMapError(f"{where}: instruction / annotations do not apply to a LeRobot dataset (its tasks are)")
    for view, key in tm.cameras.items():
        dtype = need(key, f"camera {view}").get("dtype")
        if dtype == "image":
            raise TopicMapError(f"{where}: camera {view}: {key!r} is stored as images; only video features are read")
        if dtype != "video":
            raise TopicMapError(f"{where}: camera {view}: feature {key!r} is not a video ({dtype})")
    for kind, streams in (("state", tm.state), ("actions", tm.actions)):
        for s in streams:
            names = _names(need(s.topic, kind))
            missing = [j for j in s.joints if j not in names]
            if s.type == "joint_state" and missing:
                raise TopicMapError(f"{where}: {kind} {s.topic!r}: no dims named {missing} (names: {names})")
            if s.type == "pose":
                raise TopicMapError(f"{where}: {kind} {s.topic!r}: pose streams are not read from LeRobot features")
    labels = tm.lerobot
    unknown = sorted(set(labels) - set(LABEL_KEYS))
    if unknown:
        raise TopicMapError(f"{where}: lerobot: unknown key(s) {unknown} (known: {list(LABEL_KEYS)})")
    for key in ("progress", "success"):
        if labels.get(key):
            need(str(labels[key]), f"lerobot.{key}")
    if labels.get("outcome", "unknown") not in OUTCOMES:
        raise TopicMapError(f"{where}: lerobot.outcome {labels['outcome']!r} is not one of {list(OUTCOMES)}")


# ------------------------------------------------------------------ one episode


@dataclass(frozen=True)
class _Files:
    data: Path
    videos: dict[str, tuple[Path, float, float]]  # camera feature -> (file, from_s, to_s)


def _files(root: Path, info: dict[str, Any], row: dict[str, Any], cameras: list[str]) -> _Files:
    i = int(row["episode_index"])
    if info["codebase_version"] == "v2.1":
        chunk = i // int(info.get("chunks_size", 1000))
        data = root / info["data_path"].format(episode_chunk=chunk, episode_index=i)
        videos = {
            k: (root / info["video_path"].format(episode_chunk=chunk, video_key=k, episode_index=i), 0.0, np.inf)
            for k in cameras
        }
        return _Files(data, videos)
    data = root / info["data_path"].format(chunk_index=row["data/chunk_index"], file_index=row["data/file_index"])
    videos = {}
    for k in cameras:
        path = info["video_path"].format(
            video_key=k, chunk_index=row[f"videos/{k}/chunk_index"], file_index=row[f"videos/{k}/file_index"]
        )
        videos[k] = (root / path, float(row[f"videos/{k}/from_timestamp"]), float(row[f"videos/{k}/to_timestamp"]))
    return _Files(data, videos)


def episode_files(path: Path, tm: TopicMap | None) -> list[Path]:
    """The files an episode input's ingest reads (for its identity): info, episodes metadata,
    its data file and its camera videos."""
    root = dataset_root(path)
    out = [root / "meta" / "info.json"]
    try:
        info = read_info(root)
        out += sorted((root / "meta").rglob("episodes*"))
        row = episodes_table(root, info).get(episode_index(path))
        if row is not None:
            cams = sorted(tm.cameras.values()) if tm is not None else []
            files = _files(root, info, row, cams)
            out += [files.data] + [v[0] for v in files.videos.values()]
    except (IngestError, KeyError, ValueError):
        pass  # the ingest names what is wrong; the identity covers what exists
    return [q for q in out if q.is_file()]


def _column(table: pa.Table, key: str, file: Path) -> np.ndarray:
    """A feature column as [rows, dims] float64 (scalars and length-1 lists as [rows, 1])."""
    if key not in table.column_names:
        raise IngestError(f"{file}: no column {key!r} (columns: {table.column_names})")
    col = table.column(key).combine_chunks()
    if pa.types.is_list(col.type) or pa.types.is_fixed_size_list(col.type) or pa.types.is_large_list(col.type):
        values = col.to_pylist()
        widths = {len(v) for v in values}
        if len(widths) != 1:
            raise IngestError(f"{file}: column {key!r} has rows of {sorted(widths)} values")
        return np.asarray(values, np.float64).reshape(len(values), -1)
    return np.asarray(col.to_numpy(zero_copy_only=False), np.float64).reshape(-1, 1)


def _read_stream(s: Stream, values: np.ndarray, names: list[str], where: str) -> tuple[np.ndarray, np.ndarray]:
    """[T, 37] values and mask of one map stream from a feature's [T, n] values."""
    out = np.zeros((values.shape[0], ACTION_DIM))
    for t, row in enumerate(values):
        msg: Any = {"name": names, "position": row.tolist()} if s.type == "joint_state" else row.tolist()
        try:
            out[t] = s.read(msg, where)
        except SchemaError as e:
            raise IngestError(str(e)) from e
    return out, np.broadcast_to(s.mask(), out.shape)


def _names(spec: dict[str, Any]) -> list[str]:
    """A vector feature's dim names (a list, or groups {"motors": [...]} in some datasets)."""
    names = spec.get("names") or []
    if isinstance(names, dict):
        return [n for group in names.values() for n in group]
    return list(names)


def _read_video(file: Path, start_s: float, end_s: float, fps: float) -> np.ndarray:
    """The frames of `file` presented in [start_s, end_s) (half a frame of tolerance)."""
    import av  # PyAV (the `data` extra) loads only when a video is read
    from av.error import FFmpegError

    if not file.is_file():
        raise IngestError(f"{file}: missing video file")
    half = 0.5 / fps
    frames = []
    try:
        with av.open(str(file)) as container:
            stream = container.streams.video[0]
            if start_s > half and stream.time_base is not None:
                container.seek(int((start_s - half) / stream.time_base), stream=stream, backward=True)
            for frame in container.decode(stream):
                if frame.pts is None or frame.time_base is None:
                    raise IngestError(f"{file}: a video frame without a timestamp")
                t = float(frame.pts * frame.time_base)
                if t < start_s - half:
                    continue
                if t >= end_s - half:
                    break
                frames.append(frame.to_ndarray(format="rgb24"))
    except FFmpegError as e:
        raise IngestError(f"{file}: cannot decode video ({type(e).__name__}: {e})") from e
    if not frames:
        raise IngestError(f"{file}: no video frames in [{start_s:g}, {end_s:g}) s")
    return np.stack(frames)


def ingest_episode(path: Path, tm: TopicMap, *, nonfinite: str = "mask") -> tuple[Episode, list[str], list[str]]:
    """One episode input -> (Episode, notes, non-finite reports). IngestError names the file
    and what is wrong (a missing video, lengths that disagree, a missing column)."""
    root, i = dataset_root(path), episode_index(path)
    info = read_info(root)
    check_map(tm, root, info)
    rows = episodes_table(root, info)
    if i not in rows:
        raise IngestError(f"{root}: no episode {i} in the episodes metadata")
    row = rows[i]
    fps = float(info["fps"])
    files = _files(root, info, row, list(tm.cameras.values()))
    if not files.data.is_file():
        raise IngestError(f"{files.data}: missing data file of episode {i}")
    try:
        table = pq.read_table(files.data, filters=[("episode_index", "=", i)])
    except (OSError, pa.ArrowException) as e:
        raise IngestError(f"{files.data}: cannot read Parquet ({e})") from e
    table = table.sort_by("frame_index")
    n = table.num_rows
    length = int(row.get("length", n))
    frame_index = np.asarray(table.column("frame_index").to_numpy(), np.int64)
    if n != length or not np.array_equal(frame_index, np.arange(n)):
        raise IngestError(
            f"{files.data}: episode {i} has {n} rows (frame_index {frame_index[:1].tolist()}.."
            f"{frame_index[-1:].tolist()}) but the episodes metadata says {length} frames"
        )
    notes: list[str] = []
    where = f"{root}: episode {i}"
    # video first: its length must agree with the data's
    frames: dict[str, np.ndarray] = {}
    for view, key in tm.cameras.items():
        file, start, end = files.videos[key]
        video = _read_video(file, start, end, fps)
        if video.shape[0] != n:
            raise IngestError(
                f"{file}: camera {key!r} of episode {i} has {video.shape[0]} frames where its data has {n} rows"
            )
        if tm.video_fps != fps:
            video = ego.resample_frames(video, np.arange(n) / fps, tm.video_fps)
        frames[view] = video
    n_frames = 1 + 4 * ((next(iter(frames.values())).shape[0] - 1) // 4)
    if n_frames < 5:
        raise IngestError(f"{where}: only {n} frames ({n_frames} usable at {tm.video_fps:g} fps; need >= 5)")
    frames = {v: f[:n_frames] for v, f in frames.items()}
    T = int(np.floor((n_frames - 1) / tm.video_fps * fps + 1e-6)) + 1
    if T < n:
        notes.append(f"{where}: the last {n - T} of {n} steps dropped (a clip is 4n + 1 video frames)")

    vectors = {}
    reports: list[str] = []
    for kind, streams in (("state", tm.state), ("actions", tm.actions)):
        value, mask = np.zeros((T, ACTION_DIM)), np.zeros((T, ACTION_DIM), np.float32)
        for s in streams:
            raw = _column(table, s.topic, files.data)[:T]
            names = _names(info["features"][s.topic]) or [str(d) for d in range(raw.shape[1])]
            v, m = _read_stream(s, raw, names, f"{where}: {s.topic}")
            v, m = v.astype(np.float32), m.copy()
            bad = ~np.isfinite(v).all(1)  # steps where this stream's dims hold NaN / inf (after the cast)
            if bad.any():
                what = f"{where}: {kind} {s.topic!r}: non-finite values at {int(bad.sum())} steps"
                if nonfinite == "skip":
                    raise IngestError(f"{what}: episode skipped")
                if nonfinite != "mask":
                    raise IngestError(f"{what}; nonfinite={nonfinite!r} needs mask or skip here")
                v[bad], m[bad] = 0.0, 0.0  # that stream's dims at those steps, as MCAP ingest masks
                reports.append(f"{what}: masked")
            value += v
            mask = np.maximum(mask, m)
        vectors[kind] = (value.astype(np.float32), mask)

    labels = tm.lerobot
    outcome = str(labels.get("outcome", "unknown"))
    if labels.get("success"):
        flag = _column(table, str(labels["success"]), files.data)[:, 0]
        outcome = "success" if bool(np.any(flag > 0)) else "failure"
    segments: list[Segment] = []
    if labels.get("progress"):
        key = str(labels["progress"])
        progress = _column(table, key, files.data)[:T, 0]
        if not (np.isfinite(progress).all() and (progress >= 0).all() and (progress <= 1).all()):
            raise IngestError(
                f"{files.data}: lerobot.progress column {key!r} of episode {i} has values outside [0, 1] "
                f"({float(np.nanmin(progress)):g}..{float(np.nanmax(progress)):g})"
            )
        segments = [Segment(f"progress{t}", t, t + 1, float(p), True) for t, p in enumerate(progress)]
    tasks = list(row.get("tasks") or [])
    if len(tasks) > 1:
        notes.append(f"{where}: {len(tasks)} tasks {tasks}: the instruction is the first")
    state, state_mask = vectors["state"]
    actions, action_mask = vectors["actions"]
    ep = Episode(
        episode_id=f"lerobot-{root.name}-{i:06d}",
        source=tm.source,
        embodiment=tm.embodiment,
        control_hz=fps,
        video_fps=float(tm.video_fps),
        timestamps=np.arange(T) / fps,
        state=state,
        state_mask=state_mask,
        actions=actions,
        action_mask=action_mask,
        views=tuple(v for v in VIEW_NAMES if v in frames),
        instruction=str(tasks[0]) if tasks else "",
        segments=segments,
        outcome=outcome,
        frames=frames,
        origin=str(path),
        meta={
            "topic_map": tm.name,
            "lerobot_version": info["codebase_version"],
            "lerobot_episode": i,
            **({"robot_type": info["robot_type"]} if info.get("robot_type") else {}),
            **({"embodiment_spec": tm.declared} if tm.declared else {}),
        },
    )
    try:
        ep.validate()
    except SchemaError as e:
        raise IngestError(f"{where}: {e}") from e
    return ep, notes, reports
