"""Data configs: the window geometry and the loader.

## Window geometry

Window geometry: how a training window's latent frames, actions and rewards line up in time.

One object owns the time geometry (docs/design.md "Time geometry and latent encoding"). Episodes are stored as

- latents of each view, encoded by running the causal Wan VAE *streaming* over the whole
  episode: latent 0 covers video frame 0 alone and latent k >= 1 covers video frames
  4k-3 .. 4k (`frames_per_latent` = 4), so an episode of F video frames has
  `1 + (F - 1) // 4` latents (an incomplete tail of frames is dropped);
- state, actions and reward labels on the control clock, `control_steps_per_frame`
  control steps per video frame (30 Hz control over 20 fps video -> 1.5).

A window is named by its *current* latent c (the latest observation, which ends at video
frame 4c) and holds

    latent frames   c-M .. c-1 (memory), c (current), c+1 .. c+H_v (future)   T = M+1+H_v
    actions         control steps t0 .. t0+H_a-1 with t0 = c * steps_per_latent
    rewards         the same control steps as the actions
    state           control step t0 (the state observed with the current latent)

where steps_per_latent = frames_per_latent * control_steps_per_frame must be an integer and
H_a = H_v * steps_per_latent, so that the action chunk spans exactly the future frames:
action block j (steps t0 + j*spl .. t0 + (j+1)*spl - 1) is what the robot does between
video frame 4(c+j) and 4(c+j+1), i.e. what produces future latent c+1+j. That block is the
per-frame action block ACVS conditions each future latent frame on (paper §5, docs/design.md
"Action-Conditioned Video Simulator").

Worked example (docs/design.md "Time geometry and latent encoding"): 30 Hz control, 20 fps, 4 frames per
latent -> 6 steps per latent; H_v = 5 future latents -> H_a = 30 actions, the paper's one-second chunk.

Windows never cross an episode boundary: c >= M, c + H_v <= num_latents - 1, and (when
the episode has a control-clock stream) t0 + H_a <= num_steps.
"""

from __future__ import annotations

import dataclasses
from collections.abc import Sequence
from typing import Literal

from tau0_jax.configs.base import ConfigError, register


