"""Training configuration: optimiser, run and experiment configs (frozen, `--set`-able).

An experiment file (`experiments/<name>.py`) defines `config() -> ExperimentConfig`. Every
field can be overridden on the command line, e.g. `--set train.steps=10` or
`--set model.video.num_layers=2` (dotted paths walk the nested configs).
"""

from __future__ import annotations

import dataclasses
from typing import Any, Literal

from tau0_jax.configs import register
from tau0_jax.sharding import MeshConfig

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
    init_from: str | None = None  # earlier VAM/ACVS run dir or checkpoint step dir: all params
    init_video_from: str | None = None  # converted Wan orbax checkpoint -> params["video"]
    log_every: int = 10
    tensorboard: bool = True
    progress_bar: bool | None = None  # None: when stdout is a terminal
    peak_flops_per_device: float = 0.0  # for MFU; 0: not reported (e.g. 197e12 TPU v5e bf16)


@register
class ExperimentConfig:
    """Everything one training run needs. `kind` picks the task (tau0_jax.train.tasks)."""

    kind: str = "mlp"
    model: Any = None  # the task's model config (MLPConfig / VAMConfig / ACVSConfig)
    data_source: Literal["synthetic", "loader"] = "synthetic"
    data: Any = None  # data_pipeline.loader.LoaderConfig, used when data_source = "loader"
    synthetic: SyntheticDataConfig = dataclasses.field(default_factory=SyntheticDataConfig)
    batch: BatchConfig = dataclasses.field(default_factory=BatchConfig)
    train: TrainConfig = dataclasses.field(default_factory=TrainConfig)
    optimizer: OptimizerConfig = dataclasses.field(default_factory=OptimizerConfig)
    mesh: MeshConfig = dataclasses.field(default_factory=MeshConfig)
    name: str = "experiment"


def load_experiment(path: str, overrides: tuple[str, ...] | list[str] = ()) -> ExperimentConfig:
    """Import `experiments/<name>.py`, call its `config()`, apply `key=value` overrides."""
    import importlib.util
    import os

    from tau0_jax.configs import ConfigError, apply_overrides

    if not os.path.isfile(path):
        raise ConfigError(f"experiment file {path!r} does not exist")
    import sys

    folder = os.path.dirname(os.path.abspath(path))
    spec = importlib.util.spec_from_file_location(f"tau0_experiment_{os.path.basename(path)[:-3]}", path)
    module = importlib.util.module_from_spec(spec)
    sys.path.insert(0, folder)  # an experiment may build on a sibling file (vam_posttrain on vam_pretrain)
    try:
        spec.loader.exec_module(module)
    finally:
        sys.path.remove(folder)
    if not hasattr(module, "config"):
        raise ConfigError(f"experiment file {path!r} defines no config() function")
    cfg = module.config()
    if not isinstance(cfg, ExperimentConfig):
        raise ConfigError(f"{path}: config() returned {type(cfg).__name__}, expected ExperimentConfig")
    return apply_overrides(cfg, overrides)
