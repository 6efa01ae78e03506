"""acvs_tiny on the demo shards (`python -m data_pipeline synthetic|ingest|build`), with the
same window geometry and canvas as vam_tiny_demo.py: 30 Hz control over 20 fps video, so
H_a = 2 x 6 = 12 actions (ACVS action blocks of 6 steps per future latent); two canvas
views (head, left_wrist; the ego clips fill the head slot) of 4x4 latents.

    tau0 train --config experiments/acvs_tiny_demo.py --set data.shard_dirs=shards/demo
"""

import dataclasses

from experiments.acvs_tiny import config as tiny_config
from experiments.vam_tiny_demo import config as vam_demo_config
from tau0_jax.configs import ExperimentConfig


def config() -> ExperimentConfig:
    cfg, vam = tiny_config(), vam_demo_config()
    geometry = vam.data.geometry  # one geometry for both demo models (TTC needs them to agree)
    model = dataclasses.replace(
        cfg.model,
        memory_frames=geometry.memory_frames,
        future_frames=geometry.future_frames,
        action_horizon=geometry.action_horizon,
    )
    return dataclasses.replace(
        cfg,
        name="acvs_tiny_demo",
        model=model,
        data_source="loader",
        data=dataclasses.replace(cfg.data, geometry=geometry, shard_dirs=vam.data.shard_dirs),
        batch=vam.batch,
        train=dataclasses.replace(cfg.train, run_dir="runs/acvs_tiny_demo", log_every=1),
    )
