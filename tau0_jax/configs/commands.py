"""The root configs of the command lines that are not training: `tau0 score`, `tau0 eval`,
`tau0 sim-demos`, `tau0 export-torch` and `python -m data_pipeline ingest|build|inspect|synthetic`.

Every field is a `--set key=value` of its command (tau0_jax.configs.cli), and `--help` lists
them with the `# comment` after each field. A knob has one name everywhere: the RCS knobs
of `tau0 score` are named as in TTCConfig (`rcs_times`, `rcs_grid`, `rcs_weighting`,
`rcs_contrast`, `rcs_scale`, `acvs_num_steps`), and `tau0 eval`'s test-time computation is a
TTCConfig (`ttc.*`).
"""

from __future__ import annotations

import dataclasses
import re
from typing import Literal

from tau0_jax.configs.base import ConfigError, register
from tau0_jax.configs.inference import TTCConfig
from tau0_jax.configs.serve import RemotePolicyConfig
from tau0_jax.configs.train import MeshConfig

# The receding-horizon defaults of `tau0 eval` and the simulator's baseline policies: the
# simulation benchmark's (experiments/eval_metaworld.py: chunks of 16 actions, 8 executed
# before each replan). tau0_jax.sim re-exports them.
EXECUTE = 8  # actions executed per decision before the policy replans
HORIZON = 16  # actions per chunk of the baseline policies


def _at_least(cfg: object, minimum: int, *names: str) -> None:
    for name in names:
        if getattr(cfg, name) < minimum:
            raise ConfigError(f"{type(cfg).__name__}.{name} must be >= {minimum}, got {getattr(cfg, name)}")


# ----------------------------------------------------------------------------------------
# tau0 score
# ----------------------------------------------------------------------------------------


@register
class ScoreConfig:
    """`tau0 score`: how each candidate is scored and how the run is cut into resumable parts."""

    rcs_times: int = 4  # K, the flow times each candidate is re-noised at (TTCConfig.rcs_times)
    rcs_grid: Literal["stratified", "midpoint", "iid"] = "stratified"  # the RCS time grid
    rcs_weighting: Literal["velocity", "x0"] = "velocity"  # how the K errors are averaged (x0: u²-weighted)
    rcs_contrast: Literal["none", "state"] = "none"  # state: minus the score without the state (TTCConfig)
    rcs_scale: Literal["absolute", "relative"] = "absolute"  # relative: over the chunk's energy (TTCConfig)
    acvs_num_steps: int = 10  # ACVS rollout sampling steps (with --acvs)
    seed: int = 0  # seed of the shared RCS times and noises and of the ACVS noise
    part_size: int = 64  # contexts per output part (the unit of resumption)
    batch_size: int = 8  # contexts per device batch (rounded up to the mesh's batch shards)
    mesh: MeshConfig = dataclasses.field(default_factory=lambda: MeshConfig(data=-1, fsdp=1, tensor=1))
    max_parts: int | None = None  # stop after writing this many parts (rerun to continue)
    progress: bool | None = None  # a progress bar (None: when stdout is a terminal)
    overwrite: bool = False  # an output written with other settings, checkpoints or input: start a new table

    def __post_init__(self):
        _at_least(self, 1, "rcs_times", "acvs_num_steps", "part_size", "batch_size")


# ----------------------------------------------------------------------------------------
# tau0 export-torch
# ----------------------------------------------------------------------------------------

_SIZE_UNITS = {"": 1, "B": 1, "K": 2**10, "KB": 2**10, "M": 2**20, "MB": 2**20, "G": 2**30, "GB": 2**30}


def byte_size(text: str) -> int:
    """ "5GB", "500MB", "1000000" -> bytes (powers of 1024)."""
    m = re.fullmatch(r"\s*(\d+(?:\.\d+)?)\s*([KMG]?B?)\s*", str(text).upper())
    if not m:
        raise ConfigError(f"size {text!r} is not like 5GB, 500MB or 1000000")
    return int(float(m.group(1)) * _SIZE_UNITS[m.group(2)])


