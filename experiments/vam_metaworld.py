"""vam_tiny's structure at "small" widths on Meta-World demonstrations (`tau0 sim-demos` -> `python -m data_pipeline
ingest|build`, experiments/eval_metaworld.py): 20 Hz control over 10 fps video
(`render_every` 2), so control_steps_per_frame = 2.0, a latent frame spans 4 x 2 = 8 control
steps and H_a = H_v x 8 = 16 (docs/data.md "Window geometry"); two views (head = corner,
left_wrist = gripperPOV) of 4x4 latents (64x64 images, the tiny VAE's 16x compression).

    tau0 train --config experiments/vam_metaworld.py --set data.shard_dirs=runs/eval_metaworld/shards/train

Deployment samples proposals action-only (u_z = 1, paper §4.3) and the LAR re-query uses a
clean future (u_z = 0), so those two regimes get more weight than vam_tiny's default.
Condition dropout (text 0.1, state 0.1 per sample) trains the unconditional field that
classifier-free guidance (`--set ttc.guidance.kind=cfg`) needs.
"""

import dataclasses

from experiments.vam_tiny import config as tiny_config
from tau0_jax.configs import BatchConfig, ExperimentConfig, VAMConfig, WindowGeometry

CONTROL_STEPS_PER_FRAME = 2.0  # tau0 sim-demos: 20 Hz control, a frame every 2 steps
ACTION_HORIZON = 16  # H_v (2) x 4 frames per latent x 2 control steps per frame


def config() -> ExperimentConfig:
    cfg = tiny_config()
    assert isinstance(cfg.model, VAMConfig) and cfg.data is not None  # vam_tiny's
    model = dataclasses.replace(
        cfg.model,
        # "small" widths: vam_tiny's (video 32 wide, action 16) could not learn goal-directed
        # reaching (5 % at 3,000 steps, docs/inference.md); 4x the widths, 2x the depth
        video=dataclasses.replace(
            cfg.model.video, num_attention_heads=4, attention_head_dim=32, ffn_dim=512, num_layers=4
        ),
        action=dataclasses.replace(
            cfg.model.action, horizon=ACTION_HORIZON, num_attention_heads=4, attention_head_dim=16, ffn_dim=256
        ),
        regime_probs=(0.5, 0.3, 0.2),
        text_dropout=0.1,
        state_dropout=0.1,
    )
    geometry = WindowGeometry(
        memory_frames=model.n_context - 1,
        future_frames=model.future_frames,
        action_horizon=ACTION_HORIZON,
        control_steps_per_frame=CONTROL_STEPS_PER_FRAME,
    )
    return dataclasses.replace(
        cfg,
        name="vam_metaworld",
        model=model,
        data_source="loader",
        data=dataclasses.replace(cfg.data, geometry=geometry, shard_dirs=("shards/metaworld",)),
        batch=BatchConfig(views=2, latent_height=4, latent_width=4, text_len=16),
        train=dataclasses.replace(
            cfg.train, steps=1500, global_batch=8, run_dir="runs/vam_metaworld", checkpoint_every=250, log_every=25
        ),
    )
