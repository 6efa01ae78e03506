"""Training data sources: the synthetic source's sample ids follow the global batch."""

import dataclasses
import os

import numpy as np
import pytest
from train_helpers import REPO

from tau0_jax.tasks import registry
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


def test_tau0_train_refuses_a_batch_views_count_the_shards_do_not_fill(tmp_path):
    """The synthetic mix (robots: head + left_wrist; ego clips in the head slot) fills 2 canvas
    views; an experiment declaring batch.views = 3 is refused before anything compiles, with
    the shard set's views in the message."""
    from data_pipeline import synthetic
    from tau0_jax.configs import ConfigError
    from tau0_jax.train.data import make_source

    synthetic.tiny_shard_set(tmp_path / "shards", n_robot=1, n_failure=0, n_umi=0, n_ego=1)
    cfg = load_experiment(
        os.path.join(REPO, "experiments", "vam_tiny_demo.py"),
        [f"data.shard_dirs={tmp_path / 'shards'}", "data.num_workers=0", "batch.views=3"],
    )
    with pytest.raises(ConfigError, match=r"canvas has 2 views \['head', 'left_wrist'\].*ego->head.*batch.views = 3"):
        make_source(cfg, 0, 1)
    # tau0 plan runs the same check when the shards are here, and skips it (saying so) when not
    from tau0_jax.commands.plan import check_views

    with pytest.raises(ConfigError, match=r"batch\.views = 3"):
        check_views(cfg)
    ok = dataclasses.replace(cfg, batch=dataclasses.replace(cfg.batch, views=2))
    assert check_views(ok).startswith("canvas: ['head', 'left_wrist'] from ")
    assert ok.data is not None
    absent = dataclasses.replace(ok, data=dataclasses.replace(ok.data, shard_dirs=(str(tmp_path / "nowhere"),)))
    assert check_views(absent).startswith("canvas check skipped: shard sets not here")
