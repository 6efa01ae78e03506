"""The versioned episode schema and the unified action/state space (docs/data.md "The unified action/state vector").

Schema version 1.

Unified action/state vector
---------------------------
Every embodiment's state and commanded action is written into ONE padded vector whose
dimensions are the named slots below (`SLOTS`, in this order; `ACTION_DIM = STATE_DIM = 37`).
State and action share the layout: an action slot holds the *commanded* value of the same
quantity the state slot measures (end-effector pose targets, gripper command, joint targets,
base velocity, head/waist targets). A per-dimension mask says which dims a sample really has.

| slot            | dims | meaning                                                    |
|-----------------|------|------------------------------------------------------------|
| left_ee_pos     | 3    | left (or only) end-effector position x, y, z [m], base frame |
| left_ee_quat    | 4    | left end-effector orientation quaternion x, y, z, w (w >= 0) |
| left_gripper    | 1    | left gripper opening in [0, 1] (0 closed, 1 open)          |
| right_ee_pos    | 3    | right end-effector position                                |
| right_ee_quat   | 4    | right end-effector orientation (x, y, z, w), w >= 0        |
| right_gripper   | 1    | right gripper opening in [0, 1]                            |
| left_joints     | 7    | left arm joint positions [rad]; 6-DoF arms fill the first 6 |
| right_joints    | 7    | right arm joint positions [rad]                            |
| base            | 3    | mobile base velocity vx, vy [m/s], wz [rad/s]              |
| head            | 2    | head pan, tilt [rad]                                       |
| waist           | 2    | waist pitch, lift                                          |

Quaternions are canonicalised to w >= 0 so that q and -q (the same rotation) map to one value.

Embodiments (`EMBODIMENTS`, index = the `embodiment` id of fields.py) and the dims each fills:

| embodiment  | fills                                                                     |
|-------------|---------------------------------------------------------------------------|
| agibot_g01  | both ee pose + gripper, 7+7 joints, head (2), waist (2)                   |
| arx         | both ee pose + gripper, 6+6 joints (first 6 of each joint slot)           |
| franka_dual | both ee pose + gripper, 7+7 joints                                        |
| umi         | left ee pose + left gripper ONLY (a hand-held gripper has nothing else)   |
| human       | nothing (egocentric video: no robot-compatible state or action)           |
| synthetic   | left ee pos (x, y) + left gripper: the procedural test scenes; its ee     |
|             | actions are per-step deltas (`action_kind="delta"`), all others absolute  |
| metaworld_sawyer | left ee pos (x, y, z) + left gripper: Meta-World's simulated Sawyer   |
|             | (tau0_jax.sim); ee actions are per-step deltas [m] like `synthetic`       |

Camera views
------------
Views are named from `VIEW_NAMES` (head / left_wrist / right_wrist / ego / side). Each
episode records which views it has; a shard set's view list is the union of its episodes'
views in this canonical order, and the loader fills a missing view with zeros + view mask 0.

Episode and time alignment
--------------------------
An `Episode` holds control-clock arrays of length `T_ctrl` (timestamps, state, actions,
masks, rewards) sampled at `control_hz`, and per-view video resampled to `video_fps` on the
same time origin: video frame k is at `t0 + k / video_fps`, control step j at `t0 + j / control_hz`.
Video is trimmed to `T_vid = 4n + 1` frames. The causal Wan VAE maps frame 0 alone to latent 0
and frames 4i-3..4i to latent i (i >= 1), so latent i "ends" at video frame 4i;
`latent_step[i]` is the control step at (or just before) that frame's time. With the
worked example of docs/design.md ("Time geometry and latent encoding": 30 Hz control, 20 fps video)
`latent_step[i] = 6 i`:
the action chunk that follows the current latent i starts at step 6 i, and each future
latent frame spans 6 actions.

Subtask segments are half-open control-step ranges [start, end) with a progress breakpoint
(the task progress reached when the segment succeeds, in [0, 1]) and a success flag.
"""

from __future__ import annotations

import dataclasses
import zlib
from dataclasses import dataclass, field
from typing import Any

import numpy as np

from tau0_jax.base.fields import SOURCES

SCHEMA_VERSION = 1

