"""The demonstrators of `tau0 sim-demos --demonstrators`: each runs, they solve one layout in
different ways, the mix mostly succeeds, and each episode's log names its demonstrator
(labels sidecar, summary, and the episode's meta after ingest)."""

import json
from pathlib import Path

import numpy as np
import pytest

pytest.importorskip("metaworld", reason="the `sim` extra (metaworld, mujoco) is not installed")

from data_pipeline.__main__ import main as data_main
from data_pipeline.episode_files import list_episode_files, load_episode
from tau0_jax.commands.cli import main as tau0_main
from tau0_jax.commands.sim_demos import DEMONSTRATOR_HELP
from tau0_jax.sim import metaworld_env as mw
from tau0_jax.sim.demonstrators import (
    DEMONSTRATORS,
    DemonstratorPolicy,
    parse_demonstrators,
    success_table,
    target_of,
)
from tau0_jax.sim.policies import ScriptedExpert
from tau0_jax.sim.rollout import run_episode

CAN_RENDER, RENDER_NOTE = mw.rendering_available()
needs_render = pytest.mark.skipif(not CAN_RENDER, reason=f"MuJoCo cannot render here: {RENDER_NOTE}")


def NEVER(t, success_step):  # stop rule: run to max_steps
    return False


def test_names_parse_and_the_help_lists_them():
    assert parse_demonstrators("mix") == tuple(DEMONSTRATORS) == parse_demonstrators(list(DEMONSTRATORS))
    assert parse_demonstrators("expert") == ("expert",)
    assert parse_demonstrators(" slow, mix") == ("slow", *DEMONSTRATORS)
    for name in DEMONSTRATORS:
        assert name in DEMONSTRATOR_HELP
    with pytest.raises(ValueError, match=r"unknown demonstrator 'sloww' \(known: expert, detour"):
        parse_demonstrators("expert,sloww")
    with pytest.raises(ValueError, match="name at least one"):
        parse_demonstrators(" , ")


def test_demonstrators_solve_one_layout_differently():
    """Hand paths from one layout (60 steps, nothing rendered): the expert demonstrator is
    Meta-World's expert exactly, every other one leaves its path by more than 2 cm; a
    demonstrator replays exactly; the detour goes to both sides over layouts."""
    with mw.MetaWorldSim("reach-v3", max_steps=60) as sim:
        ref = run_episode(sim, ScriptedExpert(horizon=1), 0, stop=NEVER).states[:, :3]
        for name in DEMONSTRATORS:
            rec = run_episode(sim, DemonstratorPolicy(name), 0, stop=NEVER)
            gap = float(np.linalg.norm(rec.states[:, :3] - ref, axis=1).max())
            assert (gap == 0.0) if name == "expert" else (gap > 0.02), (name, gap)
            assert rec.decisions[-1]["record"]["demonstrator"] == name
        again = run_episode(sim, DemonstratorPolicy("noisy"), 0, stop=NEVER)
        np.testing.assert_array_equal(again.states, run_episode(sim, DemonstratorPolicy("noisy"), 0, stop=NEVER).states)
        sides = set()
        for seed in range(16):
            hand = sim.reset(seed).obs[:3]
            policy = DemonstratorPolicy("detour")
            policy.attach(sim)
            policy.reset(sim.instruction)
            assert policy.via is not None and sim.last is not None
            heading, off = target_of(sim.task, sim.last.obs)[:2] - hand[:2], policy.via[:2] - hand[:2]
            sides.add(bool(heading[0] * off[1] - heading[1] * off[0] > 0))  # left or right of the straight line
        assert sides == {True, False}


def test_the_mix_mostly_succeeds_on_reach():
    rows = success_table(["reach-v3"], tuple(DEMONSTRATORS), 2)
    assert [r["demonstrator"] for r in rows] == list(DEMONSTRATORS)
    assert sum(r["successes"] for r in rows) >= 10 and all(r["successes"] >= 1 for r in rows), rows


@needs_render
def test_each_demonstrator_is_labelled_through_ingest(tmp_path):
    raw, episodes = tmp_path / "raw", tmp_path / "episodes"
    rc = tau0_main(
        ["sim-demos", "--tasks", "reach-v3", "--demonstrators", "mix", "--episodes", str(len(DEMONSTRATORS))]
        + ["--perturbed", "1", "--max-steps", "40", "--out", str(raw), "--no-progress"]
    )
    assert rc == 0
    summary = json.loads((raw / "sim-demos-summary.json").read_text())
    assert summary["demonstrators"] == list(DEMONSTRATORS)
    assert set(summary["by_demonstrator"]) == set(DEMONSTRATORS) and summary["demo_episodes"] == len(DEMONSTRATORS)
    who = {row["episode_id"]: row["demonstrator"] for row in summary["episodes"]}
    assert sorted(who.values()) == sorted([*DEMONSTRATORS, "perturbed"])
    for row in summary["episodes"]:  # episode i by demonstrator i, in its own directory
        log = raw / row["demonstrator"] / f"{row['episode_id']}.mcap"
        doc = json.loads(log.with_name(log.stem + ".labels.json").read_text())
        assert doc["demonstrator"] == row["demonstrator"] == row["kind"]
    assert data_main(["ingest", str(raw), "--out", str(episodes), "--workers", "1", "--no-progress"]) == 0
    got = {Path(ep.origin).stem: ep.meta.get("demonstrator") for ep in map(load_episode, list_episode_files(episodes))}
    assert got == who


def test_the_checks_write_nothing_and_bad_flags_are_named(tmp_path, capsys):
    check = ["--tasks", "reach-v3", "--demonstrators", "expert,slow", "--episodes", "1", "--check-demonstrators"]
    assert tau0_main(["sim-demos", *check]) == 0
    out = capsys.readouterr().out.strip().splitlines()
    assert out[0] == "| task | expert | slow |" and out[2].startswith("| reach-v3 | 1/1 (")
    assert [r["demonstrator"] for r in json.loads(out[-1])] == ["expert", "slow"]
    for argv, message in [
        (["--tasks", "reach-v3"], "--out: the output directory is required"),
        (["--tasks", "reach-v3", "--out", str(tmp_path), "--goal-marker-size", "0.05,0.08"], "give one size"),
        (["--tasks", "reach-v3", "--out", str(tmp_path), "--goal-marker-size", "big"], "'big' is not a number"),
        (["--tasks", "reach-v3", "--out", str(tmp_path), "--demonstrators", "fast"], "unknown demonstrator 'fast'"),
    ]:
        assert tau0_main(["sim-demos", *argv]) == 2
        assert message in capsys.readouterr().err
    assert not any(tmp_path.iterdir())
