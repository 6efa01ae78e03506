"""WindowGeometry: divisibility checks and the latent <-> video frame <-> control step mapping."""

import pytest

from tau0_jax.base.schema import latent_steps
from tau0_jax.configs import ConfigError, WindowGeometry, apply_overrides, from_dict, to_dict


def test_worked_example_of_design():
    g = WindowGeometry.paper_30hz()
    assert g.steps_per_latent == 6 and g.action_horizon == 30 and g.future_frames == 5
    assert g.n_context == 3 and g.num_frames == 8
    # action block j of the chunk leads to future latent j: 6 steps each, tiling the chunk
    blocks = [g.action_block(j) for j in range(g.future_frames)]
    assert [(b.start, b.stop) for b in blocks] == [(0, 6), (6, 12), (12, 18), (18, 24), (24, 30)]


def test_streamed_latent_covers_frames():
    g = WindowGeometry.tiny()
    assert g.video_frames_of_latent(0) == (0, 0)
    assert g.video_frames_of_latent(1) == (1, 4)
    assert g.video_frames_of_latent(3) == (9, 12)
    assert g.num_latents(1) == 1 and g.num_latents(5) == 2 and g.num_latents(8) == 2
    assert g.num_latents(9) == 3 and g.num_latents(0) == 0


@pytest.mark.parametrize("hz,fps", [(30.0, 20.0), (20.0, 20.0), (15.0, 10.0)])
def test_action_start_matches_schema_latent_step(hz, fps):
    """The chunk starts at the control step of the current latent's last frame (schema.latent_steps)."""
    g = WindowGeometry(
        memory_frames=0, future_frames=1, action_horizon=round(4 * hz / fps), control_steps_per_frame=hz / fps
    )
    steps = latent_steps(20, hz, fps, 10_000)
    assert [g.action_start(c) for c in range(20)] == steps.tolist()


def test_window_count_and_bounds():
    g = WindowGeometry.tiny()  # M=1, H_v=2, H_a=8, 4 steps per latent
    # 10 latents, enough steps: current c in [1, 7]
    assert g.num_windows(10) == 7
    assert g.num_windows(10, num_steps=37) == 7  # c=7 -> steps 28..35 fit in 37
    assert g.num_windows(10, num_steps=35) == 6  # c=7 would need step 35
    assert g.num_windows(3) == 0 and g.num_windows(4) == 1
    c_last = g.current_of_window(g.num_windows(10) - 1)
    sl = g.latent_slice(c_last)
    assert (sl.start, sl.stop) == (6, 10) and sl.stop - sl.start == g.num_frames
    st = g.step_slice(c_last)
    assert (st.start, st.stop) == (28, 36)


@pytest.mark.parametrize(
    "kw,msg",
    [
        ({"control_steps_per_frame": 1.3}, "not an integer"),
        ({"action_horizon": 7}, "must equal future_frames"),
        ({"future_frames": 0}, "future_frames must be >= 1"),
        ({"memory_frames": -1}, "memory_frames must be >= 0"),
    ],
)
def test_invalid_geometry_is_rejected(kw, msg):
    with pytest.raises(ConfigError, match=msg):
        WindowGeometry(**kw)


def test_config_round_trip_and_overrides():
    g = apply_overrides(WindowGeometry.paper_30hz(), ["memory_frames=4"])
    assert g.memory_frames == 4 and from_dict(to_dict(g)) == g
    with pytest.raises(ConfigError, match="must equal"):
        apply_overrides(g, ["future_frames=3"])
