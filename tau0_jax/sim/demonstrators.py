"""Demonstrators of varied habits for `tau0 sim-demos`: Meta-World's scripted expert, and the
same expert driven the ways people teleoperate (a detour, an overshoot and its correction,
a slower hand, pauses, a shaky hand), so that one layout has several ways to be solved
(each habit drawn per episode):

- `expert`: Meta-World's scripted policy of the task, unchanged;
- `detour`: first a via-point 8-14 cm to the left or right (drawn) of the straight line to
  the target, 30-50 % of the way there; then the expert;
- `overshoot`: first a via-point 5-10 cm past the target, then the expert comes back (a
  correction);
- `slow`: the expert with its hand deltas scaled by 0.6-0.8;
- `hesitant`: the expert with 2 pauses of 5-12 steps (the hand held still, the gripper
  command kept), each starting within steps 5-40;
- `noisy`: the expert with correlated noise on its hand deltas (Ornstein-Uhlenbeck,
  σ = 0.2 Meta-World action units).

`mix` names all six, in this order. The target is the task's object (obs[4:7]), or the goal
(obs[36:39]) for tasks without one (reach). A via-point is 3-8 cm above the higher of hand
and target; a detour's stays 3 cm in front of the target (towards the robot) and 20 cm
from it horizontally, as the scripted experts start their approach from the robot's side
and from afar (door-open's fails otherwise). Every via-point lies inside the hand's
workspace (`mocap_low`/`mocap_high`, 2 cm in); the hand heads for it at up to 1 cm per step
(times the demonstrator's speed) until it is within 2 cm or `VIA_MAX_STEPS` have passed,
and the expert takes over from where the hand is. The gripper command is always the
expert's. Episodes end at info["success"] or the simulator's `max_steps`, which the slow
and hesitant demonstrators reach more often.

Every demonstrator mostly succeeds (docs/inference.md, "Demonstrators", has the measured
rates); the outcome is always the simulator's info["success"]. Like the scripted expert, a
demonstrator reads the simulator's full state (`attach(sim)`), returns one action per
decision and is replanned every step (`execute = 1`). Its habits are drawn from
`(seed, layout seed, name)`: a layout replays exactly.
"""

from __future__ import annotations

import dataclasses
import time
import warnings
import zlib
from collections.abc import Sequence
from typing import Any

import numpy as np

from tau0_jax.policy.api import ActionChunk, Observation
from tau0_jax.sim.metaworld_env import MAX_STEPS, MetaWorldSim, check_tasks, env_to_robot_action
from tau0_jax.sim.policies import scripted_policy
from tau0_jax.sim.rollout import run_episode

__all__ = [
    "DEMONSTRATORS",
    "MIXES",
    "Demonstrator",
    "DemonstratorPolicy",
    "format_success",
    "parse_demonstrators",
    "success_table",
    "target_of",
    "via_point",
]

VIA_MAX_STEPS = 40  # a via-point not reached by then is given up (the expert takes over)
VIA_REACHED = 0.02  # metres
VIA_GAIN = 10.0  # Meta-World action units per metre of error (saturates at 10 cm: 1 cm per step)
BESIDE_IN_FRONT = 0.03  # a detour stays this far in front of the target (y: away from the robot)
BESIDE_MIN_DISTANCE = 0.2  # and at least this far from it, horizontally
WORKSPACE_MARGIN = 0.02  # metres inside mocap_low / mocap_high
PAUSE_STEPS = (5, 12)  # the length of one pause, inclusive
PAUSE_STARTS = (5, 40)  # a pause starts at a step in [5, 40)
NOISE_CORRELATION = 0.8  # OU: noise[t] = 0.8 · noise[t - 1] + ε
GOAL_TARGET_TASKS = ("reach-v3", "reach-wall-v3")  # no object: the goal is the target


@dataclasses.dataclass(frozen=True)
class Demonstrator:
    """One demonstrator's habits (the module docstring); each range is drawn from once per
    episode."""

    name: str
    via: str = ""  # "" (none), "beside" (a detour) or "beyond" (an overshoot)
    speed: tuple[float, float] = (1.0, 1.0)  # scale of the expert's hand deltas
    pauses: int = 0  # how many pauses
    noise_sigma: float = 0.0  # stationary std of the OU noise on the hand deltas


DEMONSTRATORS: dict[str, Demonstrator] = {
    d.name: d
    for d in (
        Demonstrator("expert"),
        Demonstrator("detour", via="beside"),
        Demonstrator("overshoot", via="beyond"),
        Demonstrator("slow", speed=(0.6, 0.8)),
        Demonstrator("hesitant", pauses=2),
        Demonstrator("noisy", noise_sigma=0.2),
    )
}
MIXES: dict[str, tuple[str, ...]] = {"mix": tuple(DEMONSTRATORS)}


