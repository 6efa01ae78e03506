"""SYNTHETIC procedural scenes: a 2-D table, a gripper dot and coloured blocks (not real data).

Every episode made here is marked synthetic (`meta["synthetic"] = True`, episode ids start
with `synthetic-`). The scenes exist so tests and the demo have multi-view data whose
actions are *predictable from the images*:

- Table: the unit square, seen by two 64x64 views: `head` (top-down, whole table) and
  `left_wrist` (a 2x zoom centred on the gripper). Blocks are coloured 0.12-wide squares,
  two place zones are outlined squares (white / black), the gripper is a dark dot whose two
  finger marks spread with its opening.
- Scripted policy (embodiment `synthetic`, 30 Hz): subtasks reach -> grasp -> place -> release
  with progress breakpoints 0.3 / 0.5 / 0.9 / 1.0. The action is the commanded end-effector
  delta `clip(target - gripper, ±V_MAX)` in the `left_ee_pos` slot (x, y), i.e. one step
  towards the visible target (the named block, then the named zone), plus the gripper
  command (1 open / 0 closed) in `left_gripper`. State = gripper position and opening.
- Failure episodes (source `failure`): the reach aims at a point 0.16 away from the block (a
  visible miss), the grasp closes on nothing, the block stays; every segment is failed.
- UMI episodes (source `umi`, embodiment `umi`): the same task seen only from the wrist
  view; state/action fill only the left end-effector pose (x, y, z = 0.1, identity
  quaternion) and gripper, actions are absolute pose targets as a UMI logger records them.
- Egocentric clips (source `ego`, embodiment `human`): view `ego`, a slowly panning camera
  and a skin-coloured "hand" that carries a block; no state or action.

Instructions come from a few templates ("pick up the red block and place it in the white
zone", ...). Control runs at 30 Hz and video at 20 fps on the same clock; episodes last 3 or
4 s (91/121 steps, 61/81 frames = 4n+1).
"""

from __future__ import annotations

import json
import shutil
from collections.abc import Callable
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from data_pipeline import ego, encode, labels, mcap_write, shards
from data_pipeline import text as text_lib
from data_pipeline.topic_maps import MAP_DIR, load_topic_map
from tau0_jax.base.schema import Episode, Segment, canonical_quat, empty_vector, slot_slice

CONTROL_HZ = 30.0
VIDEO_FPS = 20.0
IMAGE_SIZE = 64
V_MAX = 0.015  # table units per control step (a 3-4 s task at 30 Hz)
GRIPPER_RATE = 0.25  # opening change per step
BLOCK = 0.12
COLORS = {"red": (220, 40, 40), "green": (40, 180, 60), "blue": (50, 80, 230), "yellow": (230, 210, 40)}
ZONES = {"white": (250, 250, 250), "black": (15, 15, 15)}
ZONE_POS = {"white": np.array([0.82, 0.82]), "black": np.array([0.82, 0.18])}
TABLE = (150, 120, 90)
TEMPLATES = (
    "pick up the {color} block and place it in the {zone} zone",
    "put the {color} block on the {zone} zone",
    "move the {color} block to the {zone} zone",
)
PHASES = (("reach", 0.3), ("grasp", 0.5), ("place", 0.9), ("release", 1.0))
GRASP_STEPS = 6


@dataclass
class SceneState:
    gripper: np.ndarray  # [2]
    opening: float
    blocks: dict[str, np.ndarray]  # colour -> [2]


# ----------------------------------------------------------------------------------------
# Rendering
# ----------------------------------------------------------------------------------------


def _grid(size: int, center: np.ndarray, zoom: float) -> tuple[np.ndarray, np.ndarray]:
    """Table coordinates (x, y) of each pixel centre of a view of `size` px."""
    px = (np.arange(size) + 0.5) / size
    half = 0.5 / zoom
    xs = center[0] - half + 2 * half * px
    ys = center[1] - half + 2 * half * px
    return np.meshgrid(xs, ys, indexing="xy")  # [H, W] each; row = y


