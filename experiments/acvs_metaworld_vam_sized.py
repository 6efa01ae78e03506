"""experiments/acvs_metaworld.py with VAM's video backbone: the video branch as wide and deep as
experiments/vam_metaworld.py's (4 blocks, 4 heads of 32, FFN 512; the tiny ACVS has 2 blocks
32 wide), a reward head 64 wide reading blocks 1 and 3, and ψ_D / ψ_6D scaled with the width.
The paper shares one Wan backbone between VAM and ACVS (§5); here the video branch starts from
a trained VAM's (`train.init_video_from`, the VAM run directory), so the simulator begins from
what VAM learned of the scenes and only has to learn the action conditioning and the reward.

    tau0 train --config experiments/acvs_metaworld_vam_sized.py \\
        --set data.shard_dirs=RUN/shards/train --set train.init_video_from=RUN/vam \\
        --set train.run_dir=RUN/acvs_vam_sized
"""

import dataclasses

from experiments.acvs_metaworld import config as acvs_config
from experiments.vam_metaworld import config as vam_config
from tau0_jax.configs import ACVSConfig, ExperimentConfig, VAMConfig


def config() -> ExperimentConfig:
    cfg, vam = acvs_config(), vam_config()
    assert isinstance(cfg.model, ACVSConfig) and isinstance(vam.model, VAMConfig)
    video = vam.model.video  # the same shape, so the trained VAM's video params load into it
    width = video.num_attention_heads * video.attention_head_dim
    model = dataclasses.replace(
        cfg.model,
        video=video,
        reward=dataclasses.replace(
            cfg.model.reward, width=64, num_heads=4, ffn_dim=128, read_blocks=(1, video.num_layers - 1)
        ),
        psi_d_hidden=width,
        psi_6d_hidden=2 * width,
    )
    return dataclasses.replace(
        cfg,
        name="acvs_metaworld_vam_sized",
        model=model,
        train=dataclasses.replace(cfg.train, run_dir="runs/acvs_metaworld_vam_sized"),
    )
