"""Labels documents written by another tool, read through a topic map's `labels:` mapping,
the mapping's own validation, and empty label segments counted as skipped."""

import json
import shutil

import pytest

from data_pipeline import ingest, mcap_write, synthetic
from data_pipeline.__main__ import main
from data_pipeline.ego import IngestError
from data_pipeline.topic_maps import MAP_DIR, TopicMapError, load_topic_map, topic_map_from_dict

NATIVE = {
    "instruction": "stack the cups",
    "outcome": "failure",
    "segments": [
        {"name": "reach", "start_s": 0.0, "end_s": 1.0, "progress": 0.5, "success": True},
        {"name": "grasp", "start_s": 1.0, "end_s": 1.5, "progress": 0.8, "success": False},
    ],
}
# the same labels as another tool writes them: other key names, extra keys
FOREIGN = {
    "task": "stack the cups",
    "outcome": "failure",
    "control_hz": 30,
    "embodiment": "synthetic",
    "segments": [
        {"label": "reach", "start": 0.0, "end": 1.0, "progress": 0.5, "success": True, "score": 0.9},
        {"label": "grasp", "start": 1.0, "end": 1.5, "progress": 0.8, "success": False, "score": 0.2},
    ],
}
MAPPING = """
labels:
  keys: {task: instruction}
  segment_keys: {label: name}
  segment_bounds: {start: start, end: end, unit: %s}
  ignore: [control_hz, embodiment]
  segment_ignore: [score]
"""


@pytest.fixture(scope="module")
def log(tmp_path_factory):
    path = tmp_path_factory.mktemp("log") / "s.mcap"
    return mcap_write.episode_to_mcap(synthetic.robot_episode(8), path, load_topic_map("synthetic_ros2"))


def _ingest(log, tmp_path, doc, tm):
    path = shutil.copy(log, tmp_path / "s.mcap")
    (tmp_path / "s.labels.json").write_text(json.dumps(doc))
    return ingest.ingest_mcap(path, tm)


def _mapped_map(tmp_path, unit="seconds"):
    path = tmp_path / "lab_robot.yaml"
    path.write_text((MAP_DIR / "synthetic_ros2.yaml").read_text() + MAPPING % unit)
    return load_topic_map(path)


def test_a_foreign_sidecar_through_the_mapping_gives_the_native_labels(log, tmp_path):
    (native,) = _ingest(log, tmp_path, NATIVE, load_topic_map("synthetic_ros2")).episodes
    assert [(s.name, s.start, s.end, s.success) for s in native.segments] == [
        ("reach", 0, 30, True),
        ("grasp", 30, 45, False),
    ]
    (foreign,) = _ingest(log, tmp_path, FOREIGN, _mapped_map(tmp_path)).episodes
    assert [s.to_json() for s in foreign.segments] == [s.to_json() for s in native.segments]
    assert (foreign.instruction, foreign.outcome) == (native.instruction, native.outcome)
    # bounds in control steps instead of seconds
    in_steps = json.loads(json.dumps(FOREIGN))
    for d in in_steps["segments"]:
        d["start"], d["end"] = d["start"] * 30, d["end"] * 30
    (steps,) = _ingest(log, tmp_path, in_steps, _mapped_map(tmp_path, "steps")).episodes
    assert [s.to_json() for s in steps.segments] == [s.to_json() for s in native.segments]
    # without the mapping the document is refused, and the message says what can fix it
    with pytest.raises(IngestError, match=r"unknown labels key\(s\) \['control_hz', 'embodiment', 'task'\].*`labels:`"):
        _ingest(log, tmp_path, FOREIGN, load_topic_map("synthetic_ros2"))
    # a key the mapping neither renames nor ignores stays an error
    with pytest.raises(IngestError, match=r"labels segment 0: unknown key\(s\) \['confidence'\]"):
        _ingest(
            log, tmp_path, {**FOREIGN, "segments": [{**FOREIGN["segments"][0], "confidence": 1}]}, _mapped_map(tmp_path)
        )
    with pytest.raises(IngestError, match="labels: keys 'instruction' and 'task' both give 'instruction'"):
        _ingest(log, tmp_path, {"instruction": "a", **FOREIGN}, _mapped_map(tmp_path))