def parse_demonstrators(spec: str | Sequence[str]) -> tuple[str, ...]:
    """`"mix"`, `"expert"` or `"expert,detour,slow"` (or a list of names) -> the names in
    order, mixes expanded; an unknown name is an error naming it."""
    names = [s.strip() for s in spec.split(",")] if isinstance(spec, str) else [str(s).strip() for s in spec]
    out: list[str] = []
    for name in (n for n in names if n):
        if name in MIXES:
            out += MIXES[name]
        elif name in DEMONSTRATORS:
            out.append(name)
        else:
            known = ", ".join([*DEMONSTRATORS, *MIXES])
            raise ValueError(f"demonstrators: unknown demonstrator {name!r} (known: {known})")
    if not out:
        raise ValueError(f"demonstrators {spec!r}: name at least one of {', '.join([*DEMONSTRATORS, *MIXES])}")
    return tuple(out)


def target_of(task: str, obs: np.ndarray) -> np.ndarray:
    """The point a demonstrator's via-point is placed by: the task's object, or its goal."""
    return np.array(obs[36:39] if task in GOAL_TARGET_TASKS else obs[4:7], np.float64)


def via_point(kind: str, hand: np.ndarray, target: np.ndarray, rng: np.random.Generator) -> np.ndarray:
    """A detour ("beside") or overshoot ("beyond") via-point for a hand at `hand` heading for
    `target` (the module docstring's ranges), not yet clipped to the workspace."""
    d = target - hand
    n = float(np.linalg.norm(d[:2]))
    u = np.array([d[0], d[1], 0.0]) / n if n > 1e-3 else np.array([0.0, 1.0, 0.0])  # horizontal heading
    if kind == "beside":
        side = rng.choice([-1.0, 1.0])
        across = np.array([-u[1], u[0], 0.0])
        via = hand + rng.uniform(0.3, 0.5) * d + side * rng.uniform(0.08, 0.14) * across
        # the experts approach from the robot's side and start their approach from afar
        via[1] = min(via[1], target[1] - BESIDE_IN_FRONT)
        off = via[:2] - target[:2]
        if np.linalg.norm(off) < BESIDE_MIN_DISTANCE:
            via[:2] = target[:2] + off * BESIDE_MIN_DISTANCE / max(float(np.linalg.norm(off)), 1e-6)
    elif kind == "beyond":
        via = target + rng.uniform(0.05, 0.10) * u
    else:
        raise ValueError(f"via-point kind {kind!r} not in ('beside', 'beyond')")
    via[2] = max(hand[2], target[2]) + rng.uniform(0.03, 0.08)
    return via