# (slot name, width) in vector order.
SLOTS: tuple[tuple[str, int], ...] = (
    ("left_ee_pos", 3),
    ("left_ee_quat", 4),
    ("left_gripper", 1),
    ("right_ee_pos", 3),
    ("right_ee_quat", 4),
    ("right_gripper", 1),
    ("left_joints", 7),
    ("right_joints", 7),
    ("base", 3),
    ("head", 2),
    ("waist", 2),
)
SLOT_WIDTH: dict[str, int] = dict(SLOTS)
SLOT_OFFSET: dict[str, int] = {}
_off = 0
for _name, _w in SLOTS:
    SLOT_OFFSET[_name] = _off
    _off += _w
ACTION_DIM = STATE_DIM = _off  # 37
del _off, _name, _w

DIM_NAMES: tuple[str, ...] = tuple(f"{name}[{i}]" for name, w in SLOTS for i in range(w))

VIEW_NAMES: tuple[str, ...] = ("head", "left_wrist", "right_wrist", "ego", "side")

OUTCOMES = ("success", "failure", "unknown")


ACTION_KINDS = ("absolute", "delta")
DECLARED_ID_BASE = 1000  # ids of embodiments declared in topic maps start here (built-ins: 0..)


@dataclass(frozen=True)
class EmbodimentSpec:
    """Which dims of the unified vector an embodiment provides: slot -> number of leading dims."""

    name: str
    slots: dict[str, int]
    description: str = ""
    # "absolute": pose/joint actions are commanded targets; "delta": per-step commanded change
    # of the end-effector position (the gripper command is absolute either way).
    action_kind: str = "absolute"
    units: dict[str, str] = field(default_factory=dict)  # slot -> unit, as declared (documentation)
    id: int | None = None  # stable integer id; None: built in (its EMBODIMENT_SPECS index) or derived

    def mask(self) -> np.ndarray:
        """[ACTION_DIM] float32: 1 on the dims this embodiment fills."""
        m = np.zeros(ACTION_DIM, np.float32)
        for slot, n in self.slots.items():
            m[SLOT_OFFSET[slot] : SLOT_OFFSET[slot] + n] = 1.0
        return m

    def to_json(self) -> dict:
        return {
            "name": self.name,
            "id": embodiment_id(self.name) if self.name in EMBODIMENT else self.id,
            "slots": dict(self.slots),
            "action_kind": self.action_kind,
            "units": dict(self.units),
            "description": self.description,
        }

    @classmethod
    def from_json(cls, d: dict, where: str = "embodiment") -> EmbodimentSpec:
        """A declared embodiment ({name, slots: {slot: n}, action_kind, units, description,
        id}); SchemaError naming the key for a bad one."""
        if not isinstance(d, dict) or not isinstance(d.get("name"), str) or not d["name"]:
            raise SchemaError(f"{where}: an embodiment declaration needs a 'name'")
        known = {"name", "id", "slots", "action_kind", "units", "description"}
        if set(d) - known:
            raise SchemaError(f"{where}: unknown embodiment keys {sorted(set(d) - known)} (known: {sorted(known)})")
        slots = d.get("slots")
        if not isinstance(slots, dict):
            raise SchemaError(f"{where}: embodiment {d['name']!r} needs 'slots': {{slot: number of dims}}")
        for slot, n in slots.items():
            if slot not in SLOT_WIDTH:
                raise SchemaError(
                    f"{where}: embodiment {d['name']!r}: unknown slot {slot!r}; known: {list(SLOT_WIDTH)}"
                )
            if isinstance(n, bool) or not isinstance(n, int) or not 0 < n <= SLOT_WIDTH[slot]:
                raise SchemaError(
                    f"{where}: embodiment {d['name']!r}: slot {slot!r} takes 1..{SLOT_WIDTH[slot]} dims, got {n!r}"
                )
        kind = d.get("action_kind", "absolute")
        if kind not in ACTION_KINDS:
            raise SchemaError(f"{where}: embodiment {d['name']!r}: action_kind {kind!r} not in {ACTION_KINDS}")
        units = d.get("units", {}) or {}
        if not isinstance(units, dict) or any(u not in slots for u in units):
            raise SchemaError(f"{where}: embodiment {d['name']!r}: 'units' must map its slots to unit strings")
        ident = d.get("id")
        if ident is not None and (isinstance(ident, bool) or not isinstance(ident, int) or ident < DECLARED_ID_BASE):
            raise SchemaError(f"{where}: embodiment {d['name']!r}: id must be an integer >= {DECLARED_ID_BASE}")
        return cls(
            d["name"],
            {k: int(v) for k, v in slots.items()},
            str(d.get("description", "")),
            kind,
            {k: str(v) for k, v in units.items()},
            ident,
        )


