"""MetaWorldSim.snapshot / restore replay bit for bit: on every benchmark task, a chunk of
actions stepped from a snapshot gives the same observations, rewards, successes and rendered
frames every time the snapshot is restored, whatever ran in between."""

import dataclasses

import numpy as np
import pytest

pytest.importorskip("metaworld", reason="the `sim` extra (metaworld, mujoco) is not installed")

from experiments.eval_metaworld import FULL
from tau0_jax.sim import metaworld_env as mw

CAN_RENDER, RENDER_NOTE = mw.rendering_available()
needs_render = pytest.mark.skipif(not CAN_RENDER, reason=f"MuJoCo cannot render here: {RENDER_NOTE}")
CAMERAS = {"head": "corner", "left_wrist": "gripperPOV"}  # a fixed view and one that moves with the hand
CHUNK = 8  # actions per chunk: the benchmark's executed actions per decision


def random_actions(rng: np.random.Generator, n: int) -> np.ndarray:
    """n robot actions: hand deltas within ±1 cm, gripper commands in [0, 1]."""
    return rng.uniform([-0.01, -0.01, -0.01, 0.0], [0.01, 0.01, 0.01, 1.0], (n, 4))


def run_chunk(sim: mw.MetaWorldSim, actions: np.ndarray, render: bool) -> list[dict]:
    """Step every action; per step its obs, reward, success (and frames when `render`)."""
    out = []
    for a in actions:
        s = sim.step(a)
        out.append({"obs": s.obs, "reward": s.reward, "success": s.success, "frames": sim.render() if render else {}})
    return out


def assert_same(first: list[dict], again: list[dict]) -> None:
    for t, (x, y) in enumerate(zip(first, again, strict=True)):
        np.testing.assert_array_equal(y["obs"], x["obs"], err_msg=f"obs at step {t} of the chunk")
        assert (y["reward"], y["success"]) == (x["reward"], x["success"]), f"step {t}"
        for view in x["frames"]:
            np.testing.assert_array_equal(y["frames"][view], x["frames"][view], err_msg=f"{view} at step {t}")


@pytest.mark.parametrize("task", FULL.tasks)
def test_a_restored_snapshot_replays_bit_for_bit(task):
    rng = np.random.default_rng(7)
    with mw.MetaWorldSim(task, cameras=CAMERAS, image_size=32) as sim:
        sim.reset(3)
        for a in random_actions(rng, 3):
            sim.step(a)
        frames_at_snapshot = sim.render() if CAN_RENDER else {}
        snap = sim.snapshot()
        chunk_a, chunk_b = random_actions(rng, CHUNK), random_actions(rng, CHUNK)

        first = run_chunk(sim, chunk_a, CAN_RENDER)
        restored = sim.restore(snap)
        assert restored.t == 3 and sim.last is restored and sim.env.curr_path_length == 3
        for view, img in (sim.render() if CAN_RENDER else {}).items():  # rendered straight after a restore
            np.testing.assert_array_equal(img, frames_at_snapshot[view], err_msg=view)
        assert_same(first, run_chunk(sim, chunk_a, CAN_RENDER))

        # the restore does real work: other actions from the snapshot go elsewhere, and the
        # first chunk stepped on from there differs ...
        sim.restore(snap)
        other = run_chunk(sim, chunk_b, False)
        assert np.abs(other[-1]["obs"][:3] - first[-1]["obs"][:3]).max() > 1e-3
        unrestored = run_chunk(sim, chunk_a, False)
        assert not np.array_equal(unrestored[0]["obs"], first[0]["obs"])
        # ... yet restoring the snapshot once more replays the first chunk exactly
        sim.restore(snap)
        assert_same(first, run_chunk(sim, chunk_a, CAN_RENDER))


def test_snapshots_are_immutable_and_belong_to_one_layout():
    rng = np.random.default_rng(0)
    actions = random_actions(rng, 14)
    with mw.MetaWorldSim("reach-v3", max_steps=12) as sim, mw.MetaWorldSim("reach-v3", max_steps=12) as twin:
        with pytest.raises(RuntimeError, match=r"reset\(\) before snapshot\(\)"):
            sim.snapshot()
        sim.reset(5)
        for a in actions[:4]:
            sim.step(a)
        snap = sim.snapshot()
        assert snap.task == "reach-v3" and snap.seed == 5 and snap.last.t == 4
        with pytest.raises(dataclasses.FrozenInstanceError):
            snap.seed = 6  # pyright: ignore[reportAttributeAccessIssue]
        with pytest.raises(ValueError, match="read-only"):
            snap.physics[0] = 1.0
        first = run_chunk(sim, actions[4:12], False)
        assert sim.done  # the episode cap (max_steps) ...
        sim.restore(snap)
        assert not sim.done and sim.last is not None and sim.last.t == 4  # ... is undone by a restore
        assert_same(first, run_chunk(sim, actions[4:12], False))

        # another simulator of the same task, reset to the same layout, replays it too
        twin.reset(5)
        twin.restore(snap)
        assert_same(first, run_chunk(twin, actions[4:12], False))
        twin.reset(6)
        with pytest.raises(ValueError, match=r"a snapshot of reach-v3 seed 5 cannot restore reach-v3 seed 6"):
            twin.restore(snap)
    with mw.MetaWorldSim("push-v3") as push:
        push.reset(5)
        with pytest.raises(ValueError, match="cannot restore push-v3 seed 5"):
            push.restore(snap)
