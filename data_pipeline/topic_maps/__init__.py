"""Per-embodiment topic maps: which MCAP topics hold the cameras, state, actions and labels.

A topic map is a small YAML file (examples next to this module, one per embodiment:
`agibot_g01.yaml`, `arx.yaml`, `franka_dual.yaml`, `umi.yaml`, and the synthetic scenes'
`synthetic_ros2.yaml` / `synthetic_foxglove.yaml`). Keys:

    embodiment: franka_dual        # schema.EMBODIMENTS, or a declaration of a new one:
                                   #   {name: my_sawyer, slots: {left_ee_pos: 3, left_gripper: 1},
                                   #    action_kind: delta, units: {left_ee_pos: m}, id: 1234}
                                   # (id optional: crc32 of the name; schema.register_embodiment)
    source: robot                  # robot | umi | failure (a labels doc may override per episode)
    encoding: ros2                 # ros2 | foxglove: what the logs use (the writer needs it; the
                                   # reader decodes each channel by its own message encoding)
    control_hz: 30                 # the control clock every stream is resampled onto
    video_fps: 20                  # the video clock (same time origin)
    clock: log_time                # log_time | header: message time to align by
    gap_tolerance_s: 0.25          # consecutive samples further apart than this are a gap
    gap_policy: split              # split: cut the log at gaps; drop: skip a log with gaps
    min_episode_s: 1.0             # pieces shorter than this are dropped (logged)
    cameras: {head: /cam/head/compressed, left_wrist: /cam/left/compressed}
    state:                         # streams, each filling slots of the unified vector
      - {topic: /left/joint_states, type: joint_state, slot: left_joints, joints: [j1, ..., j7]}
      - {topic: /left/ee_pose, type: pose, arm: left}
      - {topic: /left/gripper, type: joint_state, slot: left_gripper, joints: [finger], scale: 12.5}
      - {topic: /state, type: json_array, layout: [left_ee_pos, "left_gripper:1"]}
    actions: [... same stream kinds, commanded values ...]
    instruction: /task/instruction # std_msgs/String or JSON {"data": str}   (optional)
    annotations: /task/annotations # a labels document as a JSON string       (optional)
    lerobot: {progress: next.reward, success: next.success}   # LeRobot datasets only: the
                                   # "topics" are feature keys (data_pipeline.lerobot)
    labels:                        # labels documents written by another tool (optional):
      keys: {task: instruction}    #   document key renames, theirs: ours
      segment_keys: {label: name}  #   segment key renames, theirs: ours (name, progress, success)
      segment_bounds: {start: start, end: end, unit: seconds}   # their bound keys; seconds | steps
      ignore: [control_hz]         #   document keys left out
      segment_ignore: [score]      #   segment keys left out

Stream types: `joint_state` (sensor_msgs/JointState or JSON {name, position}; `joints`
selects and orders names; `scale` and `offset` map each value to value * scale + offset,
e.g. gripper width [m] -> opening [0, 1], or an effort in [-1, 1] -> an opening in [0, 1]
with scale 0.5, offset 0.5; json_array streams take them too);
`pose` (geometry_msgs/PoseStamped or JSON {position, orientation}; fills <arm>_ee_pos and
<arm>_ee_quat, quaternion canonicalised to w >= 0); `json_array` (JSON {"data": [...]} or a
bare list; `layout` lists the slots it fills in order, "slot:n" for the first n dims).
Every stream is required unless it has `optional: true`; a log missing a required topic
is skipped with that reason.

Labels document (on the annotations topic, or a sidecar `<log stem>.labels.json`, which wins):

    {"instruction": "...", "outcome": "success" | "failure" | "unknown",
     "source": "failure",                            # optional override of the map's source
     "demonstrator": "operator-3",                   # optional: who or what made the episode
     "segments": [{"name": "reach", "start_s": 0.0, "end_s": 1.1, "progress": 0.3,
                   "success": true}, ...]}           # seconds from the log's first message
                   # or {"start_step": 0, "end_step": 33, ...}: control steps of the episode

Any other key is an error, unless the map's `labels:` mapping renames or ignores it
(`LabelMapping`; the mapping applies to the sidecar and to the annotations topic alike).
"""

from __future__ import annotations

import dataclasses
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np
import yaml

from tau0_jax.base.schema import (
    ACTION_DIM,
    SLOT_WIDTH,
    VIEW_NAMES,
    EmbodimentSpec,
    SchemaError,
    canonical_quat,
    embodiment_spec,
    register_embodiment,
    slot_slice,
)