def render(
    state: SceneState, view: str, size: int = IMAGE_SIZE, ego_offset: np.ndarray | None = None, hand: bool = False
) -> np.ndarray:
    """[size, size, 3] uint8 image of the scene from `view` (head | left_wrist | ego)."""
    if view == "head":
        x, y = _grid(size, np.array([0.5, 0.5]), 1.0)
    elif view == "left_wrist":
        x, y = _grid(size, state.gripper, 2.0)
    elif view == "ego":
        x, y = _grid(size, np.array([0.5, 0.5]) + (ego_offset if ego_offset is not None else 0), 1.4)
    else:
        raise ValueError(f"synthetic scenes have views head, left_wrist, ego; got {view!r}")
    img = np.empty(x.shape + (3,), np.float32)
    img[:] = TABLE
    outside = (x < 0) | (x > 1) | (y < 0) | (y > 1)
    img[outside] = (60, 60, 60)
    for zone, pos in ZONE_POS.items():
        d = np.maximum(np.abs(x - pos[0]), np.abs(y - pos[1]))
        img[(d < 0.11) & (d > 0.08)] = ZONES[zone]
    for color, pos in state.blocks.items():
        inside = (np.abs(x - pos[0]) < BLOCK / 2) & (np.abs(y - pos[1]) < BLOCK / 2)
        img[inside] = COLORS[color]
    g = state.gripper
    if hand:
        img[(x - g[0]) ** 2 + (y - g[1]) ** 2 < 0.06**2] = (235, 190, 160)
    else:
        img[(x - g[0]) ** 2 + (y - g[1]) ** 2 < 0.035**2] = (30, 30, 40)
        spread = 0.03 + 0.04 * state.opening
        for side in (-1, 1):
            finger = (np.abs(x - (g[0] + side * spread)) < 0.012) & (np.abs(y - g[1]) < 0.03)
            img[finger] = (90, 90, 100)
    return np.clip(img, 0, 255).astype(np.uint8)


# ----------------------------------------------------------------------------------------
# Scripted episodes
# ----------------------------------------------------------------------------------------


def _scene(rng: np.random.Generator) -> tuple[SceneState, str, str, str]:
    colors = rng.choice(list(COLORS), size=3, replace=False)
    blocks = {}
    for c in colors:  # keep blocks apart and off the zones
        while True:
            p = rng.uniform([0.1, 0.1], [0.62, 0.9])
            if all(np.abs(p - q).max() > BLOCK * 1.5 for q in blocks.values()):
                break
        blocks[str(c)] = p
    target, zone = str(colors[0]), str(rng.choice(list(ZONES)))
    text = TEMPLATES[rng.integers(len(TEMPLATES))].format(color=target, zone=zone)
    state = SceneState(rng.uniform([0.2, 0.2], [0.6, 0.8]), 1.0, blocks)
    return state, target, zone, text


def scripted_rollout(rng: np.random.Generator, fail: bool = False):
    """Run the scripted policy. Returns (states list per step incl. t=0, deltas [T, 2],
    gripper commands [T], segments, instruction, scene at t=0, success)."""
    state, target, zone, text = _scene(rng)
    miss = np.zeros(2)
    if fail:
        angle = rng.uniform(0, 2 * np.pi)
        miss = 0.16 * np.array([np.cos(angle), np.sin(angle)])
    states = [SceneState(state.gripper.copy(), state.opening, {k: v.copy() for k, v in state.blocks.items()})]
    deltas, grips, phase_ends = [], [], []
    held = False
    phase, hold = 0, 0
    while phase < len(PHASES):
        if len(deltas) > 4 * CONTROL_HZ:
            raise RuntimeError("scripted policy did not finish within 4 s")
        s = states[-1]
        name = PHASES[phase][0]
        goal, cmd = s.gripper, 1.0
        if name == "reach":
            goal = np.clip(s.blocks[target] + miss, 0.05, 0.95)
        elif name == "grasp":
            cmd = 0.0
        elif name == "place":
            goal, cmd = ZONE_POS[zone], 0.0
        delta = np.clip(goal - s.gripper, -V_MAX, V_MAX)
        nxt = SceneState(
            np.clip(s.gripper + delta, 0.0, 1.0),
            float(np.clip(s.opening + np.clip(cmd - s.opening, -GRIPPER_RATE, GRIPPER_RATE), 0, 1)),
            {k: v.copy() for k, v in s.blocks.items()},
        )
        if name == "grasp" and nxt.opening == 0.0 and not fail:
            held = True
        if name == "release":
            held = False
        if held:
            nxt.blocks[target] = nxt.gripper.copy()
        deltas.append(delta)
        grips.append(cmd)
        states.append(nxt)
        hold += 1
        done = {
            "reach": np.abs(goal - nxt.gripper).max() < 1e-6,
            "place": np.abs(goal - nxt.gripper).max() < 1e-6,
            "grasp": hold >= GRASP_STEPS,
            "release": hold >= GRASP_STEPS,
        }[name]
        if done:
            phase_ends.append(len(deltas))
            phase, hold = phase + 1, 0
    return states, np.array(deltas), np.array(grips), phase_ends, text, not fail


