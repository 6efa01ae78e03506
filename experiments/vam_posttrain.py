"""VAM post-training on downstream tasks: global batch 384, AdamW at 5e-5 (paper appendix),
starting from all params of the pre-training run (`train.init_from`).

Our choices: robot demonstrations of the target tasks only; 10 K steps, 500 warmup, constant
rate; the same 5.5 B model and mesh as pre-training (384 / 256 chips does not divide: use
128 chips, data=2 x fsdp=64, 3 samples per chip, one micro-batch).
"""

import dataclasses

from experiments import pod
from experiments.vam_pretrain_5p5b import config as pretrain_config
from tau0_jax.configs import ExperimentConfig, OptimizerConfig


def config() -> ExperimentConfig:
    pre = pretrain_config()
    assert pre.data is not None  # the pretraining experiment reads shards
    return dataclasses.replace(
        pre,
        name="vam_posttrain",
        data=dataclasses.replace(
            pre.data, shard_dirs=(f"{pod.SHARD_ROOT}/posttrain_robot",), weights=(1.0, 0.0, 0.0, 0.0)
        ),
        train=dataclasses.replace(
            pre.train,
            steps=10_000,
            global_batch=384,
            micro_batches=1,
            run_dir="runs/vam_posttrain",
            init_from="runs/vam_pretrain_5p5b",
            init_video_from=None,
            checkpoint_every=500,
        ),
        optimizer=OptimizerConfig(learning_rate=5e-5, warmup_steps=500, schedule="constant"),
        mesh=pod.MESH,
    )
