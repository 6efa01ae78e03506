"""The SYNTHETIC scenes: actions must be visible in, and predictable from, the images."""

import numpy as np

from data_pipeline import synthetic
from tau0_jax.base.schema import slot_slice


def dark_centroid(img):
    """Centre (x, y) in table units of the gripper's dark dot in a 64x64 head view."""
    mask = np.abs(img.astype(int) - (30, 30, 40)).sum(-1) == 0  # the dot's colour
    ys, xs = np.nonzero(mask)
    return np.array([xs.mean() + 0.5, ys.mean() + 0.5]) / img.shape[0]


def frames(ep) -> dict[str, np.ndarray]:
    """The episode's video (every synthetic episode is made with it)."""
    assert ep.frames is not None, ep.episode_id
    return ep.frames


def test_gripper_position_is_visible_and_moves_by_the_action():
    ep = synthetic.robot_episode(3)
    pos = slot_slice("left_ee_pos", 2)
    for k in (0, 10, 20, 40):  # video frame k is control step 1.5 k
        j = int(1.5 * k)
        seen = dark_centroid(frames(ep)["head"][k])
        assert np.abs(seen - ep.state[j, pos]).max() < 0.04, (k, seen, ep.state[j, pos])
    # the action is the commanded delta: the next state is state + action
    np.testing.assert_allclose(ep.state[1:, pos], np.clip(ep.state[:-1, pos] + ep.actions[:-1, pos], 0, 1), atol=1e-6)
    moving = np.abs(ep.actions[:, pos]).max(1) > 0
    assert moving.sum() > 30  # most of the task is visible motion


def test_reach_actions_point_at_the_named_block():
    ep = synthetic.robot_episode(5)
    color = next(c for c in synthetic.COLORS if c in ep.instruction)
    rgb = np.array(synthetic.COLORS[color])
    img = frames(ep)["head"][0]
    ys, xs = np.nonzero(np.abs(img.astype(int) - rgb).sum(-1) < 10)
    block = np.array([xs.mean() + 0.5, ys.mean() + 0.5]) / 64
    pos = slot_slice("left_ee_pos", 2)
    expected = np.clip(block - ep.state[0, pos], -synthetic.V_MAX, synthetic.V_MAX)
    np.testing.assert_allclose(ep.actions[0, pos], expected, atol=0.004)
    assert ep.segments[0].name == "reach" and ep.outcome == "success"


def test_failure_misses_and_success_places():
    ok, bad = synthetic.robot_episode(9), synthetic.robot_episode(9, fail=True)
    assert ok.outcome == "success" and all(s.success for s in ok.segments)
    assert bad.outcome == "failure" and bad.source == "failure" and not any(s.success for s in bad.segments)
    assert not np.array_equal(frames(ok)["head"][-1], frames(bad)["head"][-1])


def test_sources_views_and_lengths():
    eps = synthetic.mixed_episodes(n_robot=1, n_failure=1, n_umi=1, n_ego=1, seed=1)
    assert [e.source for e in eps] == ["robot", "failure", "umi", "ego"]
    assert [e.views for e in eps] == [("head", "left_wrist")] * 2 + [("left_wrist",), ("ego",)]
    for e in eps:
        e.validate()
        assert e.num_frames in (61, 81) and e.num_steps in (91, 121) and e.meta["synthetic"]
        assert frames(e)[e.views[0]].shape[1:] == (64, 64, 3)
    umi = eps[2]
    assert umi.action_mask[0].sum() == 8 and umi.embodiment == "umi"
