"""One Meta-World task as a robot of embodiment `metaworld_sawyer` (tau0_jax.base.schema).

    sim = MetaWorldSim("push-v3", cameras={"head": "corner", "left_wrist": "gripperPOV"})
    step = sim.reset(seed=3)               # the layout (object and goal positions) of seed 3
    images = sim.render()                  # {"head": uint8 [64, 64, 3], "left_wrist": ...}
    step = sim.step(robot_action)          # [dx, dy, dz (m), gripper opening command in [0, 1]]
    step.state, step.success               # [x, y, z (m), gripper opening in [0, 1]], info["success"]
    snap = sim.snapshot()                  # the exact simulator state now (a small immutable object)
    ...                                    # step ahead: try a candidate chunk of actions
    sim.restore(snap)                      # back to `snap`: the same actions replay bit for bit
    sim.close()

Robot state and action (`metaworld_sawyer`: `left_ee_pos` (3) + `left_gripper` (1), the
robot's own order of tau0_jax.policy.robot)

| robot vector | Meta-World | robot = f(Meta-World) |
|---|---|---|
| state[0:3] hand x, y, z [m] | obs[0:3] end-effector position, world frame | identity |
| state[3] gripper opening, 0 closed | obs[3] finger distance / 0.1 m in [0, 1] | identity |
| action[0:3] hand delta [m / step] | action[0:3] in [-1, 1]; the mocap moves 0.01 m per unit | 0.01 · clip(a, -1, 1) |
| action[3] opening command [0, 1] | action[3] grip effort in [-1, 1], +1 closes | (1 − effort) / 2 |

So 1 commands "open", 0 "close" and 0.5 "no force" (Meta-World's scripted experts send
efforts 0 / 0.6 / 1 / −1). Robot deltas beyond ±0.01 m per step are clipped, as Meta-World
clips its actions. The world frame is Meta-World's (the robot base near the origin).

Clocks: one `step` is one control step of a nominal `control_hz` (default 20 Hz; Meta-World
itself simulates 5 × 2.5 ms = 12.5 ms per step, the clock here is what logs and policies see).
Cameras render only when asked; `frame_due(t)` says whether step t is on the video clock
(every `render_every` control steps, default 2 -> 10 fps).

Cameras: every camera is rendered from ONE `mujoco.Renderer` on the one simulator, with
shadows, reflections and multisampling off and the offscreen buffer at the image size
(about 20× faster than MuJoCo's defaults with software OpenGL). A camera whose image "up"
points down in the world (Meta-World's `corner*` cameras) is turned by 180° so the table is
at the bottom. Suggested camera -> view (schema.VIEW_NAMES) mapping, `DEFAULT_CAMERAS` first:

| view | camera | sees |
|---|---|---|
| head | corner | the table, robot and goal from the front corner |
| left_wrist | gripperPOV | the gripper's own camera (moves with the hand) |
| side | corner2 | the table from the other corner |

Snapshots: `snapshot()` copies MuJoCo's integration state (`mj_getState` with
`mjSTATE_INTEGRATION`: time, qpos, qvel, act, the warm-start accelerations, ctrl, applied
forces, the mocap pose, ...) and the Python-side state that Meta-World's `step` reads and
writes (its step counter, the previous observation it frame-stacks, the last stable
observation, the simulation-exception flag) plus this wrapper's last `SimStep`. `restore`
writes them back and re-runs `mj_forward`, so that observations, rewards, successes and
rendered frames after a restore equal those of the first pass exactly. Meta-World's own
`get_env_state` (qpos and qvel only) misses the mocap and the warm start and does not replay.
A snapshot belongs to one layout: it restores into a simulator of the same task reset to the
same seed (the layout lives in the MuJoCo model and in the env's Python attributes, which
a snapshot does not copy).

Goals: most tasks mark the goal with a small site named "goal" (a 0.02 m sphere: 2-4 px at
64×64). `goal_visibility` projects the goal (obs[36:39]) with each camera's matrix and counts,
in one segmentation render per camera, the pixels of the marker and of the task's object
(`object_body`); the target is the marker, or the object where a task has no goal site.
`Region` says how those pixels fall on the latent grid (the rule: a latent cell at least
half covered), `visibility_table` measures it over layouts and marker sizes (`tau0
sim-demos --set check=visibility`). `goal_marker_size` enlarges the marker (a site: no physics)
for policies that must see it.
"""

