"""`vam_tiny` on the demo corpus (`make demo`, tau0_jax.demo): the grain loader over the
SYNTHETIC demo shards, with the corpus's clocks.

The synthetic scenes log control at 30 Hz and video at 20 fps (data_pipeline.synthetic), so
one latent frame spans 4 x 1.5 = 6 control steps and the 2 future latents of the tiny
models span H_a = 12 actions (`WindowGeometry.tiny_30hz`). The canvas holds the corpus's
three views (head, left_wrist, ego) of 4x4 latents each (64x64 frames, tiny Wan VAE).

    tau0 train --config experiments/vam_demo.py --set data.shard_dirs=runs/demo/shards
"""

import dataclasses

from data_pipeline.geometry import WindowGeometry
from tau0_jax.train.config import BatchConfig

from vam_tiny import config as tiny_config  # experiments/ is on sys.path (train.config.load_experiment)

GEOMETRY = WindowGeometry.tiny_30hz()  # M 1, H_v 2, H_a 12, 1.5 control steps per video frame
VIEWS = ("head", "left_wrist", "ego")


def config():
    tiny = tiny_config()
    model = dataclasses.replace(tiny.model, n_context=GEOMETRY.n_context, future_frames=GEOMETRY.future_frames,
                                action=dataclasses.replace(tiny.model.action, horizon=GEOMETRY.action_horizon))
    return dataclasses.replace(
        tiny,
        name="vam_demo",
        model=model,
        data_source="loader",
        data=dataclasses.replace(tiny.data, shard_dirs=("runs/demo/shards",), geometry=GEOMETRY, views=VIEWS),
        batch=BatchConfig(views=len(VIEWS), latent_height=4, latent_width=4, text_len=tiny.data.text_len),
        train=dataclasses.replace(tiny.train, run_dir="runs/demo/vam"),
    )