def test_a_bad_label_mapping_is_a_topic_map_error_naming_the_key():
    base = {"embodiment": "umi", "cameras": {"left_wrist": "/c"}}
    for labels, match in [
        ({"renames": {}}, r"labels: unknown key\(s\) \['renames'\]"),
        ({"keys": {"task": "instructions"}}, "labels.keys: task: 'instructions' is not a labels key"),
        ({"keys": ["task"]}, r"labels.keys: \['task'\] is not a mapping of key names"),
        ({"segment_keys": {"t0": "start_s"}}, "labels.segment_keys: t0: 'start_s' is not one of .* segment_bounds"),
        ({"segment_bounds": {"start": "t0", "end": "t1"}}, "labels.segment_bounds: needs exactly start, end and unit"),
        ({"segment_bounds": {"start": "t0", "end": "t1", "unit": "frames"}}, "unit: 'frames' is not one of"),
        ({"keys": {"a": "outcome", "b": "outcome"}}, "labels.keys: 'a' and 'b' both rename to 'outcome'"),
        ({"keys": {"task": "instruction"}, "ignore": ["task"]}, r"labels: \['task'\] both renamed and ignored"),
        ({"ignore": "control_hz"}, "labels.ignore: 'control_hz' is not a list of key names"),
    ]:
        with pytest.raises(TopicMapError, match=match):
            topic_map_from_dict({**base, "labels": labels}, where="my_robot.yaml")


def test_empty_segments_are_skipped_and_named(log, tmp_path, capsys):
    doc = {
        "outcome": "success",
        "segments": [
            {"name": "nothing", "start_step": 0, "end_step": 0},
            {"name": "reach", "start_step": 0, "end_step": 30},
            {"name": "blink", "start_s": 1.5, "end_s": 1.51},  # a third of a control step at 30 Hz
        ],
    }
    result = _ingest(log, tmp_path, doc, load_topic_map("synthetic_ros2"))
    assert [s.name for s in result.episodes[0].segments] == ["reach"]
    first, second = result.segments_skipped
    assert first == (
        f"{tmp_path / 's.mcap'}: episode s: labels segment 0 ('nothing') skipped: end_step=0.0 equals "
        "start_step=0.0: an empty segment (a segment covers [start, end))"
    )
    assert "episode s: labels segment 2 ('blink') skipped: shorter than one control step at 30 Hz" in second
    argv = ["ingest", str(tmp_path), "--out", str(tmp_path / "out"), "--topic-map", "synthetic_ros2", "--no-progress"]
    assert main(argv) == 0
    out = capsys.readouterr().out
    assert "label segments skipped: 2\n" in out and f"  {first}\n" in out


def test_the_demonstrator_goes_from_the_labels_to_the_episode_meta(tmp_path):
    """Written from `meta["demonstrator"]` (sidecar and annotations topic alike), read back
    into the episode's meta; a foreign key renames to it; a bad value is named."""
    ep, tm = synthetic.robot_episode(8), load_topic_map("synthetic_ros2")
    ep.meta["demonstrator"] = "operator-3"
    for on_topic in (True, False):
        d = tmp_path / ("topic" if on_topic else "sidecar")
        d.mkdir()
        path = mcap_write.episode_to_mcap(ep, d / "s.mcap", tm, labels_on_topic=on_topic)
        assert (d / "s.labels.json").exists() is not on_topic
        (got,) = ingest.ingest_mcap(path, tm).episodes
        assert got.meta["demonstrator"] == "operator-3"
    (plain,) = _ingest(tmp_path / "sidecar" / "s.mcap", tmp_path, NATIVE, tm).episodes
    assert "demonstrator" not in plain.meta
    mapped = tmp_path / "op_robot.yaml"
    mapped.write_text((MAP_DIR / "synthetic_ros2.yaml").read_text() + "labels:\n  keys: {operator: demonstrator}\n")
    (got,) = _ingest(
        tmp_path / "sidecar" / "s.mcap", tmp_path, dict(NATIVE, operator="ana"), load_topic_map(mapped)
    ).episodes
    assert got.meta["demonstrator"] == "ana"
    for bad in ("", 3, None):
        with pytest.raises(IngestError, match=rf"labels demonstrator {bad!r} is not a non-empty string"):
            _ingest(tmp_path / "sidecar" / "s.mcap", tmp_path, dict(NATIVE, demonstrator=bad), tm)
