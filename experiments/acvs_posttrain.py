"""ACVS post-training on downstream tasks, beside vam_posttrain: global batch 384, AdamW at
5e-5 (paper appendix), on the target tasks' robot demonstrations and their failure rollouts.

Shared backbone (paper §5: ACVS is the same Wan DiT as VAM's video branch): the video branch
starts from the post-trained VAM run (`train.init_video_from` reads only its params["video"]),
the action conditioning (zero-initialised ψ_D / ψ_6D: at step 0 ACVS predicts the video VAM
predicts) and the reward head from scratch. To continue the ACVS pre-training run instead:
`--set train.init_from=runs/acvs_pretrain_5b --set train.init_video_from=` (or both: the
pre-trained heads with the VAM backbone).

Our choices: 10 K steps, 500 warmup, constant rate; failure windows weighted like the demos
(1:1); the mesh of vam_posttrain (128 chips, data=2 x fsdp=64, one micro-batch).
"""

import dataclasses

from experiments import pod
from experiments.acvs_pretrain_5b import config as pretrain_config
from tau0_jax.configs import ExperimentConfig, OptimizerConfig


def config() -> ExperimentConfig:
    pre = pretrain_config()
    assert pre.data is not None  # the pretraining experiment reads shards
    return dataclasses.replace(
        pre,
        name="acvs_posttrain",
        data=dataclasses.replace(
            pre.data,
            shard_dirs=(f"{pod.SHARD_ROOT}/posttrain_robot", f"{pod.SHARD_ROOT}/posttrain_failure"),
            weights=(1.0, 0.0, 0.0, 1.0),
        ),
        train=dataclasses.replace(
            pre.train,
            steps=10_000,
            global_batch=384,
            micro_batches=1,
            run_dir="runs/acvs_posttrain",
            init_from=None,
            init_video_from="runs/vam_posttrain",
            checkpoint_every=500,
        ),
        optimizer=OptimizerConfig(learning_rate=5e-5, warmup_steps=500, schedule="constant"),
        mesh=pod.MESH,
    )
