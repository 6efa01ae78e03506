"""Session fixtures of the policy tests: a tiny synthetic shard set (with a build record), a
random-init tiny VAM (and ACVS) checkpoint trained "on" it (config + stats items as a
loader run writes them), the episode the observations replay. Makes policy_helpers.py
importable (pytest runs with --import-mode=importlib)."""

from __future__ import annotations

import os
import sys

sys.path.insert(0, os.path.dirname(os.path.abspath(__file__)))

import pytest
from policy_helpers import make_shards, write_run

from data_pipeline import encode, synthetic


@pytest.fixture(scope="session")
def shard_dir(tmp_path_factory):
    return make_shards(tmp_path_factory.mktemp("policy") / "shards", "pixel-pool:8", encode.PixelPoolEncoder(8))


@pytest.fixture(scope="session")
def vam_run(shard_dir, tmp_path_factory):
    return write_run("vam", shard_dir, str(tmp_path_factory.mktemp("policy") / "vam"), seed=0)[0]


@pytest.fixture(scope="session")
def acvs_run(shard_dir, tmp_path_factory):
    """ACVS with 2 memory latents (context 3), one more than VAM's context of 2."""
    return write_run("acvs", shard_dir, str(tmp_path_factory.mktemp("policy") / "acvs"), seed=1, memory_frames=2)[0]


@pytest.fixture(scope="session")
def episode():
    """The first robot episode of the shard set, with its frames (synthetic is deterministic)."""
    return synthetic.robot_episode(0)
