"""The policy's data side without a model: state/action packing, the episode-start rule, the
video clock and the streamed latents (equal to the shards the model trained on)."""

from __future__ import annotations

import numpy as np
import pytest
from policy_helpers import observations

from data_pipeline import encode
from data_pipeline.shards import ShardSet
from tau0_jax.base import canvas
from tau0_jax.base.schema import ACTION_DIM, EMBODIMENT_SPECS, SLOT_OFFSET
from tau0_jax.policy import RobotInterface, UnknownEmbodimentError, context_indices
from tau0_jax.policy.encoders import PixelPoolStream
from tau0_jax.policy.streaming import FrameClock, LatentStream


def _unit_quats(robot: RobotInterface, x: np.ndarray, rng) -> np.ndarray:
    """x [..., D] with every quaternion slot a unit quaternion with w >= 0 (what a robot reports)."""
    at = 0
    for slot, n in robot.slots.items():
        if slot.endswith("_quat"):
            q = rng.standard_normal(x.shape[:-1] + (4,))
            x[..., at : at + 4] = np.sign(q[..., 3:]) * q / np.linalg.norm(q, axis=-1, keepdims=True)
        at += n
    return x


@pytest.mark.parametrize("spec", EMBODIMENT_SPECS, ids=lambda e: e.name)
def test_state_and_action_round_trip(spec):
    robot = RobotInterface(spec.name)
    assert robot.dim == int(spec.mask().sum())
    rng = np.random.default_rng(0)
    x = _unit_quats(robot, rng.standard_normal(robot.dim), rng)
    vec, mask = robot.pack_state(x)
    assert vec.shape == mask.shape == (ACTION_DIM,)
    np.testing.assert_array_equal(mask, spec.mask())
    assert np.all(vec[mask == 0] == 0)
    np.testing.assert_allclose(robot.unpack_state(vec), x, rtol=1e-6, atol=1e-6)
    chunk = _unit_quats(robot, rng.standard_normal((5, robot.dim)), rng)
    np.testing.assert_allclose(robot.unpack_actions(robot.pack_actions(chunk)), chunk, rtol=1e-5, atol=1e-6)


def test_robot_order_scale_and_errors():
    robot = RobotInterface("synthetic", scale={"left_gripper": 12.5})
    vec, _ = robot.pack_state(np.array([0.1, 0.2, 0.04]))  # x, y, gripper width 0.04 m -> opening 0.5
    assert vec[SLOT_OFFSET["left_ee_pos"] : SLOT_OFFSET["left_ee_pos"] + 2].tolist() == pytest.approx([0.1, 0.2])
    assert vec[SLOT_OFFSET["left_gripper"]] == pytest.approx(0.5)
    assert robot.unpack_actions(vec[None])[0].tolist() == pytest.approx([0.1, 0.2, 0.04])
    assert robot.action_kind == "delta" and RobotInterface("franka_dual").action_kind == "absolute"
    with pytest.raises(ValueError, match=r"shape \(3,\)"):
        robot.pack_state(np.zeros(4))
    with pytest.raises(UnknownEmbodimentError, match=r"unknown embodiment 'spot'.*franka_dual"):
        RobotInterface("spot")
    with pytest.raises(ValueError, match="right_gripper"):
        RobotInterface("synthetic", scale={"right_gripper": 2.0})


def test_episode_start_rule():
    """Before the context is full, the episode's first latent fills the missing memory."""
    assert context_indices(0, 3) == [0, 0, 0]
    assert context_indices(1, 3) == [0, 0, 1]
    assert context_indices(2, 3) == [0, 1, 2]
    assert context_indices(7, 3) == [5, 6, 7]
    assert context_indices(4, 1) == [4]
    stream = LatentStream(PixelPoolStream(8), keep=3)
    frames = [{"head": np.full((16, 16, 3), 10 * i, np.uint8)} for i in range(9)]
    stream.add(frames[:1])
    ctx, idx = stream.context(3)
    assert idx == [0, 0, 0] and all(np.array_equal(c["head"], ctx[0]["head"]) for c in ctx)
    stream.add(frames[1:9])  # latents 1 (frames 1-4) and 2 (frames 5-8)
    ctx, idx = stream.context(3)
    assert idx == [0, 1, 2] and stream.count == 3
    assert not np.array_equal(ctx[1]["head"], ctx[2]["head"])
    with pytest.raises(ValueError, match="camera set changed"):
        stream.add([{"head": frames[0]["head"], "left_wrist": frames[0]["head"]}])


def test_frame_clock_nearest_sample_ties_to_earlier():
    clock = FrameClock(video_fps=20.0)
    got = []
    for j in range(10):  # 30 Hz observations: ticks at 0, 1.5, 3, 4.5 ... control steps
        got += clock.push(j / 30, j)
    # tick k at control step 1.5 k: even k exact, odd k a tie between 1.5k -/+ 0.5 -> the earlier
    assert got == [0, 1, 3, 4, 6, 7, 9]
    assert clock.held == 0
    sparse = FrameClock(20.0)
    assert sparse.push(0.0, "a") == ["a"]
    assert sparse.push(0.4, "b") == ["a", "a", "a", "a", "b", "b", "b", "b"]  # ticks 1..8: nearest of a / b
    assert sparse.held == 7  # every tick but 0 and 8 is a held frame
    with pytest.raises(ValueError, match="must not decrease"):
        sparse.push(0.1, "c")


def test_stream_reproduces_the_shard_latents(shard_dir, episode):
    """Observations at the control rate, through the clock and the streaming encoder, give
    the latents the build stored for that episode (float16 in the shards)."""
    ss = ShardSet.open(shard_dir)
    ref = next(e for e in ss.episodes if e.episode_id == episode.episode_id)
    stored = ss.read_episode(ref).latents
    assert stored is not None
    robot = RobotInterface("synthetic")
    clock, stream = FrameClock(episode.video_fps), LatentStream(PixelPoolStream(8), keep=1000)
    for obs in observations(episode, range(episode.num_steps), robot):
        stream.add(clock.push(obs.timestamp, obs.images))
    assert stream.count == ref.num_latents and clock.held == 0
    for v in episode.views:
        got = np.stack([lat[v] for lat in stream.latents])
        np.testing.assert_allclose(got, stored[v], atol=2e-3)
    # and the canvas the policy builds from them is the loader's (one implementation)
    both, present = canvas.assemble_canvas({"head": stored["head"][:2]}, ("head", "left_wrist"), (2, 4, 4, 8))
    assert present.tolist() == [True, False] and np.all(both[:, :, 4:] == 0)
    assert encode.PixelPoolEncoder(8).name == "pixel_pool_z8"
