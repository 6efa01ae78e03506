"""`acvs_tiny` on the demo corpus (`make demo`, tau0_jax.demo): the grain loader over the
SYNTHETIC demo shards, with the corpus's clocks (see vam_demo.py: H_a = 12 actions over 2
future latents, i.e. ACVS action blocks of 6 steps; 3 views of 4x4 latents).

    tau0 train --config experiments/acvs_demo.py --set data.shard_dirs=runs/demo/shards
"""

import dataclasses

from tau0_jax.train.config import BatchConfig

from acvs_tiny import config as tiny_config  # experiments/ is on sys.path (train.config.load_experiment)
from vam_demo import GEOMETRY, VIEWS


def config():
    tiny = tiny_config()
    model = dataclasses.replace(tiny.model, memory_frames=GEOMETRY.memory_frames, future_frames=GEOMETRY.future_frames,
                                action_horizon=GEOMETRY.action_horizon)
    return dataclasses.replace(
        tiny,
        name="acvs_demo",
        model=model,
        data_source="loader",
        data=dataclasses.replace(tiny.data, shard_dirs=("runs/demo/shards",), geometry=GEOMETRY, views=VIEWS),
        batch=BatchConfig(views=len(VIEWS), latent_height=4, latent_width=4, text_len=tiny.data.text_len),
        train=dataclasses.replace(tiny.train, run_dir="runs/demo/acvs"),
    )
