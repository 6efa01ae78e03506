"""Raw logs -> `Episode`s: MCAP robot/UMI/failure logs through a topic map, MP4 ego clips.

MCAP path (`ingest_mcap`):
1. Read every mapped topic with the `mcap` reader; decode each channel by its message
   encoding: `cdr` (ROS 2, mcap-ros2-support), `protobuf` (Foxglove schemas,
   mcap-protobuf-support) or `json`. A required topic that is absent -> IngestError.
2. Message times: log time, or the header/`timestamp` stamp with `clock: header`.
3. Gaps: consecutive samples of any required stream further apart than `gap_tolerance_s`.
   With `gap_policy: split` the log is cut into the gap-free intervals (each becomes an
   episode `<stem>-p<k>`; pieces shorter than `min_episode_s` are dropped with a logged
   reason); with `drop` a log with any gap is skipped.
4. Each interval [a, b] (common to all streams) gets a video clock a + k / video_fps
   (k < 4n+1 frames, trimmed) and a control clock a + j / control_hz up to the last frame;
   every stream takes the sample nearest in time to each tick (exact when clocks agree).
   A file whose records cannot be read to the end is a CorruptFileError naming the byte
   where reading stopped (`check_records`).
5. Labels: the sidecar `<stem>.labels.json` if present, else the last message on the
   annotations topic (a JSON labels document, data_pipeline.topic_maps), its keys renamed
   or left out by the map's `labels:` mapping (`map_labels`); the instruction topic fills
   the instruction when the document has none. Segment times are seconds from the log's
   first message; they are converted to control steps of each piece and clipped. A segment
   that is invalid, empty or shorter than one control step is skipped and named.
   The optional `demonstrator` (a non-empty string: an operator, a scripted policy) goes
   to the episode's `meta["demonstrator"]`.
6. Non-finite samples: a state or action sample holding NaN or inf (after the cast to
   float32) at a control step is handled by the `nonfinite` option: `mask` (default) zeroes
   that stream's values and mask dims at those steps, so the episode keeps every other
   stream and step and nothing non-finite is written; `split` cuts the piece around the
   affected steps (the parts become episodes as gap pieces do, short ones are dropped);
   `skip` drops the episode. Each case is reported in `IngestResult.nonfinite`, naming the
   episode, the stream and the number of control steps.
"""

from __future__ import annotations

import io
import json
from collections.abc import Callable
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np
from mcap.reader import make_reader
from mcap.stream_reader import StreamReader
from PIL import Image

from data_pipeline import ego, lerobot
from data_pipeline.ego import CorruptFileError, IngestError
from data_pipeline.topic_maps import LABEL_KEYS, SEGMENT_KEYS, LabelMapping, TopicMap
from tau0_jax.base.fields import SOURCES
from tau0_jax.base.schema import ACTION_DIM, OUTCOMES, VIEW_NAMES, Episode, SchemaError, Segment

NONFINITE_POLICIES = ("mask", "split", "skip")


@dataclass
class IngestResult:
    episodes: list[Episode]
    notes: list[str] = field(default_factory=list)  # dropped pieces and other logged decisions
    segments_skipped: list[str] = field(default_factory=list)  # invalid label segments, each named
    nonfinite: list[str] = field(default_factory=list)  # NaN/inf state/action steps: episode, stream, steps, action


_MAPPING_HINT = "a topic map's `labels:` mapping renames or ignores keys of another tool's labels"


