"""Counterfactual branches (tau0_jax.sim.counterfactual): branching leaves the episode as it
was; the branch of the chunk that ran is what the episode did; each branch is a robot log that
`data_pipeline ingest` reads with the parent's context and step-local progress labels."""

import numpy as np
import pytest

pytest.importorskip("metaworld", reason="the `sim` extra (metaworld, mujoco) is not installed")

from data_pipeline.__main__ import main as data_main
from data_pipeline.episode_files import list_episode_files, load_episode
from data_pipeline.labels import labels_for
from experiments.decision_bank import relabelled_logs
from tau0_jax.base.schema import slot_slice
from tau0_jax.policy.api import ActionChunk
from tau0_jax.sim import metaworld_env as mw
from tau0_jax.sim.counterfactual import Brancher, progress_labels, proposal_chunks, write_branches
from tau0_jax.sim.policies import ScriptedExpert
from tau0_jax.sim.rollout import run_episode

CAN_RENDER, RENDER_NOTE = mw.rendering_available()
needs_render = pytest.mark.skipif(not CAN_RENDER, reason=f"MuJoCo cannot render here: {RENDER_NOTE}")

H, N = 16, 2  # the chunk horizon and the number of proposals


class Proposer:
    """A blind stand-in for a VAM policy: N chunks (the expert's direction, and a random one),
    the first returned; its record lists the candidates as VAMPolicy's does."""

    needs_images, horizon = False, H

    def reset(self, instruction: str) -> None:
        self.rng = np.random.default_rng(0)

    def attach(self, sim):
        self.expert = ScriptedExpert(horizon=1)
        self.expert.attach(sim)
        self.expert.reset(sim.instruction)

    def infer(self, obs):
        toward = np.repeat(self.expert.infer(obs).actions[:1], H, 0)
        cands = np.stack([toward, mw.env_to_robot_action(self.rng.uniform(-1, 1, (H, 4)))]).astype(np.float32)
        return ActionChunk(actions=cands[0], record={"candidate_actions": cands})


def _episode(sim, brancher=None, video=True):
    return run_episode(
        sim, Proposer(), 3, execute=8, oracle=brancher, stop=lambda t, s: False,
        video_views=tuple(sim.cameras) if video else (),
    )  # fmt: skip


def test_progress_labels():
    np.testing.assert_allclose(progress_labels(np.array([0.0, 2.5, 12.0, 4.0]), None), [0, 0.25, 1, 0.4])
    np.testing.assert_allclose(progress_labels(np.array([1.0, 3.0, 2.0]), 1), [0.1, 1, 1])


@needs_render
def test_branching_leaves_the_episode_as_it_was(tmp_path):
    with mw.MetaWorldSim("reach-v3", max_steps=48) as sim:
        plain = _episode(sim)
        brancher = Brancher(proposal_chunks(ScriptedExpert(horizon=1)), steps=H)
        rec = _episode(sim, brancher)
        np.testing.assert_array_equal(rec.states, plain.states)
        np.testing.assert_array_equal(rec.rewards, plain.rewards)
        for v in plain.frames:
            np.testing.assert_array_equal(np.stack(rec.frames[v]), np.stack(plain.frames[v]))
        # decisions at 0, 8, …, 40; a branch needs 16 steps before and 16 after: t = 16, 24, 32
        assert sorted({b.t for b in brancher.branches}) == [16, 24, 32]
        assert [b.kind for b in brancher.branches if b.t == 16] == ["proposal 0", "proposal 1", "expert"]
        # proposal 0 is what ran: its first 8 steps are the episode's (state, reward and video)
        b = next(b for b in brancher.branches if b.t == 16 and b.kind == "proposal 0")
        np.testing.assert_array_equal(b.states[:9], rec.states[16:25])
        np.testing.assert_array_equal(b.rewards[:8], rec.rewards[16:24])
        np.testing.assert_array_equal(b.frames["head"][3], rec.frames["head"][rec.frame_steps.index(24)])
        # the other chunks went elsewhere
        other = next(b for b in brancher.branches if b.t == 16 and b.kind == "proposal 1")
        assert np.abs(other.states[-1] - b.states[-1]).max() > 1e-3

        logs = tmp_path / "counterfactual" / "reach-v3"  # the decision bank's layout
        rows = write_branches(logs, rec, brancher.branches, sim, brancher.prefix, {"episode": 0})
    assert len(rows) == 9 and (logs / "topic_map.yaml").exists()
    episodes = tmp_path / "episodes"
    assert data_main(["ingest", str(logs), "--out", str(episodes), "--workers", "1", "--no-progress"]) == 0
    loaded = {ep.meta["demonstrator"]: ep for ep in map(load_episode, list_episode_files(episodes))}
    assert len(loaded) == 9
    ep = loaded["counterfactual proposal 1 t=16"]
    assert (ep.source, ep.num_steps, ep.num_frames) == ("failure", 33, 17)
    # the context is the parent's 16 steps before the decision, then the branch
    np.testing.assert_allclose(ep.state[:17, slot_slice("left_ee_pos")], rec.states[0:17, :3], atol=1e-6)
    np.testing.assert_allclose(ep.state[16:, slot_slice("left_ee_pos")], other.states[:, :3], atol=1e-6)
    np.testing.assert_allclose(ep.actions[16:32, slot_slice("left_ee_pos")], other.actions[:, :3], atol=1e-6)
    assert ep.frames is not None
    np.testing.assert_array_equal(ep.frames["head"][:9], np.stack(rec.frames["head"][0:9]))
    np.testing.assert_array_equal(ep.frames["head"][9:], np.stack(other.frames["head"]))
    # the labels are the simulator's progress, step by step; the last step (a padded action) has none
    rewards, mask = labels_for(ep)
    want = np.concatenate([progress_labels(rec.rewards[0:16], None), progress_labels(other.rewards, None)])
    np.testing.assert_allclose(rewards[:32], want, atol=1e-6)
    assert mask[:32].all() and mask[32] == 0

    # the decision bank's relative targets: the same logs, progress relative to the decision's
    relative = relabelled_logs(tmp_path, gain=2.5) / "reach-v3"
    episodes = tmp_path / "episodes_relative"
    assert data_main(["ingest", str(relative), "--out", str(episodes), "--workers", "1", "--no-progress"]) == 0
    loaded = {ep.meta["demonstrator"]: ep for ep in map(load_episode, list_episode_files(episodes))}
    rewards, mask = labels_for(loaded["counterfactual proposal 1 t=16"])
    np.testing.assert_allclose(rewards[:32], np.clip(0.5 + 2.5 * (want - want[15]), 0, 1), atol=1e-6)
    assert mask[:32].all() and mask[32] == 0