_ARM = {"ee_pos": 3, "ee_quat": 4, "gripper": 1}


def _arms(sides=("left", "right"), joints: int | None = 7) -> dict[str, int]:
    out = {}
    for s in sides:
        out.update({f"{s}_{k}": v for k, v in _ARM.items()})
        if joints:
            out[f"{s}_joints"] = joints
    return out


EMBODIMENT_SPECS: tuple[EmbodimentSpec, ...] = (
    EmbodimentSpec(
        "agibot_g01",
        {**_arms(), "head": 2, "waist": 2},
        "AGIBOT G01 humanoid: two 7-DoF arms with grippers, 2-DoF head and waist",
    ),
    EmbodimentSpec("arx", _arms(joints=6), "ARX dual 6-DoF arms with parallel grippers"),
    EmbodimentSpec("franka_dual", _arms(), "two Franka Panda 7-DoF arms with Franka hands"),
    EmbodimentSpec(
        "umi", _arms(("left",), joints=None), "UMI hand-held gripper: end-effector pose (SLAM) and gripper width only"
    ),
    EmbodimentSpec("human", {}, "egocentric human video: no state or action"),
    EmbodimentSpec(
        "synthetic",
        {"left_ee_pos": 2, "left_gripper": 1},
        "procedural 2-D table scenes of data_pipeline.synthetic (clearly synthetic)",
        action_kind="delta",
    ),
    EmbodimentSpec(
        "metaworld_sawyer",
        {"left_ee_pos": 3, "left_gripper": 1},
        "Meta-World's simulated Sawyer (MuJoCo, tau0_jax.sim): hand position + gripper opening",
        action_kind="delta",
    ),
)
EMBODIMENTS: tuple[str, ...] = tuple(e.name for e in EMBODIMENT_SPECS)  # the built-in ones
# Every embodiment this process knows: the built-ins, then those declared in topic maps and
# registered (`register_embodiment`) by ingest, by opening a shard set or by loading a
# checkpoint (each carries its embodiment table). name -> spec / stable id.
EMBODIMENT: dict[str, EmbodimentSpec] = {e.name: e for e in EMBODIMENT_SPECS}
EMBODIMENT_ID: dict[str, int] = {name: i for i, name in enumerate(EMBODIMENTS)}


class SchemaError(ValueError):
    """An episode that violates the schema; the message names the episode and the field."""


def embodiment_spec(name: str) -> EmbodimentSpec:
    if name not in EMBODIMENT:
        raise SchemaError(
            f"unknown embodiment {name!r}; known: {', '.join(EMBODIMENT)} (declare a new one in its topic map)"
        )
    return EMBODIMENT[name]


def embodiment_id(name: str) -> int:
    embodiment_spec(name)
    return EMBODIMENT_ID[name]


def _derived_id(name: str) -> int:
    """A declared embodiment's id when the declaration gives none: stable across runs and
    machines (crc32 of the name), in [DECLARED_ID_BASE, DECLARED_ID_BASE + 10^6)."""
    return DECLARED_ID_BASE + zlib.crc32(name.encode()) % 1_000_000


def register_embodiment(spec: EmbodimentSpec, where: str = "") -> EmbodimentSpec:
    """Make a declared embodiment known to this process (idempotent). SchemaError when the
    name is built in with other slots, already declared differently, or its id is taken."""
    at = f"{where}: " if where else ""
    ident = spec.id if spec.id is not None else _derived_id(spec.name)
    spec = dataclasses.replace(spec, id=ident)
    known = EMBODIMENT.get(spec.name)
    if known is not None:
        if spec.name in EMBODIMENTS:
            if dict(known.slots) != dict(spec.slots) or known.action_kind != spec.action_kind:
                raise SchemaError(
                    f"{at}embodiment {spec.name!r} is built in with slots {known.slots} ({known.action_kind}); "
                    f"a declaration may not change it: declare a new name"
                )
            return known
        if (known.slots, known.action_kind, known.id) != (spec.slots, spec.action_kind, spec.id):
            raise SchemaError(
                f"{at}embodiment {spec.name!r} is declared twice, differently: {known.to_json()} vs {spec.to_json()}"
            )
        return known
    taken = [n for n, i in EMBODIMENT_ID.items() if i == ident]
    if taken:
        raise SchemaError(f"{at}embodiment {spec.name!r}: id {ident} is already {taken[0]!r}; give it another id")
    EMBODIMENT[spec.name] = spec
    EMBODIMENT_ID[spec.name] = ident
    return spec


