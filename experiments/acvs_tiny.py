"""ACVS at CPU size: the tiny Wan backbone + action conditioning + reward head (tests, demo).

Synthetic batches by default; on the demo shards:
    tau0 train --config experiments/acvs_tiny.py --set data_source=loader --set data.shard_dirs=/path/a,/path/b
"""

import dataclasses

from data_pipeline.schema import ACTION_DIM
from tau0_jax.configs import (
    ACVSConfig,
    BatchConfig,
    ExperimentConfig,
    LoaderConfig,
    MeshConfig,
    OptimizerConfig,
    TrainConfig,
    WindowGeometry,
)


def config() -> ExperimentConfig:
    model = dataclasses.replace(ACVSConfig.tiny(), action_dim=ACTION_DIM)  # M 1, H_v 2, H_a 8
    return ExperimentConfig(
        name="acvs_tiny",
        model=model,
        data_source="synthetic",
        data=LoaderConfig(
            geometry=WindowGeometry(
                memory_frames=model.memory_frames,
                future_frames=model.future_frames,
                action_horizon=model.action_horizon,
                control_steps_per_frame=1.0,
            ),
            text_len=16,
            num_workers=0,
        ),
        batch=BatchConfig(views=2, latent_height=4, latent_width=4, text_len=16),
        train=TrainConfig(steps=200, global_batch=4, run_dir="runs/acvs_tiny", checkpoint_every=50, log_every=10),
        optimizer=OptimizerConfig(learning_rate=1e-3, warmup_steps=10, schedule="cosine"),
        mesh=MeshConfig(data=1, fsdp=-1, tensor=1),
    )
