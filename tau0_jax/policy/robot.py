"""A robot's own state/action vectors <-> the unified 37-dim vector (tau0_jax.base.schema).

A robot speaks in its own order: the slots its embodiment declares
(`schema.EMBODIMENT_SPECS[...].slots`, in declaration order), each slot's first n dims.
`synthetic` (x, y of `left_ee_pos`, then `left_gripper`) is a 3-vector; `franka_dual` is
left_ee_pos(3), left_ee_quat(4), left_gripper(1), right_ee_pos(3), ..., right_joints(7): 30.
`RobotInterface(embodiment, scale={slot: s})` multiplies a slot's robot values by `s` to
get schema units (a gripper reporting its width 0..0.08 m has scale 12.5, as in the topic
maps), and divides actions by it on the way back.

    robot = RobotInterface("synthetic")
    vec, mask = robot.pack_state(np.array([x, y, opening]))        # [37], [37]
    actions = robot.unpack_actions(chunk)                          # [H, 37] -> [H, 3]

Quaternion slots of the state are made unit with w >= 0 (as ingest stores them,
`schema.canonical_quat`); quaternions in returned actions are normalised the same way.
Whether actions are absolute targets or per-step deltas is the embodiment's
`action_kind` (training data define it; the policy returns what it was trained on).
"""

from __future__ import annotations

import dataclasses

import numpy as np

from tau0_jax.base.schema import ACTION_DIM, EMBODIMENTS, SLOT_OFFSET, canonical_quat, embodiment_spec

__all__ = ["RobotInterface", "UnknownEmbodimentError"]


class UnknownEmbodimentError(ValueError):
    """An embodiment the schema or the checkpoint does not know; the message lists the known ones."""


@dataclasses.dataclass(frozen=True)
class RobotInterface:
    embodiment: str
    scale: dict[str, float] = dataclasses.field(default_factory=dict)  # slot -> robot value × scale = schema unit

    def __post_init__(self):
        if self.embodiment not in EMBODIMENTS:
            raise UnknownEmbodimentError(
                f"unknown embodiment {self.embodiment!r}; the schema knows {', '.join(EMBODIMENTS)}"
            )
        bad = sorted(set(self.scale) - set(self.slots))
        if bad:
            raise ValueError(
                f"RobotInterface.scale names slots {bad} that {self.embodiment} does not have: {self.slots}"
            )

    @property
    def slots(self) -> dict[str, int]:
        """slot -> number of leading dims, in the robot's order."""
        return dict(embodiment_spec(self.embodiment).slots)

    @property
    def action_kind(self) -> str:
        return embodiment_spec(self.embodiment).action_kind

    @property
    def dim(self) -> int:
        """D: the length of the robot's own state/action vector."""
        return sum(self.slots.values())

    @property
    def mask(self) -> np.ndarray:
        """[37] float32: 1 on the unified dims this robot fills."""
        return embodiment_spec(self.embodiment).mask()

    def _index(self) -> np.ndarray:
        """[D] int: the unified dim of each robot dim."""
        return np.concatenate(
            [np.arange(SLOT_OFFSET[s], SLOT_OFFSET[s] + n) for s, n in self.slots.items()] or [np.zeros(0, int)]
        ).astype(np.int64)

    def _scales(self) -> np.ndarray:
        return np.concatenate(
            [np.full(n, self.scale.get(s, 1.0)) for s, n in self.slots.items()] or [np.zeros(0)]
        ).astype(np.float64)

    def _canonical_quats(self, vec: np.ndarray) -> np.ndarray:
        """Quaternion slots (full width) of [..., 37] made unit with w >= 0."""
        out = np.array(vec, np.float64)
        for s, n in self.slots.items():
            if s.endswith("_quat") and n == 4:
                o = SLOT_OFFSET[s]
                out[..., o : o + 4] = canonical_quat(out[..., o : o + 4])
        return out

    def pack_state(self, state) -> tuple[np.ndarray, np.ndarray]:
        """The robot's state [D] (its units and order) -> (unified state [37], mask [37]) float32."""
        x = np.asarray(state, np.float64)
        if x.shape != (self.dim,):
            raise ValueError(
                f"state of {self.embodiment} must have shape ({self.dim},): slots {self.slots} in that order; "
                f"got shape {x.shape}"
            )
        if not np.isfinite(x).all():
            raise ValueError(f"state of {self.embodiment} is not finite: {x.tolist()}")
        vec = np.zeros(ACTION_DIM, np.float64)
        vec[self._index()] = x * self._scales()
        return self._canonical_quats(vec).astype(np.float32), self.mask

    def unpack_state(self, vec) -> np.ndarray:
        """Inverse of `pack_state`: unified [..., 37] -> the robot's [..., D]."""
        v = np.asarray(vec, np.float64)
        return (v[..., self._index()] / self._scales()).astype(np.float32)

    def pack_actions(self, actions) -> np.ndarray:
        """The robot's actions [..., D] -> unified [..., 37] (zeros off the robot's dims)."""
        a = np.asarray(actions, np.float64)
        if a.shape[-1] != self.dim:
            raise ValueError(f"actions of {self.embodiment} must end in {self.dim} dims, got shape {a.shape}")
        vec = np.zeros(a.shape[:-1] + (ACTION_DIM,), np.float64)
        vec[..., self._index()] = a * self._scales()
        return vec.astype(np.float32)

    def unpack_actions(self, vec) -> np.ndarray:
        """Unified actions [..., 37] (model output, un-normalised) -> the robot's [..., D] float32,
        quaternions normalised with w >= 0."""
        v = np.asarray(vec, np.float64)
        if v.shape[-1] != ACTION_DIM:
            raise ValueError(f"unified actions must end in {ACTION_DIM} dims, got shape {v.shape}")
        return (self._canonical_quats(v)[..., self._index()] / self._scales()).astype(np.float32)
