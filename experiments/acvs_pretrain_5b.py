"""ACVS pre-training, 5 B: the Wan2.2-TI2V-5B backbone + action conditioning + reward head.

Same corpus as VAM pre-training plus the rollout/failure windows, which supervise video and
(dense, negative) reward; egocentric clips supervise video only (docs/data.md "Supervision masks per source").
Global batch 12,288, AdamW 5e-5 (paper appendix). The paper gives no failure-data hours: the
failure weight 2.0 K h-equivalents is our choice. Mesh, micro-batching and geometry as in
vam_pretrain_5p5b (experiments.pod: M = 2 memory frames where VAM has none, H_v = 5, H_a = 30 in 5 action
blocks of 6).
"""

import dataclasses

from experiments import pod
from tau0_jax.configs import ACVSConfig, ExperimentConfig

HOURS = {"robot": 17.8e3, "umi": 6.5e3, "ego": 3.0e3, "failure": 2.0e3}  # fields.SOURCES order


def model() -> ACVSConfig:
    base = ACVSConfig.tau0_5b()
    # attention "auto" as in vam_pretrain_5p5b: Pallas on TPU, cuDNN on GPU, blockwise on CPU at this length
    return dataclasses.replace(
        base, video=dataclasses.replace(base.video, dtype="bfloat16", remat="full", remat_group=5, attention="auto")
    )


def config() -> ExperimentConfig:
    return pod.pretrain("acvs_pretrain_5b", model(), HOURS)
