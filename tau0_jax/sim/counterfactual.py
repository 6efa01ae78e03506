"""Counterfactual branches: what other chunks would have done from the same simulator state.

A policy's rollout shows one action per state, so nothing in it tells a reward model that
another action from the same state leads elsewhere. At a decision of a closed loop
(`rollout.run_episode`'s `oracle` callback), `Brancher` saves the simulator, runs each of
several chunks from that state for a whole action horizon (`steps` control steps, video
rendered on the video clock), and restores it, so the episode goes on as if nothing had
looked. The chunks (`chunks_of`): the policy's own proposals, and the scripted expert
replanning every step (a chunk that makes progress from a state the policy reached).

Each branch becomes a robot log of its own (`branch_episode`, written through the real
MCAP → ingest → build path by `write_branches`): the parent episode's last `prefix` control
steps (its frames, states and actions: the context a model sees at the decision), then the
branch's steps. `prefix` = 16 at 8 control steps per latent frame gives two latent frames
before the decision: the memory frame and the current one; the window whose current latent
is the decision's has the branch as its future.

Labels, step-local, in the segments format of docs/data.md: every control step is a
segment of its own named "progress" with progress p_t = the simulator's dense reward of the
step over its maximum (Meta-World's rewards lie in [0, 10]), and 1 from the first success on.
A one-step successful segment labels its step with exactly its progress (data_pipeline.labels),
so the reward targets are the simulator's progress, step by step; the last logged step (whose
action no window uses) is not labelled. The source is `failure`: the video and the reward
supervise, the actions are model inputs and never imitation targets (tau0_jax.base.masks),
because most branches are not good behaviour. Who made a branch survives ingest as the
episode's `meta["demonstrator"]`: "counterfactual <kind> t=<decision step>".
"""

from __future__ import annotations

import dataclasses
from collections.abc import Callable, Iterable
from pathlib import Path
from typing import Any

import numpy as np
import yaml

from data_pipeline import mcap_write
from data_pipeline.topic_maps import topic_map_from_dict
from tau0_jax.base.schema import Episode, Segment
from tau0_jax.policy.api import Observation
from tau0_jax.sim.demos import sawyer_episode, topic_map_dict
from tau0_jax.sim.metaworld_env import MetaWorldSim
from tau0_jax.sim.rollout import EpisodeRecord

__all__ = [
    "PREFIX",
    "Branch",
    "Brancher",
    "branch_episode",
    "branch_id",
    "progress_labels",
    "proposal_chunks",
    "write_branches",
]

MAX_REWARD = 10.0  # Meta-World's dense rewards lie in [0, MAX_REWARD]
SOURCE = "failure"  # video and reward supervise; actions are inputs, not imitation targets
PREFIX = 16  # parent steps before the decision in a branch log: two latent frames at 8 steps each

# what `chunks_of` returns: (kind, chunk) with chunk an array [>= steps, 4] of robot actions
# or a policy (`infer(Observation) -> chunk`) run closed loop, replanning every step
Chunk = tuple[str, Any]


@dataclasses.dataclass
class Branch:
    """One chunk run from a decision's state (robot units, steps relative to the decision)."""

    kind: str  # e.g. "proposal 2", "expert"
    t: int  # the decision's control step in the parent episode
    decision: int  # the decision's index in the parent episode
    actions: np.ndarray  # [steps, 4]
    states: np.ndarray  # [steps + 1, 4]: the state at the decision, then after each action
    rewards: np.ndarray  # [steps]: the reward of each action
    success_step: int | None  # the first relative step whose action succeeded (None: never)
    frames: dict[str, list[np.ndarray]]  # view -> frames after relative steps render_every, 2·render_every, …


def progress_labels(rewards: np.ndarray, success_step: int | None) -> np.ndarray:
    """p_t = reward_t / 10, and 1 from the first success on (module docstring)."""
    p = np.clip(np.asarray(rewards, np.float64) / MAX_REWARD, 0.0, 1.0)
    if success_step is not None:
        p[success_step:] = 1.0
    return p


