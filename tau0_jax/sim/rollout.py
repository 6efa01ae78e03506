"""The closed loop: one episode of a policy on a `MetaWorldSim`, receding horizon.

At each decision the policy gets an `Observation` (the camera images when it declares
`needs_images`, else none; the robot state; the time t / control_hz), returns H actions, and
the first `execute` of them run before it is asked again (the rest are dropped); a policy
that fixes its own `execute` (the privileged baselines replan every step: `execute_of`)
runs that many instead. The loop
ends when `stop(t, success_step)` says so, at the first success by default, or at the
simulator's `max_steps`. `video_views` are rendered on the video clock (every
`render_every` steps) for recording; decision images are rendered only for policies that
look, and reuse a video frame of the same step. Between decisions a looking policy is handed
every video frame through `policy.api.observe` (a streaming VAM encodes each one, as the
shard build encoded every frame of the demonstrations).

Each decision is recorded with its latency (wall time of `policy.infer`) and the number of
JIT programs the policy compiled during it (`policy.api.compiled_programs`; 0 for policies
that compile nothing), so that compilation can be reported apart from warm decisions.
`oracle(sim, entry, actions, execute)` (tau0_jax.sim.oracle.Oracle) is called at each
decision before any of its actions runs: it may step the simulator but must leave it as it
found it (snapshot / restore), may add to the entry, and returns the actions to execute.
`on_decision(entry)` is called with each decision's entry as soon as it is made (after the
oracle).
"""

from __future__ import annotations

import dataclasses
import time
from collections.abc import Callable
from typing import Any

import numpy as np

from tau0_jax.policy.api import Observation, compiled_programs, observe
from tau0_jax.sim.metaworld_env import MetaWorldSim

__all__ = ["EpisodeRecord", "execute_of", "run_episode", "stop_at_success"]


@dataclasses.dataclass
class EpisodeRecord:
    """What happened in one episode (robot units; steps on the control clock)."""

    task: str
    seed: int
    states: np.ndarray  # [T + 1, 4]: s_0 .. s_T
    actions: np.ndarray  # [T, 4]: a_t applied at s_t (robot units)
    env_actions: np.ndarray  # [T, 4]: the Meta-World actions applied (clipped)
    success_step: int | None  # first t with info["success"] at s_t (None: never)
    contact_step: int | None  # first t with info near_object or grasp_success (None: never)
    decisions: list[dict[str, Any]]  # per decision: t, latency_s, compiled (programs), record
    frames: dict[str, list[np.ndarray]]  # view -> frames at frame_steps
    frame_steps: list[int]
    rewards: np.ndarray = dataclasses.field(default_factory=lambda: np.zeros(0))  # [T]: the reward of a_t

    @property
    def steps(self) -> int:
        return int(self.actions.shape[0])

    @property
    def success(self) -> bool:
        return self.success_step is not None


def stop_at_success(t: int, success_step: int | None) -> bool:
    return success_step is not None


def execute_of(policy, execute: int) -> int:
    """Actions of each chunk the loop runs for `policy`: its own `execute` where it fixes one
    (the privileged baselines: 1, tau0_jax.sim.policies), else `execute`."""
    own = getattr(policy, "execute", None)
    return int(execute if own is None else own)


def run_episode(
    sim: MetaWorldSim,
    policy,
    seed: int,
    *,
    execute: int = 1,
    stop: Callable[[int, int | None], bool] = stop_at_success,
    video_views: tuple[str, ...] = (),
    on_decision: Callable[[dict[str, Any]], None] | None = None,
    oracle: Callable[[MetaWorldSim, dict[str, Any], np.ndarray, int], np.ndarray] | None = None,
) -> EpisodeRecord:
    """Run one episode on the layout of `seed` (module docstring)."""
    execute = execute_of(policy, execute)
    if execute < 1:
        raise ValueError(f"execute must be >= 1, got {execute}")
    step = sim.reset(seed)
    if hasattr(policy, "attach"):  # privileged policies read the simulator's full state
        policy.attach(sim)
    policy.reset(sim.instruction)
    looks = bool(getattr(policy, "needs_images", True))
    states, actions, env_actions, rewards = [step.state], [], [], []
    frames: dict[str, list[np.ndarray]] = {v: [] for v in video_views}
    frame_steps: list[int] = []
    decisions: list[dict[str, Any]] = []
    success_step = contact_step = None
    cached: tuple[int, dict[str, np.ndarray]] | None = None

    def video(t: int) -> None:
        nonlocal cached
        if video_views and sim.frame_due(t):
            imgs = {v: sim.render_camera(sim.cameras[v]) for v in video_views}
            cached = (t, imgs)
            for v in video_views:
                frames[v].append(imgs[v])
            frame_steps.append(t)

    def camera_images(t: int) -> dict[str, np.ndarray]:
        """Every camera at step t, reusing the video frame rendered at this step."""
        if cached is not None and cached[0] == t and set(cached[1]) == set(sim.cameras):
            return cached[1]
        return sim.render()

    video(0)
    t = 0
    while not sim.done and not stop(t, success_step):
        images = camera_images(t) if looks else {}
        obs = Observation(images=images, state=step.state.copy(), timestamp=t / sim.control_hz)
        programs = compiled_programs(policy)
        t0 = time.perf_counter()
        chunk = policy.infer(obs)
        latency = time.perf_counter() - t0
        compiled = 0 if programs is None else (compiled_programs(policy) or 0) - programs
        acts = np.asarray(chunk.actions, np.float32)
        if acts.ndim != 2 or acts.shape[1] != 4 or acts.shape[0] < 1:
            raise ValueError(f"policy {type(policy).__name__} returned actions of shape {acts.shape}, expected [H, 4]")
        decisions.append({"t": t, "latency_s": latency, "compiled": compiled, "record": chunk.record})
        if oracle is not None:
            acts = np.asarray(oracle(sim, decisions[-1], acts, execute), np.float32)
        if on_decision is not None:
            on_decision(decisions[-1])
        run = acts[:execute]
        for i, a in enumerate(run):
            step = sim.step(a)
            t = step.t
            actions.append(a)
            env_actions.append(step.env_action)
            rewards.append(step.reward)
            states.append(step.state)
            if success_step is None and step.success:
                success_step = t
            if contact_step is None and (step.info.get("near_object") or step.info.get("grasp_success")):
                contact_step = t
            video(t)
            if sim.done or stop(t, success_step):
                break
            if looks and i < len(run) - 1 and sim.frame_due(t):
                # a video frame between decisions: a streaming policy encodes it (the next
                # decision's `infer` hands over the frame at its own step itself)
                observe(
                    policy, Observation(images=camera_images(t), state=step.state.copy(), timestamp=t / sim.control_hz)
                )
    return EpisodeRecord(
        task=sim.task,
        seed=int(seed),
        states=np.stack(states).astype(np.float32),
        actions=np.stack(actions).astype(np.float32) if actions else np.zeros((0, 4), np.float32),
        env_actions=np.stack(env_actions).astype(np.float32) if env_actions else np.zeros((0, 4), np.float32),
        success_step=success_step,
        contact_step=contact_step,
        decisions=decisions,
        frames=frames,
        frame_steps=frame_steps,
        rewards=np.asarray(rewards, np.float64),
    )
