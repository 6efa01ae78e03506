"""VAM pre-training, 5.5 B (Wan2.2-TI2V-5B video branch + 0.5 B action branch).

Paper appendix: 27.3 K hours (robot teleoperation 17.8 K h, UMI 6.5 K h, egocentric 3.0 K h;
rollout/failure windows train ACVS, never a VAM imitation target), global batch 12,288,
AdamW at 5e-5. The video branch starts from the converted Wan2.2-TI2V-5B checkpoint. Mesh,
micro-batching, geometry and schedule: experiments.pod (1,440 video + 31 action/state
tokens per sample).
"""

import dataclasses

from experiments import pod
from tau0_jax.configs import ExperimentConfig, VAMConfig

HOURS = {"robot": 17.8e3, "umi": 6.5e3, "ego": 3.0e3, "failure": 0.0}  # fields.SOURCES order


def model() -> VAMConfig:
    base = VAMConfig.tau0_5p5b()
    return dataclasses.replace(
        base,
        # attention "auto": the Pallas flash kernel on TPU, cuDNN on GPU, blockwise on CPU at this
        # length (tau0_jax.models.attention): no [B, H, N, N] logits held (experiments/README.md)
        # remat_group 5: two-level remat, 11 stored layer inputs instead of 30 (wan.scan_blocks)
        video=dataclasses.replace(
            base.video, dtype="bfloat16", remat="full", remat_group=5, text_len=512, attention="auto"
        ),
        action=dataclasses.replace(base.action, dtype="bfloat16", attention="auto"),
    )


def config() -> ExperimentConfig:
    return pod.pretrain("vam_pretrain_5p5b", model(), HOURS)
