"""ACVS pre-training, 5 B: the Wan2.2-TI2V-5B backbone + action conditioning + reward head.

Same corpus as VAM pre-training plus the rollout/failure windows, which supervise video and
(dense, negative) reward; egocentric clips supervise video only (DESIGN.md §2 source rules).
Global batch 12,288, AdamW 5e-5 (paper appendix). The paper gives no failure-data hours: the
failure weight 2.0 K h-equivalents is our choice. Mesh, micro-batching and geometry as in
vam_pretrain_5p5b (M = 2 memory frames, H_v = 5, H_a = 30 in 5 action blocks of 6).
"""

import dataclasses

from data_pipeline.geometry import WindowGeometry
from data_pipeline.loader import LoaderConfig
from tau0_jax.configs import ACVSConfig
from tau0_jax.sharding import MeshConfig
from tau0_jax.train.config import BatchConfig, ExperimentConfig, OptimizerConfig, TrainConfig

HOURS = {"robot": 17.8e3, "umi": 6.5e3, "ego": 3.0e3, "failure": 2.0e3}  # fields.SOURCES order
SHARDS = ("/data/tau0/shards/robot", "/data/tau0/shards/umi", "/data/tau0/shards/ego",
          "/data/tau0/shards/failure")


def model() -> ACVSConfig:
    base = ACVSConfig.tau0_5b()
    return dataclasses.replace(base, video=dataclasses.replace(base.video, dtype="bfloat16", remat="full"))


def config() -> ExperimentConfig:
    return ExperimentConfig(
        name="acvs_pretrain_5b",
        kind="acvs",
        model=model(),
        data_source="loader",
        data=LoaderConfig(shard_dirs=SHARDS, geometry=WindowGeometry.paper_30hz(),
                          weights=tuple(HOURS.values()), text_len=64, num_workers=8, read_threads=4,
                          worker_buffer_size=4, on_bad_record="skip"),
        batch=BatchConfig(views=3, latent_height=16, latent_width=20, text_len=64),
        train=TrainConfig(steps=40_000, global_batch=12_288, micro_batches=12, seed=0,
                          run_dir="runs/acvs_pretrain_5b", checkpoint_every=500, keep_checkpoints=3,
                          init_video_from="checkpoints/wan2.2_ti2v_5b", log_every=10,
                          peak_flops_per_device=459e12),
        optimizer=OptimizerConfig(learning_rate=5e-5, warmup_steps=2_000, schedule="cosine",
                                  end_lr_fraction=0.1, weight_decay=0.01, clip_norm=1.0),
        mesh=MeshConfig(data=-1, fsdp=64, tensor=1),
    )
