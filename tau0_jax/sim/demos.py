"""Simulated demonstrations as robot logs: Meta-World rollouts of demonstrators (the scripted
expert and the habits of tau0_jax.sim.demonstrators) and of the perturbed expert, written
exactly as a robot's logs are (ROS 2 MCAP through `data_pipeline.mcap_write`, a
`topic_map.yaml` beside them, a `<log>.labels.json` sidecar), so `python -m data_pipeline
ingest` / `build` read them like any other robot's.

    DIR/<demonstrator>/metaworld-<task>-<demonstrator>-s<seed>.mcap  + .labels.json, topic_map.yaml
    DIR/perturbed/metaworld-<task>-perturbed-s<seed>.mcap            + .labels.json, topic_map.yaml
    DIR/sim-demos-summary.json     every episode: seed, demonstrator, outcome, steps, perturbation

Seeds: demonstration i of a task uses layout seed `seed + i` and the demonstrator
`demonstrators[i mod len(demonstrators)]` (default: the expert alone, in DIR/expert/);
perturbed episode j uses `seed + 1000 + j` (`tau0 eval` draws its layouts from 10000 on, so
they are held out). Every rollout replans at each control step (the expert is exact).
Perturbed episode j gets perturbation offset / noise / early_release for j mod 3 = 0 / 1 / 2
(`perturbation="mix"`).

Who made an episode: the labels document's `demonstrator` (the demonstrator's name, or
`perturbed`), which ingest keeps as the episode's `meta["demonstrator"]`; the summary rows
have it and the habits drawn (speed, via-point, pauses).

Length: an episode runs until `hold_steps` after the first success (info["success"]) or
`max_steps`, and is cut at the last video frame that makes the clip 4n + 1 frames long (the
length ingest keeps); the action at that last step is logged too.

Labels (the labels document of docs/data.md, times in seconds of the log clock):
- outcome: "success" when info["success"] held at some logged step, else "failure";
  source "failure" for failed rollouts, "robot" otherwise (a perturbed rollout that
  recovered is an honest success);
- segments: `approach` [0, c) with progress 0.5 up to the first contact c (info
  near_object or grasp_success; tasks with no object such as reach have no approach), then
  the task segment (the task's name, progress 1.0) to the first success step inclusive, then
  `hold` (progress 1.0) to the end. In a failure the segment in progress at the end, and
  every later one, is failed: an approach that reached the object keeps progress 0.5. The
  failed part starts where the failure does: in a perturbed rollout the steps of that
  segment before the perturbation's onset are the expert's own, the same states and actions
  as in a success, so they form a segment of no progress (progress = the progress before
  it, succeeded: the label stays at that level) and only the steps from the onset are
  failed. Step-local, not episode-wide.
"""

from __future__ import annotations

import json
import time
from pathlib import Path
from typing import Any

import numpy as np
import yaml
from tqdm.auto import tqdm

from data_pipeline import mcap_write
from data_pipeline.topic_maps import topic_map_from_dict
from tau0_jax.base.schema import VIEW_NAMES, Episode, Segment, empty_vector, slot_slice
from tau0_jax.sim.demonstrators import DemonstratorPolicy, parse_demonstrators
from tau0_jax.sim.metaworld_env import (
    CONTROL_HZ,
    EMBODIMENT,
    IMAGE_SIZE,
    MAX_STEPS,
    RENDER_EVERY,
    MetaWorldSim,
    check_tasks,
    parse_cameras,
)
from tau0_jax.sim.policies import PERTURBATIONS, PerturbedExpert
from tau0_jax.sim.rollout import EpisodeRecord, run_episode

__all__ = ["PERTURBED_SEED_OFFSET", "episode_of", "sawyer_episode", "segments_of", "topic_map_dict", "write_demos"]

PERTURBED = "perturbed"  # the demonstrator label (and directory) of the perturbed expert's episodes

PERTURBED_SEED_OFFSET = 1000
HOLD_STEPS = 10
APPROACH_PROGRESS = 0.5


