"""Embodiments as data: declarations in topic maps, the registry's stable ids and its
refusals, the affine map of a stream, label segments in control steps."""

import numpy as np
import pytest

from data_pipeline import ingest
from data_pipeline.topic_maps import TopicMapError, topic_map_from_dict
from tau0_jax.base import schema


def _map(embodiment, **gripper):
    return {
        "embodiment": embodiment,
        "cameras": {"head": "/cam"},
        "state": [{"topic": "/g", "type": "joint_state", "slot": "left_gripper", "joints": ["f"], **gripper}],
    }


def test_a_declared_embodiment_gets_a_stable_id_and_is_recorded():
    decl = {"name": "test_arm_a", "slots": {"left_ee_pos": 3, "left_gripper": 1}, "action_kind": "delta"}
    tm = topic_map_from_dict(_map(decl), "a.yaml")
    assert tm.embodiment == "test_arm_a" and tm.declared["slots"] == decl["slots"]
    ident = schema.embodiment_id("test_arm_a")
    assert ident >= schema.DECLARED_ID_BASE and ident == schema._derived_id("test_arm_a")  # crc32: any process
    assert topic_map_from_dict(_map(decl), "again.yaml").declared == tm.declared  # idempotent
    table = schema.embodiment_table(["test_arm_a", "franka_dual"])
    assert table["franka_dual"]["id"] == schema.EMBODIMENTS.index("franka_dual")
    schema.register_table(table, "index.json")  # a recorded table registers cleanly again


def test_declarations_that_conflict_are_refused_naming_the_problem():
    with pytest.raises(TopicMapError, match="built in with slots"):
        topic_map_from_dict(_map({"name": "franka_dual", "slots": {"left_gripper": 1}}), "b.yaml")
    topic_map_from_dict(_map({"name": "test_arm_b", "slots": {"left_gripper": 1}}), "b.yaml")
    with pytest.raises(TopicMapError, match="declared twice, differently"):
        topic_map_from_dict(_map({"name": "test_arm_b", "slots": {"left_gripper": 1}, "action_kind": "delta"}), "c")
    with pytest.raises(TopicMapError, match="unknown slot 'left_hand'"):
        topic_map_from_dict(_map({"name": "test_arm_c", "slots": {"left_hand": 1}}), "d.yaml")
    with pytest.raises(TopicMapError, match=r"takes 1\.\.3 dims"):
        topic_map_from_dict(_map({"name": "test_arm_c", "slots": {"left_ee_pos": 4}}), "d.yaml")
    with pytest.raises(TopicMapError, match=r"id .* is already 'test_arm_b'"):
        topic_map_from_dict(
            _map({"name": "test_arm_d", "slots": {"left_gripper": 1}, "id": schema.embodiment_id("test_arm_b")}), "e"
        )
    with pytest.raises(TopicMapError, match="does not have"):  # a stream outside the declared slots
        topic_map_from_dict(_map({"name": "test_arm_e", "slots": {"left_ee_pos": 2}}), "f.yaml")


def test_a_streams_affine_map_and_its_inverse():
    tm = topic_map_from_dict(
        _map({"name": "test_arm_f", "slots": {"left_gripper": 1}}, scale=0.5, offset=0.5), "g.yaml"
    )
    (s,) = tm.state
    g = schema.slot_slice("left_gripper")
    for effort, opening in ((-1.0, 0.0), (0.0, 0.5), (1.0, 1.0)):
        v = s.read({"name": ["f"], "position": [effort]}, "msg")
        assert v[g][0] == pytest.approx(opening)
        np.testing.assert_allclose(s._raw(v[g]), [effort])


def test_label_segments_in_control_steps_or_seconds_not_both():
    assert ingest.segment_problem({"start_step": 3, "end_step": 9}) is None
    assert ingest.segment_bounds({"start_step": 3, "end_step": 9}, 30.0) == (3.0, 9.0)
    assert ingest.segment_bounds({"start_s": 0.1, "end_s": 0.3}, 30.0) == pytest.approx((3.0, 9.0))
    assert "one of the two" in str(ingest.segment_problem({"start_s": 0, "end_step": 9}))
    assert "end_step=2.0 is before start_step=5.0" in str(ingest.segment_problem({"start_step": 5, "end_step": 2}))