MAP_DIR = Path(__file__).parent
STREAM_TYPES = ("joint_state", "pose", "json_array")
LABEL_KEYS = ("instruction", "outcome", "source", "segments", "demonstrator")  # of a labels document
SEGMENT_KEYS = ("name", "start_s", "end_s", "start_step", "end_step", "progress", "success")  # of one segment
SEGMENT_BOUND_KEYS = {"seconds": ("start_s", "end_s"), "steps": ("start_step", "end_step")}


class TopicMapError(ValueError):
    """A malformed topic map; the message names the file and the key."""


def _get(msg, name, default=None):
    """Field of a decoded message: ROS 2 objects have attributes, JSON messages are dicts."""
    if isinstance(msg, dict):
        return msg.get(name, default)
    return getattr(msg, name, default)


@dataclass(frozen=True)
class Stream:
    topic: str
    type: str
    slot: str = ""
    arm: str = ""
    joints: tuple[str, ...] = ()
    scale: float = 1.0  # affine map of the values (joint_state, json_array): value * scale + offset
    offset: float = 0.0
    layout: tuple[str, ...] = ()
    optional: bool = False

    def targets(self) -> list[slice]:
        """The vector slices this stream fills, in message order."""
        if self.type == "pose":
            return [slot_slice(f"{self.arm}_ee_pos"), slot_slice(f"{self.arm}_ee_quat")]
        if self.type == "joint_state":
            return [slot_slice(self.slot, len(self.joints) or None)]
        out = []
        for item in self.layout:
            name, _, n = item.partition(":")
            out.append(slot_slice(name, int(n) if n else None))
        return out

    def mask(self) -> np.ndarray:
        m = np.zeros(ACTION_DIM, np.float32)
        for s in self.targets():
            m[s] = 1.0
        return m

    def read(self, msg, where: str) -> np.ndarray:
        """[37] float64 with this stream's dims filled (others 0) from a decoded message."""
        out = np.zeros(ACTION_DIM)
        if self.type == "pose":
            pose = _get(msg, "pose", msg)
            p, q = _get(pose, "position"), _get(pose, "orientation")
            p = [_get(p, k) for k in "xyz"] if not isinstance(p, (list, tuple)) else p
            q = [_get(q, k) for k in "xyzw"] if not isinstance(q, (list, tuple)) else q
            if len(p) != 3 or len(q) != 4:
                raise SchemaError(f"{where}: pose needs 3 position and 4 orientation values")
            pos_s, quat_s = self.targets()
            out[pos_s], out[quat_s] = p, canonical_quat(np.array(q, np.float64))
            return out
        if self.type == "joint_state":
            names, pos = list(_get(msg, "name", []) or []), list(_get(msg, "position", []) or [])
            if self.joints:
                missing = [j for j in self.joints if j not in names]
                if missing:
                    raise SchemaError(f"{where}: joint state lacks joints {missing} (has {names})")
                pos = [pos[names.index(j)] for j in self.joints]
            (s,) = self.targets()
            if len(pos) != s.stop - s.start:
                raise SchemaError(
                    f"{where}: joint state has {len(pos)} positions, slot {self.slot} takes {s.stop - s.start}"
                )
            out[s] = np.asarray(pos, np.float64) * self.scale + self.offset
            return out
        data = msg if isinstance(msg, list) else _get(msg, "data")
        if data is None:
            raise SchemaError(f"{where}: JSON array message has no 'data' list")
        targets = self.targets()
        need = sum(s.stop - s.start for s in targets)
        if len(data) != need:
            raise SchemaError(f"{where}: JSON array has {len(data)} values, layout {list(self.layout)} needs {need}")
        k = 0
        for s in targets:
            n = s.stop - s.start
            out[s] = np.asarray(data[k : k + n], np.float64) * self.scale + self.offset
            k += n
        return out

    def write(self, writer, t_ns: int, values: np.ndarray) -> None:
        """Write this stream's dims of `values` [37] as one message (inverse of `read`)."""
        if self.type == "pose":
            pos_s, quat_s = self.targets()
            writer.pose(self.topic, t_ns, values[pos_s], values[quat_s])
        elif self.type == "joint_state":
            (s,) = self.targets()
            names = list(self.joints) or [f"{self.slot}_{i}" for i in range(s.stop - s.start)]
            writer.joint_state(self.topic, t_ns, names, self._raw(values[s]))
        else:
            writer.array(self.topic, t_ns, self._raw(np.concatenate([values[s] for s in self.targets()])))

    def _raw(self, values) -> np.ndarray:
        """The message values of unified-vector values (the inverse of the affine map)."""
        return (np.asarray(values, np.float64) - self.offset) / self.scale


