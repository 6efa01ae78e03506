"""acvs_tiny on Meta-World demonstrations, with the geometry and canvas of
experiments/vam_metaworld.py (TTC needs the two models to agree): 20 Hz control over 10 fps
video, H_a = 16 actions in ACVS action blocks of 8 control steps per future latent; two
views of 4x4 latents. The perturbed-expert failures (source `failure`, labelled segments)
supervise the reward head.

    tau0 train --config experiments/acvs_metaworld.py --set data.shard_dirs=runs/eval_metaworld/shards/train
"""

from experiments.vam_metaworld import config as vam_config
from tau0_jax.configs import ExperimentConfig
from tau0_jax.demo.configs import acvs_beside


def config() -> ExperimentConfig:
    return acvs_beside(vam_config(), "acvs_metaworld", steps=1500, global_batch=8, checkpoint_every=250, log_every=25)