def topic_map_dict(cameras: dict[str, str], control_hz: float, video_fps: float) -> dict[str, Any]:
    """The topic map of these logs (the shipped `metaworld_sawyer` map for the defaults)."""

    def num(x: float) -> int | float:  # YAML shows 20, not 20.0
        return int(x) if float(x).is_integer() else float(x)

    return {
        "embodiment": EMBODIMENT,
        "source": "robot",
        "encoding": "ros2",
        "control_hz": num(control_hz),
        "video_fps": num(video_fps),
        "clock": "header",
        "gap_tolerance_s": 0.25,
        "gap_policy": "split",
        "min_episode_s": 1.0,
        "cameras": {v: f"/metaworld/camera/{c}/compressed" for v, c in cameras.items()},
        "state": [
            {"topic": "/sawyer/hand_position", "type": "joint_state", "slot": "left_ee_pos", "joints": ["x", "y", "z"]},
            {"topic": "/sawyer/gripper_state", "type": "joint_state", "slot": "left_gripper", "joints": ["opening"]},
        ],
        "actions": [
            {
                "topic": "/sawyer/hand_delta_command",
                "type": "joint_state",
                "slot": "left_ee_pos",
                "joints": ["x", "y", "z"],
            },
            {"topic": "/sawyer/gripper_command", "type": "joint_state", "slot": "left_gripper", "joints": ["opening"]},
        ],
        "instruction": "/task/instruction",
        "annotations": "/task/annotations",
    }