@dataclass(frozen=True)
class LabelMapping:
    """How to read labels documents written by another tool: their keys -> ours. Every key
    of theirs is renamed (`keys` in the document, `segment_keys` and `segment_bounds` in each
    segment), left out (`ignore`, `segment_ignore`) or kept as it is, then the document is
    checked as a native one (an unknown key stays an error)."""

    keys: dict[str, str] = field(default_factory=dict)  # document level, theirs -> one of LABEL_KEYS
    segment_keys: dict[str, str] = field(default_factory=dict)  # segment level -> name | progress | success
    segment_bounds: dict[str, str] = field(default_factory=dict)  # {start: key, end: key, unit: seconds|steps}
    ignore: tuple[str, ...] = ()  # document keys left out
    segment_ignore: tuple[str, ...] = ()  # segment keys left out

    def segment_renames(self) -> dict[str, str]:
        """Their segment key -> ours, the bounds included."""
        out = dict(self.segment_keys)
        if self.segment_bounds:
            ours = SEGMENT_BOUND_KEYS[self.segment_bounds["unit"]]
            out[self.segment_bounds["start"]], out[self.segment_bounds["end"]] = ours
        return out


@dataclass(frozen=True)
class TopicMap:
    embodiment: str  # a built-in name, or (in the YAML) a declaration {name, slots, action_kind, units, id}
    source: str = "robot"
    encoding: str = "ros2"
    control_hz: float = 30.0
    video_fps: float = 20.0
    clock: str = "log_time"
    gap_tolerance_s: float = 0.25
    gap_policy: str = "split"
    min_episode_s: float = 1.0
    cameras: dict[str, str] = field(default_factory=dict)
    state: tuple[Stream, ...] = ()
    actions: tuple[Stream, ...] = ()
    instruction: str = ""
    annotations: str = ""
    labels: LabelMapping = field(default_factory=LabelMapping)  # foreign labels documents (LabelMapping)
    name: str = ""
    declared: dict = field(default_factory=dict)  # the embodiment declaration (EmbodimentSpec.to_json), if any
    lerobot: dict = field(default_factory=dict)  # LeRobot datasets: labels from features (data_pipeline.lerobot)
    given: tuple[str, ...] = ()  # the keys the YAML sets (the others are defaults)

    def state_mask(self) -> np.ndarray:
        return np.clip(sum((s.mask() for s in self.state), np.zeros(ACTION_DIM, np.float32)), 0, 1)

    def action_mask(self) -> np.ndarray:
        return np.clip(sum((s.mask() for s in self.actions), np.zeros(ACTION_DIM, np.float32)), 0, 1)

    def topics(self) -> dict[str, str]:
        """topic -> role, for every mapped topic."""
        out = {t: f"camera {v}" for v, t in self.cameras.items()}
        out.update({s.topic: "state" for s in self.state})
        out.update({s.topic: "action" for s in self.actions})
        if self.instruction:
            out[self.instruction] = "instruction"
        if self.annotations:
            out[self.annotations] = "annotations"
        return out


_TYPE_CHECKS = {
    "str": (lambda v: isinstance(v, str), "a string"),
    "float": (lambda v: isinstance(v, (int, float)) and not isinstance(v, bool), "a number"),
    "bool": (lambda v: isinstance(v, bool), "true or false"),
    "dict[str, str]": (
        lambda v: isinstance(v, dict) and all(isinstance(k, str) and isinstance(x, str) for k, x in v.items()),
        "a mapping of view name to topic",
    ),
    "tuple[str, ...]": (
        lambda v: isinstance(v, (list, tuple)) and all(isinstance(x, str) for x in v),
        "a list of strings",
    ),
    "tuple[Stream, ...]": (lambda v: isinstance(v, (list, tuple)), "a list of streams"),
}


def _check_types(d: dict, cls: type, where: str) -> None:
    """A value of the wrong type (`control_hz: thirty`, a list for `cameras`) is a
    TopicMapError naming the key, the value and the type it needs."""
    for f in dataclasses.fields(cls):
        if f.name in d and d[f.name] is not None and str(f.type) in _TYPE_CHECKS:
            ok, needs = _TYPE_CHECKS[str(f.type)]
            if not ok(d[f.name]):
                raise TopicMapError(f"{where}: {f.name}: {d[f.name]!r} is not {needs}")