class DemonstratorPolicy:
    """A demonstrator (`DEMONSTRATORS`) as a privileged policy of `tau0_jax.policy.api`:
    `attach(sim)` after `sim.reset(seed)`, `reset(instruction)`, then one `infer` per step."""

    needs_images = False
    execute = 1  # one action per decision, replanned every step
    horizon = 1

    def __init__(self, demonstrator: Demonstrator | str, seed: int = 0):
        if isinstance(demonstrator, str):
            if demonstrator not in DEMONSTRATORS:
                raise ValueError(f"unknown demonstrator {demonstrator!r} (known: {', '.join(DEMONSTRATORS)})")
            demonstrator = DEMONSTRATORS[demonstrator]
        self.demonstrator, self.seed = demonstrator, int(seed)
        self.sim: MetaWorldSim | None = None
        self._expert: Any = None

    def attach(self, sim: MetaWorldSim) -> None:
        self.sim, self._expert = sim, scripted_policy(sim.task)

    def reset(self, instruction: str) -> None:
        """Draw this episode's habits (from `(seed, layout seed, name)`)."""
        sim, d = self.sim, self.demonstrator
        if sim is None or sim.last is None or sim.seed is None:
            raise RuntimeError(f"{type(self).__name__} is privileged: attach(sim) after sim.reset(seed), then reset()")
        rng = np.random.default_rng([self.seed, sim.seed, zlib.crc32(d.name.encode())])
        n = sim.max_steps + 1
        self.speed = float(rng.uniform(*d.speed))
        self.via: np.ndarray | None = None
        if d.via:
            obs = sim.last.obs
            env = sim.env
            raw = via_point(d.via, np.array(obs[:3], np.float64), target_of(sim.task, obs), rng)
            self.via = np.clip(raw, env.mocap_low + WORKSPACE_MARGIN, env.mocap_high - WORKSPACE_MARGIN)
        self.via_until: int | None = None if d.via else 0  # the step the hand left the via-point
        self.pauses: list[tuple[int, int]] = []
        self.paused = np.zeros(n, bool)
        for _ in range(d.pauses):
            start = int(rng.integers(*PAUSE_STARTS))
            end = start + int(rng.integers(PAUSE_STEPS[0], PAUSE_STEPS[1] + 1))
            self.pauses.append((start, end))
            self.paused[start:end] = True
        self.noise = np.zeros((n, 3))
        if d.noise_sigma > 0:  # OU with stationary std sigma
            eps = rng.normal(0.0, d.noise_sigma * np.sqrt(1 - NOISE_CORRELATION**2), (n, 3))
            for t in range(1, n):
                self.noise[t] = NOISE_CORRELATION * self.noise[t - 1] + eps[t]

    def _expert_action(self, obs: np.ndarray) -> np.ndarray:
        with warnings.catch_warnings():  # "Constant(s) may be too high": the gains saturate by design
            warnings.simplefilter("ignore", UserWarning)
            a = self._expert.get_action(obs.copy())  # some experts write into the observation
        return np.clip(np.asarray(a, np.float64), -1.0, 1.0)

    def infer(self, obs: Observation) -> ActionChunk:
        t0 = time.perf_counter()
        sim = self.sim
        if sim is None or sim.last is None:
            raise RuntimeError(f"{type(self).__name__}: attach(sim) and sim.reset(seed) first")
        t, o = sim.last.t, sim.last.obs
        a = self._expert_action(o)
        if self.via is not None and self.via_until is None:
            hand = np.asarray(o[:3], np.float64)
            if np.linalg.norm(self.via - hand) < VIA_REACHED or t >= VIA_MAX_STEPS:
                self.via_until = t
            else:
                a[:3] = np.clip(VIA_GAIN * (self.via - hand), -1.0, 1.0)
        k = min(t, len(self.paused) - 1)
        if self.paused[k]:
            a[:3] = 0.0
        a[:3] = np.clip(a[:3] * self.speed + self.noise[k], -1.0, 1.0)
        return ActionChunk(env_to_robot_action(a[None]), self._record(time.perf_counter() - t0))

    def _record(self, seconds: float) -> dict[str, Any]:
        d = self.demonstrator
        out: dict[str, Any] = {"timings": {"infer_s": seconds}, "demonstrator": d.name}
        if d.speed != (1.0, 1.0):
            out["speed"] = round(self.speed, 3)
        if self.via is not None:
            out["via"] = [round(float(v), 4) for v in self.via]
            out["via_until"] = self.via_until
        if self.pauses:
            out["pauses"] = [list(p) for p in self.pauses]
        if d.noise_sigma > 0:
            out["noise_sigma"] = d.noise_sigma
        return out


def success_table(
    tasks: list[str],
    names: Sequence[str] = tuple(DEMONSTRATORS),
    episodes: int = 10,
    *,
    seed: int = 0,
    max_steps: int = MAX_STEPS,
) -> list[dict[str, Any]]:
    """Each demonstrator on each task, layouts `seed`, `seed + 1`, ... (the same for every
    demonstrator), physics only (nothing rendered), each episode ending at its first
    info["success"] or `max_steps`: rows of task, demonstrator, successes, episodes and the
    mean steps to success."""
    check_tasks(tasks)
    names = parse_demonstrators(list(names))
    rows = []
    for task in tasks:
        with MetaWorldSim(task, max_steps=max_steps) as sim:
            for name in names:
                steps = [
                    run_episode(sim, DemonstratorPolicy(name, seed=seed), seed + i).success_step
                    for i in range(episodes)
                ]
                done = [s for s in steps if s is not None]
                rows.append(
                    {
                        "task": task,
                        "demonstrator": name,
                        "successes": len(done),
                        "episodes": episodes,
                        "mean_steps": float(np.mean(done)) if done else None,
                    }
                )
    return rows


def format_success(rows: list[dict[str, Any]]) -> str:
    """The success rows as a Markdown table: a row per task, a column per demonstrator,
    each cell `successes/episodes (mean steps to success)`."""
    names = list(dict.fromkeys(r["demonstrator"] for r in rows))
    tasks = list(dict.fromkeys(r["task"] for r in rows))
    cell = {(r["task"], r["demonstrator"]): r for r in rows}
    lines = ["| task | " + " | ".join(names) + " |", "|---|" + "---|" * len(names)]
    for task in tasks:
        cols = []
        for name in names:
            r = cell[(task, name)]
            steps = "" if r["mean_steps"] is None else f" ({r['mean_steps']:.0f})"
            cols.append(f"{r['successes']}/{r['episodes']}{steps}")
        lines.append(f"| {task} | " + " | ".join(cols) + " |")
    return "\n".join(lines)