from __future__ import annotations

import copy
import dataclasses
import functools
import os
import pickle
from typing import Any

import mujoco
import numpy as np
from metaworld.env_dict import ALL_V3_ENVIRONMENTS, ML1_ARGS_KWARGS
from metaworld.types import Task

from tau0_jax.base.schema import VIEW_NAMES

__all__ = [
    "ACTION_SCALE",
    "CONTROL_HZ",
    "DEFAULT_CAMERAS",
    "EMBODIMENT",
    "IMAGE_SIZE",
    "LATENT_CELL",
    "MAX_STEPS",
    "RENDER_EVERY",
    "TASKS",
    "GoalView",
    "MetaWorldSim",
    "Region",
    "SimSnapshot",
    "SimStep",
    "check_tasks",
    "env_to_robot_action",
    "format_visibility",
    "goal_visibility",
    "instruction_of",
    "object_body",
    "parse_cameras",
    "project",
    "rendering_available",
    "robot_state_of",
    "robot_to_env_action",
    "visibility_table",
]

EMBODIMENT = "metaworld_sawyer"
CONTROL_HZ = 20.0
RENDER_EVERY = 2
IMAGE_SIZE = 64
MAX_STEPS = 150
ACTION_SCALE = 0.01  # metres per step of a unit Meta-World action (SawyerXYZEnv.action_scale)
DEFAULT_CAMERAS: dict[str, str] = {"head": "corner", "left_wrist": "gripperPOV"}
TASKS: tuple[str, ...] = tuple(ALL_V3_ENVIRONMENTS)

_INSTRUCTIONS = {
    "reach-v3": "reach the red goal point with the gripper",
    "reach-wall-v3": "reach the goal point behind the wall",
    "push-v3": "push the puck to the green goal",
    "push-wall-v3": "push the puck around the wall to the goal",
    "push-back-v3": "pull the puck back to the goal",
    "pick-place-v3": "pick up the puck and place it at the blue goal",
    "drawer-open-v3": "open the drawer",
    "drawer-close-v3": "close the drawer",
    "door-open-v3": "open the door",
    "door-close-v3": "close the door",
    "button-press-topdown-v3": "press the button from the top",
    "button-press-v3": "press the button",
    "window-open-v3": "slide the window open",
    "window-close-v3": "slide the window closed",
    "peg-insert-side-v3": "insert the peg into the hole from the side",
}


def instruction_of(task: str) -> str:
    """The language instruction of a task (a fixed sentence; Meta-World has none of its own)."""
    return _INSTRUCTIONS.get(task, task.removesuffix("-v3").replace("-", " "))


# ----------------------------------------------------------------------------------------
# The metaworld_sawyer state/action mapping (table in the module docstring)
# ----------------------------------------------------------------------------------------


def robot_state_of(obs: np.ndarray) -> np.ndarray:
    """Meta-World observation [39] -> robot state [x, y, z, opening] float32."""
    return np.asarray(obs[:4], np.float32).copy()


def env_to_robot_action(action: np.ndarray) -> np.ndarray:
    """Meta-World action [..., 4] (dx, dy, dz, effort in [-1, 1]) -> robot action [..., 4]
    (hand delta [m], gripper opening command in [0, 1])."""
    a = np.clip(np.asarray(action, np.float64), -1.0, 1.0)
    out = np.empty_like(a)
    out[..., :3] = a[..., :3] * ACTION_SCALE
    out[..., 3] = (1.0 - a[..., 3]) / 2.0
    return out.astype(np.float32)


def robot_to_env_action(action: np.ndarray) -> np.ndarray:
    """Robot action [..., 4] -> Meta-World action [..., 4] in [-1, 1] (the inverse, clipped)."""
    r = np.asarray(action, np.float64)
    if r.shape[-1] != 4:
        raise ValueError(f"a {EMBODIMENT} action has 4 dims (dx, dy, dz, gripper), got shape {r.shape}")
    if not np.isfinite(r).all():
        raise ValueError(f"{EMBODIMENT} action is not finite: {r.tolist()}")
    out = np.empty_like(r)
    out[..., :3] = r[..., :3] / ACTION_SCALE
    out[..., 3] = 1.0 - 2.0 * r[..., 3]
    return np.clip(out, -1.0, 1.0).astype(np.float32)