@register
class WindowGeometry:
    """Memory/current/future latent frames, the action horizon and the clocks that tie them."""

    memory_frames: int = 1  # M: clean latent frames before the current one (ACVS memory)
    future_frames: int = 2  # H_v: future latent frames predicted per window
    action_horizon: int = 8  # H_a: control steps per action chunk
    control_steps_per_frame: float = 1.0  # control-clock steps per (resampled) video frame
    frames_per_latent: int = 4  # Wan VAE temporal compression

    def __post_init__(self):
        for name in ("future_frames", "action_horizon", "frames_per_latent"):
            if getattr(self, name) < 1:
                raise ConfigError(f"WindowGeometry.{name} must be >= 1, got {getattr(self, name)}")
        if self.memory_frames < 0:
            raise ConfigError(f"WindowGeometry.memory_frames must be >= 0, got {self.memory_frames}")
        if self.control_steps_per_frame <= 0:
            raise ConfigError(f"WindowGeometry.control_steps_per_frame must be > 0, got {self.control_steps_per_frame}")
        spl = self.frames_per_latent * self.control_steps_per_frame
        if abs(spl - round(spl)) > 1e-9:
            raise ConfigError(
                f"WindowGeometry: frames_per_latent * control_steps_per_frame = "
                f"{self.frames_per_latent} * {self.control_steps_per_frame} = {spl} is not an "
                "integer; a latent frame must span a whole number of control steps"
            )
        if self.action_horizon != self.future_frames * round(spl):
            raise ConfigError(
                f"WindowGeometry: action_horizon={self.action_horizon} must equal future_frames * "
                f"steps_per_latent = {self.future_frames} * {round(spl)} = "
                f"{self.future_frames * round(spl)} so that the chunk spans the future frames"
            )

    # -- presets ---------------------------------------------------------------------------

    @classmethod
    def tiny(cls) -> WindowGeometry:
        """Tests and benchmarks: 1 memory + 1 current + 2 future latents, 8 actions."""
        return cls()

    @classmethod
    def tiny_30hz(cls) -> WindowGeometry:
        """Tiny windows on 30 Hz control over 20 fps video (data_pipeline.synthetic's clocks):
        6 steps per latent, H_a = 12."""
        return cls(memory_frames=1, future_frames=2, action_horizon=12, control_steps_per_frame=1.5)

    @classmethod
    def paper_30hz(cls) -> WindowGeometry:
        """30 Hz control, 20 fps video, H_v = 5, H_a = 30 (docs/design.md "Time geometry and latent encoding").

        The paper does not state M; 2 memory latents (0.4 s) is our choice."""
        return cls(memory_frames=2, future_frames=5, action_horizon=30, control_steps_per_frame=1.5)

    # -- derived sizes ---------------------------------------------------------------------

    @property
    def n_context(self) -> int:
        """Clean context latent frames: memory + current."""
        return self.memory_frames + 1

    @property
    def num_frames(self) -> int:
        """T: latent frames per window."""
        return self.memory_frames + 1 + self.future_frames

    @property
    def steps_per_latent(self) -> int:
        """Control steps spanned by one latent frame (the ACVS action block length)."""
        return round(self.frames_per_latent * self.control_steps_per_frame)

    # -- the latent <-> video frame <-> control step mapping -------------------------------

    def video_frames_of_latent(self, k: int) -> tuple[int, int]:
        """First and last video frame (inclusive) that streamed latent k covers."""
        if k < 0:
            raise ValueError(f"latent index must be >= 0, got {k}")
        if k == 0:
            return 0, 0
        return self.frames_per_latent * (k - 1) + 1, self.frames_per_latent * k

    def num_latents(self, num_video_frames: int) -> int:
        """Latents the streaming encoder yields for an episode of that many video frames."""
        if num_video_frames < 1:
            return 0
        return 1 + (num_video_frames - 1) // self.frames_per_latent

    def latent_slice(self, current: int) -> slice:
        """Latent frames of the window whose current latent is `current` (T of them)."""
        return slice(current - self.memory_frames, current + self.future_frames + 1)

    def action_start(self, current: int) -> int:
        """First control step of the chunk: the step at the current latent's last frame."""
        return current * self.steps_per_latent

    def step_slice(self, current: int) -> slice:
        """Control steps of the action chunk (and of the reward labels), H_a of them."""
        t0 = self.action_start(current)
        return slice(t0, t0 + self.action_horizon)

    def action_block(self, j: int) -> slice:
        """Steps within the chunk that lead to future latent j (0-based): the ACVS block."""
        if not 0 <= j < self.future_frames:
            raise ValueError(f"future frame index {j} outside [0, {self.future_frames})")
        return slice(j * self.steps_per_latent, (j + 1) * self.steps_per_latent)

    def num_windows(self, num_latents: int, num_steps: int | None = None) -> int:
        """Valid current latents c = M, M+1, ... of an episode (0 when it is too short).

        `num_steps` is the length of the episode's control-clock stream (None for sources
        without one, e.g. egocentric video): the chunk must then also fit in it."""
        last = num_latents - 1 - self.future_frames
        if num_steps is not None:
            last = min(last, (num_steps - self.action_horizon) // self.steps_per_latent)
        return max(0, last - self.memory_frames + 1)

    def current_of_window(self, w: int) -> int:
        """The current latent of the episode's w-th valid window."""
        return self.memory_frames + w


@register
class RewardLabelConfig:
    """The dense reward label shape (data_pipeline.labels), applied by the loader to the
    subtask segments the shards store, so changing it needs no rebuild.

    A successful segment k labels step t with b_k + γ^(e_k − 1 − t)·(p_k − b_k), γ =
    discount_per_second^(1 / control_hz); a failed one with −failure_value; b_1 = baseline.
    The default equals γ = 0.98 per step at 30 Hz."""

    discount_per_second: float = 0.98**30
    failure_value: float = 1.0  # c > 0: the label of a failed segment is −c
    baseline: float = 0.0  # the task progress before the first segment, in [0, 1)

    def __post_init__(self):
        if not 0.0 < self.discount_per_second <= 1.0:
            raise ConfigError(
                f"RewardLabelConfig.discount_per_second must be in (0, 1], got {self.discount_per_second}"
            )
        if self.failure_value <= 0:
            raise ConfigError(f"RewardLabelConfig.failure_value must be > 0, got {self.failure_value}")
        if not 0.0 <= self.baseline < 1.0:
            raise ConfigError(f"RewardLabelConfig.baseline must be in [0, 1), got {self.baseline}")


@register
class LoaderConfig:
    """Everything the loader needs; training configs hold one (`--set data.seed=3`)."""

    shard_dirs: tuple[str, ...] = ()  # finished shard sets (data_pipeline.shards)
    geometry: WindowGeometry = dataclasses.field(default_factory=WindowGeometry)
    # mixture weights in fields.SOURCES order (robot, umi, ego, failure); () = by hours of
    # each source present. Weight 0 drops a source; a positive weight needs windows.
    weights: tuple[float, ...] = ()
    global_batch_size: int = 8  # split evenly over processes
    seed: int = 0
    num_epochs: int | None = None  # per source; None = forever (finite: ends when a source runs out)
    views: tuple[str, ...] = ()  # canvas view order (slot names); () = the shard sets' views after view_slots
    # shard view -> canvas slot, "VIEW=SLOT": an egocentric clip fills the robot head camera's
    # slot (the camera it resembles at deployment), not a column of its own
    view_slots: tuple[str, ...] = ("ego=head",)
    text_len: int = 16  # text embeddings are truncated / zero-padded to this length
    umi_action_weight: float = 1.0  # UMI action-target down-weight in (0, 1]
    normalization: Literal["mean_std", "quantile"] = "mean_std"  # quantile: q01 -> -1, q99 -> 1
    stats_path: str = ""  # a stats.json to use instead of the shard sets' own
    num_workers: int = 2  # mp_prefetch worker processes; 0 = decode in this process
    worker_buffer_size: int = 2  # batches buffered per worker
    read_threads: int = 2  # decode threads per worker
    on_bad_record: Literal["raise", "skip"] = "raise"
    max_skips_per_sample: int = 8  # consecutive bad replacements before giving up
    rewards: RewardLabelConfig = dataclasses.field(default_factory=RewardLabelConfig)  # label shape, at load time

    @classmethod
    def tiny(cls, shard_dirs: Sequence[str] = ()) -> LoaderConfig:
        return cls(shard_dirs=tuple(shard_dirs))
