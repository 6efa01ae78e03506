"""The policy interface every controller in this repository speaks (trained VAM policies,
the simulator's scripted experts, random actions), so `tau0 eval` drives them the same way.

    policy.reset(instruction)          start an episode (clears streaming/memory state)
    policy.infer(obs) -> ActionChunk   one decision: H actions in the robot's own action space
    observe(policy, obs)               between decisions: policy.observe(obs) where it has one
    compiled_programs(policy)          JIT programs it compiled so far (None: it compiles none)

An `Observation` is what a robot (or simulator) hands over at one decision point: each
camera's uint8 RGB image [H, W, 3] keyed by the checkpoint's view names, the robot's state
in its own units and order (the embodiment's declared slots say how it maps into the unified
vector), and a timestamp in seconds since the episode started.
"""

from __future__ import annotations

import dataclasses
from typing import Any, Protocol

import numpy as np


@dataclasses.dataclass
class Observation:
    images: dict[str, np.ndarray]  # view name -> uint8 [H, W, 3]
    state: np.ndarray  # float [D_state] in the robot's own units and order
    timestamp: float  # seconds since the episode started


@dataclasses.dataclass
class ActionChunk:
    actions: np.ndarray  # float32 [H, D_action] in the robot's own action space
    record: dict[str, Any] = dataclasses.field(default_factory=dict)  # timings, branch taken, scores


class Policy(Protocol):
    def reset(self, instruction: str) -> None: ...

    def infer(self, obs: Observation) -> ActionChunk: ...


def observe(policy: Policy, obs: Observation) -> None:
    """Hand `policy` an observation between decisions (a control step whose chunk is already
    being executed). Policies that stream video (`VAMPolicy`: every camera frame enters its
    causal VAE stream) define `observe(obs)`; for the others this does nothing. An
    evaluation loop calls it on every control step it does not call `infer` on."""
    fn = getattr(policy, "observe", None)
    if fn is not None:
        fn(obs)


def compiled_programs(policy: Policy) -> int | None:
    """How many JIT programs `policy` has compiled so far, or None for a policy that compiles
    none. Policies that run jit-compiled JAX stages (`VAMPolicy`) define
    `compiled_programs()`; a decision during which the count grows paid for compilation, so
    an evaluation loop reports it apart from the warm decisions."""
    fn = getattr(policy, "compiled_programs", None)
    return None if fn is None else int(fn())
