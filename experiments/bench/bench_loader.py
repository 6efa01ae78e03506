"""Loader throughput for the tiny geometry: samples/s in-process and with mp_prefetch workers.

Builds a small shard set of random episodes in a temporary directory with the shard writer
of data_pipeline.shards (20 Hz control = video rate, as WindowGeometry.tiny() expects;
2 views of [4, 4, 8] latents like the tiny Wan config; 24-dim text), then times
`Loader.iterator()` after a warm-up (the first batches include worker start-up).

    .venv/bin/python experiments/bench/bench_loader.py
"""

from __future__ import annotations

import json
import tempfile
import time

import numpy as np

from data_pipeline.loader import Loader, LoaderConfig
from data_pipeline.schema import EMBODIMENT, Episode
from data_pipeline.shards import write_shard_set
from tau0_jax.configs import WindowGeometry

LATENT = (4, 4, 8)
SOURCES = (
    ("robot", "franka_dual", ("head", "left_wrist"), 24),
    ("umi", "umi", ("left_wrist",), 8),
    ("ego", "human", ("head",), 8),
    ("failure", "arx", ("head", "left_wrist"), 8),
)


def random_episode(rng, eid, source, embodiment, views, num_latents=60, text_id="t0") -> Episode:
    T = 4 * (num_latents - 1) + 1
    m = np.tile(EMBODIMENT[embodiment].mask(), (T, 1))
    return Episode(
        episode_id=eid,
        source=source,
        embodiment=embodiment,
        control_hz=20.0,
        video_fps=20.0,
        timestamps=np.arange(T) / 20.0,
        state=rng.normal(size=m.shape).astype(np.float32) * m,
        state_mask=m,
        actions=rng.normal(size=m.shape).astype(np.float32) * m,
        action_mask=m,
        views=views,
        latents={v: rng.normal(size=(num_latents,) + LATENT).astype(np.float32) for v in views},
        rewards=rng.uniform(0, 1, T).astype(np.float32),
        reward_mask=np.ones(T, np.float32),
        text_id=text_id if source != "ego" else "",
        instruction="pick up the block",
    )


def build(directory) -> None:
    rng = np.random.default_rng(0)
    eps = [
        random_episode(rng, f"{source}{i:03d}", source, emb, views)
        for source, emb, views, n in SOURCES
        for i in range(n)
    ]
    texts = {"t0": ("pick up the block", rng.normal(size=(7, 24)).astype(np.float32))}
    write_shard_set(directory, eps, texts, episodes_per_shard=16)


def rate(cfg: LoaderConfig, warmup: int = 3, batches: int = 40) -> dict:
    t0 = time.perf_counter()
    it = Loader(cfg).iterator()
    for _ in range(warmup):
        next(it)
    t1 = time.perf_counter()
    for _ in range(batches):
        next(it)
    t2 = time.perf_counter()
    it.close()
    return {"samples_per_s": batches * cfg.global_batch_size / (t2 - t1), "startup_s": t1 - t0}


def main(global_batch_size: int = 8, batches: int = 40) -> dict:
    with tempfile.TemporaryDirectory() as d:
        build(d)
        base = LoaderConfig(
            shard_dirs=(d,),
            geometry=WindowGeometry.tiny(),
            global_batch_size=global_batch_size,
            weights=(0.6, 0.2, 0.1, 0.1),
            text_len=16,
        )
        inproc = rate(LoaderConfig(**{**base.__dict__, "num_workers": 0}), batches=batches)
        workers = rate(LoaderConfig(**{**base.__dict__, "num_workers": 2, "read_threads": 1}), batches=batches)
    return {
        "geometry": "WindowGeometry.tiny() (M=1, H_v=2, H_a=8), latents 2 views x [4, 4, 8], text [16, 24]",
        "global_batch_size": global_batch_size,
        "in_process_samples_per_s": round(inproc["samples_per_s"], 1),
        "mp_prefetch_2_workers_samples_per_s": round(workers["samples_per_s"], 1),
        "mp_prefetch_startup_s": round(workers["startup_s"], 2),
    }


if __name__ == "__main__":
    print(json.dumps(main(), indent=1))