def _segments(phase_ends: list[int], num_steps: int, fail: bool) -> list[Segment]:
    segs, start = [], 0
    for i, ((name, progress), end) in enumerate(zip(PHASES, phase_ends, strict=True)):
        end = num_steps if i == len(PHASES) - 1 else end
        segs.append(Segment(name, start, end, progress, success=not fail))
        start = end
    return segs


def _frames_from_states(
    states: list[SceneState],
    num_frames: int,
    views: tuple[str, ...],
    *,
    hand: bool = False,
    ego_offset: Callable[[int], np.ndarray] | None = None,
) -> dict:
    """Render each video frame at its time k / VIDEO_FPS, interpolating the step states
    (`ego_offset(k)`: the camera offset of frame k)."""
    out = {v: np.empty((num_frames, IMAGE_SIZE, IMAGE_SIZE, 3), np.uint8) for v in views}
    for k in range(num_frames):
        t = k * CONTROL_HZ / VIDEO_FPS
        j = min(int(np.floor(t)), len(states) - 2)
        w = t - j
        a, b = states[j], states[j + 1]
        s = SceneState(
            (1 - w) * a.gripper + w * b.gripper,
            (1 - w) * a.opening + w * b.opening,
            {c: (1 - w) * a.blocks[c] + w * b.blocks[c] for c in a.blocks},
        )
        for v in views:
            out[v][k] = render(s, v, ego_offset=None if ego_offset is None else ego_offset(k), hand=hand)
    return out


def _pad_to_duration(states, deltas, grips):
    """Hold still after the task ends, until 3 s or 4 s (so video has 4n+1 frames)."""
    steps = len(deltas)
    duration = 3.0 if steps <= 3 * CONTROL_HZ else 4.0
    total = int(duration * CONTROL_HZ) + 1  # steps 0..duration inclusive: 91 or 121
    if steps + 1 > total:
        raise RuntimeError(f"scripted episode took {steps} steps, longer than {duration} s")
    while len(states) < total:
        s = states[-1]
        states.append(SceneState(s.gripper.copy(), s.opening, {k: v.copy() for k, v in s.blocks.items()}))
    n_pad = total - len(deltas)
    deltas = np.concatenate([deltas, np.zeros((n_pad, 2))])
    grips = np.concatenate([grips, np.full(n_pad, grips[-1])])
    return states, deltas, grips, duration


def robot_episode(seed: int, fail: bool = False) -> Episode:
    """A synthetic robot (or failure) episode with views head + left_wrist."""
    rng = np.random.default_rng(seed)
    states, deltas, grips, phase_ends, text, success = scripted_rollout(rng, fail)
    states, deltas, grips, duration = _pad_to_duration(states, deltas, grips)
    T = len(states)
    state, state_mask = empty_vector(T)
    actions, action_mask = empty_vector(T)
    pos, grip = slot_slice("left_ee_pos", 2), slot_slice("left_gripper")
    state[:, pos] = [s.gripper for s in states]
    state[:, grip] = np.array([[s.opening] for s in states])
    state_mask[:, pos] = state_mask[:, grip] = 1.0
    actions[:, pos] = deltas
    actions[:, grip] = grips[:, None]
    action_mask[:, pos] = action_mask[:, grip] = 1.0
    n_frames = int(duration * VIDEO_FPS) + 1
    views = ("head", "left_wrist")
    kind = "failure" if fail else "robot"
    return Episode(
        episode_id=f"synthetic-{kind}-{seed:06d}",
        source=kind,
        embodiment="synthetic",
        control_hz=CONTROL_HZ,
        video_fps=VIDEO_FPS,
        timestamps=np.arange(T) / CONTROL_HZ,
        state=state,
        state_mask=state_mask,
        actions=actions,
        action_mask=action_mask,
        views=views,
        instruction=text,
        segments=_segments(phase_ends, T, fail),
        outcome="success" if success else "failure",
        frames=_frames_from_states(states, n_frames, views),
        meta={"synthetic": True, "seed": seed},
    )


