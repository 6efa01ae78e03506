"""Training data sources: the synthetic source's sample ids follow the global batch."""

import os

import numpy as np
from train_helpers import REPO

from tau0_jax.models import registry
from tau0_jax.train.data import SyntheticSource
from tau0_jax.train.experiment import load_experiment


def test_synthetic_sample_ids_are_global_batch_and_position_in_every_process():
    cfg = load_experiment(os.path.join(REPO, "experiments", "vam_tiny.py"), ["train.global_batch=4"])
    task = registry.trainable(cfg.kind)

    def source(p, n):
        return SyntheticSource(task, cfg.model, cfg.batch, seed=0, global_batch=4, process_index=p, process_count=n)

    one, two = source(0, 1), [source(p, 2) for p in range(2)]
    for b in range(3):
        full, parts = next(one), [next(s) for s in two]
        np.testing.assert_array_equal(full["sample_id"], [[b, i] for i in range(4)])
        assert full["sample_id"].dtype == np.int32
        np.testing.assert_array_equal(np.concatenate([q["sample_id"] for q in parts]), full["sample_id"])
        np.testing.assert_array_equal(np.concatenate([q["latents"] for q in parts]), full["latents"])
