"""`tau0 sim-demos` writes robot logs that `data_pipeline` ingests and builds like a robot's:
the right embodiment, clocks, states, labels (success from info["success"])."""

import json
from pathlib import Path

import numpy as np
import pytest

pytest.importorskip("metaworld", reason="the `sim` extra (metaworld, mujoco) is not installed")

from data_pipeline import pipeline
from data_pipeline.__main__ import main as data_main
from data_pipeline.episode_files import list_episode_files, load_episode
from data_pipeline.labels import dense_rewards
from data_pipeline.shards import ShardSet
from tau0_jax.base.schema import slot_slice
from tau0_jax.commands.cli import main as tau0_main
from tau0_jax.sim import metaworld_env as mw
from tau0_jax.sim.demos import segments_of
from tau0_jax.sim.policies import ScriptedExpert
from tau0_jax.sim.rollout import EpisodeRecord, run_episode

CAN_RENDER, RENDER_NOTE = mw.rendering_available()
needs_render = pytest.mark.skipif(not CAN_RENDER, reason=f"MuJoCo cannot render here: {RENDER_NOTE}")


def _rec(success_step, contact_step, steps=40):
    z = np.zeros((steps, 4), np.float32)
    return EpisodeRecord("push-v3", 0, np.zeros((steps + 1, 4)), z, z, success_step, contact_step, [], {}, [])


def test_segments_follow_the_documented_rules():
    segs, outcome = segments_of(_rec(30, 10), 41, "push-v3")
    assert outcome == "success"
    assert [(s.name, s.start, s.end, s.progress, s.success) for s in segs] == [
        ("approach", 0, 10, 0.5, True),
        ("push", 10, 31, 1.0, True),
        ("hold", 31, 41, 1.0, True),
    ]
    segs, outcome = segments_of(_rec(None, 12), 41, "push-v3")
    assert outcome == "failure" and [(s.name, s.start, s.end, s.success) for s in segs] == [
        ("approach", 0, 12, True),
        ("push", 12, 41, False),
    ]
    segs, outcome = segments_of(_rec(None, None), 41, "reach-v3")
    assert outcome == "failure" and [(s.name, s.start, s.end, s.success) for s in segs] == [("reach", 0, 41, False)]
    segs, _ = segments_of(_rec(30, 2), 41, "push-v3", min_approach=8)  # contact at the start: no approach
    assert [s.name for s in segs] == ["push", "hold"]
    # a failure starts at the perturbation's onset: the expert's own steps before it are not failed
    segs, outcome = segments_of(_rec(None, None), 41, "reach-v3", failure_onset=15)
    assert outcome == "failure" and [(s.start, s.end, s.progress, s.success) for s in segs] == [
        (0, 15, 0.0, True),
        (15, 41, 1.0, False),
    ]
    segs, _ = segments_of(_rec(None, 12), 41, "push-v3", failure_onset=20)  # after the contact
    assert [(s.name, s.start, s.end, s.progress, s.success) for s in segs] == [
        ("approach", 0, 12, 0.5, True),
        ("push", 12, 20, 0.5, True),
        ("push", 20, 41, 1.0, False),
    ]
    segs, _ = segments_of(_rec(None, 12), 41, "push-v3", failure_onset=5)  # before it: the approach held
    assert [(s.start, s.end, s.success) for s in segs] == [(0, 12, True), (12, 41, False)]
    # and the labels: 0 before the onset, −1 from it (data_pipeline.labels)
    r, mask = dense_rewards(segments_of(_rec(None, None), 41, "reach-v3", failure_onset=15)[0], 41, "failure")
    assert (mask == 1).all() and (r[:15] == 0).all() and (r[15:] == -1).all()


@pytest.fixture(scope="module")
def demos(tmp_path_factory):
    out = tmp_path_factory.mktemp("simdemos")
    if not CAN_RENDER:
        pytest.skip(f"MuJoCo cannot render here: {RENDER_NOTE}")
    rc = tau0_main(
        ["sim-demos", "--tasks", "reach-v3", "--episodes", "1", "--perturbed", "1", "--max-steps", "60"]
        + ["--out", str(out), "--no-progress"]
    )
    assert rc == 0
    return out