def proposal_chunks(expert: Any | None = None) -> Callable[[MetaWorldSim, dict[str, Any], np.ndarray], list[Chunk]]:
    """`chunks_of` for a policy whose record lists its candidates (`VAMPolicy`): each
    proposal, and `expert` (a privileged policy, e.g. `ScriptedExpert(horizon=1)`) when given."""

    def chunks_of(sim: MetaWorldSim, entry: dict[str, Any], actions: np.ndarray) -> list[Chunk]:
        record = entry["record"]
        cands = record.get("candidate_actions")
        if cands is None:
            raise ValueError(f"branching on the proposals needs record['candidate_actions'] (keys: {sorted(record)})")
        out: list[Chunk] = [(f"proposal {i}", np.asarray(c, np.float32)) for i, c in enumerate(cands)]
        if expert is not None:
            out.append(("expert", expert))
        return out

    return chunks_of


class Brancher:
    """The `oracle` callback of `rollout.run_episode` that branches (module docstring).

    A decision at step t branches when `t >= prefix`, t is a multiple of `stride` (the
    latent clock: the decision is a window's current latent) and the episode has `steps`
    steps left. `then` (e.g. `oracle.Oracle()`) is called afterwards and says what runs.
    `branches` collects every Branch of the episode; `reset()` empties it.
    """

    def __init__(
        self,
        chunks_of: Callable[[MetaWorldSim, dict[str, Any], np.ndarray], Iterable[Chunk]],
        *,
        steps: int = 16,
        prefix: int = PREFIX,
        stride: int = 8,
        then: Callable[[MetaWorldSim, dict[str, Any], np.ndarray, int], np.ndarray] | None = None,
    ):
        if steps < 1 or prefix < 0 or stride < 1:
            raise ValueError(f"steps ({steps}) and stride ({stride}) must be >= 1 and prefix ({prefix}) >= 0")
        self.chunks_of, self.steps, self.prefix, self.stride, self.then = chunks_of, steps, prefix, stride, then
        self.branches: list[Branch] = []
        self._decision = 0

    def reset(self) -> None:
        self.branches, self._decision = [], 0

    def __call__(self, sim: MetaWorldSim, entry: dict[str, Any], actions: np.ndarray, execute: int) -> np.ndarray:
        t = int(entry["t"])
        if t >= self.prefix and t % self.stride == 0 and t + self.steps <= sim.max_steps:
            snap = sim.snapshot()
            for kind, chunk in self.chunks_of(sim, entry, actions):
                try:
                    self.branches.append(self._run(sim, kind, t, chunk))
                finally:
                    sim.restore(snap)
        self._decision += 1
        return actions if self.then is None else self.then(sim, entry, actions, execute)

    def _run(self, sim: MetaWorldSim, kind: str, t: int, chunk: Any) -> Branch:
        last = sim.last
        assert last is not None  # inside an episode
        if isinstance(chunk, np.ndarray):
            if chunk.ndim != 2 or chunk.shape[0] < self.steps or chunk.shape[1] != 4:
                raise ValueError(f"branch {kind!r} at step {t}: a chunk [>= {self.steps}, 4], got {chunk.shape}")
        else:
            if hasattr(chunk, "attach"):
                chunk.attach(sim)
            chunk.reset(sim.instruction)
        views = tuple(sim.cameras)
        actions, states, rewards = [], [last.state], []
        frames: dict[str, list[np.ndarray]] = {v: [] for v in views}
        success_step = None
        step = last
        for j in range(self.steps):
            if isinstance(chunk, np.ndarray):
                a = chunk[j]
            else:
                obs = Observation(images={}, state=step.state.copy(), timestamp=step.t / sim.control_hz)
                a = chunk.infer(obs).actions[0]
            step = sim.step(np.asarray(a, np.float32))
            actions.append(np.asarray(a, np.float32))
            states.append(step.state)
            rewards.append(step.reward)
            if success_step is None and step.success:
                success_step = j
            if sim.frame_due(step.t):
                for v in views:
                    frames[v].append(sim.render_camera(sim.cameras[v]))
        return Branch(
            kind=kind,
            t=t,
            decision=self._decision,
            actions=np.stack(actions).astype(np.float32),
            states=np.stack(states).astype(np.float32),
            rewards=np.asarray(rewards, np.float64),
            success_step=success_step,
            frames=frames,
        )


