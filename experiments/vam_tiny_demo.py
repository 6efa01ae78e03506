"""vam_tiny on the demo shards (`python -m data_pipeline synthetic|ingest|build`): 30 Hz control
and 20 fps video, so H_a = 2 x 6 = 12; two canvas views of 4x4 latents.

    tau0 train --config experiments/vam_tiny_demo.py --set data.shard_dirs=shards/demo

Defined in `tau0_jax.demo.configs` (the demo trains it too).
"""

from tau0_jax.demo.configs import vam_tiny_demo as config

__all__ = ["config"]
