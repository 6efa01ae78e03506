"""The Meta-World wrapper: the metaworld_sawyer state/action mapping, fixed-seed layouts,
one renderer for every camera, and the goal-visibility check (projection vs. pixels)."""

import numpy as np
import pytest

pytest.importorskip("metaworld", reason="the `sim` extra (metaworld, mujoco) is not installed")

from data_pipeline.topic_maps import load_topic_map, topic_map_from_dict
from tau0_jax.base import schema
from tau0_jax.sim import metaworld_env as mw
from tau0_jax.sim.demos import topic_map_dict

CAN_RENDER, RENDER_NOTE = mw.rendering_available()
needs_render = pytest.mark.skipif(not CAN_RENDER, reason=f"MuJoCo cannot render here: {RENDER_NOTE}")


@pytest.fixture(scope="module")
def reach():
    sim = mw.MetaWorldSim("reach-v3", max_steps=30)
    yield sim
    sim.close()


def test_action_mapping_is_the_documented_affine_map():
    env = np.array([[1.0, -0.5, 0.0, 1.0], [0.2, 0.0, -1.0, -1.0], [0.0, 0.0, 0.0, 0.0]])
    robot = mw.env_to_robot_action(env)
    np.testing.assert_allclose(robot[:, :3], env[:, :3] * 0.01, atol=1e-7)  # metres per step
    np.testing.assert_allclose(robot[:, 3], [0.0, 1.0, 0.5])  # +1 effort closes = opening 0
    np.testing.assert_allclose(mw.robot_to_env_action(robot), env, atol=1e-6)
    clipped = mw.robot_to_env_action(np.array([0.05, -0.05, 0.0, 2.0]))  # beyond ±0.01 m, opening > 1
    np.testing.assert_allclose(clipped, [1.0, -1.0, 0.0, -1.0])
    with pytest.raises(ValueError, match="4 dims"):
        mw.robot_to_env_action(np.zeros(3))
    with pytest.raises(ValueError, match="not finite"):
        mw.robot_to_env_action(np.array([np.nan, 0, 0, 0]))


def test_embodiment_is_appended_and_the_shipped_map_matches_the_writer():
    assert schema.EMBODIMENTS[:6] == ("agibot_g01", "arx", "franka_dual", "umi", "human", "synthetic")
    assert schema.EMBODIMENTS[-1] == "metaworld_sawyer"
    spec = schema.embodiment_spec("metaworld_sawyer")
    assert spec.action_kind == "delta" and np.flatnonzero(spec.mask()).tolist() == [0, 1, 2, 7]
    shipped = load_topic_map("metaworld_sawyer")
    written = topic_map_from_dict(topic_map_dict(mw.DEFAULT_CAMERAS, 20.0, 10.0), "metaworld_sawyer")
    assert written == shipped


def test_state_is_the_observation_and_seeds_fix_the_layout(reach):
    a = reach.reset(3)
    np.testing.assert_array_equal(a.state, a.obs[:4].astype(np.float32))
    assert 0.0 <= a.state[3] <= 1.0 and not a.success and a.t == 0
    goal3 = reach.goal
    reach.reset(4)
    assert np.linalg.norm(reach.goal - goal3) > 1e-3  # another seed, another goal
    a2 = reach.reset(3)
    np.testing.assert_array_equal(a2.obs, a.obs)
    # a robot delta of +1 cm / step in x moves the hand along +x (the mocap leads, the hand follows)
    start = a2.state.copy()
    for _ in range(10):
        s = reach.step(np.array([0.01, 0.0, 0.0, 0.5]))
    assert s.t == 10 and s.state[0] - start[0] > 0.04 and abs(s.state[1] - start[1]) < 0.02
    np.testing.assert_allclose(s.env_action, [1.0, 0.0, 0.0, 0.0], atol=1e-6)
    with pytest.raises(RuntimeError, match="max_steps"):
        for _ in range(30):
            reach.step(np.zeros(4))
    assert reach.done


def test_bad_names_are_named():
    with pytest.raises(ValueError, match="unknown Meta-World task 'reach-v9'"):
        mw.MetaWorldSim("reach-v9")
    with pytest.raises(ValueError, match="view names must be from"):
        mw.parse_cameras("top=corner")
    with pytest.raises(ValueError, match="VIEW=CAMERA"):
        mw.parse_cameras("corner")
    assert mw.parse_cameras("head=corner, side=corner2") == {"head": "corner", "side": "corner2"}
    with pytest.raises(ValueError, match="no camera 'nope'"):
        mw.MetaWorldSim("reach-v3", cameras={"head": "nope"})


@needs_render
def test_one_renderer_renders_every_camera_upright(reach):
    reach.reset(0)
    imgs = reach.render()
    renderer = reach._renderer
    assert set(imgs) == {"head", "left_wrist"}
    for img in imgs.values():
        assert img.shape == (64, 64, 3) and img.dtype == np.uint8 and img.std() > 5
    assert not np.array_equal(imgs["head"], imgs["left_wrist"])
    again = reach.render()
    assert reach._renderer is renderer  # one renderer, reused for every camera and call
    np.testing.assert_array_equal(again["head"], imgs["head"])
    # upright: the corner camera sees the grey floor/table edge low in the image, the bright
    # backdrop high; turned by 180° the bright half would be at the bottom
    head = imgs["head"].astype(float).mean(-1)
    assert head[:16].mean() > head[-16:].mean()


