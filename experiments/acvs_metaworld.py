"""acvs_tiny on Meta-World demonstrations, with the geometry and canvas of
experiments/vam_metaworld.py (TTC needs the two models to agree): 20 Hz control over 10 fps
video, H_a = 16 actions in ACVS action blocks of 8 control steps per future latent; two
views of 4x4 latents. The perturbed-expert failures (source `failure`, labelled segments)
supervise the reward head.

    tau0 train --config experiments/acvs_metaworld.py --set data.shard_dirs=runs/eval_metaworld/shards/train
"""

import dataclasses

from experiments.acvs_tiny import config as tiny_config
from experiments.vam_metaworld import config as vam_config
from tau0_jax.configs import ACVSConfig, ExperimentConfig


def config() -> ExperimentConfig:
    cfg, vam = tiny_config(), vam_config()
    assert isinstance(cfg.model, ACVSConfig) and cfg.data is not None and vam.data is not None
    geometry = vam.data.geometry
    model = dataclasses.replace(
        cfg.model,
        memory_frames=geometry.memory_frames,
        future_frames=geometry.future_frames,
        action_horizon=geometry.action_horizon,
    )
    return dataclasses.replace(
        cfg,
        name="acvs_metaworld",
        model=model,
        data_source="loader",
        data=dataclasses.replace(cfg.data, geometry=geometry, shard_dirs=vam.data.shard_dirs),
        batch=vam.batch,
        train=dataclasses.replace(
            cfg.train, steps=1500, global_batch=8, run_dir="runs/acvs_metaworld", checkpoint_every=250, log_every=25
        ),
    )
