"""VAM at CPU size: the tiny Wan + action branch, for the tests and the demo.

Synthetic batches by default; on the demo shards:
    tau0 train --config experiments/vam_tiny.py --set data_source=loader --set data.shard_dirs=/path/a,/path/b
(the loader's latent canvas must match `batch`: 2 views of 4x4 latents, 16 text tokens).

Defined in `tau0_jax.demo.configs` (the demo trains it too).
"""

from tau0_jax.demo.configs import vam_tiny as config

__all__ = ["config"]
