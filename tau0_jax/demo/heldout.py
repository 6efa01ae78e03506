"""The held-out windows the demo scores, decides on and reports: the VAM experiment's loader
over `<out>/shards/heldout`, with the training shards' view order and statistics."""

from __future__ import annotations

import dataclasses
from pathlib import Path

from data_pipeline.loader import Loader
from tau0_jax.configs import LoaderConfig
from tau0_jax.demo.configs import vam_tiny_demo

HELDOUT_WEIGHTS = (1.0, 0.0, 0.0, 1.0)  # fields.SOURCES order (robot, umi, ego, failure): sources with actions


def heldout_loader_config(out: Path) -> LoaderConfig:
    """The VAM experiment's loader over the held-out shards, normalised with the training
    shards' statistics (what the models were trained with), robot + failure windows only."""
    cfg = vam_tiny_demo()
    assert cfg.data is not None
    train = dataclasses.replace(cfg.data, shard_dirs=(str(out / "shards" / "train"),), num_workers=0)
    views = Loader(train, process_index=0, process_count=1).layout.views  # the canvas the models were trained on
    return dataclasses.replace(
        train,
        shard_dirs=(str(out / "shards" / "heldout"),),
        weights=HELDOUT_WEIGHTS,
        views=views,
        stats_path=str(out / "shards" / "train" / "stats.json"),
    )