def embodiment_table(names) -> dict[str, dict]:
    """The table a shard set / checkpoint records: name -> {id, slots, action_kind, units, description}."""
    return {n: embodiment_spec(n).to_json() for n in sorted(set(names))}


def register_table(table: dict | None, where: str = "") -> None:
    """Register the declared embodiments of a recorded table (built-ins are checked to agree)."""
    for name, d in (table or {}).items():
        d = dict(d)
        ident = d.pop("id", None)
        spec = EmbodimentSpec.from_json({**d, "name": name, **({} if name in EMBODIMENTS else {"id": ident})}, where)
        if name in EMBODIMENTS and ident is not None and ident != EMBODIMENT_ID[name]:
            raise SchemaError(f"{where}: embodiment {name!r} has id {ident} here but {EMBODIMENT_ID[name]} built in")
        register_embodiment(spec, where)


def slot_slice(slot: str, n: int | None = None) -> slice:
    """The vector slice of `slot` (its first `n` dims when given)."""
    if slot not in SLOT_OFFSET:
        raise SchemaError(f"unknown slot {slot!r}; known: {', '.join(SLOT_WIDTH)}")
    n = SLOT_WIDTH[slot] if n is None else n
    if not 0 < n <= SLOT_WIDTH[slot]:
        raise SchemaError(f"slot {slot!r} has {SLOT_WIDTH[slot]} dims, asked for {n}")
    return slice(SLOT_OFFSET[slot], SLOT_OFFSET[slot] + n)


def canonical_quat(q: np.ndarray) -> np.ndarray:
    """[..., 4] (x, y, z, w) unit quaternions with w >= 0."""
    q = np.asarray(q, np.float64)
    q = q / np.maximum(np.linalg.norm(q, axis=-1, keepdims=True), 1e-12)
    return np.where(q[..., 3:4] < 0, -q, q)


@dataclass
class Segment:
    """A subtask segment: control steps [start, end), progress breakpoint reached at its end."""

    name: str
    start: int
    end: int
    progress: float
    success: bool = True

    def to_json(self) -> dict:
        return dataclasses.asdict(self)

    @classmethod
    def from_json(cls, d: dict) -> Segment:
        return cls(str(d["name"]), int(d["start"]), int(d["end"]), float(d["progress"]), bool(d.get("success", True)))


