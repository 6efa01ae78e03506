"""Training data sources: per-process numpy batches with a checkpointable iterator state.

Every source the loop uses follows one protocol (the one grain's `DatasetIterator` has):

    next(source) -> {field: np.ndarray}   this process's slice of the next global batch
    source.get_state() -> JSON-able dict;  source.set_state(dict)
    source.stats() -> dict                normalisation statistics stored with the checkpoint

`SyntheticSource` is a deterministic numpy source (global batch n is a pure function of
(seed, n), sliced per process), used by the MLP task, the tests and shape-only runs.
`make_source` picks the grain loader (`data_pipeline.loader`) for any other data config.
"""

from __future__ import annotations

from typing import Any

import numpy as np

from tau0_jax.train import tasks
from tau0_jax.train.config import ExperimentConfig, SyntheticDataConfig


class SyntheticSource:
    def __init__(self, task: tasks.Task, model_cfg: Any, *, seed: int, global_batch: int,
                 process_index: int = 0, process_count: int = 1):
        if global_batch % process_count:
            raise ValueError(f"global batch {global_batch} is not divisible by {process_count} processes")
        self.task, self.model_cfg, self.seed = task, model_cfg, seed
        self.global_batch = global_batch
        self.local = global_batch // process_count
        self.offset = process_index * self.local
        self.next_batch = 0

    def __iter__(self):
        return self

    def __next__(self) -> dict:
        rng = np.random.default_rng([self.seed, self.next_batch])
        batch = self.task.synthetic_batch(self.model_cfg, rng, self.global_batch)
        self.next_batch += 1
        return {k: v[self.offset:self.offset + self.local] for k, v in batch.items()}

    def get_state(self) -> dict:
        return {"next_batch": self.next_batch, "seed": self.seed}

    def set_state(self, state: dict) -> None:
        if state.get("seed", self.seed) != self.seed:
            raise ValueError(f"data state was saved with seed {state['seed']}, this run uses {self.seed}")
        self.next_batch = int(state["next_batch"])

    def stats(self) -> dict:
        return {}


def make_source(cfg: ExperimentConfig, process_index: int, process_count: int):
    """The data source of experiment `cfg` for this process."""
    task = tasks.get(cfg.kind)
    if isinstance(cfg.data, SyntheticDataConfig):
        return SyntheticSource(task, cfg.model, seed=cfg.data.seed, global_batch=cfg.train.global_batch,
                               process_index=process_index, process_count=process_count)
    from data_pipeline import loader  # the grain loader (Data pipeline II)

    return loader.make_train_iterator(cfg.data, model=cfg.model, global_batch=cfg.train.global_batch,
                                      process_index=process_index, process_count=process_count)
