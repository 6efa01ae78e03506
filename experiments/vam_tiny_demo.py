"""vam_tiny on the demo shards (`python -m data_pipeline synthetic|ingest|build`): 30 Hz control
and 20 fps video, so a latent frame spans 6 control steps and H_a = 2 x 6 = 12; two canvas
views (head, left_wrist; the ego clips fill the head slot, LoaderConfig.view_slots) of 4x4
latents.

    tau0 train --config experiments/vam_tiny_demo.py --set data.shard_dirs=shards/demo
"""

import dataclasses

from experiments.vam_tiny import config as tiny_config
from tau0_jax.configs import BatchConfig, ExperimentConfig, WindowGeometry


def config() -> ExperimentConfig:
    cfg = tiny_config()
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
