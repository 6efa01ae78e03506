"""The pod setup the 5.5 B experiments share (VAM and ACVS pre-training, VAM post-training).

Our choices where the paper is silent (override any field with --set):
- mesh for 256 chips: data=4 x fsdp=64 (`data=-1` fills: on 64 chips data=1). Weights and Adam
  moments are split 64 ways (5.5 B x 16 B / 64 ≈ 1.4 GB per chip); gradients are reduced over
  all 256. No tensor parallelism: at width 3072 the per-chip matmuls are already efficient
  and FSDP's all-gathers overlap with the scanned blocks.
- micro_batches=12: 12,288 / 256 chips = 48 samples per chip per step, 4 per micro-batch,
  remat "full" (each scanned block recomputed in the backward pass), bf16 compute, fp32 masters.
- 3 views of 256x320 px -> 16x20 latents per view (canvas 16x60), the paper's 30 Hz window
  (current + 5 future latent frames, 30 actions; ACVS adds 2 memory latents before the
  current one); text truncated to 64 tokens.
- 40 K steps (≈ 5 passes over 1-s windows of 27.3 K h), 2 K warmup, cosine to 10 %.
- peak 459 TFLOP/s per chip (TPU v5p bf16) for MFU; set 989e12 for H100 SXM.
"""

import dataclasses

from tau0_jax.configs import (
    ACVSConfig,
    BatchConfig,
    ExperimentConfig,
    LoaderConfig,
    MeshConfig,
    OptimizerConfig,
    TrainConfig,
    VAMConfig,
    WindowGeometry,
)

SHARD_ROOT = "/data/tau0/shards"
WAN_CHECKPOINT = "checkpoints/wan2.2_ti2v_5b"  # `tau0 convert-wan ... --out checkpoints/wan2.2_ti2v_5b`
MESH = MeshConfig(data=-1, fsdp=64, tensor=1)
BATCH = BatchConfig(views=3, latent_height=16, latent_width=20, text_len=64)


def geometry(model: VAMConfig | ACVSConfig) -> WindowGeometry:
    """The paper's 30 Hz window with the model's memory: VAM sees the current latent only
    (Eq. 1), ACVS two memory latents before it (Eq. 3; the paper does not state M)."""
    memory = model.n_context - 1 if isinstance(model, VAMConfig) else model.memory_frames
    return dataclasses.replace(WindowGeometry.paper_30hz(), memory_frames=memory)


def loader(hours: dict[str, float], model: VAMConfig | ACVSConfig) -> LoaderConfig:
    """The corpus mixed by hours, in fields.SOURCES order (robot, umi, ego, failure); a source
    with 0 hours is left out (no shard set, weight 0)."""
    shard_dirs = tuple(f"{SHARD_ROOT}/{source}" for source, h in hours.items() if h > 0)
    return LoaderConfig(
        shard_dirs=shard_dirs,
        geometry=geometry(model),
        weights=tuple(hours.values()),
        text_len=BATCH.text_len,
        num_workers=8,
        read_threads=4,
        worker_buffer_size=4,
        on_bad_record="skip",
    )


def pretrain(name: str, model: VAMConfig | ACVSConfig, hours: dict[str, float]) -> ExperimentConfig:
    """A pre-training run on the pod: global batch 12,288, AdamW at 5e-5 (paper appendix)."""
    return ExperimentConfig(
        name=name,
        model=model,
        data_source="loader",
        data=loader(hours, model),
        batch=BATCH,
        train=TrainConfig(
            steps=40_000,
            global_batch=12_288,
            micro_batches=12,
            seed=0,
            run_dir=f"runs/{name}",
            checkpoint_every=500,
            keep_checkpoints=3,
            init_video_from=WAN_CHECKPOINT,
            log_every=10,
            peak_flops_per_device=459e12,
        ),
        optimizer=OptimizerConfig(
            learning_rate=5e-5,
            warmup_steps=2_000,
            schedule="cosine",
            end_lr_fraction=0.1,
            weight_decay=0.01,
            clip_norm=1.0,
        ),
        mesh=MESH,
    )