def map_labels(doc, mapping: LabelMapping, where: str):
    """A labels document with its keys renamed or left out by the topic map's mapping
    (theirs -> ours, in the document and in each segment); other keys are kept as they are,
    for `check_label_keys`. Two keys that end up as one (`task` renamed to `instruction`
    next to an `instruction`) are an IngestError naming both."""
    if not isinstance(doc, dict):
        return doc

    def rename(d: dict[str, Any], renames: dict[str, str], ignore: tuple[str, ...], what: str) -> dict:
        out: dict = {}
        origin: dict[str, str] = {}
        for theirs, value in d.items():
            if theirs in ignore:
                continue
            ours = renames.get(theirs, theirs)
            if ours in out:
                raise IngestError(f"{where}: {what}: keys {origin[ours]!r} and {theirs!r} both give {ours!r}")
            out[ours], origin[ours] = value, theirs
        return out

    out = rename(doc, mapping.keys, mapping.ignore, "labels")
    if isinstance(out.get("segments"), list):
        renames = mapping.segment_renames()
        out["segments"] = [
            rename(d, renames, mapping.segment_ignore, f"labels segment {i}") if isinstance(d, dict) else d
            for i, d in enumerate(out["segments"])
        ]
    return out


def check_label_keys(doc: dict, where: str) -> None:
    """Unknown or misspelled keys of a labels document (or of one of its segments) are an
    IngestError naming the key, as unknown topic-map keys are."""
    if not isinstance(doc, dict):
        raise IngestError(f"{where}: a labels document is a JSON object, got {type(doc).__name__}")
    unknown = sorted(set(doc) - set(LABEL_KEYS))
    if unknown:
        raise IngestError(f"{where}: unknown labels key(s) {unknown} (known: {list(LABEL_KEYS)}; {_MAPPING_HINT})")
    segments = doc.get("segments", [])
    if not isinstance(segments, list):
        raise IngestError(f"{where}: labels 'segments' must be a list, got {type(segments).__name__}")
    for i, d in enumerate(segments):
        if not isinstance(d, dict):
            raise IngestError(f"{where}: labels segment {i} must be an object, got {d!r}")
        unknown = sorted(set(d) - set(SEGMENT_KEYS))
        if unknown:
            raise IngestError(
                f"{where}: labels segment {i}: unknown key(s) {unknown} (known: {list(SEGMENT_KEYS)}; {_MAPPING_HINT})"
            )


def segment_bounds(d: dict, control_hz: float) -> tuple[float, float]:
    """A labels segment's [start, end) in control steps of the log: from start_step/end_step,
    or start_s/end_s (seconds from the log's first message) times control_hz."""
    if "start_step" in d or "end_step" in d:
        return float(d["start_step"]), float(d["end_step"])
    return float(d["start_s"]) * control_hz, float(d["end_s"]) * control_hz


def segment_problem(d: dict) -> str | None:
    """Why a labels segment cannot be used (None when it can): missing, mixed or non-numeric
    bounds, end before or equal to start, progress outside [0, 1], a success that is not
    true/false."""
    steps, seconds = ("start_step" in d or "end_step" in d), ("start_s" in d or "end_s" in d)
    if steps and seconds:
        return "gives both seconds (start_s/end_s) and control steps (start_step/end_step): one of the two"
    keys = ("start_step", "end_step") if steps else ("start_s", "end_s")
    try:
        start, end = float(d[keys[0]]), float(d[keys[1]])
    except (KeyError, TypeError, ValueError):
        return f"needs numeric {keys[0]} and {keys[1]}, got {keys[0]}={d.get(keys[0])!r}, {keys[1]}={d.get(keys[1])!r}"
    if not (np.isfinite(start) and np.isfinite(end)) or end < start:
        return f"{keys[1]}={end} is before {keys[0]}={start}" if end < start else f"non-finite bounds {start}, {end}"
    if end == start:
        return f"{keys[1]}={end} equals {keys[0]}={start}: an empty segment (a segment covers [start, end))"
    progress = d.get("progress", 1.0)
    if isinstance(progress, bool) or not isinstance(progress, (int, float)) or not 0.0 <= progress <= 1.0:
        return f"progress={progress!r} is not a number in [0, 1]"
    if not isinstance(d.get("success", True), bool):
        return f"success={d.get('success')!r} is not true or false"
    return None


@dataclass
class _Series:
    times: np.ndarray  # [N] int64 ns, ascending
    values: list  # decoded messages (or image bytes)