def check_tasks(tasks) -> None:
    """Unknown task names are one error naming them (before any simulator starts)."""
    bad = [t for t in tasks if t not in ALL_V3_ENVIRONMENTS]
    if bad or not tasks:
        raise ValueError(f"unknown Meta-World task(s) {bad or '(none given)'}; tasks: {', '.join(TASKS)}")


def parse_cameras(spec: str | dict[str, str] | None) -> dict[str, str]:
    """`"head=corner,left_wrist=gripperPOV"` (or a dict) -> {view: camera}, views checked."""
    if spec is None:
        return dict(DEFAULT_CAMERAS)
    if isinstance(spec, str):
        pairs = [p.split("=", 1) for p in spec.split(",") if p.strip()]
        if any(len(p) != 2 for p in pairs):
            raise ValueError(f"cameras {spec!r}: expected VIEW=CAMERA[,VIEW=CAMERA...], e.g. head=corner")
        spec = {v.strip(): c.strip() for v, c in pairs}
    bad = [v for v in spec if v not in VIEW_NAMES]
    if bad or not spec:
        raise ValueError(f"cameras {spec}: view names must be from {VIEW_NAMES} (at least one)")
    return dict(spec)


# ----------------------------------------------------------------------------------------
# Rendering and projection
# ----------------------------------------------------------------------------------------


@functools.cache
def rendering_available() -> tuple[bool, str]:
    """(True, backend) when MuJoCo renders offscreen here, else (False, the reason). Renders
    one 16×16 frame of an empty model (once per process)."""
    backend = f"MUJOCO_GL={os.environ.get('MUJOCO_GL', '')!r}"
    try:
        empty = mujoco.MjModel.from_xml_string("<mujoco/>")  # pyright: ignore[reportAttributeAccessIssue] - no stubs
        r = mujoco.Renderer(empty, 16, 16)
        try:
            r.render()
        finally:
            r.close()
    except Exception as e:  # noqa: BLE001 - the GL backends raise many types (FatalError, NullFunctionError, ...)
        return False, (
            f"{backend}: MuJoCo cannot render offscreen ({type(e).__name__}: {e}); MuJoCo reads MUJOCO_GL when it "
            "is first imported: set MUJOCO_GL=egl (or osmesa) in the environment"
        )
    return True, backend


def _camera_id(model, camera: str) -> int:
    try:
        return int(model.camera(camera).id)
    except KeyError:
        names = [model.camera(i).name for i in range(model.ncam)]
        raise ValueError(f"no camera {camera!r} in this Meta-World model; cameras: {names}") from None


def _upside_down(data, cid: int) -> bool:
    """The camera's image-up axis (column 1 of cam_xmat) points down in the world."""
    return bool(data.cam_xmat[cid].reshape(3, 3)[2, 1] < 0)


def project(model, data, camera: str, points, width: int, height: int) -> tuple[np.ndarray, np.ndarray]:
    """World points [N, 3] -> (pixel (col, row) [N, 2] float in the image `MetaWorldSim.render`
    returns, with the 180° turn of upside-down cameras; depth [N] along the view axis, > 0
    in front of the camera). Pinhole model of MuJoCo's camera: vertical field of view
    `cam_fovy`, square pixels, principal point at the image centre."""
    cid = _camera_id(model, camera)
    p = np.atleast_2d(np.asarray(points, np.float64))
    rot = data.cam_xmat[cid].reshape(3, 3)  # columns: camera x (right), y (up), z (backwards)
    cam = (p - data.cam_xpos[cid]) @ rot
    depth = -cam[:, 2]
    f = 0.5 * height / np.tan(np.deg2rad(model.cam_fovy[cid]) / 2)
    with np.errstate(divide="ignore", invalid="ignore"):
        col = width / 2 + f * cam[:, 0] / depth
        row = height / 2 - f * cam[:, 1] / depth
    if _upside_down(data, cid):
        col, row = width - col, height - row
    return np.stack([col, row], -1), depth