@needs_render
@pytest.mark.parametrize("task", ["reach-v3", "push-v3", "pick-place-v3"])
def test_goal_marker_is_where_the_camera_matrix_projects_it(task):
    with mw.MetaWorldSim(task) as sim:
        sim.reset(1)
        seen = mw.goal_visibility(sim)
        head = seen["head"]
        assert head.in_frame and head.marker_pixels > 0 and head.visible, head
        assert head.marker_centroid is not None
        assert np.hypot(*np.subtract(head.marker_centroid, head.pixel)) < 2.5, head  # projection == pixels
        assert float(sim.env.model.site_rgba[sim._goal_site, 3]) > 0  # the marker is restored
        # a point behind the camera is not in front of it
        cam = sim.env.data.cam_xpos[sim.env.model.camera("corner").id]
        _, depth = mw.project(sim.env.model, sim.env.data, "corner", 2 * cam - sim.goal, 64, 64)
        assert depth[0] < 0


@needs_render
def test_goal_marker_size_makes_a_small_goal_bigger():
    with mw.MetaWorldSim("reach-v3") as small, mw.MetaWorldSim("reach-v3", goal_marker_size=0.05) as big:
        small.reset(1)
        big.reset(1)
        assert mw.goal_visibility(big)["head"].marker_pixels > 2 * mw.goal_visibility(small)["head"].marker_pixels


def test_a_region_falls_on_the_latent_grid_by_the_half_cell_rule():
    mask = np.zeros((16, 16), bool)
    mask[4:8, 4:8] = True  # one aligned 4×4 cell, full
    r = mw.Region.of(mask, 4)
    assert (r.pixels, r.cell_pixels, r.cells, r.covers_cell, r.centroid) == (16, 16, 1, True, (6.0, 6.0))
    assert not mw.Region.of(mask, 16).covers_cell  # 16 of 256 pixels of the one 16×16 cell
    mask[:] = False
    mask[2:6, 2:6] = True  # 16 pixels across four cells, 4 in each
    assert (mw.Region.of(mask, 4).cell_pixels, mw.Region.of(mask, 4).cells) == (4, 0)
    mask[:] = False
    mask[0:2, 0:4] = True  # half a cell covers it
    assert mw.Region.of(mask, 4).cells == 1
    with pytest.raises(ValueError, match="latent cell 5 px does not tile a 16×16 image"):
        mw.Region.of(mask, 5)


@needs_render
def test_the_goal_is_the_marker_or_else_the_object():
    """reach-v3 has a goal site: its pixels are those that change when the marker is hidden.
    button-press-topdown-v3 has none: the button (the geoms nearest obs[4:7]) is counted,
    where the camera matrix projects it; the visibility table has one row per view for it."""
    with mw.MetaWorldSim("reach-v3") as sim:
        sim.reset(1)
        head = mw.goal_visibility(sim)["head"]
        assert head.target is head.marker and head.target_name == "goal marker" and head.object_body == "obj"
        model, site = sim.env.model, sim._goal_site
        shown, alpha = sim.render_camera("corner").astype(int), float(model.site_rgba[site, 3])
        model.site_rgba[site, 3] = 0.0
        hidden = sim.render_camera("corner").astype(int)
        model.site_rgba[site, 3] = alpha
        assert head.marker_pixels == int((np.abs(shown - hidden).max(-1) > 8).sum()) > 0
    with mw.MetaWorldSim("button-press-topdown-v3") as sim:
        first = sim.reset(1)
        head = mw.goal_visibility(sim, cell=4)["head"]
        assert head.marker is None and head.target is head.object and head.target_name == "object button"
        assert head.visible and head.target.pixels > 5 and head.target.centroid is not None
        px, _ = mw.project(sim.env.model, sim.env.data, "corner", first.obs[4:7], 64, 64)
        assert np.hypot(*np.subtract(head.target.centroid, px[0])) < 3.0, (head.target, px)
    rows = mw.visibility_table(["reach-v3", "button-press-topdown-v3"], marker_sizes=(None, 0.08), layouts=1)
    assert [(r["task"], r["view"], r["marker_size"]) for r in rows] == [
        ("reach-v3", "head", 0.02),
        ("reach-v3", "left_wrist", 0.02),
        ("reach-v3", "head", 0.08),
        ("reach-v3", "left_wrist", 0.08),
        ("button-press-topdown-v3", "head", None),
        ("button-press-topdown-v3", "left_wrist", None),
    ]
    big = rows[2]
    assert big["covers_4"] == 1 and big["covers_16"] == 0 and big["target_pixels"] > 16
    assert "| reach-v3 | head=corner | 0.08 | goal marker |" in mw.format_visibility(rows)
