"""acvs_tiny on the demo shards, with the window geometry and canvas of vam_tiny_demo.py.

    tau0 train --config experiments/acvs_tiny_demo.py --set data.shard_dirs=shards/demo

Defined in `tau0_jax.demo.configs` (the demo trains it too).
"""

from tau0_jax.demo.configs import acvs_tiny_demo as config

__all__ = ["config"]
