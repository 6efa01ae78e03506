"""VAM at CPU size: the tiny Wan + action branch, for the tests and the demo.

Synthetic batches by default; on the demo shards:
    tau0 train --config experiments/vam_tiny.py --set data_source=loader --set data.shard_dirs=/path/a,/path/b
(the loader's latent canvas must match `batch`: 2 views of 4x4 latents, 16 text tokens).
"""

import dataclasses

from data_pipeline.schema import ACTION_DIM, STATE_DIM
from tau0_jax.configs import (
    BatchConfig,
    ExperimentConfig,
    LoaderConfig,
    MeshConfig,
    OptimizerConfig,
    TrainConfig,
    VAMConfig,
    WindowGeometry,
)


def config() -> ExperimentConfig:
    tiny = VAMConfig.tiny()  # n_context 2 (1 memory + current), H_v 2, H_a 8
    # the unified 37-dim action/state vectors the loader emits (data_pipeline.schema)
    model = dataclasses.replace(
        tiny, action=dataclasses.replace(tiny.action, action_dim=ACTION_DIM, state_dim=STATE_DIM)
    )
    return ExperimentConfig(
        name="vam_tiny",
        model=model,
        data_source="synthetic",
        data=LoaderConfig(
            geometry=WindowGeometry(
                memory_frames=model.n_context - 1,
                future_frames=model.future_frames,
                action_horizon=model.action.horizon,
                control_steps_per_frame=1.0,
            ),
            text_len=16,
            num_workers=0,
        ),
        batch=BatchConfig(views=2, latent_height=4, latent_width=4, text_len=16),
        train=TrainConfig(steps=200, global_batch=4, run_dir="runs/vam_tiny", checkpoint_every=50, log_every=10),
        optimizer=OptimizerConfig(learning_rate=1e-3, warmup_steps=10, schedule="cosine"),
        mesh=MeshConfig(data=1, fsdp=-1, tensor=1),
    )