def umi_episode(seed: int) -> Episode:
    """A synthetic UMI episode: wrist view only; state/action on left ee pose + gripper only."""
    rng = np.random.default_rng(seed)
    states, _, grips, phase_ends, text, _ = scripted_rollout(rng)
    states, _, grips, duration = _pad_to_duration(states, np.zeros((len(states) - 1, 2)), grips)
    T = len(states)
    state, state_mask = empty_vector(T)
    pose = np.array([[s.gripper[0], s.gripper[1], 0.1] for s in states])
    quat = canonical_quat(np.tile([0.0, 0.0, 0.0, 1.0], (T, 1)))
    opening = np.array([s.opening for s in states])
    state[:, slot_slice("left_ee_pos")] = pose
    state[:, slot_slice("left_ee_quat")] = quat
    state[:, slot_slice("left_gripper")] = opening[:, None]
    for sl in ("left_ee_pos", "left_ee_quat", "left_gripper"):
        state_mask[:, slot_slice(sl)] = 1.0
    actions = np.zeros_like(state)  # absolute target = the next pose; the last step holds
    actions[:-1] = state[1:]
    actions[-1] = state[-1]
    actions[:, slot_slice("left_gripper")] = grips[:, None]
    n_frames = int(duration * VIDEO_FPS) + 1
    return Episode(
        episode_id=f"synthetic-umi-{seed:06d}",
        source="umi",
        embodiment="umi",
        control_hz=CONTROL_HZ,
        video_fps=VIDEO_FPS,
        timestamps=np.arange(T) / CONTROL_HZ,
        state=state,
        state_mask=state_mask.copy(),
        actions=actions.astype(np.float32),
        action_mask=state_mask.copy(),
        views=("left_wrist",),
        instruction=text,
        segments=_segments(phase_ends, T, False),
        outcome="success",
        frames=_frames_from_states(states, n_frames, ("left_wrist",)),
        meta={"synthetic": True, "seed": seed},
    )


def ego_clip(seed: int) -> tuple[np.ndarray, dict]:
    """A synthetic egocentric clip: (frames [T, 64, 64, 3] uint8 at 20 fps, sidecar dict)."""
    rng = np.random.default_rng(seed)
    states, _, _, phase_ends, text, _ = scripted_rollout(rng)
    states, _, _, duration = _pad_to_duration(states, np.zeros((len(states) - 1, 2)), np.ones(len(states) - 1))
    n_frames = int(duration * VIDEO_FPS) + 1
    phase = rng.uniform(0, 2 * np.pi)
    frames = _frames_from_states(
        states,
        n_frames,
        ("ego",),
        hand=True,
        ego_offset=lambda k: 0.08 * np.array([np.cos(phase + k / 15), np.sin(phase + k / 15)]),
    )["ego"]
    segs = [
        {
            "name": name,
            "start_s": (0 if i == 0 else phase_ends[i - 1]) / CONTROL_HZ,
            "end_s": (phase_ends[i] if i < len(PHASES) - 1 else len(states)) / CONTROL_HZ,
            "progress": p,
            "success": True,
        }
        for i, (name, p) in enumerate(PHASES)
    ]
    sidecar = {
        "instruction": text,
        "segments": segs,
        "outcome": "success",
        "fps": VIDEO_FPS,
        "synthetic": True,
        "seed": seed,
    }
    return frames, sidecar