# ----------------------------------------------------------------------------------------
# The simulator
# ----------------------------------------------------------------------------------------


@dataclasses.dataclass
class SimStep:
    """The simulator after a reset or a step."""

    t: int  # control steps taken
    state: np.ndarray  # robot state [4]
    obs: np.ndarray  # Meta-World's full observation [39] (privileged: object and goal positions)
    success: bool  # info["success"] of the last step (False after a reset)
    reward: float = 0.0
    info: dict[str, Any] = dataclasses.field(default_factory=dict)
    env_action: np.ndarray | None = None  # the Meta-World action applied ([4], clipped)


# MuJoCo's integration state: everything mj_step reads (time, qpos, qvel, act, warm start,
# ctrl, applied forces, equality flags, mocap pose, userdata, plugin state)
_STATE_SPEC = mujoco.mjtState.mjSTATE_INTEGRATION  # pyright: ignore[reportAttributeAccessIssue] - C enums, no stubs


def _get_physics(model, data) -> np.ndarray:
    """MjData's integration state as a read-only float64 vector [mj_stateSize]."""
    out = np.empty(mujoco.mj_stateSize(model, _STATE_SPEC), np.float64)  # pyright: ignore[reportAttributeAccessIssue]
    mujoco.mj_getState(model, data, out, _STATE_SPEC)  # pyright: ignore[reportAttributeAccessIssue]
    out.flags.writeable = False
    return out


def _set_physics(model, data, physics: np.ndarray) -> None:
    """Write an integration state back and recompute what derives from it (mj_forward:
    positions, contacts, cameras), as Meta-World's `step` leaves MjData after each step.

    mj_forward's constraint solver starts from the warm-start accelerations and overwrites
    them with its solution, which differs from the saved one by rounding (~1e-14); the next
    mj_step would start from that and drift. So the state is written again after the
    forward pass: the derived quantities stay, the warm start is the saved one."""
    size = mujoco.mj_stateSize(model, _STATE_SPEC)  # pyright: ignore[reportAttributeAccessIssue]
    if physics.shape != (size,):
        raise ValueError(f"snapshot physics has shape {physics.shape}, this model's integration state is ({size},)")
    state = np.array(physics)
    mujoco.mj_setState(model, data, state, _STATE_SPEC)  # pyright: ignore[reportAttributeAccessIssue]
    mujoco.mj_forward(model, data)  # pyright: ignore[reportAttributeAccessIssue]
    mujoco.mj_setState(model, data, state, _STATE_SPEC)  # pyright: ignore[reportAttributeAccessIssue]


def _frozen(a) -> np.ndarray | None:
    """A read-only float64 copy of `a` (None stays None)."""
    if a is None:
        return None
    out = np.array(a, np.float64)
    out.flags.writeable = False
    return out


@dataclasses.dataclass(frozen=True)
class SimSnapshot:
    """The exact state of a `MetaWorldSim` between two steps (`MetaWorldSim.snapshot`).

    Every array is a read-only copy; `MetaWorldSim.restore` copies again, so one snapshot
    can be restored any number of times. The layout (object and goal positions, in the MuJoCo
    model and the env's attributes) is not copied: `task` and `seed` name it, and `restore`
    refuses a simulator on another task or layout."""

    task: str
    seed: int
    physics: np.ndarray  # mj_getState(mjSTATE_INTEGRATION) [mj_stateSize]: time, qpos, qvel, act, ...
    path_length: int  # env.curr_path_length: Meta-World's step counter (it refuses steps past max_path_length)
    prev_obs: np.ndarray  # env._prev_obs [18]: the observation that the next one frame-stacks
    last_stable_obs: np.ndarray | None  # env._last_stable_obs [39]: returned again after a simulation exception
    saw_sim_exception: bool  # env._did_see_sim_exception
    last: SimStep  # the wrapper's last step (t, obs, success, reward, info, env_action)