def _decoders():
    # the ROS 2 / protobuf decoders (the `data` extra) load only when an MCAP log is read
    from mcap_protobuf.decoder import DecoderFactory as ProtoFactory
    from mcap_ros2.decoder import DecoderFactory as Ros2Factory

    return [Ros2Factory(), ProtoFactory()]


def _stamp_ns(msg) -> int | None:
    hdr = msg.get("timestamp") if isinstance(msg, dict) else getattr(getattr(msg, "header", None), "stamp", None)
    if hdr is None and not isinstance(msg, dict):
        ts = getattr(msg, "timestamp", None)  # foxglove protobuf
        if ts is not None and hasattr(ts, "ToNanoseconds"):
            return int(ts.ToNanoseconds())
    if hdr is None:
        return None
    sec = hdr["sec"] if isinstance(hdr, dict) else hdr.sec
    nsec = hdr.get("nanosec", hdr.get("nsec", 0)) if isinstance(hdr, dict) else hdr.nanosec
    return int(sec) * 1_000_000_000 + int(nsec)


def check_records(path: Path) -> None:
    """Read an MCAP file's records from its start, CRCs checked: a file whose records stop
    before its end (cut off, or overwritten) raises CorruptFileError naming the byte where
    reading stopped, the end of the last complete record."""
    size = path.stat().st_size
    offset = 0
    with open(path, "rb") as f:
        try:
            for _ in StreamReader(f, skip_magic=False, validate_crcs=True).records:
                offset = f.tell()
        except Exception as e:  # the mcap reader raises many types on corrupt input
            why = f"{type(e).__name__}: {e}" if str(e) else type(e).__name__
            raise CorruptFileError(
                f"{path}: truncated or corrupt MCAP: reading stopped at byte {offset} of {size} "
                f"(the record there is cut off or unreadable: {why})"
            ) from e


def read_topics(path: Path, tm: TopicMap) -> tuple[dict[str, _Series], int]:
    """topic -> time-sorted decoded series for every mapped topic present; and the log start
    (the earliest camera/state/action message time, on the map's clock)."""
    wanted = tm.topics()
    raw: dict[str, list[tuple[int, object]]] = {}
    start = None
    with open(path, "rb") as f:
        reader = make_reader(f)
        summary = reader.get_summary()
        if summary is None:
            check_records(path)
            raise IngestError(f"{path}: MCAP has no summary section (still being written?)")
        present = {ch.topic for ch in summary.channels.values()}
        missing = [f"{t} ({wanted[t]})" for t in wanted if t not in present and _required(tm, t)]
        if missing:
            raise IngestError(f"{path}: missing mapped topic(s): {', '.join(missing)}")
        factories = _decoders()
        decoders: dict[int, Callable[[bytes], Any]] = {}
        for schema, channel, message in reader.iter_messages(topics=[t for t in wanted if t in present]):
            if channel.id not in decoders:
                decoders[channel.id] = _decoder_for(channel, schema, factories, path)
            msg = decoders[channel.id](message.data)
            t = message.log_time
            if tm.clock == "header" and channel.topic not in (tm.instruction, tm.annotations):
                stamp = _stamp_ns(msg)
                if stamp is None:
                    raise IngestError(f"{path}: topic {channel.topic} has no header stamp (clock: header)")
                t = stamp
            if channel.topic not in (tm.instruction, tm.annotations):  # the log start, on the chosen clock
                start = t if start is None else min(start, t)
            raw.setdefault(channel.topic, []).append((t, msg))
    series = {}
    for topic, items in raw.items():
        items.sort(key=lambda x: x[0])
        series[topic] = _Series(np.array([t for t, _ in items], np.int64), [m for _, m in items])
    return series, (start or 0)


def _required(tm: TopicMap, topic: str) -> bool:
    """Cameras and non-optional state/action streams are required; labels topics are not."""
    return topic in set(tm.cameras.values()) | {s.topic for s in tm.state + tm.actions if not s.optional}