def ego_episode(seed: int) -> Episode:
    """The in-memory episode an ego clip ingests to (for shard-level tests)."""
    frames, sidecar = ego_clip(seed)
    return ego.episode_from_clip(
        f"synthetic-ego-{seed:06d}", frames, sidecar, VIDEO_FPS, CONTROL_HZ, origin=f"synthetic-ego-{seed:06d}"
    )


def mixed_episodes(
    n_robot: int = 2, n_failure: int = 1, n_umi: int = 1, n_ego: int = 1, seed: int = 0
) -> list[Episode]:
    """A small mix of every source (seeds offset by source so ids stay distinct)."""
    eps = [robot_episode(seed + i) for i in range(n_robot)]
    eps += [robot_episode(seed + 1000 + i, fail=True) for i in range(n_failure)]
    eps += [umi_episode(seed + 2000 + i) for i in range(n_umi)]
    eps += [ego_episode(seed + 3000 + i) for i in range(n_ego)]
    return eps


def tiny_shard_set(
    directory,
    n_robot: int = 2,
    n_failure: int = 1,
    n_umi: int = 1,
    n_ego: int = 1,
    seed: int = 0,
    encoder=None,
    text_encoder=None,
    episodes_per_shard: int = 8,
):
    """Write a small finished shard set (index + stats) from synthetic in-memory episodes and
    return the opened `ShardSet`. Frames are encoded by `encoder` (default: the deterministic
    `encode.PixelPoolEncoder(z_dim=8)`, fast; pass `encode.VAEEncoder.tiny()` for the real
    tiny Wan VAE); text by `text_encoder` (default `text.HashTextEncoder(dim=24)`)."""
    encoder = encoder if encoder is not None else encode.PixelPoolEncoder(z_dim=8)
    text_encoder = text_encoder if text_encoder is not None else text_lib.HashTextEncoder(dim=24)
    eps = mixed_episodes(n_robot, n_failure, n_umi, n_ego, seed)
    for ep in eps:
        labels.label_episode(ep)
    encode.encode_episodes(eps, encoder)
    texts = text_lib.TextCache(text_encoder).assign(eps)
    return shards.write_shard_set(directory, eps, texts, episodes_per_shard=episodes_per_shard)


def write_raw_corpus(
    directory, n_robot: int = 4, n_failure: int = 2, n_umi: int = 2, n_ego: int = 2, seed: int = 0
) -> list:
    """Write SYNTHETIC raw files as real logs: robot episodes alternate ROS 2 and Foxglove MCAP
    (`robot_ros2/`, `robot_foxglove/`), failures are Foxglove MCAP with `.labels.json` sidecars
    (`failure/`), UMI is Foxglove MCAP (`umi/`), ego clips are MP4 + JSON (`ego/`). Each MCAP
    directory holds its `topic_map.yaml`. Returns the raw file paths."""
    root = Path(directory)
    paths = []

    def put(sub: str, map_name: str, ep: Episode, labels_on_topic: bool = True):
        d = root / sub
        d.mkdir(parents=True, exist_ok=True)
        if not (d / "topic_map.yaml").exists():
            shutil.copy(MAP_DIR / f"{map_name}.yaml", d / "topic_map.yaml")
        paths.append(
            mcap_write.episode_to_mcap(
                ep, d / f"{ep.episode_id}.mcap", load_topic_map(map_name), labels_on_topic=labels_on_topic
            )
        )

    for i in range(n_robot):
        enc = ("ros2", "foxglove")[i % 2]
        put(f"robot_{enc}", f"synthetic_{enc}", robot_episode(seed + i))
    for i in range(n_failure):
        put("failure", "synthetic_foxglove", robot_episode(seed + 1000 + i, fail=True), labels_on_topic=False)
    for i in range(n_umi):
        put("umi", "umi", umi_episode(seed + 2000 + i))
    for i in range(n_ego):
        (root / "ego").mkdir(parents=True, exist_ok=True)
        frames, sidecar = ego_clip(seed + 3000 + i)
        mp4 = root / "ego" / f"synthetic-ego-{seed + 3000 + i:06d}.mp4"
        ego.write_mp4(mp4, frames, VIDEO_FPS)
        mp4.with_suffix(".json").write_text(json.dumps(sidecar, indent=1))
        paths.append(mp4)
    return paths
