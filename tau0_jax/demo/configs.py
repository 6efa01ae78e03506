"""The CPU-sized experiments of the tests and the demo, as functions of the package.

`tau0 train --config` takes them by name (`tau0_jax.demo.configs:vam_tiny_demo`) or through
the experiment files of the same names in `experiments/`, which re-export them.

    vam_tiny()        VAM at CPU size: the tiny Wan + action branch, synthetic batches
    acvs_tiny()       ACVS at CPU size: the tiny Wan backbone + action conditioning + reward head
    vam_tiny_demo()   vam_tiny on the demo shards: 30 Hz control over 20 fps video
    acvs_tiny_demo()  acvs_tiny with the same window geometry and canvas as vam_tiny_demo
    acvs_beside(vam)  acvs_tiny with the geometry, canvas and shards of any VAM experiment

Both tiny models run on 2 views of 4x4 latents with 16 text tokens. The demo shards come
from `python -m data_pipeline synthetic|ingest|build`: 30 Hz control and 20 fps video, so a
latent frame spans 6 control steps and H_a = 2 x 6 = 12 (ACVS action blocks of 6 steps per
future latent); the two canvas views are head and left_wrist (the ego clips fill the head
slot, `LoaderConfig.view_slots`).
"""

from __future__ import annotations

import dataclasses

from tau0_jax.base.schema import ACTION_DIM, STATE_DIM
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

__all__ = ["acvs_beside", "acvs_tiny", "acvs_tiny_demo", "vam_tiny", "vam_tiny_demo"]


def _tiny_experiment(name: str, model, geometry: WindowGeometry) -> ExperimentConfig:
    return ExperimentConfig(
        name=name,
        model=model,
        data_source="synthetic",
        data=LoaderConfig(geometry=geometry, text_len=16, num_workers=0),
        batch=BatchConfig(views=2, latent_height=4, latent_width=4, text_len=16),
        train=TrainConfig(steps=200, global_batch=4, run_dir=f"runs/{name}", checkpoint_every=50, log_every=10),
        optimizer=OptimizerConfig(learning_rate=1e-3, warmup_steps=10, schedule="cosine"),
        mesh=MeshConfig(data=1, fsdp=-1, tensor=1),
    )


def vam_tiny() -> ExperimentConfig:
    tiny = VAMConfig.tiny()  # n_context 2 (1 memory + current), H_v 2, H_a 8
    # the unified 37-dim action/state vectors the loader emits (tau0_jax.base.schema)
    model = dataclasses.replace(
        tiny, action=dataclasses.replace(tiny.action, action_dim=ACTION_DIM, state_dim=STATE_DIM)
    )
    geometry = WindowGeometry(
        memory_frames=model.n_context - 1,
        future_frames=model.future_frames,
        action_horizon=model.action.horizon,
        control_steps_per_frame=1.0,
    )
    return _tiny_experiment("vam_tiny", model, geometry)


def acvs_tiny() -> ExperimentConfig:
    model = dataclasses.replace(ACVSConfig.tiny(), action_dim=ACTION_DIM)  # M 1, H_v 2, H_a 8
    geometry = WindowGeometry(
        memory_frames=model.memory_frames,
        future_frames=model.future_frames,
        action_horizon=model.action_horizon,
        control_steps_per_frame=1.0,
    )
    return _tiny_experiment("acvs_tiny", model, geometry)


def vam_tiny_demo() -> ExperimentConfig:
    cfg = vam_tiny()
    assert isinstance(cfg.model, VAMConfig) and cfg.data is not None
    model = dataclasses.replace(cfg.model, action=dataclasses.replace(cfg.model.action, horizon=12))
    geometry = WindowGeometry(
        memory_frames=model.n_context - 1,
        future_frames=model.future_frames,
        action_horizon=12,
        control_steps_per_frame=1.5,
    )
    return dataclasses.replace(
        cfg,
        name="vam_tiny_demo",
        model=model,
        data_source="loader",
        data=dataclasses.replace(cfg.data, geometry=geometry, shard_dirs=("shards/demo",)),
        batch=BatchConfig(views=2, latent_height=4, latent_width=4, text_len=16),
        train=dataclasses.replace(cfg.train, run_dir="runs/vam_tiny_demo", log_every=1),
    )


def acvs_beside(vam: ExperimentConfig, name: str, **train) -> ExperimentConfig:
    """acvs_tiny with the window geometry, canvas and shards of the VAM experiment `vam` (test-time
    computation needs the two models to agree on them); `train` replaces TrainConfig fields,
    and the run directory is `runs/<name>`."""
    cfg = acvs_tiny()
    assert cfg.data is not None and vam.data is not None
    geometry = vam.data.geometry
    model = dataclasses.replace(
        cfg.model,
        memory_frames=geometry.memory_frames,
        future_frames=geometry.future_frames,
        action_horizon=geometry.action_horizon,
    )
    return dataclasses.replace(
        cfg,
        name=name,
        model=model,
        data_source="loader",
        data=dataclasses.replace(cfg.data, geometry=geometry, shard_dirs=vam.data.shard_dirs),
        batch=vam.batch,
        train=dataclasses.replace(cfg.train, run_dir=f"runs/{name}", **train),
    )


def acvs_tiny_demo() -> ExperimentConfig:
    return acvs_beside(vam_tiny_demo(), "acvs_tiny_demo", log_every=1)