@register
class ExportConfig:
    """`tau0 export-torch`: which checkpoint step, and how the PyTorch export is written."""

    dtype: Literal["float32", "bfloat16"] = "float32"  # dtype of the exported tensors
    step: int | None = None  # checkpoint step (None: the latest)
    kind: Literal["vam", "acvs"] | None = None  # fail unless the checkpoint is of this kind
    max_shard_size: str = "5GB"  # shard a component's safetensors above this size (e.g. 5GB, 200MB)

    def __post_init__(self):
        byte_size(self.max_shard_size)  # a bad size is named when the config is made

    @property
    def max_shard_bytes(self) -> int:
        return byte_size(self.max_shard_size)


# ----------------------------------------------------------------------------------------
# The simulator: tau0 eval, tau0 sim-demos
# ----------------------------------------------------------------------------------------


@register
class SimSceneConfig:
    """The Meta-World episodes of `tau0 eval` and `tau0 sim-demos`: tasks, layouts, cameras, clocks."""

    tasks: tuple[str, ...] = ()  # Meta-World tasks, e.g. reach-v3,push-v3 (required)
    episodes: int = 10  # episodes (layouts) per task
    seed: int = 0  # first layout seed (episode i: seed + i)
    max_steps: int = 150  # episode cap in control steps
    cameras: str = "head=corner,left_wrist=gripperPOV"  # VIEW=CAMERA,... (MuJoCo cameras)
    image_size: int = 64  # square image size in pixels
    control_hz: float = 20.0  # control clock
    render_every: int = 2  # control steps per video frame
    progress: bool | None = None  # a progress bar (None: when stdout is a terminal)

    def __post_init__(self):
        _at_least(self, 1, "episodes", "max_steps", "image_size", "render_every")

    def require_tasks(self) -> tuple[str, ...]:
        if not self.tasks:
            raise ConfigError("tasks: name the Meta-World tasks, e.g. --set tasks=reach-v3,push-v3")
        return self.tasks


@register
class EvalConfig(SimSceneConfig):
    """`tau0 eval`: the closed-loop evaluation of policy variants, and what the variants are
    built from (tau0_jax.sim.policies.make_policy)."""

    seed: int = 10_000  # first layout seed (episode i: seed + i); the seed of the random and VAM policies
    policy_seed: int | None = None  # the policies' noise seed (None: seed); others replicate a row's layouts
    variants: tuple[str, ...] = ("random", "expert")  # policy variants (tau0 eval --help lists them)
    execute: int = EXECUTE  # actions executed per decision before replanning (privileged rows: every step)
    horizon: int = HORIZON  # chunk length H of the baseline policies (a VAM's is its model's)
    goal_marker_size: float | None = None  # rendered goal marker radius [m] (None: Meta-World's 0.02)
    vam_checkpoint: str | None = None  # VAM training run or checkpoint of the vam variants
    acvs_checkpoint: str | None = None  # ACVS training run or checkpoint (vam-rcs-acvs-lar, vam-acvs-select)
    critic_checkpoint: str | None = None  # ranking critic directory (vam-critic-select)
    heldout_shards: tuple[str, ...] = ()  # held-out shard sets that calibrate γ (ACVS rows without ttc.gamma)
    gamma_quantile: float = 0.5  # γ = this quantile of the held-out gate values
    oracle: bool = False  # try every candidate of every VAM decision from a simulator snapshot (sim.oracle)
    sheets: bool = True  # a contact sheet per variant
    ttc: TTCConfig = dataclasses.field(default_factory=TTCConfig)  # test-time computation of the VAM rows
    remote: RemotePolicyConfig = dataclasses.field(default_factory=RemotePolicyConfig)  # the remote row's client

    def __post_init__(self):
        super().__post_init__()
        _at_least(self, 1, "execute", "horizon")
        if not 0.0 <= self.gamma_quantile <= 1.0:
            raise ConfigError(f"EvalConfig.gamma_quantile must be in [0, 1], got {self.gamma_quantile}")


