"""experiments/acvs_metaworld_vam_sized.py trained on counterfactual branches: from saved
simulator states of the RCS policy's closed-loop decisions, each proposal (and the scripted
expert) run for a whole action horizon, rendered and labelled with the simulator's progress
(tau0_jax.sim.counterfactual; written by `python -m experiments.decision_bank`'s collect
stage through MCAP -> ingest -> build). Every training state has several actions with
different outcomes, which is what a reward head must see to rank candidates.

Only the branch shards: their labels are step-local simulator progress, which the
demonstrations' milestone segments would contradict. The video branch starts from the
benchmark's VAM and the normalisation statistics are VAM's (the policy refuses an ACVS with
others):

    tau0 train --config experiments/acvs_metaworld_counterfactual.py --set data.shard_dirs=BANK/cf_shards \\
        --set data.stats_path=RUN/shards/train/stats.json --set train.init_video_from=RUN/vam \\
        --set train.run_dir=BANK/acvs_counterfactual
"""

import dataclasses

from experiments.acvs_metaworld_vam_sized import config as vam_sized_config
from tau0_jax.configs import ExperimentConfig


def config() -> ExperimentConfig:
    cfg = vam_sized_config()
    return dataclasses.replace(
        cfg,
        name="acvs_metaworld_counterfactual",
        train=dataclasses.replace(
            cfg.train, steps=1500, global_batch=16, run_dir="runs/acvs_metaworld_counterfactual", log_every=25
        ),
    )
