"""MCAP ingestion: real ROS 2 and Foxglove (protobuf + JSON) logs written, read back, resampled."""

import json

import numpy as np
import pytest

from data_pipeline import ingest, mcap_write, synthetic
from data_pipeline.ego import IngestError
from data_pipeline.topic_maps import TopicMapError, load_topic_map, topic_map_from_dict
from tau0_jax.base import schema


def assert_same_episode(got, ep):
    assert got.views == ep.views and got.num_steps == ep.num_steps and got.num_frames == ep.num_frames
    for v in ep.views:
        np.testing.assert_array_equal(got.frames[v], ep.frames[v], err_msg=f"frames {v}")
    np.testing.assert_array_equal(got.state, ep.state)
    np.testing.assert_array_equal(got.actions, ep.actions)
    np.testing.assert_array_equal(got.state_mask, ep.state_mask)
    np.testing.assert_array_equal(got.action_mask, ep.action_mask)
    assert [s.to_json() for s in got.segments] == [s.to_json() for s in ep.segments]
    assert (got.instruction, got.outcome, got.source) == (ep.instruction, ep.outcome, ep.source)


@pytest.mark.parametrize(
    "map_name,make",
    [
        ("synthetic_ros2", lambda: synthetic.robot_episode(1)),
        ("synthetic_foxglove", lambda: synthetic.robot_episode(2, fail=True)),
        ("umi", lambda: synthetic.umi_episode(3)),
    ],
)
def test_round_trip(tmp_path, map_name, make):
    ep, tm = make(), load_topic_map(map_name)
    path = mcap_write.episode_to_mcap(ep, tmp_path / "log.mcap", tm)
    res = ingest.ingest_mcap(path, tm)
    assert len(res.episodes) == 1 and not res.notes
    assert_same_episode(res.episodes[0], ep)


def random_embodiment_episode(embodiment, views, seed=0, T=61, n_frames=41):
    """Random values on exactly the dims the embodiment provides, random small images."""
    rng = np.random.default_rng(seed)
    mask = np.tile(schema.embodiment_spec(embodiment).mask(), (T, 1))
    state = (rng.standard_normal((T, schema.ACTION_DIM)) * mask).astype(np.float32)
    actions = (rng.standard_normal((T, schema.ACTION_DIM)) * mask).astype(np.float32)
    for arr in (state, actions):
        for arm in ("left", "right"):
            sl = schema.slot_slice(f"{arm}_ee_quat")
            if mask[0, sl].any():
                arr[:, sl] = schema.canonical_quat(arr[:, sl]).astype(np.float32)
    frames = {v: rng.integers(0, 256, (n_frames, 32, 48, 3), dtype=np.uint8) for v in views}
    return schema.Episode(
        episode_id="e",
        source="robot",
        embodiment=embodiment,
        control_hz=30.0,
        video_fps=20.0,
        timestamps=np.arange(T) / 30.0,
        state=state,
        state_mask=mask.copy(),
        actions=actions,
        action_mask=mask.copy(),
        views=views,
        instruction="fold the towel",
        segments=[schema.Segment("fold", 0, T, 1.0)],
        outcome="success",
        frames=frames,
    )


@pytest.mark.parametrize("map_name", ["franka_dual", "arx", "agibot_g01"])
def test_real_embodiment_maps_round_trip(tmp_path, map_name):
    tm = load_topic_map(map_name)
    ep = random_embodiment_episode(tm.embodiment, tuple(tm.cameras))
    res = ingest.ingest_mcap(mcap_write.episode_to_mcap(ep, tmp_path / "log.mcap", tm), tm)
    got = res.episodes[0]
    # float32 values survive float64 (ROS 2) and JSON exactly; quaternions re-canonicalised in float64
    np.testing.assert_allclose(got.state, ep.state, atol=1e-6)
    np.testing.assert_allclose(got.actions, ep.actions, atol=1e-6)
    np.testing.assert_array_equal(got.action_mask, ep.action_mask)
    assert got.frames is not None and ep.frames is not None
    for v in ep.views:
        np.testing.assert_array_equal(got.frames[v], ep.frames[v])
    assert got.instruction == "fold the towel"


