"""ACVS at CPU size: the tiny Wan backbone + action conditioning + reward head (tests, demo).

Synthetic batches by default; on the demo shards:
    tau0 train --config experiments/acvs_tiny.py --set data_source=loader --set data.shard_dirs=/path/a,/path/b

Defined in `tau0_jax.demo.configs` (the demo trains it too).
"""

from tau0_jax.demo.configs import acvs_tiny as config

__all__ = ["config"]