def _decoder_for(channel, schema, factories, path) -> Callable[[bytes], Any]:
    if channel.message_encoding == "json":
        return lambda data: json.loads(data)
    for fac in factories:
        dec = fac.decoder_for(channel.message_encoding, schema)
        if dec is not None:
            return dec
    raise IngestError(
        f"{path}: topic {channel.topic}: no decoder for message encoding "
        f"{channel.message_encoding!r} (schema {getattr(schema, 'name', None)!r})"
    )


def decode_image(msg, where: str) -> np.ndarray:
    data = msg.get("data") if isinstance(msg, dict) else msg.data
    if data is None:
        raise IngestError(f"{where}: image message has no data")
    if isinstance(data, (list, tuple)):
        data = bytes(data)
    try:
        return np.asarray(Image.open(io.BytesIO(bytes(data))).convert("RGB"))
    except Exception as e:  # PIL raises several types for bad data
        raise IngestError(f"{where}: cannot decode image ({type(e).__name__}: {e})") from e


def _gap_free_intervals(series: list[np.ndarray], tol_ns: int) -> tuple[list[tuple[int, int]], list[str]]:
    """Intervals [a, b] (ns) covered by every series with no gap > tol; and gap descriptions."""
    a, b = max(s[0] for s in series), min(s[-1] for s in series)
    if b <= a:
        return [], ["streams do not overlap in time"]
    gaps = []
    for s in series:
        gaps.extend((int(s[i]), int(s[i + 1])) for i in np.nonzero(np.diff(s) > tol_ns)[0])
    gaps.sort()
    intervals, cur = [], a
    for g0, g1 in gaps:
        if g1 <= cur or g0 >= b:
            continue
        if g0 > cur:
            intervals.append((cur, g0))
        cur = max(cur, g1)
    if cur < b:
        intervals.append((cur, b))
    notes = [f"gap of {(g1 - g0) / 1e9:.3f} s at {(g0 - a) / 1e9:.3f} s" for g0, g1 in gaps]
    return intervals, notes


def _nearest(times: np.ndarray, grid: np.ndarray) -> np.ndarray:
    idx = np.clip(np.searchsorted(times, grid), 1, len(times) - 1)
    left, right = times[idx - 1], times[idx]
    return np.where(grid - left <= right - grid, idx - 1, idx) if len(times) > 1 else np.zeros_like(grid)


def _labels_doc(path: Path, tm: TopicMap, series: dict[str, _Series]) -> dict:
    sidecar = path.with_name(path.stem + ".labels.json")
    doc = {}
    if sidecar.exists():
        try:
            doc = json.loads(sidecar.read_text())
        except json.JSONDecodeError as e:
            raise IngestError(f"{sidecar}: invalid labels JSON ({e})") from e
    elif tm.annotations and tm.annotations in series:
        msg = series[tm.annotations].values[-1]
        text = msg.get("data") if isinstance(msg, dict) else msg.data
        if text is None:
            raise IngestError(f"{path}: annotations topic {tm.annotations}: message has no data")
        try:
            doc = json.loads(text)
        except json.JSONDecodeError as e:
            raise IngestError(f"{path}: annotations topic {tm.annotations}: invalid JSON ({e})") from e
    where = str(sidecar if sidecar.exists() else path)
    doc = map_labels(doc, tm.labels, where)
    if not doc.get("instruction") and tm.instruction and tm.instruction in series:
        msg = series[tm.instruction].values[-1]
        doc["instruction"] = msg.get("data") if isinstance(msg, dict) else msg.data
    check_label_keys(doc, where)
    if doc.get("outcome", "unknown") not in OUTCOMES:
        raise IngestError(f"{path}: labels outcome {doc.get('outcome')!r} not in {OUTCOMES}")
    if doc.get("source", tm.source) not in SOURCES:
        raise IngestError(f"{path}: labels source {doc.get('source')!r} not in {SOURCES}")
    who = doc.get("demonstrator")
    if "demonstrator" in doc and not (isinstance(who, str) and who.strip()):
        raise IngestError(f"{where}: labels demonstrator {who!r} is not a non-empty string")
    return doc