def branch_episode(
    rec: EpisodeRecord, branch: Branch, sim: MetaWorldSim, prefix: int, episode_id: str, meta: dict | None = None
) -> Episode:
    """The log of one branch: the parent's last `prefix` steps, then the branch (module
    docstring). `rec` is the parent episode, recorded with its video (`video_views`)."""
    t0, t, h = branch.t - prefix, branch.t, len(branch.actions)
    if t0 < 0 or t > rec.steps:
        raise ValueError(f"{episode_id}: a branch at step {t} needs {prefix} parent steps before it (of {rec.steps})")
    T = prefix + h + 1  # steps 0 .. prefix + h: an action at each, the last one repeated
    s = np.concatenate([rec.states[t0:t], branch.states])  # [T, 4]
    a = np.concatenate([rec.actions[t0:t], branch.actions, branch.actions[-1:]])  # [T, 4]
    step_of = {st: i for i, st in enumerate(rec.frame_steps)}
    before = list(range(t0, t + 1, sim.render_every))
    missing = [st for st in before if st not in step_of]
    if missing:
        raise ValueError(f"{episode_id}: the parent episode has no video frame at steps {missing[:4]} (video_views)")
    frames = {
        v: np.stack([rec.frames[v][step_of[st]] for st in before] + list(branch.frames[v])) for v in branch.frames
    }
    expect = T // sim.render_every + 1 if (T - 1) % sim.render_every == 0 else None
    if expect is None or any(len(f) != expect for f in frames.values()):
        raise ValueError(f"{episode_id}: {T} steps and frames {[len(f) for f in frames.values()]} do not line up")
    parent_success = rec.success_step is not None and rec.success_step < t
    if parent_success:
        raise ValueError(f"{episode_id}: the parent succeeded at step {rec.success_step}, before the branch at {t}")
    p = np.concatenate([progress_labels(rec.rewards[t0:t], None), progress_labels(branch.rewards, branch.success_step)])
    segments = [Segment("progress", i, i + 1, float(p[i]), True) for i in range(T - 1)]
    outcome = "success" if branch.success_step is not None else "unknown"
    meta = {
        "seed": rec.seed,
        "kind": "counterfactual",
        "demonstrator": f"counterfactual {branch.kind} t={t}",  # kept by ingest (docs/data.md)
        "branch": branch.kind,
        "t": t,
        "decision": branch.decision,
        **(meta or {}),
    }
    return sawyer_episode(sim, episode_id, SOURCE, s, a, frames, segments, outcome, meta)


def branch_id(task: str, seed: int, t: int, kind: str) -> str:
    """The episode id (and file stem) of the branch `kind` ("proposal 2", "expert") taken at
    step `t` of the episode of layout `seed` of `task`."""
    return f"metaworld-{task.removesuffix('-v3')}-cf-s{seed:05d}-t{t:03d}-{kind.replace(' ', '')}"


def write_branches(
    out: str | Path,
    rec: EpisodeRecord,
    branches: list[Branch],
    sim: MetaWorldSim,
    prefix: int,
    meta: dict | None = None,
) -> list[dict[str, Any]]:
    """Write each branch of one parent episode as `<out>/<episode id>.mcap` + labels sidecar,
    with the topic map of `tau0 sim-demos` beside them; returns a summary row per branch."""
    out = Path(out)
    out.mkdir(parents=True, exist_ok=True)
    tm_dict = topic_map_dict(dict(sim.cameras), sim.control_hz, sim.video_fps)
    tm_path = out / "topic_map.yaml"
    if not tm_path.exists():
        tm_path.write_text(
            "# written by tau0_jax.sim.counterfactual: Meta-World's Sawyer as ROS 2 logs\n"
            + yaml.safe_dump(tm_dict, sort_keys=False)
        )
    tm = topic_map_from_dict(tm_dict, str(tm_path))
    rows = []
    for b in branches:
        eid = branch_id(sim.task, rec.seed, b.t, b.kind)
        ep = branch_episode(rec, b, sim, prefix, eid, meta)
        mcap_write.episode_to_mcap(ep, out / f"{eid}.mcap", tm, labels_on_topic=False)
        p = progress_labels(b.rewards, b.success_step)
        rows.append({"episode_id": eid, "branch": b.kind, "t": b.t, "success": b.success_step is not None,
                     "max_progress": float(p.max())})  # fmt: skip
    return rows