def test_umi_masks_only_ee_pose_and_gripper(tmp_path):
    tm = load_topic_map("umi")
    got = ingest.ingest_mcap(
        mcap_write.episode_to_mcap(synthetic.umi_episode(5), tmp_path / "u.mcap", tm), tm
    ).episodes[0]
    names = {schema.DIM_NAMES[i].split("[")[0] for i in np.nonzero(got.action_mask[0])[0]}
    assert names == {"left_ee_pos", "left_ee_quat", "left_gripper"}
    assert (got.action_mask == got.action_mask[0]).all() and got.source == "umi"


def test_gap_splits_the_log(tmp_path):
    ep, tm = synthetic.robot_episode(4), load_topic_map("synthetic_foxglove")
    path = mcap_write.episode_to_mcap(
        ep, tmp_path / "gap.mcap", tm, skip=lambda topic, t: topic == "/synthetic/wrist" and 1.5 < t < 2.0
    )
    res = ingest.ingest_mcap(path, tm)
    assert [e.episode_id for e in res.episodes] == ["gap-p0", "gap-p1"]
    assert any("gap of 0.500 s at 1.500 s" in n for n in res.notes)
    first, second = res.episodes
    assert first.num_frames == 29 and second.num_frames == 21  # 4n+1 frames in [0, 1.45] and [2.0, 3.0]
    assert second.frames is not None and ep.frames is not None
    np.testing.assert_array_equal(second.frames["head"], ep.frames["head"][40:61])
    np.testing.assert_array_equal(second.actions, ep.actions[60:91])
    # segments are re-based onto the piece's clock and clipped
    for seg in second.segments:
        orig = next(s for s in ep.segments if s.name == seg.name)
        assert seg.start == max(orig.start - 60, 0) and seg.end == min(orig.end - 60, second.num_steps)
    drop = topic_map_from_dict({**json.loads(json.dumps(_as_dict(tm))), "gap_policy": "drop"})
    with pytest.raises(IngestError, match="gap_policy: drop"):
        ingest.ingest_mcap(path, drop)


def _as_dict(tm):
    import dataclasses

    d = dataclasses.asdict(tm)
    d["state"] = [{k: v for k, v in s.items() if v not in ((), "", False, 1.0)} for s in d["state"]]
    d["actions"] = [{k: v for k, v in s.items() if v not in ((), "", False, 1.0)} for s in d["actions"]]
    return d


def test_short_piece_is_dropped_with_reason(tmp_path):
    ep, tm = synthetic.robot_episode(6), load_topic_map("synthetic_ros2")
    path = mcap_write.episode_to_mcap(
        ep, tmp_path / "short.mcap", tm, skip=lambda topic, t: topic == "/synthetic/ee_state" and 0.5 < t < 1.0
    )
    res = ingest.ingest_mcap(path, tm)
    assert len(res.episodes) == 1 and any("dropped" in n and "min_episode_s" in n for n in res.notes)


