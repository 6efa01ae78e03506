"""Ingest of real MCAP logs with a NaN joint state or an inf action: masked (default), split
around, or the episode skipped, and always named in the summary; the shards built from a
masked ingest have finite statistics."""

import dataclasses
import json

import numpy as np
import pytest

from data_pipeline import __main__ as dp_cli
from data_pipeline import ingest, mcap_write, pipeline, synthetic
from data_pipeline.ego import IngestError
from data_pipeline.topic_maps import load_topic_map
from tau0_jax.base import schema

POS, GRIP = schema.slot_slice("left_ee_pos", 2), schema.slot_slice("left_gripper")


def _log(tmp_path, name, *, nan_state_steps=(), inf_action_steps=(), map_name="synthetic_ros2", seed=3):
    """A real MCAP log of a synthetic episode with NaN in the ee-state JointState at some
    control steps and +inf in the gripper command at others."""
    ep, tm = synthetic.robot_episode(seed), load_topic_map(map_name)
    planted = ep.state.copy(), ep.actions.copy()
    planted[0][list(nan_state_steps), POS.start] = np.nan
    planted[1][list(inf_action_steps), GRIP.start] = np.inf
    bad = dataclasses.replace(ep, state=planted[0], actions=planted[1])
    return mcap_write.episode_to_mcap(bad, tmp_path / f"{name}.mcap", tm), ep, tm


def test_nan_state_and_inf_action_are_masked_and_named(tmp_path):
    path, ep, tm = _log(tmp_path, "nan", nan_state_steps=(30, 31), inf_action_steps=(40,))
    res = ingest.ingest_mcap(path, tm)
    (got,) = res.episodes
    for arr in (got.state, got.actions, got.state_mask, got.action_mask):
        assert np.isfinite(arr).all()
    # exactly the planted streams at the planted steps are masked out (value 0, mask 0)
    assert (got.state_mask[[30, 31], POS] == 0).all() and (got.state[[30, 31], POS] == 0).all()
    assert (got.state_mask[[30, 31], GRIP] == 1).all()  # the gripper-state stream was fine
    assert (got.action_mask[40, GRIP] == 0).all() and (got.action_mask[40, POS] == 1).all()
    keep = np.ones(got.num_steps, bool)
    keep[[30, 31]] = False
    np.testing.assert_array_equal(got.state[keep], ep.state[keep])
    assert got.state_mask.sum() == ep.state_mask.sum() - 4 and got.action_mask.sum() == ep.action_mask.sum() - 1
    (line,) = res.nonfinite
    assert line.startswith(f"{path}: episode nan: ")
    assert "state stream /synthetic/ee_state: 2 control step(s) with NaN/inf (at 1.000-1.033 s)" in line
    assert "action stream /synthetic/gripper_command: 1 control step(s) with NaN/inf" in line
    assert line.endswith("masked (mask 0 and value 0 at those steps)")


def test_inf_in_a_json_action_array_is_masked(tmp_path):
    """Foxglove JSON logs carry NaN / Infinity literals; ingest reads them and masks the step."""
    path, _, tm = _log(tmp_path, "fox", inf_action_steps=(10,), map_name="synthetic_foxglove")
    (got,) = ingest.ingest_mcap(path, tm).episodes
    assert np.isfinite(got.actions).all() and (got.action_mask[10] == 0).all() and (got.action_mask[11] > 0).any()


def test_split_cuts_the_episode_around_the_bad_steps(tmp_path):
    path, ep, tm = _log(tmp_path, "cut", nan_state_steps=(45, 46))
    res = ingest.ingest_mcap(path, tm, nonfinite="split")
    assert [e.episode_id for e in res.episodes] == ["cut-p0", "cut-p1"]
    first, second = res.episodes
    for e in res.episodes:
        assert np.isfinite(e.state).all() and (e.state_mask[:, POS] == 1).all()  # nothing masked: cut out
    np.testing.assert_array_equal(first.state, ep.state[: first.num_steps])
    np.testing.assert_array_equal(second.state, ep.state[47 : 47 + second.num_steps])
    (line,) = res.nonfinite
    assert f"{path}: episode cut: state stream /synthetic/ee_state: 2 control step(s)" in line
    assert line.endswith("split around them (2 control step(s) cut, 2 piece(s) left)")


def test_skip_drops_the_episode_with_a_named_reason(tmp_path):
    path, _, tm = _log(tmp_path, "skipme", inf_action_steps=(5,))
    with pytest.raises(IngestError) as info:
        ingest.ingest_mcap(path, tm, nonfinite="skip")
    msg = str(info.value)
    assert "no episode left after gap and non-finite handling" in msg
    assert "episode skipme: action stream /synthetic/gripper_command: 1 control step(s) with NaN/inf" in msg
    assert msg.endswith("episode skipped)")
    with pytest.raises(ValueError, match="nonfinite='drop' is not one of"):
        ingest.ingest_mcap(path, tm, nonfinite="drop")


def test_cli_summary_names_masked_steps_and_the_shards_have_finite_stats(tmp_path, capsys):
    raw = tmp_path / "raw"
    raw.mkdir()
    _log(raw, "clean", seed=4)
    bad, _, _ = _log(raw, "bad", nan_state_steps=(12,), inf_action_steps=(20, 21))
    episodes = tmp_path / "episodes"
    argv = ["ingest", str(raw), "--out", str(episodes), "--topic-map", "synthetic_ros2", "--no-progress"]
    assert dp_cli.main(argv) == 0
    out = capsys.readouterr().out
    assert "episodes written: 2" in out and "episodes with non-finite state/action steps: 1" in out
    assert f"  {bad}: episode bad: action stream /synthetic/gripper_command: 2 control step(s)" in out
    summary = json.loads((episodes / "ingest-summary-00000-of-00001.json").read_text())
    assert (
        len(summary["nonfinite"]) == 1
        and "state stream /synthetic/ee_state: 1 control step(s)" in (summary["nonfinite"][0])
    )
    # a rerun with another policy is another ingest (the option is part of each input's identity)
    again = pipeline.run_ingest([raw], episodes, topic_map="synthetic_ros2", nonfinite="skip", progress=False)
    assert again.files_redone == 2 and again.episodes_written == 1 and again.files_skipped[0]["path"] == str(bad)
    pipeline.run_ingest([raw], episodes, topic_map="synthetic_ros2", progress=False)  # back to mask
    shards = tmp_path / "shards"
    pipeline.run_build(episodes, shards, encoder="pixel-pool", text_encoder="hash", progress=False)
    stats = json.loads((shards / "stats.json").read_text())
    table = stats["embodiments"]["synthetic"]
    for stream in ("state", "action"):
        s = table[stream]
        assert all(np.isfinite(s[k]).all() for k in ("mean", "std", "q01", "q99")), stream
        assert sum(s["nonfinite"]) == 0, stream  # nothing non-finite reached the shards
    # the masked steps are left out of the statistics: 2 fewer gripper-command values than ee-delta ones
    assert table["action"]["count"][GRIP.start] == table["action"]["count"][POS.start] - 2