def _stream(d: dict, where: str) -> Stream:
    if not isinstance(d, dict) or "topic" not in d or "type" not in d:
        raise TopicMapError(f"{where}: each stream needs 'topic' and 'type', got {d!r}")
    if d["type"] not in STREAM_TYPES:
        raise TopicMapError(f"{where}: stream {d['topic']}: type {d['type']!r} not in {STREAM_TYPES}")
    names = {f.name for f in dataclasses.fields(Stream)}
    unknown = set(d) - names
    if unknown:
        raise TopicMapError(f"{where}: stream {d['topic']}: unknown keys {sorted(unknown)}")
    _check_types(d, Stream, f"{where}: stream {d['topic']}")
    kw = dict(d)
    kw["joints"] = tuple(kw.get("joints", ()))
    kw["layout"] = tuple(kw.get("layout", ()))
    s = Stream(**kw)
    try:
        if s.type == "pose" and s.arm not in ("left", "right"):
            raise TopicMapError(f"{where}: pose stream {s.topic}: arm {s.arm!r} is not left or right")
        if s.type == "joint_state" and s.slot not in SLOT_WIDTH:
            raise TopicMapError(
                f"{where}: joint_state stream {s.topic}: slot {s.slot!r} is not one of {list(SLOT_WIDTH)}"
            )
        if s.type == "json_array" and not s.layout:
            raise TopicMapError(f"{where}: json_array stream {s.topic} needs a layout")
        s.targets()
    except SchemaError as e:
        raise TopicMapError(f"{where}: stream {s.topic}: {e}") from e
    return s


def load_topic_map(path_or_name: str | Path) -> TopicMap:
    """Load a YAML topic map: a path, or the name of an example here (e.g. 'franka_dual')."""
    p = Path(path_or_name)
    if not p.exists() and (MAP_DIR / f"{path_or_name}.yaml").exists():
        p = MAP_DIR / f"{path_or_name}.yaml"
    if not p.exists():
        raise TopicMapError(
            f"{path_or_name}: no such topic map (examples: {', '.join(sorted(q.stem for q in MAP_DIR.glob('*.yaml')))})"
        )
    try:
        d = yaml.safe_load(p.read_text())
    except yaml.YAMLError as e:
        raise TopicMapError(f"{p}: invalid YAML ({e})") from e
    return topic_map_from_dict(d, str(p))


def topic_map_from_dict(d: dict, where: str = "topic map") -> TopicMap:
    if not isinstance(d, dict) or "embodiment" not in d:
        raise TopicMapError(f"{where}: needs an 'embodiment' key")
    if isinstance(d["embodiment"], dict):  # a declaration: a robot the schema does not list
        try:
            spec = register_embodiment(EmbodimentSpec.from_json(d["embodiment"], where), where)
        except SchemaError as e:
            raise TopicMapError(str(e)) from e
        d = {**d, "embodiment": spec.name, "declared": spec.to_json()}
    names = {f.name for f in dataclasses.fields(TopicMap)}
    unknown = set(d) - names
    if unknown:
        raise TopicMapError(f"{where}: unknown keys {sorted(unknown)} (known: {sorted(names)})")
    _check_types(d, TopicMap, where)
    kw = dict(d)
    kw["state"] = tuple(_stream(s, f"{where}: state") for s in d.get("state", []) or [])
    kw["actions"] = tuple(_stream(s, f"{where}: actions") for s in d.get("actions", []) or [])
    kw["cameras"] = dict(d.get("cameras", {}) or {})
    kw["labels"] = _label_mapping(d.get("labels") or {}, f"{where}: labels")
    if not isinstance(d.get("lerobot") or {}, dict):
        raise TopicMapError(f"{where}: lerobot: {d['lerobot']!r} is not a mapping (progress, success, outcome)")
    kw["lerobot"] = dict(d.get("lerobot") or {})
    kw["given"] = tuple(sorted(k for k in d if k not in ("declared", "given")))
    kw.setdefault("name", Path(where).stem)
    tm = TopicMap(**kw)
    try:
        spec = embodiment_spec(tm.embodiment)
    except SchemaError as e:
        raise TopicMapError(f"{where}: {e}") from e
    allowed = spec.mask()
    for kind, mask in (("state", tm.state_mask()), ("actions", tm.action_mask())):
        extra = np.nonzero((mask > 0) & (allowed == 0))[0]
        if extra.size:
            raise TopicMapError(
                f"{where}: {kind} fill dims {extra.tolist()} that embodiment {tm.embodiment} "
                f"does not have (schema.EMBODIMENT_SPECS)"
            )
    if tm.gap_policy not in ("split", "drop"):
        raise TopicMapError(f"{where}: gap_policy {tm.gap_policy!r} not in (split, drop)")
    if tm.clock not in ("log_time", "header"):
        raise TopicMapError(f"{where}: clock {tm.clock!r} not in (log_time, header)")
    if tm.encoding not in ("ros2", "foxglove"):
        raise TopicMapError(f"{where}: encoding {tm.encoding!r} not in (ros2, foxglove)")
    if not tm.cameras:
        raise TopicMapError(f"{where}: needs at least one camera")
    wrong = [v for v in tm.cameras if v not in VIEW_NAMES]
    if wrong:
        raise TopicMapError(
            f"{where}: cameras: {', '.join(map(repr, wrong))} is not a view slot (view slots: {', '.join(VIEW_NAMES)})"
        )
    return tm


