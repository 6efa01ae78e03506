"""VAM pre-training, 5.5 B (Wan2.2-TI2V-5B video branch + 0.5 B action branch).

Paper appendix: 27.3 K hours (robot teleoperation 17.8 K h, UMI 6.5 K h, egocentric 3.0 K h;
rollout/failure windows train ACVS, never a VAM imitation target), global batch 12,288,
AdamW at 5e-5. The video branch starts from the converted Wan2.2-TI2V-5B checkpoint
(`tau0 convert-wan ... --out checkpoints/wan2.2_ti2v_5b`).

Our choices where the paper is silent (override with --set):
- mesh for 256 chips: data=4 x fsdp=64 (`data=-1` fills: on 64 chips data=1). Weights and Adam
  moments are split 64 ways (5.5 B x 16 B / 64 ≈ 1.4 GB per chip); gradients are reduced over
  all 256. No tensor parallelism: at width 3072 the per-chip matmuls are already efficient
  and FSDP's all-gathers overlap with the scanned blocks.
- micro_batches=12: 12,288 / 256 chips = 48 samples per chip per step, 4 per micro-batch,
  remat "full" (each scanned block recomputed in the backward pass), bf16 compute, fp32 masters.
- 3 views of 256x320 px -> 16x20 latents per view (canvas 16x60), 8 latent frames
  (2 memory + current + 5 future): 1,920 video + 31 action/state tokens per sample.
- 40 K steps (≈ 5 passes over 1-s windows of 27.3 K h), 2 K warmup, cosine to 10 %.
- peak 459 TFLOP/s per chip (TPU v5p bf16) for MFU; set 989e12 for H100 SXM.
"""

import dataclasses

from data_pipeline.geometry import WindowGeometry
from data_pipeline.loader import LoaderConfig
from tau0_jax.configs import VAMConfig
from tau0_jax.sharding import MeshConfig
from tau0_jax.train.config import BatchConfig, ExperimentConfig, OptimizerConfig, TrainConfig

HOURS = {"robot": 17.8e3, "umi": 6.5e3, "ego": 3.0e3, "failure": 0.0}  # fields.SOURCES order
SHARDS = ("/data/tau0/shards/robot", "/data/tau0/shards/umi", "/data/tau0/shards/ego")


def model() -> VAMConfig:
    base = VAMConfig.tau0_5p5b()
    return dataclasses.replace(
        base,
        video=dataclasses.replace(base.video, dtype="bfloat16", remat="full", text_len=512),
        action=dataclasses.replace(base.action, dtype="bfloat16"),
    )


def config() -> ExperimentConfig:
    m = model()
    return ExperimentConfig(
        name="vam_pretrain_5p5b",
        kind="vam",
        model=m,
        data_source="loader",
        data=LoaderConfig(shard_dirs=SHARDS, geometry=WindowGeometry.paper_30hz(),
                          weights=tuple(HOURS.values()), text_len=64, num_workers=8, read_threads=4,
                          worker_buffer_size=4, on_bad_record="skip"),
        batch=BatchConfig(views=3, latent_height=16, latent_width=20, text_len=64),
        train=TrainConfig(steps=40_000, global_batch=12_288, micro_batches=12, seed=0,
                          run_dir="runs/vam_pretrain_5p5b", checkpoint_every=500, keep_checkpoints=3,
                          init_video_from="checkpoints/wan2.2_ti2v_5b", log_every=10,
                          peak_flops_per_device=459e12),
        optimizer=OptimizerConfig(learning_rate=5e-5, warmup_steps=2_000, schedule="cosine",
                                  end_lr_fraction=0.1, weight_decay=0.01, clip_norm=1.0),
        mesh=MeshConfig(data=-1, fsdp=64, tensor=1),
    )