def test_missing_topic_and_corrupt_file_are_reported(tmp_path):
    ep, tm = synthetic.robot_episode(7), load_topic_map("synthetic_ros2")
    path = mcap_write.episode_to_mcap(
        ep, tmp_path / "nogrip.mcap", tm, skip=lambda topic, t: topic == "/synthetic/gripper_command"
    )
    with pytest.raises(IngestError, match=r"nogrip.mcap: missing mapped topic\(s\): /synthetic/gripper_command"):
        ingest.ingest_mcap(path, tm)
    good = mcap_write.episode_to_mcap(ep, tmp_path / "good.mcap", tm)
    bad = tmp_path / "corrupt.mcap"
    data = good.read_bytes()
    bad.write_bytes(data[: len(data) // 2])
    with pytest.raises(IngestError, match=r"corrupt\.mcap"):
        ingest.ingest_mcap(bad, tm)
    (tmp_path / "garbage.mcap").write_bytes(b"not an mcap file at all" * 10)
    with pytest.raises(IngestError, match=r"garbage\.mcap"):
        ingest.ingest_mcap(tmp_path / "garbage.mcap", tm)


def test_sidecar_labels_win_over_the_topic(tmp_path):
    ep, tm = synthetic.robot_episode(8), load_topic_map("synthetic_foxglove")
    path = mcap_write.episode_to_mcap(ep, tmp_path / "s.mcap", tm)
    (tmp_path / "s.labels.json").write_text(
        json.dumps(
            {
                "instruction": "stack the cups",
                "outcome": "failure",
                "source": "failure",
                "segments": [{"name": "try", "start_s": 0.5, "end_s": 1.0, "progress": 0.5, "success": False}],
            }
        )
    )
    got = ingest.ingest_mcap(path, tm).episodes[0]
    assert (got.instruction, got.outcome, got.source) == ("stack the cups", "failure", "failure")
    assert [(s.start, s.end, s.success) for s in got.segments] == [(15, 30, False)]


def test_labels_are_validated(tmp_path):
    ep, tm = synthetic.robot_episode(8), load_topic_map("synthetic_foxglove")
    path = mcap_write.episode_to_mcap(ep, tmp_path / "s.mcap", tm)
    sidecar = tmp_path / "s.labels.json"
    good = {"name": "reach", "start_s": 0.0, "end_s": 0.5, "progress": 0.5, "success": True}
    for doc, match in [
        ({"instructoin": "typo"}, r"unknown labels key\(s\) \['instructoin'\]"),
        ({"segments": [dict(good, sucess=True)]}, r"labels segment 0: unknown key\(s\) \['sucess'\]"),
    ]:
        sidecar.write_text(json.dumps(doc))
        with pytest.raises(IngestError, match=match):
            ingest.ingest_mcap(path, tm)
    bad = [
        dict(good, name="backwards", start_s=1.0, end_s=0.8),
        dict(good, name="too far", start_s=0.6, end_s=0.9, progress=1.5),
        dict(good, name="stringly", start_s=0.6, end_s=0.9, success="yes"),
        dict(good, name="overlap", start_s=0.25, end_s=0.75),
    ]
    sidecar.write_text(json.dumps({"segments": [good, *bad, dict(good, name="place", start_s=1.0, end_s=1.2)]}))
    result = ingest.ingest_mcap(path, tm)
    assert [s.name for s in result.episodes[0].segments] == ["reach", "place"]  # nothing coerced
    skipped = result.segments_skipped
    assert len(skipped) == 4 and all("episode s: labels segment" in s for s in skipped)
    for s, why in zip(
        skipped, ["end_s=0.8 is before start_s=1.0", "progress=1.5", "success='yes'", "overlaps"], strict=True
    ):
        assert why in s, s


def test_topic_map_validation_names_the_problem():
    with pytest.raises(TopicMapError, match="does not have"):
        topic_map_from_dict(
            {
                "embodiment": "umi",
                "cameras": {"left_wrist": "/c"},
                "state": [{"topic": "/j", "type": "joint_state", "slot": "left_joints"}],
            }
        )
    with pytest.raises(TopicMapError, match="unknown keys"):
        topic_map_from_dict({"embodiment": "umi", "cameras": {"left_wrist": "/c"}, "camras": {}})
    with pytest.raises(TopicMapError, match="no such topic map"):
        load_topic_map("nonexistent_robot")
    base = {"embodiment": "umi", "cameras": {"left_wrist": "/c"}}
    for change, match in [
        ({"control_hz": "thirty"}, "control_hz: 'thirty' is not a number"),
        ({"cameras": ["/c"]}, r"cameras: \['/c'\] is not a mapping of view name to topic"),
        (
            {"state": [{"topic": "/j", "type": "joint_state", "slot": "left_joints", "scale": "big"}]},
            "stream /j: scale: 'big' is not a number",
        ),
    ]:
        with pytest.raises(TopicMapError, match=match):
            topic_map_from_dict({**base, **change}, where="my_robot.yaml")


def test_header_clock_ignores_recording_latency(tmp_path):
    """Jittered log times (0-60 ms late, per topic) with exact header stamps: `clock: header`
    recovers the exact streams; the log-time clock would pick wrong neighbours."""
    ep, tm = synthetic.robot_episode(12), load_topic_map("synthetic_ros2")
    assert tm.clock == "header"
    rng = np.random.default_rng(0)
    path = mcap_write.episode_to_mcap(
        ep, tmp_path / "late.mcap", tm, log_delay=lambda topic, t: int(rng.integers(0, 60_000_000))
    )
    assert_same_episode(ingest.ingest_mcap(path, tm).episodes[0], ep)
    by_log = topic_map_from_dict({**_as_dict(tm), "clock": "log_time"})
    got = ingest.ingest_mcap(path, by_log).episodes[0]
    assert not np.array_equal(got.actions[: got.num_steps], ep.actions[: got.num_steps])