@dataclass
class Episode:
    """One episode, before (`frames`) or after (`latents`) encoding. Shapes:

    timestamps [T_ctrl] float64 seconds from the episode start, on the control clock;
    state, state_mask, actions, action_mask [T_ctrl, 37] float32;
    rewards, reward_mask [T_ctrl] float32 (filled by data_pipeline.labels at build time);
    frames: view -> [T_vid, H, W, 3] uint8 (T_vid = 4n + 1, at video_fps);
    latents: view -> [T_lat, h, w, z] float32 with T_lat = 1 + (T_vid - 1) // 4;
    latent_step [T_lat] int32: control step aligned with the last video frame of each latent
    (derived from the clocks; kept for the whole episode when only a latent range is read).
    """

    episode_id: str
    source: str
    embodiment: str
    control_hz: float
    video_fps: float
    timestamps: np.ndarray
    state: np.ndarray
    state_mask: np.ndarray
    actions: np.ndarray
    action_mask: np.ndarray
    views: tuple[str, ...]
    instruction: str = ""
    segments: list[Segment] = field(default_factory=list)
    outcome: str = "unknown"
    frames: dict[str, np.ndarray] | None = None
    latents: dict[str, np.ndarray] | None = None
    rewards: np.ndarray | None = None
    reward_mask: np.ndarray | None = None
    text_id: str = ""
    origin: str = ""  # the raw file this episode came from
    meta: dict[str, Any] = field(default_factory=dict)
    latent_step: np.ndarray | None = None  # [T_lat] int32, derived from the clocks when None

    def __post_init__(self):
        if self.latent_step is not None:
            return
        if self.frames:
            n_lat = 1 + (next(iter(self.frames.values())).shape[0] - 1) // 4
        elif self.latents:
            n_lat = next(iter(self.latents.values())).shape[0]
        else:
            return  # neither video nor latents yet: nothing to align
        self.latent_step = latent_steps(n_lat, self.control_hz, self.video_fps, self.num_steps)

    @property
    def num_steps(self) -> int:
        return int(self.timestamps.shape[0])

    @property
    def num_latents(self) -> int:
        """Latent frames of the whole episode (also when only a latent range was read)."""
        return 0 if self.latent_step is None else int(self.latent_step.shape[0])

    @property
    def num_frames(self) -> int:
        if self.frames:
            return int(next(iter(self.frames.values())).shape[0])
        return 1 + 4 * (self.num_latents - 1) if self.num_latents else 0

    @property
    def duration_s(self) -> float:
        return self.num_steps / self.control_hz

    def view_stack(self, view_names: tuple[str, ...]) -> tuple[np.ndarray, np.ndarray]:
        """Latents in the given view order: ([T_lat, V, h, w, z], view_mask [V]); zeros where missing."""
        if not self.latents:
            raise SchemaError(f"episode {self.episode_id}: has no latents (not encoded)")
        ref = next(iter(self.latents.values()))
        out = np.zeros((ref.shape[0], len(view_names)) + ref.shape[1:], np.float32)
        mask = np.zeros(len(view_names), np.float32)
        for i, v in enumerate(view_names):
            if v in self.latents:
                out[:, i] = self.latents[v]
                mask[i] = 1.0
        return out, mask

    def validate(self) -> None:
        """Raise SchemaError naming the episode and field on any inconsistency."""
        eid = self.episode_id
        if self.source not in SOURCES:
            raise SchemaError(f"episode {eid}: source {self.source!r} not in {SOURCES}")
        embodiment_spec(self.embodiment)
        if self.outcome not in OUTCOMES:
            raise SchemaError(f"episode {eid}: outcome {self.outcome!r} not in {OUTCOMES}")
        T = self.num_steps
        for name, shape in (
            ("state", (T, STATE_DIM)),
            ("state_mask", (T, STATE_DIM)),
            ("actions", (T, ACTION_DIM)),
            ("action_mask", (T, ACTION_DIM)),
        ):
            got = tuple(np.shape(getattr(self, name)))
            if got != shape:
                raise SchemaError(f"episode {eid}: {name} has shape {got}, expected {shape}")
        for name in ("rewards", "reward_mask"):
            arr = getattr(self, name)
            if arr is not None and tuple(arr.shape) != (T,):
                raise SchemaError(f"episode {eid}: {name} has shape {arr.shape}, expected ({T},)")
        for v in self.views:
            if v not in VIEW_NAMES:
                raise SchemaError(f"episode {eid}: view {v!r} not in {VIEW_NAMES}")
        if self.frames is not None:
            if set(self.frames) != set(self.views):
                raise SchemaError(f"episode {eid}: frames views {sorted(self.frames)} != views {self.views}")
            lengths = {v: f.shape[0] for v, f in self.frames.items()}
            for v, f in self.frames.items():
                if f.ndim != 4 or f.shape[-1] != 3 or f.dtype != np.uint8:
                    raise SchemaError(f"episode {eid}: frames[{v}] must be uint8 [T, H, W, 3], got {f.dtype} {f.shape}")
            if len(set(lengths.values())) > 1 or (next(iter(lengths.values()), 1) - 1) % 4:
                raise SchemaError(f"episode {eid}: frame counts {lengths} must be equal and 4n+1")
        if self.latents is not None:
            shapes = {v: l.shape for v, l in self.latents.items()}
            if set(self.latents) != set(self.views):
                raise SchemaError(f"episode {eid}: latents views {sorted(self.latents)} != views {self.views}")
            if len(set(shapes.values())) > 1:
                raise SchemaError(f"episode {eid}: latent shapes differ across views: {shapes}")
        for s in self.segments:
            if not (0 <= s.start < s.end <= T):
                raise SchemaError(f"episode {eid}: segment {s.name!r} [{s.start}, {s.end}) outside [0, {T})")
        if self.latent_step is not None and self.latent_step.size:
            last = self.latent_step[-1]
            if last >= T:
                raise SchemaError(f"episode {eid}: video ends at control step {last} but there are only {T} steps")


def latent_steps(num_latents: int, control_hz: float, video_fps: float, num_steps: int) -> np.ndarray:
    """[T_lat] int32: control step j = floor(4 i * control_hz / video_fps) of latent i's last frame."""
    i = np.arange(num_latents)
    return np.floor(4 * i * control_hz / video_fps + 1e-6).astype(np.int32)


def empty_vector(num_steps: int) -> tuple[np.ndarray, np.ndarray]:
    """Zero values and zero mask, [T, 37] float32 each."""
    return np.zeros((num_steps, ACTION_DIM), np.float32), np.zeros((num_steps, ACTION_DIM), np.float32)