def _last_logged_step(num_actions: int, render_every: int) -> int:
    """L: the last step kept, a multiple of 4 · render_every with an action at it."""
    return ((num_actions - 1) // (4 * render_every)) * 4 * render_every


def segments_of(
    rec: EpisodeRecord, num_steps: int, task: str, min_approach: int = 1, failure_onset: int | None = None
) -> tuple[list[Segment], str]:
    """(segments, outcome) of an episode cut to `num_steps` control steps (module docstring).
    A contact earlier than `min_approach` steps (the hand starts at the object) has no approach.
    `failure_onset`: the step the failure starts at (a perturbed rollout's onset); in a
    failure the steps of the failing segment before it are not failed (module docstring)."""
    name = task.removesuffix("-v3")
    s = rec.success_step if rec.success_step is not None and rec.success_step < num_steps else None
    c = rec.contact_step
    if c is None or c < min_approach or c >= num_steps or (s is not None and c > s):
        c = None
    segs = [Segment("approach", 0, c, APPROACH_PROGRESS, True)] if c is not None else []
    start = c or 0
    if s is None:
        onset = start if failure_onset is None else min(max(int(failure_onset), start), num_steps - 1)
        if onset > start:  # the expert's own steps before the failure starts: no progress, no failure
            before = APPROACH_PROGRESS if c is not None else 0.0
            segs.append(Segment(name, start, onset, before, True))
        return segs + [Segment(name, onset, num_steps, 1.0, False)], "failure"
    segs.append(Segment(name, start, s + 1, 1.0, True))
    if s + 1 < num_steps:
        segs.append(Segment("hold", s + 1, num_steps, 1.0, True))
    return segs, "success"


def episode_of(rec: EpisodeRecord, sim: MetaWorldSim, episode_id: str, meta: dict | None = None) -> Episode:
    """A data_pipeline Episode (unified 37-dim vectors, frames) of a rollout, cut to 4n+1 frames."""
    L = _last_logged_step(rec.steps, sim.render_every)
    T = L + 1
    keep = [i for i, t in enumerate(rec.frame_steps) if t <= L]
    if [rec.frame_steps[i] for i in keep] != list(range(0, L + 1, sim.render_every)):
        raise RuntimeError(f"{episode_id}: frames at steps {rec.frame_steps[:8]}... do not cover 0..{L}")
    frames = {v: np.stack([rec.frames[v][i] for i in keep]) for v in rec.frames}
    onset = (meta or {}).get("onset") if (meta or {}).get("kind") == PERTURBED else None
    segments, outcome = segments_of(rec, T, sim.task, min_approach=4 * sim.render_every, failure_onset=onset)
    if rec.success_step is not None and outcome != "success":
        outcome, segments = "unknown", []  # succeeded only after the logged part: no honest label
    source = "failure" if outcome == "failure" else "robot"
    meta = {"seed": rec.seed, **(meta or {})}
    return sawyer_episode(sim, episode_id, source, rec.states[:T], rec.actions[:T], frames, segments, outcome, meta)


def sawyer_episode(
    sim: MetaWorldSim,
    episode_id: str,
    source: str,
    states: np.ndarray,
    actions: np.ndarray,
    frames: dict[str, np.ndarray],
    segments: list[Segment],
    outcome: str,
    meta: dict[str, Any],
) -> Episode:
    """A validated data_pipeline Episode of the simulated Sawyer at the simulator's clocks:
    `states` / `actions` [T, 4] (hand position, gripper) packed into the unified vectors
    (declared slots `left_ee_pos`, `left_gripper`), `frames` view -> [F, H, W, 3]."""
    T = len(states)
    state, state_mask = empty_vector(T)
    action, action_mask = empty_vector(T)
    pos, grip = slot_slice("left_ee_pos"), slot_slice("left_gripper")
    state[:, pos], state[:, grip] = states[:, :3], states[:, 3:4]
    action[:, pos], action[:, grip] = actions[:, :3], actions[:, 3:4]
    state_mask[:, pos] = state_mask[:, grip] = action_mask[:, pos] = action_mask[:, grip] = 1.0
    ep = Episode(
        episode_id=episode_id,
        source=source,
        embodiment=EMBODIMENT,
        control_hz=sim.control_hz,
        video_fps=sim.video_fps,
        timestamps=np.arange(T) / sim.control_hz,
        state=state,
        state_mask=state_mask,
        actions=action,
        action_mask=action_mask,
        views=tuple(v for v in VIEW_NAMES if v in frames),
        instruction=sim.instruction,
        segments=segments,
        outcome=outcome,
        frames=frames,
        meta={"simulated": True, "task": sim.task, **meta},
    )
    ep.validate()
    return ep


def write_demos(
    out: str | Path,
    tasks: list[str],
    episodes: int,
    perturbed: int,
    *,
    seed: int = 0,
    cameras: dict[str, str] | str | None = None,
    image_size: int = IMAGE_SIZE,
    control_hz: float = CONTROL_HZ,
    render_every: int = RENDER_EVERY,
    max_steps: int = MAX_STEPS,
    hold_steps: int = HOLD_STEPS,
    perturbation: str = "mix",
    demonstrators: str | list[str] = "expert",
    goal_marker_size: float | None = None,
    image_format: str = "png",
    progress: bool | None = None,
) -> dict[str, Any]:
    """Roll out `episodes` demonstrations (by `demonstrators` in turn: a name, a comma list or
    `mix`, tau0_jax.sim.demonstrators) and `perturbed` perturbed-expert episodes per task and
    write them as logs under `out` (module docstring). Returns the summary (also written as
    JSON)."""
    if episodes < 0 or perturbed < 0 or episodes + perturbed == 0:
        raise ValueError(f"--episodes {episodes} and --perturbed {perturbed}: need >= 0 each, > 0 in all")
    if max(episodes, perturbed) > PERTURBED_SEED_OFFSET:
        raise ValueError(f"at most {PERTURBED_SEED_OFFSET} episodes of each kind per task (seed ranges)")
    check_tasks(tasks)
    names = parse_demonstrators(demonstrators)
    cams = parse_cameras(cameras)
    out = Path(out)
    stride = 4 * render_every
    tm_dict = topic_map_dict(cams, control_hz, control_hz / render_every)
    tm = topic_map_from_dict(tm_dict, str(out / "topic_map.yaml"))

    def stop(t: int, success_step: int | None) -> bool:  # hold, then end one step past a 4n+1-th frame
        return success_step is not None and t - 1 >= success_step + hold_steps and (t - 1) % stride == 0

    # (task, kind: a demonstrator or "perturbed", layout seed, perturbation): demonstrations
    # cycle through `names`, perturbation "mix" through offset / noise / early_release
    jobs = [(task, names[i % len(names)], seed + i, "") for task in tasks for i in range(episodes)]
    jobs += [
        (
            task,
            PERTURBED,
            seed + PERTURBED_SEED_OFFSET + j,
            PERTURBATIONS[j % 3] if perturbation == "mix" else perturbation,
        )
        for task in tasks
        for j in range(perturbed)
    ]
    rows: list[dict[str, Any]] = []
    t_start = time.perf_counter()
    sims: dict[str, MetaWorldSim] = {}
    bar = tqdm(jobs, desc="sim-demos", unit="episode", disable=progress is False)
    try:
        for task, kind, ep_seed, how in bar:
            if task not in sims:
                for s in sims.values():
                    s.close()
                sims = {
                    task: MetaWorldSim(
                        task,
                        cameras=cams,
                        image_size=image_size,
                        control_hz=control_hz,
                        render_every=render_every,
                        max_steps=max_steps,
                        goal_marker_size=goal_marker_size,
                    )
                }
            sim = sims[task]
            policy = PerturbedExpert(1, how, seed=seed) if kind == PERTURBED else DemonstratorPolicy(kind, seed=seed)
            rec = run_episode(sim, policy, ep_seed, execute=1, stop=stop, video_views=tuple(cams))
            if rec.steps < stride + 1:
                raise RuntimeError(f"{task} seed {ep_seed}: {rec.steps} steps, too short for one latent frame")
            info = dict(rec.decisions[-1]["record"]) if rec.decisions else {}
            info.pop("timings", None)
            info["demonstrator"] = kind
            eid = f"metaworld-{task.removesuffix('-v3')}-{kind}-s{ep_seed:05d}"
            ep = episode_of(rec, sim, eid, {"kind": kind, **info})
            d = out / kind
            d.mkdir(parents=True, exist_ok=True)
            (d / "topic_map.yaml").write_text(
                "# written by tau0 sim-demos (tau0_jax.sim.demos): Meta-World's Sawyer as ROS 2 logs\n"
                + yaml.safe_dump(tm_dict, sort_keys=False)
            )
            mcap_write.episode_to_mcap(ep, d / f"{eid}.mcap", tm, image_format=image_format, labels_on_topic=False)
            rows.append(
                {
                    "episode_id": eid,
                    "task": task,
                    "kind": kind,
                    "seed": ep_seed,
                    "sim_success": rec.success,
                    "success_step": rec.success_step,
                    "outcome": ep.outcome,
                    "steps_logged": ep.num_steps,
                    "frames_logged": ep.num_frames,
                    **info,
                }
            )
            bar.set_postfix_str(f"{task} {kind} {'ok' if rec.success else 'fail'}")
    finally:
        bar.close()
        for s in sims.values():
            s.close()
    summary = _summary(rows, time.perf_counter() - t_start)
    summary.update(
        {
            "out": str(out),
            "tasks": list(tasks),
            "cameras": cams,
            "control_hz": control_hz,
            "video_fps": control_hz / render_every,
            "image_size": image_size,
            "max_steps": max_steps,
            "demonstrators": list(names),
            "goal_marker_size": goal_marker_size,
            "episodes": rows,
        }
    )
    out.mkdir(parents=True, exist_ok=True)
    (out / "sim-demos-summary.json").write_text(json.dumps(summary, indent=1))
    return summary


def _summary(rows: list[dict[str, Any]], seconds: float) -> dict[str, Any]:
    demos = [r for r in rows if r["kind"] != PERTURBED]
    expert = [r for r in rows if r["kind"] == "expert"]
    pert = [r for r in rows if r["kind"] == PERTURBED]
    failed = sum(not r["sim_success"] for r in pert)
    by: dict[str, dict[str, int]] = {}
    for r in demos:
        d = by.setdefault(r["kind"], {"episodes": 0, "successes": 0})
        d["episodes"] += 1
        d["successes"] += bool(r["sim_success"])
    return {
        "demo_episodes": len(demos),
        "demo_successes": sum(r["sim_success"] for r in demos),
        "by_demonstrator": by,
        "expert_episodes": len(expert),
        "expert_successes": sum(r["sim_success"] for r in expert),
        "perturbed_episodes": len(pert),
        "perturbed_failures": failed,
        "perturbed_failure_rate": failed / len(pert) if pert else None,
        "seconds": round(seconds, 1),
    }


def summary_line(summary: dict[str, Any]) -> str:
    s = summary
    by = s["by_demonstrator"]
    if set(by) <= {"expert"}:
        line = f"sim-demos: {s['expert_episodes']} expert episodes ({s['expert_successes']} succeeded)"
    else:
        each = ", ".join(f"{name} {d['successes']}/{d['episodes']}" for name, d in by.items())
        line = f"sim-demos: {s['demo_episodes']} demonstrations ({s['demo_successes']} succeeded: {each})"
    line += f", {s['perturbed_episodes']} perturbed"
    if s["perturbed_episodes"]:
        line += f" ({s['perturbed_failures']} truly failed = {100 * s['perturbed_failure_rate']:.0f}%)"
    line += f"; {s['demo_episodes'] + s['perturbed_episodes']} logs in {s['out']} in {s['seconds']} s"
    return line
