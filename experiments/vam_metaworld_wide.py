"""experiments/vam_metaworld.py at twice the widths: video 8 heads x 32 (256 wide, FFN 1024),
action 8 heads x 16 (128 wide, FFN 512), 4 blocks each; the same data, geometry, regimes and
schedule. The capacity axis of experiments/README.md trains it; the benchmark trains it in
place of the table's VAM with `--set vam_experiment=vam_metaworld_wide.py`.

    tau0 train --config experiments/vam_metaworld_wide.py --set data.shard_dirs=runs/eval_metaworld/shards/train
"""

import dataclasses

from experiments.vam_metaworld import config as narrow_config
from tau0_jax.configs import ExperimentConfig, VAMConfig


def config() -> ExperimentConfig:
    cfg = narrow_config()
    assert isinstance(cfg.model, VAMConfig)  # vam_metaworld's
    video = dataclasses.replace(cfg.model.video, num_attention_heads=8, attention_head_dim=32, ffn_dim=1024)
    action = dataclasses.replace(cfg.model.action, num_attention_heads=8, attention_head_dim=16, ffn_dim=512)
    model = dataclasses.replace(cfg.model, video=video, action=action)
    return dataclasses.replace(
        cfg,
        name="vam_metaworld_wide",
        model=model,
        train=dataclasses.replace(cfg.train, run_dir="runs/vam_metaworld_wide"),
    )
