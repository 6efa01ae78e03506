"""Training data sources: per-process numpy batches with a checkpointable iterator state.

Every source the loop uses follows one protocol (the one grain's `DatasetIterator` has):

    next(source) -> {field: np.ndarray}   this process's slice of the next global batch
    source.get_state() -> JSON-able dict;  source.set_state(dict)
    source.stats() -> dict                normalisation statistics stored with the checkpoint
    source.metrics() -> dict              this process's counters to log with the step metrics
                                          (may be empty); those named by SUMMED_COUNTERS are
                                          summed over processes before logging (train.loop)

`SyntheticSource` is a deterministic numpy source (global batch n is a pure function of
(seed, n), sliced per process), used by the MLP task, the tests and shape-only runs.
`make_source` picks it or the grain loader (`data_pipeline.loader`) by `cfg.data_source`.
"""

from __future__ import annotations

import dataclasses
import json
from pathlib import Path
from typing import Any

import numpy as np

from data_pipeline import shards
from data_pipeline.loader import Loader
from tau0_jax.base import fields
from tau0_jax.configs import ConfigError, ExperimentConfig, LoaderConfig
from tau0_jax.tasks import registry

# counters of `metrics()` that add up over processes (prefixes); the loop logs their totals
SUMMED_COUNTERS = ("loader/samples/", "loader/bad_records_skipped")


class SyntheticSource:
    def __init__(
        self,
        task: registry.ModelKind,
        model_cfg: Any,
        batch_cfg: Any,
        *,
        seed: int,
        global_batch: int,
        process_index: int = 0,
        process_count: int = 1,
    ):
        if global_batch % process_count:
            raise ValueError(f"global batch {global_batch} is not divisible by {process_count} processes")
        if task.synthetic_batch is None:
            raise ConfigError(f"model kind {task.name!r} has no synthetic batches")
        self.synthetic_batch = task.synthetic_batch
        self.task, self.model_cfg, self.batch_cfg, self.seed = task, model_cfg, batch_cfg, seed
        self.global_batch = global_batch
        self.local = global_batch // process_count
        self.offset = process_index * self.local
        self.next_batch = 0

    def __iter__(self):
        return self

    def __next__(self) -> dict:
        rng = np.random.default_rng([self.seed, self.next_batch])
        batch = self.synthetic_batch(self.model_cfg, self.batch_cfg, rng, self.global_batch)
        if "sample_id" in batch:  # fields batches: (global batch index, position), tau0_jax.base.fields
            batch["sample_id"] = fields.sample_ids(self.next_batch, np.arange(self.global_batch))
        self.next_batch += 1
        return {k: v[self.offset : self.offset + self.local] for k, v in batch.items()}

    def get_state(self) -> dict:
        return {"next_batch": self.next_batch, "seed": self.seed}

    def set_state(self, state: dict) -> None:
        """Continue at `state["next_batch"]`; a state without a batch index >= 0 is an error (a
        broken checkpoint), another seed a ConfigError (another run's stream)."""
        batch = state.get("next_batch") if isinstance(state, dict) else None
        if not isinstance(batch, int) or isinstance(batch, bool) or batch < 0:
            raise ValueError(f"synthetic data state {state!r} has no next_batch index >= 0")
        if state.get("seed", self.seed) != self.seed:
            raise ConfigError(
                f"the data state was saved with synthetic.seed={state['seed']}, this run uses {self.seed}: "
                "the synthetic stream of another seed is another run (resume with the saved seed, or use a new "
                "train.run_dir)"
            )
        self.next_batch = batch

    def stats(self) -> dict:
        return {}

    def metrics(self) -> dict:
        return {}