def _sample_streams(streams, series, grid, path) -> tuple[np.ndarray, np.ndarray, dict[str, np.ndarray]]:
    """(values [T, 37] float32, mask [T, 37], {topic: [T] bool steps whose sample holds NaN/inf}).

    A non-finite sample (also a float64 value that overflows float32) is masked out: the
    stream's dims at that step get value 0 and mask 0, so nothing non-finite is returned."""
    values = np.zeros((len(grid), ACTION_DIM), np.float64)
    mask = np.zeros((len(grid), ACTION_DIM), np.float32)
    present = []
    for s in streams:
        if s.topic not in series:
            continue  # optional stream absent
        ser = series[s.topic]
        idx = _nearest(ser.times, grid)
        m = s.mask() > 0
        cache: dict[int, np.ndarray] = {}
        for j, i in enumerate(idx):
            if i not in cache:
                try:
                    cache[i] = s.read(ser.values[i], f"{path}: topic {s.topic}")
                except SchemaError as e:
                    raise IngestError(str(e)) from e
            values[j, m] = cache[i][m]
        mask[:, m] = 1.0
        present.append((s.topic, m))
    with np.errstate(over="ignore"):  # a float64 value beyond float32's range becomes inf: caught below
        out = values.astype(np.float32)
    bad: dict[str, np.ndarray] = {}
    for topic, m in present:
        steps = ~np.isfinite(out[:, m]).all(axis=1)
        if steps.any():
            bad[topic] = bad.get(topic, np.zeros(len(grid), bool)) | steps
            out[np.ix_(steps, m)] = 0.0
            mask[np.ix_(steps, m)] = 0.0
    return out, mask, bad


def _control_grid(a: int, b: int, control_hz: float) -> np.ndarray:
    """Control ticks a + j / control_hz (ns) up to b."""
    T = int(np.floor((b - a) / 1e9 * control_hz + 1e-6)) + 1
    return a + np.round(np.arange(T) * 1e9 / control_hz).astype(np.int64)


def _describe_nonfinite(bad: dict[tuple[str, str], np.ndarray], t0_ns: int, grid: np.ndarray) -> str:
    """`state stream /j: 3 control step(s) with NaN/inf (at 1.200-1.267 s); ...` (seconds from t0)."""
    parts = []
    for (kind, topic), steps in sorted(bad.items()):
        at = (grid[steps] - t0_ns) / 1e9
        n = int(steps.sum())
        parts.append(f"{kind} stream {topic}: {n} control step(s) with NaN/inf (at {at.min():.3f}-{at.max():.3f} s)")
    return "; ".join(parts)


def _split_nonfinite(path, tm, series, intervals, log_start, result) -> list[tuple[int, int]]:
    """`nonfinite: split`: each interval cut around the control steps whose state or action
    sample holds NaN/inf (the runs of good steps remain), each cut reported."""
    out = []
    for a, b in intervals:
        grid = _control_grid(a, b, tm.control_hz)
        bad = {("state", t): v for t, v in _sample_streams(tm.state, series, grid, path)[2].items()}
        bad |= {("action", t): v for t, v in _sample_streams(tm.actions, series, grid, path)[2].items()}
        if not bad:
            out.append((a, b))
            continue
        any_bad = np.any(list(bad.values()), axis=0)
        good = np.flatnonzero(~any_bad)
        runs = np.split(good, np.flatnonzero(np.diff(good) > 1) + 1) if good.size else []
        pieces = [(int(grid[r[0]]), int(grid[r[-1]])) for r in runs if r.size > 1]
        result.nonfinite.append(
            f"{path}: episode {path.stem}: {_describe_nonfinite(bad, log_start, grid)}: "
            f"split around them ({int(any_bad.sum())} control step(s) cut, {len(pieces)} piece(s) left)"
        )
        out += pieces
    return out