@needs_render
def test_sim_demos_writes_logs_with_labels(demos, capsys):
    summary = json.loads((demos / "sim-demos-summary.json").read_text())
    assert (summary["expert_episodes"], summary["perturbed_episodes"]) == (1, 1)
    assert summary["demonstrators"] == ["expert"] and summary["by_demonstrator"] == {
        "expert": {"episodes": 1, "successes": 1}
    }
    expert, perturbed = summary["episodes"]
    assert expert["kind"] == "expert" == expert["demonstrator"] and expert["sim_success"]
    assert expert["outcome"] == "success"
    assert perturbed["perturbation"] == "offset" and not perturbed["sim_success"] and perturbed["outcome"] == "failure"
    assert summary["perturbed_failure_rate"] == 1.0
    for kind in ("expert", "perturbed"):
        assert (demos / kind / "topic_map.yaml").exists()
        (log,) = (demos / kind).glob("*.mcap")
        doc = json.loads(log.with_name(log.stem + ".labels.json").read_text())
        assert doc["outcome"] == {"expert": "success", "perturbed": "failure"}[kind]
        assert doc["demonstrator"] == kind  # the expert's, or the perturbed expert's
        assert doc["instruction"] == mw.instruction_of("reach-v3")


@needs_render
def test_ingest_and_build_read_them_like_robot_logs(demos, tmp_path):
    episodes = tmp_path / "episodes"
    assert data_main(["ingest", str(demos), "--out", str(episodes), "--workers", "1", "--no-progress"]) == 0
    summary = json.loads((demos / "sim-demos-summary.json").read_text())
    by_kind = {row["kind"]: row for row in summary["episodes"]}
    loaded = [load_episode(p) for p in list_episode_files(episodes)]
    got = {Path(ep.origin).stem: ep for ep in loaded}  # episode ids add a hash of the log's path
    assert sorted(got) == sorted(r["episode_id"] for r in summary["episodes"])
    for row in summary["episodes"]:
        ep = got[row["episode_id"]]
        assert ep.embodiment == "metaworld_sawyer" and ep.views == ("head", "left_wrist")
        assert (ep.control_hz, ep.video_fps) == (20.0, 10.0)
        assert ep.num_steps == row["steps_logged"] and ep.num_frames == row["frames_logged"]
        assert ep.frames is not None and ep.frames["head"].shape == (row["frames_logged"], 64, 64, 3)
        assert np.flatnonzero(ep.state_mask[0]).tolist() == [0, 1, 2, 7] == np.flatnonzero(ep.action_mask[0]).tolist()
    ex = got[by_kind["expert"]["episode_id"]]
    s = by_kind["expert"]["success_step"]
    assert (ex.source, ex.outcome, ex.meta["demonstrator"]) == ("robot", "success", "expert")
    assert [(g.name, g.start, g.end, g.success) for g in ex.segments] == [
        ("reach", 0, s + 1, True),
        ("hold", s + 1, ex.num_steps, True),
    ]
    fail = got[by_kind["perturbed"]["episode_id"]]
    assert (fail.source, fail.outcome) == ("failure", "failure")
    # the failed segment starts at the perturbation's onset, drawn in [0, 20) (PerturbedExpert)
    onset = fail.segments[-1].start
    assert 0 <= onset < 20
    before = [("reach", 0, onset, True)] if onset > 0 else []
    assert [(g.name, g.start, g.end, g.success) for g in fail.segments] == before + [
        ("reach", onset, fail.num_steps, False)
    ]
    # the logged states are the simulator's: replay the expert on the same layout, no rendering
    with mw.MetaWorldSim("reach-v3", max_steps=60) as sim:
        rec = run_episode(sim, ScriptedExpert(horizon=1), by_kind["expert"]["seed"], execute=1, stop=lambda t, s: False)
    T = ex.num_steps
    np.testing.assert_allclose(ex.state[:, slot_slice("left_ee_pos")], rec.states[:T, :3], atol=1e-6)
    np.testing.assert_allclose(ex.state[:, slot_slice("left_gripper")], rec.states[:T, 3:], atol=1e-6)
    np.testing.assert_allclose(ex.actions[:, slot_slice("left_ee_pos")], rec.actions[:T, :3], atol=1e-6)
    assert rec.success_step == s
    # build: dense rewards from the labels, 1.0 at the success step, -1 on the failure from its onset
    shards = tmp_path / "shards"
    pipeline.run_build(episodes, shards, encoder="pixel-pool", progress=False)
    ss = ShardSet.open(shards)
    built = {r.episode_id: ss.read_episode(r) for r in ss.episodes}
    assert {e.embodiment for e in built.values()} == {"metaworld_sawyer"}
    bex, bfail = built[ex.episode_id], built[fail.episode_id]
    assert bex.rewards is not None and bfail.rewards is not None and bex.reward_mask is not None
    assert bex.rewards[s] == pytest.approx(1.0) and bex.rewards[0] < 1.0 and bex.reward_mask.all()
    np.testing.assert_array_equal(bfail.rewards[:onset], 0.0)  # the expert's own steps: no progress
    np.testing.assert_array_equal(bfail.rewards[onset:], -1.0)  # failed from the onset
    assert ss.stats is not None and "metaworld_sawyer" in ss.stats["embodiments"]
