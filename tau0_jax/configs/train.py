"""Training configs: mesh, optimiser, batch, run and the experiment that holds them all."""

from __future__ import annotations

import dataclasses
import math
from typing import ClassVar, Literal

import numpy as np

from tau0_jax.configs.base import ConfigError, register
from tau0_jax.configs.data import LoaderConfig
from tau0_jax.configs.models import ACVSConfig, MLPConfig, VAMConfig


class MeshError(ValueError):
    """A mesh that cannot be built on the available devices; the message names the sizes."""


@register
class MeshConfig:
    """Mesh axis sizes. One axis may be -1: it takes the devices the others leave."""

    data: int = 1
    fsdp: int = -1
    tensor: int = 1

    def axis_sizes(self, num_devices: int) -> tuple[int, int, int]:
        sizes = [self.data, self.fsdp, self.tensor]
        if any(s == 0 or s < -1 for s in sizes):
            raise MeshError(
                f"mesh axis sizes must be positive or -1, got data={self.data}, fsdp={self.fsdp}, tensor={self.tensor}"
            )
        fill = [i for i, s in enumerate(sizes) if s == -1]
        if len(fill) > 1:
            raise MeshError(
                f"at most one mesh axis may be -1 ({num_devices} devices), got data={self.data}, "
                f"fsdp={self.fsdp}, tensor={self.tensor}"
            )
        known = int(np.prod([s for s in sizes if s != -1]))
        if fill:
            if num_devices % known:
                raise MeshError(
                    f"mesh data={self.data}, fsdp={self.fsdp}, tensor={self.tensor} does not "
                    f"divide {num_devices} devices ({num_devices} % {known} != 0)"
                )
            sizes[fill[0]] = num_devices // known
        if int(np.prod(sizes)) != num_devices:
            raise MeshError(
                f"mesh data={sizes[0]}, fsdp={sizes[1]}, tensor={sizes[2]} needs "
                f"{int(np.prod(sizes))} devices but there are {num_devices}"
            )
        return tuple(sizes)  # type: ignore[return-value]


# Parameters whose path matches one of these get no weight decay: norm scales/biases,
# every bias, and the AdaLN modulation tables (Wan's `modulation`, `head/modulation`).
NO_DECAY_PATTERNS = (r"(^|/)norm", r"(^|/)bias$", r"modulation")


@register
class OptimizerConfig:
    """AdamW with linear warmup, then cosine decay or a constant rate, and global-norm clipping.

    Paper appendix: AdamW, lr 5e-5, for both stages. Patterns are regexes searched in the
    '/'-joined parameter path (e.g. 'blocks/self_attn/q/kernel').
    """

    learning_rate: float = 5e-5
    warmup_steps: int = 1000
    schedule: Literal["cosine", "constant"] = "cosine"
    decay_steps: int = 0  # cosine length after warmup; 0: until train.steps
    end_lr_fraction: float = 0.1  # cosine ends at learning_rate * this
    b1: float = 0.9
    b2: float = 0.999
    eps: float = 1e-8
    weight_decay: float = 0.01
    no_decay_patterns: tuple[str, ...] = NO_DECAY_PATTERNS
    clip_norm: float = 1.0  # 0 disables clipping
    freeze_patterns: tuple[str, ...] = ()  # matching params are not updated (no optimiser state)
    train_patterns: tuple[str, ...] = ()  # when set, only matching params are trained

    def __post_init__(self):
        for name in ("learning_rate", "weight_decay", "eps", "clip_norm"):
            value = getattr(self, name)
            if not math.isfinite(value) or value < 0:
                raise ConfigError(f"OptimizerConfig.{name} must be a finite number >= 0, got {value}")
        if self.warmup_steps < 0 or self.decay_steps < 0:
            raise ConfigError(
                f"OptimizerConfig: warmup_steps ({self.warmup_steps}) and decay_steps ({self.decay_steps}) must be >= 0"
            )


@register
class SyntheticDataConfig:
    """A deterministic in-memory data source: batch n is a pure function of (seed, n).

    Used by the tests, the MLP task and shape-only runs; its iterator state (the next batch
    index) is checkpointed exactly like the grain loader's.
    """

    seed: int = 0


@register
class BatchConfig:
    """Sizes of a batch that the model config does not fix (they come from the VAE encoding of
    the shards and the loader): used for synthetic data, `tau0 plan` and the FLOP count."""

    views: int = 2  # V: camera views on the canvas
    latent_height: int = 4  # latent rows per view
    latent_width: int = 4  # latent columns per view (the canvas is V times wider)
    text_len: int = 16  # text tokens as the loader pads them


@register
class TrainConfig:
    steps: int = 1000
    global_batch: int = 8
    micro_batches: int = 1  # gradient accumulation: global_batch is split into this many scans
    seed: int = 0
    # bf16 compute with fp32 master weights: params of >= 2 dims are cast to this dtype inside
    # the step before the forward pass (gradients flow back to the fp32 masters). None: the
    # model config's own dtype handling decides.
    compute_dtype: str | None = None
    run_dir: str = "runs/default"  # checkpoints/, metrics.jsonl, tensorboard/ live here
    checkpoint_every: int = 1000
    keep_checkpoints: int = 3
    async_checkpointing: bool = True
    resume: bool = True  # continue from the latest complete checkpoint in run_dir
    # with no checkpoint left in run_dir but steps moved aside to corrupt_checkpoints/ (they did
    # not restore): start again from step 0 instead of refusing to
    restart_from_scratch: bool = False
    init_from: str | None = None  # earlier VAM/ACVS run dir or checkpoint step dir: all params
    init_video_from: str | None = None  # converted Wan checkpoint or a VAM/ACVS run -> params["video"]
    log_every: int = 10
    tensorboard: bool = True
    progress_bar: bool | None = None  # None: when stdout is a terminal
    peak_flops_per_device: float = 0.0  # for MFU; 0: not reported (e.g. 197e12 TPU v5e bf16)

    def __post_init__(self):
        for name in ("steps", "global_batch", "micro_batches", "checkpoint_every", "keep_checkpoints", "log_every"):
            if getattr(self, name) < 1:
                raise ConfigError(f"TrainConfig.{name} must be >= 1, got {getattr(self, name)}")
        if self.global_batch % self.micro_batches:
            raise ConfigError(
                f"TrainConfig: global_batch={self.global_batch} is not divisible by micro_batches={self.micro_batches}"
            )


@register
class ExperimentConfig:
    """Everything one training run needs. The model config's class picks the task
    (`kind`, tau0_jax.tasks.registry); `kind` is derived, and written to checkpoints."""

    __derived__: ClassVar[tuple[str, ...]] = ("kind",)

    model: MLPConfig | VAMConfig | ACVSConfig = dataclasses.field(default_factory=MLPConfig)
    data_source: Literal["synthetic", "loader"] = "synthetic"
    data: LoaderConfig | None = None  # used when data_source = "loader"
    synthetic: SyntheticDataConfig = dataclasses.field(default_factory=SyntheticDataConfig)
    batch: BatchConfig = dataclasses.field(default_factory=BatchConfig)
    train: TrainConfig = dataclasses.field(default_factory=TrainConfig)
    optimizer: OptimizerConfig = dataclasses.field(default_factory=OptimizerConfig)
    mesh: MeshConfig = dataclasses.field(default_factory=MeshConfig)
    name: str = "experiment"

    @property
    def kind(self) -> str:
        """The training task: "mlp", "vam" or "acvs" (the model config's `kind`)."""
        return self.model.kind