def ingest_mcap(path: str | Path, tm: TopicMap, *, nonfinite: str = "mask") -> IngestResult:
    """One MCAP log -> episodes (see the module docstring). Raises IngestError to skip the file.

    nonfinite: what to do with NaN/inf state/action samples, one of NONFINITE_POLICIES."""
    if nonfinite not in NONFINITE_POLICIES:
        raise ValueError(f"nonfinite={nonfinite!r} is not one of {NONFINITE_POLICIES}")
    path = Path(path)
    try:
        series, log_start = read_topics(path, tm)
    except IngestError:
        raise
    except Exception as e:  # the mcap reader raises many types on corrupt input
        check_records(path)  # a truncated or corrupt file: named with the byte where reading stopped
        raise IngestError(f"{path}: cannot read MCAP ({type(e).__name__}: {e})") from e
    required = [t for t in tm.topics() if _required(tm, t) and t in series]
    empty = [t for t in tm.topics() if _required(tm, t) and t not in series]
    if empty:
        raise IngestError(f"{path}: mapped topic(s) without messages: {', '.join(empty)}")
    doc = _labels_doc(path, tm, series)
    intervals, gap_notes = _gap_free_intervals([series[t].times for t in required], int(tm.gap_tolerance_s * 1e9))
    result = IngestResult([])
    if gap_notes and tm.gap_policy == "drop":
        raise IngestError(f"{path}: {gap_notes[0]} (gap_policy: drop; {len(gap_notes)} gap(s))")
    result.notes.extend(f"{path}: {n}, split" for n in gap_notes)
    if nonfinite == "split":
        intervals = _split_nonfinite(path, tm, series, intervals, log_start, result)
    for k, (a, b) in enumerate(intervals):
        n_frames = int(np.floor((b - a) / 1e9 * tm.video_fps + 1e-6)) + 1
        n_frames = 1 + 4 * ((n_frames - 1) // 4)
        duration = (n_frames - 1) / tm.video_fps
        if duration < tm.min_episode_s or n_frames < 5:
            result.notes.append(
                f"{path}: piece {k} of {(b - a) / 1e9:.3f} s dropped (shorter than min_episode_s={tm.min_episode_s})"
            )
            continue
        T = int(np.floor(duration * tm.control_hz + 1e-6)) + 1
        ctrl = a + np.round(np.arange(T) * 1e9 / tm.control_hz).astype(np.int64)
        vid = a + np.round(np.arange(n_frames) * 1e9 / tm.video_fps).astype(np.int64)
        state, state_mask, bad_state = _sample_streams(tm.state, series, ctrl, path)
        actions, action_mask, bad_actions = _sample_streams(tm.actions, series, ctrl, path)
        eid = path.stem if len(intervals) == 1 else f"{path.stem}-p{k}"
        bad = {("state", t): v for t, v in bad_state.items()} | {("action", t): v for t, v in bad_actions.items()}
        if bad:
            what = _describe_nonfinite(bad, log_start, ctrl)
            if nonfinite == "skip":
                result.nonfinite.append(f"{path}: episode {eid}: {what}: episode skipped")
                continue
            # mask, or a split piece that still samples a bad message (a clock tie): masked
            result.nonfinite.append(f"{path}: episode {eid}: {what}: masked (mask 0 and value 0 at those steps)")
        frames = {}
        for view, topic in tm.cameras.items():
            ser = series[topic]
            idx = _nearest(ser.times, vid)
            decoded: dict[int, np.ndarray] = {}
            for i in idx:
                if i not in decoded:
                    decoded[i] = decode_image(ser.values[i], f"{path}: topic {topic} message {i}")
            shapes = {decoded[i].shape for i in decoded}
            if len(shapes) > 1:
                raise IngestError(f"{path}: topic {topic}: image sizes change within the log: {sorted(shapes)}")
            frames[view] = np.stack([decoded[i] for i in idx])
        offset_steps = (a - log_start) / 1e9 * tm.control_hz
        segments: list[Segment] = []
        for i, d in enumerate(doc.get("segments", [])):
            name = str(d.get("name", f"segment{i}"))
            problem = segment_problem(d)
            s0 = s1 = 0
            if problem is None:
                start, end = segment_bounds(d, tm.control_hz)
                r0, r1 = round(start - offset_steps), round(end - offset_steps)
                s0, s1 = max(r0, 0), min(r1, T)
                hit = next((s for s in segments if s0 < s.end and s.start < s1), None)
                if r1 <= r0:
                    problem = (
                        f"shorter than one control step at {tm.control_hz:g} Hz "
                        f"(control steps {start:.3f}..{end:.3f} of the log round to none)"
                    )
                elif hit is not None:
                    problem = f"overlaps segment {hit.name!r} (steps {s0}..{s1} vs {hit.start}..{hit.end})"
            if problem is not None:
                result.segments_skipped.append(
                    f"{path}: episode {eid}: labels segment {i} ({name!r}) skipped: {problem}"
                )
                continue
            if s1 > s0:  # a segment outside this piece of the log belongs to another piece
                segments.append(Segment(name, s0, s1, float(d.get("progress", 1.0)), bool(d.get("success", True))))
        ep = Episode(
            episode_id=eid,
            source=doc.get("source", tm.source),
            embodiment=tm.embodiment,
            control_hz=float(tm.control_hz),
            video_fps=float(tm.video_fps),
            timestamps=(ctrl - a) / 1e9,
            state=state,
            state_mask=state_mask,
            actions=actions,
            action_mask=action_mask,
            views=tuple(v for v in VIEW_NAMES if v in frames),
            instruction=str(doc.get("instruction", "")),
            segments=segments,
            outcome=doc.get("outcome", "unknown"),
            frames=frames,
            origin=str(path),
            meta={
                "topic_map": tm.name,
                "log_start_ns": int(log_start),
                "piece_start_ns": int(a),
                **({"embodiment_spec": tm.declared} if tm.declared else {}),
                **({"demonstrator": doc["demonstrator"]} if "demonstrator" in doc else {}),
            },
        )
        try:
            ep.validate()
        except SchemaError as e:
            raise IngestError(f"{path}: {e}") from e
        result.episodes.append(ep)
    if not result.episodes:
        why = "; ".join(result.notes + result.nonfinite) or "empty"
        raise IngestError(f"{path}: no episode left after gap and non-finite handling ({why})")
    return result


def ingest_file(
    path: str | Path,
    tm: TopicMap | None,
    video_fps: float = 20.0,
    control_hz: float = 30.0,
    *,
    nonfinite: str = "mask",
) -> IngestResult:
    """Dispatch: a LeRobot episode input (`<root>/#episode-N`, data_pipeline.lerobot) and
    `.mcap` through the topic map (`nonfinite`: see ingest_mcap), `.mp4` as an egocentric
    clip (no state or actions)."""
    path = Path(path)
    if lerobot.is_episode_input(path):
        if tm is None:
            raise IngestError(f"{path}: a LeRobot episode needs a topic map of the dataset's features")
        ep, notes, reports = lerobot.ingest_episode(path, tm, nonfinite=nonfinite)
        return IngestResult([ep], notes=notes, nonfinite=reports)
    if path.suffix == ".mcap":
        if tm is None:
            raise IngestError(f"{path}: an MCAP log needs a topic map")
        return ingest_mcap(path, tm, nonfinite=nonfinite)
    if path.suffix == ".mp4":
        return IngestResult([ego.ingest_mp4(path, video_fps, control_hz)])
    raise IngestError(f"{path}: unsupported file type {path.suffix!r} (expected .mcap or .mp4)")