class MetaWorldSim:
    """One Meta-World task with fixed-seed layouts, an episode cap and a shared renderer."""

    def __init__(
        self,
        task: str,
        *,
        cameras: dict[str, str] | str | None = None,
        image_size: int = IMAGE_SIZE,
        control_hz: float = CONTROL_HZ,
        render_every: int = RENDER_EVERY,
        max_steps: int = MAX_STEPS,
        goal_marker_size: float | None = None,
    ):
        if task not in ALL_V3_ENVIRONMENTS:
            raise ValueError(f"unknown Meta-World task {task!r}; tasks: {', '.join(TASKS)}")
        if render_every < 1 or max_steps < 1 or image_size < 8 or control_hz <= 0:
            raise ValueError(
                f"render_every={render_every}, max_steps={max_steps} must be >= 1, image_size={image_size} >= 8, "
                f"control_hz={control_hz} > 0"
            )
        self.task = task
        self.cameras = parse_cameras(cameras)
        self.image_size, self.control_hz, self.render_every = int(image_size), float(control_hz), int(render_every)
        self.max_steps = int(max_steps)
        self.instruction = instruction_of(task)
        self.env = ALL_V3_ENVIRONMENTS[task]()  # no render_mode: this class renders (one renderer)
        if self.env.max_path_length < self.max_steps:
            raise ValueError(f"max_steps={max_steps} exceeds Meta-World's max_path_length {self.env.max_path_length}")
        model = self.env.model
        for cam in self.cameras.values():
            _camera_id(model, cam)
        try:
            self._goal_site = int(model.site("goal").id)
        except KeyError:
            self._goal_site = -1  # a task without a goal marker: goal_visibility counts its object
        if goal_marker_size is not None and self._goal_site >= 0:
            model.site_size[self._goal_site, 0] = goal_marker_size
        self._renderer = None
        self.last: SimStep | None = None
        self.seed: int | None = None

    # -- episodes --------------------------------------------------------------------------
    def _task_of_seed(self, seed: int) -> Task:
        """The Meta-World task (object/goal layout) drawn from `seed`, as metaworld.MT1 draws
        its 50 tasks but for one seed (seconds faster than building MT1)."""
        env = self.env
        kwargs = dict(ML1_ARGS_KWARGS[self.task]["kwargs"])
        kwargs.pop("task_id", None)
        env._set_task_inner(**kwargs)
        env._freeze_rand_vec, env.seeded_rand_vec = False, True
        env._set_task_called = True
        env.seed(int(seed))
        env.reset()
        rand_vec = np.array(env._last_rand_vec)
        kwargs.update(rand_vec=rand_vec, env_cls=type(env), partially_observable=False)
        return Task(env_name=self.task, data=pickle.dumps(kwargs))

    def reset(self, seed: int) -> SimStep:
        """Start an episode on the layout of `seed` (deterministic: the same seed gives the
        same object and goal positions and the same simulation)."""
        self.env.set_task(self._task_of_seed(seed))
        self.env.seed(int(seed))
        obs, info = self.env.reset()
        self.seed = int(seed)
        self.last = SimStep(0, robot_state_of(obs), np.asarray(obs, np.float64), False, 0.0, dict(info))
        return self.last

    def step(self, robot_action) -> SimStep:
        """Apply one robot action [4] (see the module docstring) for one control step."""
        if self.last is None:
            raise RuntimeError(f"{self.task}: reset() before step()")
        if self.last.t >= self.max_steps:
            raise RuntimeError(f"{self.task}: the episode is over ({self.max_steps} steps, max_steps)")
        a = robot_to_env_action(robot_action)
        obs, reward, _, _, info = self.env.step(a)
        self.last = SimStep(
            self.last.t + 1,
            robot_state_of(obs),
            np.asarray(obs, np.float64),
            bool(info.get("success", False)),
            float(reward),
            dict(info),
            a,
        )
        return self.last

    @property
    def done(self) -> bool:
        return self.last is not None and self.last.t >= self.max_steps

    # -- snapshots -------------------------------------------------------------------------
    def snapshot(self) -> SimSnapshot:
        """The exact simulator state now: `restore` brings it back, and the same actions
        then give the same observations, rewards, successes and frames, bit for bit."""
        if self.last is None or self.seed is None:
            raise RuntimeError(f"{self.task}: reset() before snapshot()")
        env = self.env
        prev_obs = _frozen(env._prev_obs)
        assert prev_obs is not None  # set by every reset
        return SimSnapshot(
            task=self.task,
            seed=self.seed,
            physics=_get_physics(env.model, env.data),
            path_length=int(env.curr_path_length),
            prev_obs=prev_obs,
            last_stable_obs=_frozen(env._last_stable_obs),
            saw_sim_exception=bool(env._did_see_sim_exception),
            last=copy.deepcopy(self.last),
        )

    def restore(self, snapshot: SimSnapshot) -> SimStep:
        """Put the simulator back into `snapshot`'s state (taken by `snapshot()` on this or
        another simulator of the same task, reset to the same seed); returns the restored
        last step."""
        if snapshot.task != self.task or snapshot.seed != self.seed:
            raise ValueError(
                f"a snapshot of {snapshot.task} seed {snapshot.seed} cannot restore {self.task} seed {self.seed}: "
                f"reset({snapshot.seed}) on a {snapshot.task} simulator first (the layout is not in the snapshot)"
            )
        env = self.env
        _set_physics(env.model, env.data, snapshot.physics)
        env.curr_path_length = snapshot.path_length
        env._prev_obs = np.array(snapshot.prev_obs)
        env._last_stable_obs = None if snapshot.last_stable_obs is None else np.array(snapshot.last_stable_obs)
        env._did_see_sim_exception = snapshot.saw_sim_exception
        self.last = copy.deepcopy(snapshot.last)
        return self.last

    def frame_due(self, t: int) -> bool:
        """Step t is on the video clock (a frame every `render_every` control steps)."""
        return t % self.render_every == 0

    @property
    def video_fps(self) -> float:
        return self.control_hz / self.render_every

    @property
    def goal(self) -> np.ndarray:
        """The goal position [3] (world frame) of the current episode."""
        if self.last is None:
            raise RuntimeError(f"{self.task}: reset() first")
        return self.last.obs[36:39].copy()

    # -- rendering -------------------------------------------------------------------------
    def _get_renderer(self):
        if self._renderer is None:
            ok, why = rendering_available()
            if not ok:
                raise RuntimeError(f"cannot render Meta-World cameras: {why}")
            model, s = self.env.model, self.image_size
            model.vis.quality.shadowsize = 0  # a 4096² shadow map per light is most of the cost
            model.vis.quality.offsamples = 0
            model.vis.global_.offwidth = model.vis.global_.offheight = s
            self._renderer = mujoco.Renderer(model, s, s)
            flags = mujoco.mjtRndFlag  # pyright: ignore[reportAttributeAccessIssue] - C enums, no stubs
            self._renderer.scene.flags[flags.mjRND_SHADOW] = 0
            self._renderer.scene.flags[flags.mjRND_REFLECTION] = 0
        return self._renderer

    def render_camera(self, camera: str) -> np.ndarray:
        """One MuJoCo camera, uint8 [S, S, 3], upright."""
        r = self._get_renderer()
        cid = _camera_id(self.env.model, camera)
        r.update_scene(self.env.data, camera=cid)
        img = r.render()
        return np.ascontiguousarray(img[::-1, ::-1] if _upside_down(self.env.data, cid) else img)

    def render(self) -> dict[str, np.ndarray]:
        """Every configured camera of the current simulator state: {view: uint8 [S, S, 3]}."""
        return {view: self.render_camera(cam) for view, cam in self.cameras.items()}

    def close(self) -> None:
        if self._renderer is not None:
            self._renderer.close()
            self._renderer = None
        self.env.close()

    def __enter__(self):
        return self

    def __exit__(self, *exc):
        self.close()