def _label_mapping(d, where: str) -> LabelMapping:
    """The `labels:` mapping of a topic map, checked: every error names the key at fault."""
    if not isinstance(d, dict):
        raise TopicMapError(f"{where}: must be a mapping, got {d!r}")
    names = [f.name for f in dataclasses.fields(LabelMapping)]
    unknown = sorted(set(d) - set(names))
    if unknown:
        raise TopicMapError(f"{where}: unknown key(s) {unknown} (known: {names})")
    for key in ("keys", "segment_keys", "segment_bounds"):
        value = d.get(key) or {}
        if not (isinstance(value, dict) and all(isinstance(k, str) and isinstance(v, str) for k, v in value.items())):
            raise TopicMapError(f"{where}.{key}: {value!r} is not a mapping of key names")
    for key in ("ignore", "segment_ignore"):
        value = d.get(key) or []
        if not (isinstance(value, (list, tuple)) and all(isinstance(v, str) for v in value)):
            raise TopicMapError(f"{where}.{key}: {value!r} is not a list of key names")
    mapping = LabelMapping(
        keys=dict(d.get("keys") or {}),
        segment_keys=dict(d.get("segment_keys") or {}),
        segment_bounds=dict(d.get("segment_bounds") or {}),
        ignore=tuple(d.get("ignore") or ()),
        segment_ignore=tuple(d.get("segment_ignore") or ()),
    )
    for theirs, ours in mapping.keys.items():
        if ours not in LABEL_KEYS:
            raise TopicMapError(f"{where}.keys: {theirs}: {ours!r} is not a labels key (one of {list(LABEL_KEYS)})")
    renamable = ("name", "progress", "success")
    for theirs, ours in mapping.segment_keys.items():
        if ours not in renamable:
            raise TopicMapError(
                f"{where}.segment_keys: {theirs}: {ours!r} is not one of {list(renamable)} "
                "(the start and end of a segment are given by segment_bounds)"
            )
    bounds = mapping.segment_bounds
    if bounds:
        if set(bounds) != {"start", "end", "unit"}:
            raise TopicMapError(f"{where}.segment_bounds: needs exactly start, end and unit, got {sorted(bounds)}")
        if bounds["unit"] not in SEGMENT_BOUND_KEYS:
            raise TopicMapError(
                f"{where}.segment_bounds.unit: {bounds['unit']!r} is not one of {list(SEGMENT_BOUND_KEYS)}"
            )
        if bounds["start"] == bounds["end"]:
            raise TopicMapError(f"{where}.segment_bounds: start and end are both {bounds['start']!r}")
        twice = sorted({bounds["start"], bounds["end"]} & set(mapping.segment_keys))
        if twice:
            raise TopicMapError(f"{where}: {twice} renamed by both segment_keys and segment_bounds")
    for level, renames, ignore in (
        ("keys", mapping.keys, mapping.ignore),
        ("segment_keys", mapping.segment_renames(), mapping.segment_ignore),
    ):
        both = sorted(set(renames) & set(ignore))
        if both:
            raise TopicMapError(f"{where}: {both} both renamed and ignored (one or the other)")
        targets: dict[str, str] = {}
        for theirs, ours in renames.items():
            if ours in targets:
                raise TopicMapError(f"{where}.{level}: {targets[ours]!r} and {theirs!r} both rename to {ours!r}")
            targets[ours] = theirs
    return mapping


def labels_document(ep) -> dict:
    """The labels document (see the module docstring) of an Episode, times in seconds; its
    `demonstrator` (who or what made the episode) is `ep.meta["demonstrator"]` when set."""
    doc = {
        "instruction": ep.instruction,
        "outcome": ep.outcome,
        "source": ep.source,
        "segments": [
            {
                "name": s.name,
                "start_s": s.start / ep.control_hz,
                "end_s": s.end / ep.control_hz,
                "progress": s.progress,
                "success": s.success,
            }
            for s in ep.segments
        ],
    }
    if ep.meta.get("demonstrator"):
        doc["demonstrator"] = str(ep.meta["demonstrator"])
    return doc