class LoaderSource:
    """The grain loader (`data_pipeline.loader`) behind the source protocol above."""

    def __init__(self, loader, iterator):
        self.loader, self.iterator = loader, iterator

    def __iter__(self):
        return self

    def __next__(self) -> dict:
        return next(self.iterator)

    def get_state(self) -> dict:
        return self.iterator.get_state()

    def set_state(self, state: dict) -> None:
        self.iterator.set_state(state)

    def stats(self) -> dict:
        """What a checkpoint records of its data: the shard sets, their normalisation statistics,
        their embodiment table (stable ids; declared embodiments included) and, per shard set,
        its build record (what encoded it, `build.json`; None when it has none), which a
        resumed run compares (train.resume_check.check_shard_builds)."""
        return {
            "shard_sets": list(self.loader.cfg.shard_dirs),
            "stats": self.loader.stats,
            "embodiments": self.loader.embodiments,
            "builds": {d: read_build_record(d) for d in self.loader.cfg.shard_dirs},
        }

    def metrics(self) -> dict:
        return self.iterator.metrics()


def read_build_record(shard_dir: str) -> dict | None:
    """The build record of a shard set (`<dir>/build.json`, also carried in its index.json as
    "build": data_pipeline.shards), or None for shards built without one."""
    path = Path(shard_dir) / shards.BUILD_FILE
    if not path.exists():
        return None
    try:
        return json.loads(path.read_text())
    except json.JSONDecodeError as e:
        raise shards.ShardError(f"{path}: not a readable build record ({e})") from None


def check_batch_shapes(expected: dict, got: dict, where: str) -> None:
    bad = {k: (got.get(k), v) for k, v in expected.items() if tuple(got.get(k) or ()) != tuple(v)}
    if bad:
        raise ValueError(
            f"{where}: batch fields do not match the experiment's model/batch config "
            "(loader, expected): " + ", ".join(f"{k}: {g} vs {e}" for k, (g, e) in bad.items())
        )


Source = SyntheticSource | LoaderSource


def check_canvas(ld: Loader, batch_views: int) -> None:
    """The loader's canvas slots (the shard sets' views after LoaderConfig.view_slots) must be
    the experiment's batch.views; ConfigError naming every shard set's views otherwise."""
    if len(ld.layout.views) != batch_views:
        raise ConfigError(
            f"the loader's canvas has {len(ld.layout.views)} views {list(ld.layout.views)} (shard set views -> "
            f"slots: {ld.describe_views()}) but batch.views = {batch_views}: set --set "
            f"batch.views={len(ld.layout.views)}, or choose the slots with data.views / data.view_slots"
        )


def make_source(cfg: ExperimentConfig, process_index: int, process_count: int) -> Source:
    """The data source of experiment `cfg` for this process.

    With a `LoaderConfig`, `train.global_batch` is the batch size (the loader's own
    `global_batch_size` is replaced by it), and the loader's batch shapes must equal what the
    model and `cfg.batch` expect (checked here, before anything is compiled)."""
    task = registry.trainable(cfg.kind)
    if cfg.data_source == "synthetic":
        return SyntheticSource(
            task,
            cfg.model,
            cfg.batch,
            seed=cfg.synthetic.seed,
            global_batch=cfg.train.global_batch,
            process_index=process_index,
            process_count=process_count,
        )
    if not isinstance(cfg.data, LoaderConfig):
        raise TypeError(
            f"data_source='loader' needs ExperimentConfig.data to be a data_pipeline.loader."
            f"LoaderConfig, got {type(cfg.data).__name__}"
        )
    data_cfg = dataclasses.replace(cfg.data, global_batch_size=cfg.train.global_batch)
    ld = Loader(data_cfg, process_index=process_index, process_count=process_count)
    check_canvas(ld, cfg.batch.views)
    expected = {
        k: v.shape for k, v in task.batch_spec(cfg.model, cfg.batch, cfg.train.global_batch // process_count).items()
    }
    check_batch_shapes(expected, ld.batch_shapes(), f"loader over {list(data_cfg.shard_dirs)}")
    return LoaderSource(ld, ld.iterator())