@register
class SimDemosConfig(SimSceneConfig):
    """`tau0 sim-demos`: demonstrations and perturbed rollouts written as robot logs, or a check."""

    perturbed: int = 0  # perturbed-expert episodes per task (failures)
    demonstrators: str = "expert"  # who demonstrates, in turn per episode: a name or comma list (see below)
    perturbation: Literal["mix", "offset", "noise", "early_release"] = "mix"  # of the perturbed expert
    goal_marker_size: str | None = None  # goal marker radius [m]; check=visibility: a comma list
    hold_steps: int = 10  # steps kept after the first success
    image_format: Literal["png", "jpeg"] = "png"  # CompressedImage encoding
    check: Literal["none", "demonstrators", "visibility"] = "none"  # a check that writes nothing (see below)

    def __post_init__(self):
        super().__post_init__()
        if self.perturbed < 0 or self.hold_steps < 0:
            raise ConfigError(f"SimDemosConfig: perturbed and hold_steps must be >= 0, got {self}")


# ----------------------------------------------------------------------------------------
# python -m data_pipeline
# ----------------------------------------------------------------------------------------


@register
class SliceConfig:
    """The slice of a data-pipeline job: `num_shards` jobs split the inputs into disjoint slices."""

    num_shards: int = 1  # parallel jobs (disjoint slices)
    shard_index: int = 0  # this job's slice, in [0, num_shards)
    progress: bool = True  # progress bars

    def __post_init__(self):
        if not 0 <= self.shard_index < self.num_shards:
            raise ConfigError(f"shard_index must be in [0, num_shards={self.num_shards}), got {self.shard_index}")


@register
class IngestConfig(SliceConfig):
    """`python -m data_pipeline ingest`: raw MCAP / MP4 files -> episode files."""

    topic_map: str | None = None  # topic map YAML or example name (a topic_map.yaml next to a log wins)
    workers: int = 1  # parallel worker processes (they exit when this command dies)
    video_fps: float = 20.0  # video clock of MP4 clips
    control_hz: float = 30.0  # control clock of MP4 clips
    nonfinite: Literal["mask", "split", "skip"] = "mask"  # NaN/inf samples: mask the steps, split or skip the episode
    strict: bool = False  # exit 1 when any input is skipped (default: only when every input is)


@register
class BuildConfig(SliceConfig):
    """`python -m data_pipeline build`: episode files -> encoded, labelled ArrayRecord shards."""

    encoder: str = "vae-tiny"  # vae-tiny[:seed] | pixel-pool[:z] | vae:<dir> (a `tau0 convert-vae` output)
    text_encoder: str = "hash"  # hash[:dim] | umt5-tiny[:dim] | umt5:<dir>
    episodes_per_shard: int = 64  # episodes per shard file
    latents_per_record: int = 64  # latent frames per record of long episodes
    encode_batch: int = 8  # clips per VAE call (padded to the device count)
    view_sizes: tuple[str, ...] = ()  # VIEW=HxW: resize a view before encoding
    jax_distributed: bool = False  # initialise jax.distributed; its process index/count are the slice
    finalize: bool | None = None  # merge index/stats at the end (None: when this is the only job)
    compile_cache: str | None = None  # persistent XLA cache directory (None: <out>/_xla_cache; 'none': off)

    def view_size_map(self) -> dict[str, tuple[int, int]]:
        """`view_sizes` as {view: (height, width)}."""
        out = {}
        for item in self.view_sizes:
            view, _, size = item.partition("=")
            h, _, w = size.partition("x")
            if not (view and h.isdigit() and w.isdigit()):
                raise ConfigError(f"view_sizes: {item!r} is not VIEW=HxW (e.g. head=64x64)")
            out[view] = (int(h), int(w))
        return out


@register
class InspectConfig:
    """`python -m data_pipeline inspect`: the summary of a shard set."""

    json: bool = False  # print JSON instead of the table


@register
class SyntheticConfig:
    """`python -m data_pipeline synthetic`: SYNTHETIC raw logs (MCAP: ROS 2 + Foxglove; MP4 ego clips)."""

    robot: int = 4  # robot episodes
    failure: int = 2  # failure episodes
    umi: int = 2  # UMI (handheld gripper) episodes
    ego: int = 2  # egocentric MP4 clips
    seed: int = 0  # the corpus seed
