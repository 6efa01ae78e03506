"""Write robot logs as real MCAP files, in the encodings real logs use.

`McapLogWriter(path, encoding)` with encoding
- `"ros2"`: profile ros2, CDR messages via mcap-ros2-support: `sensor_msgs/msg/CompressedImage`
  (images), `sensor_msgs/msg/JointState` (joints, gripper), `geometry_msgs/msg/PoseStamped`
  (end-effector poses), `std_msgs/msg/String` (instruction, annotation JSON);
- `"foxglove"`: `foxglove.CompressedImage` as protobuf, and JSON messages (with a JSON Schema)
  for state/action arrays (`{"timestamp": {...}, "data": [floats]}`), strings (`{"data": str}`),
  joint states (`{"timestamp", "name": [...], "position": [...]}`) and poses
  (`{"timestamp", "position": [x, y, z], "orientation": [x, y, z, w]}`).

All methods take the log time in integer nanoseconds; the header/`timestamp` stamp is set to
the same time. `episode_to_mcap` writes a whole `Episode` through a topic map (the inverse of
`data_pipeline.ingest`), which is how tests and the demo make their logs.
"""

from __future__ import annotations

import io
import json
from pathlib import Path

import numpy as np
from mcap.writer import Writer as McapWriter
from PIL import Image

from data_pipeline.topic_maps import labels_document

_HEADER = """================================================================================
MSG: std_msgs/Header
builtin_interfaces/Time stamp
string frame_id
================================================================================
MSG: builtin_interfaces/Time
int32 sec
uint32 nanosec
"""

ROS2_MSGDEFS = {
    "sensor_msgs/msg/CompressedImage": "std_msgs/Header header\nstring format\nuint8[] data\n" + _HEADER,
    "sensor_msgs/msg/JointState": (
        "std_msgs/Header header\nstring[] name\nfloat64[] position\nfloat64[] velocity\nfloat64[] effort\n" + _HEADER
    ),
    "geometry_msgs/msg/PoseStamped": (
        "std_msgs/Header header\ngeometry_msgs/Pose pose\n"
        + _HEADER
        + """\
================================================================================
MSG: geometry_msgs/Pose
geometry_msgs/Point position
geometry_msgs/Quaternion orientation
================================================================================
MSG: geometry_msgs/Point
float64 x
float64 y
float64 z
================================================================================
MSG: geometry_msgs/Quaternion
float64 x
float64 y
float64 z
float64 w
"""
    ),
    "std_msgs/msg/String": "string data\n",
}

_JSON_SCHEMAS = {
    "tau0.FloatArray": {
        "type": "object",
        "properties": {"timestamp": {"type": "object"}, "data": {"type": "array", "items": {"type": "number"}}},
    },
    "tau0.String": {"type": "object", "properties": {"data": {"type": "string"}}},
    "tau0.JointState": {
        "type": "object",
        "properties": {
            "timestamp": {"type": "object"},
            "name": {"type": "array", "items": {"type": "string"}},
            "position": {"type": "array", "items": {"type": "number"}},
        },
    },
    "tau0.Pose": {
        "type": "object",
        "properties": {
            "timestamp": {"type": "object"},
            "position": {"type": "array", "items": {"type": "number"}},
            "orientation": {"type": "array", "items": {"type": "number"}},
        },
    },
}

ENCODINGS = ("ros2", "foxglove")


def encode_image(frame: np.ndarray, fmt: str = "png") -> bytes:
    """[H, W, 3] uint8 -> PNG or JPEG bytes."""
    buf = io.BytesIO()
    Image.fromarray(frame).save(buf, format={"png": "PNG", "jpeg": "JPEG", "jpg": "JPEG"}[fmt], quality=95)
    return buf.getvalue()