# ----------------------------------------------------------------------------------------
# Is the goal visible?
# ----------------------------------------------------------------------------------------

LATENT_CELL = 16  # pixels per latent cell side: the benchmark's tiny VAE (16× spatial, 64 px -> 4×4 latents)
_GEOM = int(mujoco.mjtObj.mjOBJ_GEOM)  # pyright: ignore[reportAttributeAccessIssue] - C enums, no stubs
_SITE = int(mujoco.mjtObj.mjOBJ_SITE)  # pyright: ignore[reportAttributeAccessIssue]


@dataclasses.dataclass(frozen=True)
class Region:
    """Where one thing lies in one camera image, and how it falls on the latent grid: the
    image cut into aligned `cell` × `cell` pixel cells (the pixels one latent summarises)."""

    pixels: int  # pixels where it is the nearest surface
    centroid: tuple[float, float] | None  # (col, row) of those pixels (None: not seen)
    cell: int  # the cell side in pixels
    cell_pixels: int  # the most of its pixels inside one cell
    cells: int  # cells at least half covered by it

    @property
    def covers_cell(self) -> bool:
        """The rule: at least one latent cell is at least half this thing's pixels."""
        return self.cells > 0

    @classmethod
    def of(cls, mask: np.ndarray, cell: int) -> Region:
        h, w = mask.shape
        if cell < 1 or h % cell or w % cell:
            raise ValueError(f"latent cell {cell} px does not tile a {h}×{w} image")
        n = int(mask.sum())
        centroid = None
        if n:
            rows, cols = np.nonzero(mask)
            centroid = (float(cols.mean() + 0.5), float(rows.mean() + 0.5))
        per_cell = mask.reshape(h // cell, cell, w // cell, cell).sum((1, 3))
        return cls(n, centroid, cell, int(per_cell.max()), int((per_cell * 2 >= cell * cell).sum()))


@dataclasses.dataclass
class GoalView:
    """Where one camera sees the goal and the task's object."""

    view: str
    camera: str
    pixel: tuple[float, float]  # projected goal (col, row)
    depth: float  # metres in front of the camera (< 0: behind it)
    in_frame: bool  # the projection lies inside the image, in front of the camera
    marker: Region | None  # the goal marker (the "goal" site); None: the task has none
    object: Region  # the task's object: every geom of `object_body`
    object_body: str  # the body of the geom nearest Meta-World's object position obs[4:7]

    @property
    def target(self) -> Region:
        """What shows the goal: the marker, or the object for tasks without one."""
        return self.marker if self.marker is not None else self.object

    @property
    def target_name(self) -> str:
        return "goal marker" if self.marker is not None else f"object {self.object_body}"

    @property
    def marker_pixels(self) -> int:
        return 0 if self.marker is None else self.marker.pixels

    @property
    def marker_centroid(self) -> tuple[float, float] | None:
        return None if self.marker is None else self.marker.centroid

    @property
    def visible(self) -> bool:
        """The target renders (a marker also projects into the frame)."""
        return self.target.pixels > 0 and (self.marker is None or self.in_frame)


def object_body(sim: MetaWorldSim) -> int:
    """The body id of the task's object: the body of the geom nearest obs[4:7] (Meta-World's
    object position: the puck, the drawer handle, the button, the door handle, ...)."""
    if sim.last is None:
        raise RuntimeError(f"{sim.task}: reset() first")
    data = sim.env.data
    nearest = int(np.argmin(np.linalg.norm(data.geom_xpos - sim.last.obs[4:7], axis=1)))
    return int(sim.env.model.geom_bodyid[nearest])


def _segmentation(sim: MetaWorldSim, camera: str) -> np.ndarray:
    """MuJoCo's segmentation render of one camera: int32 [S, S, 2] (object id, object type)
    of the nearest surface per pixel, -1 for none, upright as `render_camera`."""
    r = sim._get_renderer()
    cid = _camera_id(sim.env.model, camera)
    r.update_scene(sim.env.data, camera=cid)
    r.enable_segmentation_rendering()
    try:
        seg = r.render()
    finally:
        r.disable_segmentation_rendering()
    return np.ascontiguousarray(seg[::-1, ::-1] if _upside_down(sim.env.data, cid) else seg)


def goal_visibility(sim: MetaWorldSim, cell: int = LATENT_CELL) -> dict[str, GoalView]:
    """For each configured camera of the current episode: the goal's projection, and the
    pixels of the goal marker (the "goal" site, when the task has one) and of the task's
    object (`object_body`), from one segmentation render per camera; `cell`: the latent
    cell side in pixels (`Region`)."""
    if sim.last is None:
        raise RuntimeError(f"{sim.task}: reset() first")
    model, data, s = sim.env.model, sim.env.data, sim.image_size
    body = object_body(sim)
    object_geoms = np.flatnonzero(model.geom_bodyid == body)
    out = {}
    for view, cam in sim.cameras.items():
        px, depth = project(model, data, cam, sim.goal[None], s, s)
        col, row = (float(v) for v in px[0])
        in_frame = bool(depth[0] > 0 and 0 <= col < s and 0 <= row < s)
        seg = _segmentation(sim, cam)
        ids, types = seg[..., 0], seg[..., 1]
        marker = None
        if sim._goal_site >= 0:
            marker = Region.of((types == _SITE) & (ids == sim._goal_site), cell)
        obj = Region.of((types == _GEOM) & np.isin(ids, object_geoms), cell)
        out[view] = GoalView(view, cam, (col, row), float(depth[0]), in_frame, marker, obj, model.body(body).name)
    return out


def visibility_table(
    tasks: list[str],
    cameras: dict[str, str] | str | None = None,
    marker_sizes: tuple[float | None, ...] = (None,),
    layouts: int = 5,
    seed: int = 0,
    cells: tuple[int, ...] = (4, LATENT_CELL),
    image_size: int = IMAGE_SIZE,
) -> list[dict[str, Any]]:
    """Rows of the goal-visibility check: per task, camera and goal-marker size (None:
    Meta-World's; one row for a task without a marker), the target (`GoalView.target`) and
    the object at reset on the layouts `seed`, `seed + 1`, ...: mean pixels, layouts where the
    goal projects into the frame, and per cell size the layouts where the target covers a
    latent cell (`Region.covers_cell`) and the most target pixels in one cell."""
    check_tasks(tasks)
    rows = []
    for task in tasks:
        for size in marker_sizes:
            with MetaWorldSim(task, cameras=cameras, image_size=image_size, goal_marker_size=size) as sim:
                has_site = sim._goal_site >= 0
                views: dict[str, list[dict[int, GoalView]]] = {v: [] for v in sim.cameras}
                for layout in range(seed, seed + layouts):
                    sim.reset(layout)
                    by_cell = {c: goal_visibility(sim, c) for c in cells}
                    for v in sim.cameras:
                        views[v].append({c: by_cell[c][v] for c in cells})
                for v, seen in views.items():
                    first = seen[0][cells[0]]
                    row: dict[str, Any] = {
                        "task": task,
                        "view": v,
                        "camera": first.camera,
                        "marker_size": (size if size is not None else _default_marker_size(sim)) if has_site else None,
                        "target": first.target_name,
                        "layouts": layouts,
                        "in_frame": sum(g[cells[0]].in_frame for g in seen),
                        "target_pixels": float(np.mean([g[cells[0]].target.pixels for g in seen])),
                        "object_pixels": float(np.mean([g[cells[0]].object.pixels for g in seen])),
                    }
                    for c in cells:
                        row[f"covers_{c}"] = sum(g[c].target.covers_cell for g in seen)
                        row[f"cell_pixels_{c}"] = max(g[c].target.cell_pixels for g in seen)
                        row[f"object_covers_{c}"] = sum(g[c].object.covers_cell for g in seen)
                    rows.append(row)
            if not has_site:
                break  # no marker: its size changes nothing
    return rows


def _default_marker_size(sim: MetaWorldSim) -> float:
    return round(float(sim.env.model.site_size[sim._goal_site, 0]), 4)


def format_visibility(rows: list[dict[str, Any]]) -> str:
    """The visibility rows as a Markdown table (`visibility_table`)."""
    cells = sorted(int(k.removeprefix("covers_")) for k in rows[0] if k.startswith("covers_")) if rows else []
    head = ["task", "view=camera", "marker", "target", "px", "in frame"]
    head += [f"covers {c}×{c} (max px)" for c in cells] + ["object px"] + [f"object covers {c}×{c}" for c in cells]
    lines = ["| " + " | ".join(head) + " |", "|" + "---|" * len(head)]
    for r in rows:
        n = r["layouts"]
        cols = [r["task"], f"{r['view']}={r['camera']}", "-" if r["marker_size"] is None else f"{r['marker_size']:g}"]
        cols += [r["target"], f"{r['target_pixels']:.1f}", f"{r['in_frame']}/{n}"]
        cols += [f"{r[f'covers_{c}']}/{n} ({r[f'cell_pixels_{c}']})" for c in cells]
        cols += [f"{r['object_pixels']:.0f}"] + [f"{r[f'object_covers_{c}']}/{n}" for c in cells]
        lines.append("| " + " | ".join(cols) + " |")
    return "\n".join(lines)