def _stamp(t_ns: int) -> dict:
    return {"sec": int(t_ns // 1_000_000_000), "nanosec": int(t_ns % 1_000_000_000)}


class McapLogWriter:
    """One MCAP log file in the chosen encoding. Use as a context manager or call finish()."""

    def __init__(self, path: str | Path, encoding: str = "ros2", log_delay=None):
        """log_delay(topic, t_ns) -> ns added to the log time only (the header/`timestamp`
        stamp stays t_ns), to simulate recording latency for `clock: header` maps."""
        if encoding not in ENCODINGS:
            raise ValueError(f"{path}: encoding {encoding!r} not in {ENCODINGS}")
        self.path, self.encoding = Path(path), encoding
        self._delay = log_delay or (lambda topic, t_ns: 0)
        self._file = open(self.path, "wb")  # noqa: SIM115 held open until finish() (this class is the context manager)
        if encoding == "ros2":
            # mcap-ros2-support (the `data` extra) loads only when a ROS 2 log is written
            from mcap_ros2.writer import Writer as Ros2Writer

            self._ros = Ros2Writer(self._file)
            self._schemas = {}
        else:
            self._mcap = McapWriter(self._file)
            self._mcap.start(profile="", library="tau0-jax data_pipeline")
            self._channels: dict[str, int] = {}
            self._schema_ids: dict[str, int] = {}

    # -- ros2 ------------------------------------------------------------------------------
    def _ros_write(self, topic: str, datatype: str, msg: dict, t_ns: int) -> None:
        if datatype not in self._schemas:
            self._schemas[datatype] = self._ros.register_msgdef(datatype, ROS2_MSGDEFS[datatype])
        log_t = t_ns + self._delay(topic, t_ns)
        self._ros.write_message(topic, self._schemas[datatype], msg, log_time=log_t, publish_time=log_t)

    # -- foxglove --------------------------------------------------------------------------
    def _channel(self, topic: str, schema_key: str, encoding: str, register) -> int:
        if topic not in self._channels:
            if schema_key not in self._schema_ids:
                self._schema_ids[schema_key] = register()
            self._channels[topic] = self._mcap.register_channel(
                topic=topic, message_encoding=encoding, schema_id=self._schema_ids[schema_key]
            )
        return self._channels[topic]

    def _json_write(self, topic: str, schema_name: str, obj: dict, t_ns: int) -> None:
        def register():
            return self._mcap.register_schema(
                schema_name, "jsonschema", json.dumps(_JSON_SCHEMAS[schema_name]).encode()
            )

        ch = self._channel(topic, schema_name, "json", register)
        log_t = t_ns + self._delay(topic, t_ns)
        self._mcap.add_message(ch, log_time=log_t, publish_time=log_t, data=json.dumps(obj).encode())

    # -- message kinds ---------------------------------------------------------------------
    def image(self, topic: str, t_ns: int, frame: np.ndarray, fmt: str = "png") -> None:
        data = encode_image(frame, fmt)
        if self.encoding == "ros2":
            self._ros_write(
                topic,
                "sensor_msgs/msg/CompressedImage",
                {"header": {"stamp": _stamp(t_ns), "frame_id": topic}, "format": fmt, "data": data},
                t_ns,
            )
            return
        # the Foxglove protobuf schemas (the `data` extra) load only when a Foxglove log is written
        from foxglove_schemas_protobuf.CompressedImage_pb2 import CompressedImage
        from mcap_protobuf.schema import register_schema

        msg = CompressedImage(frame_id=topic, data=data, format=fmt)
        msg.timestamp.FromNanoseconds(int(t_ns))
        ch = self._channel(
            topic, "foxglove.CompressedImage", "protobuf", lambda: register_schema(self._mcap, CompressedImage)
        )
        log_t = t_ns + self._delay(topic, t_ns)
        self._mcap.add_message(ch, log_time=log_t, publish_time=log_t, data=msg.SerializeToString())

    def joint_state(self, topic: str, t_ns: int, names: list[str], positions) -> None:
        positions = [float(p) for p in positions]
        if self.encoding == "ros2":
            self._ros_write(
                topic,
                "sensor_msgs/msg/JointState",
                {
                    "header": {"stamp": _stamp(t_ns), "frame_id": ""},
                    "name": list(names),
                    "position": positions,
                    "velocity": [],
                    "effort": [],
                },
                t_ns,
            )
        else:
            self._json_write(
                topic, "tau0.JointState", {"timestamp": _stamp(t_ns), "name": list(names), "position": positions}, t_ns
            )

    def pose(self, topic: str, t_ns: int, position, orientation) -> None:
        p, q = [float(v) for v in position], [float(v) for v in orientation]
        if self.encoding == "ros2":
            self._ros_write(
                topic,
                "geometry_msgs/msg/PoseStamped",
                {
                    "header": {"stamp": _stamp(t_ns), "frame_id": "base"},
                    "pose": {
                        "position": dict(zip("xyz", p, strict=True)),
                        "orientation": dict(zip("xyzw", q, strict=True)),
                    },
                },
                t_ns,
            )
        else:
            self._json_write(topic, "tau0.Pose", {"timestamp": _stamp(t_ns), "position": p, "orientation": q}, t_ns)

    def array(self, topic: str, t_ns: int, values) -> None:
        """A JSON float array (Foxglove-style logs only; ROS 2 logs use JointState/PoseStamped)."""
        if self.encoding == "ros2":
            raise ValueError(
                f"{self.path}: JSON arrays are a Foxglove/JSON encoding; topic {topic} in a ros2 log "
                "should be a JointState or PoseStamped"
            )
        self._json_write(
            topic, "tau0.FloatArray", {"timestamp": _stamp(t_ns), "data": [float(v) for v in values]}, t_ns
        )

    def string(self, topic: str, t_ns: int, text: str) -> None:
        if self.encoding == "ros2":
            self._ros_write(topic, "std_msgs/msg/String", {"data": text}, t_ns)
        else:
            self._json_write(topic, "tau0.String", {"data": text}, t_ns)

    def finish(self) -> None:
        if self._file.closed:
            return
        (self._ros if self.encoding == "ros2" else self._mcap).finish()
        self._file.close()

    def __enter__(self):
        return self

    def __exit__(self, *exc):
        self.finish()


def episode_to_mcap(
    ep,
    path: str | Path,
    topic_map,
    *,
    t0_ns: int = 1_700_000_000_000_000_000,
    image_format: str = "png",
    labels_on_topic: bool = True,
    skip=None,
    log_delay=None,
) -> Path:
    """Write an Episode (with frames) as an MCAP log through `topic_map` (a TopicMap).

    Streams are written at their own clocks: video frames at k / video_fps, state and actions
    at j / control_hz, from t0_ns. Labels go to the map's annotation topic as a JSON string
    (seconds from t0), or, with labels_on_topic=False, to a `<path stem>.labels.json` sidecar.
    `skip(topic, t_seconds) -> bool` drops messages, to make logs with gaps or missing topics;
    `log_delay` is passed to McapLogWriter (recording latency).
    """
    path = Path(path)
    enc = topic_map.encoding
    with McapLogWriter(path, enc, log_delay) as w:
        for view, topic in topic_map.cameras.items():
            if view not in ep.views:
                continue
            for k, frame in enumerate(ep.frames[view]):
                if not (skip and skip(topic, k / ep.video_fps)):
                    w.image(topic, t0_ns + round(k * 1e9 / ep.video_fps), frame, image_format)
        for streams, values in ((topic_map.state, ep.state), (topic_map.actions, ep.actions)):
            by_topic: dict[str, list] = {}
            for stream in streams:
                by_topic.setdefault(stream.topic, []).append(stream)
            for topic, group in by_topic.items():
                for j in range(ep.num_steps):
                    if skip and skip(topic, j / ep.control_hz):
                        continue
                    t_ns = t0_ns + round(j * 1e9 / ep.control_hz)
                    if len(group) == 1:
                        group[0].write(w, t_ns, values[j])
                    else:  # several joint groups on one JointState topic: one message with all names
                        names, pos = [], []
                        for st in group:
                            if st.type != "joint_state":
                                raise ValueError(f"topic {topic}: only joint_state streams may share a topic")
                            (sl,) = st.targets()
                            names += list(st.joints) or [f"{st.slot}_{i}" for i in range(sl.stop - sl.start)]
                            pos += list(np.asarray(values[j][sl], np.float64) / st.scale)
                        w.joint_state(topic, t_ns, names, pos)
        doc = labels_document(ep)
        if topic_map.instruction and ep.instruction:
            w.string(topic_map.instruction, t0_ns, ep.instruction)
        if labels_on_topic and topic_map.annotations:
            w.string(topic_map.annotations, t0_ns, json.dumps(doc))
    if not labels_on_topic:
        path.with_name(path.stem + ".labels.json").write_text(json.dumps(doc, indent=1))
    return path
