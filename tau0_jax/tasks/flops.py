"""Analytic training FLOPs and tokens per sample of the trainable model kinds (fwd + bwd =
3 x fwd; what `tau0 plan` and the training log report as MFU)."""

from __future__ import annotations

from tau0_jax.configs import ACVSConfig, BatchConfig, MLPConfig, VAMConfig
from tau0_jax.models import vam, wan

__all__ = ["acvs_flops", "acvs_tokens", "mlp_flops", "vam_flops", "vam_tokens", "video_tokens"]


def mlp_flops(cfg: MLPConfig, b: BatchConfig) -> float:
    return 3 * 2 * 2 * cfg.features * cfg.hidden  # two F·H matmuls, 2 FLOPs/MAC, bwd = 2 x fwd


def video_tokens(cfg: VAMConfig | ACVSConfig, b: BatchConfig) -> int:
    pt, ph, pw = cfg.video.patch_size
    return (cfg.num_frames // pt) * (b.latent_height // ph) * (b.views * b.latent_width // pw)


def vam_flops(cfg: VAMConfig, b: BatchConfig) -> float:
    return 3 * vam.forward_flops(cfg, video_tokens(cfg, b), b.text_len + 1)


def acvs_flops(cfg: ACVSConfig, b: BatchConfig) -> float:
    """The Wan backbone's FLOPs; ψ_D/ψ_6D and the reward head (< 2% at 5B) are not counted."""
    return 3 * wan.forward_flops(cfg.video, video_tokens(cfg, b), b.text_len + 1)


def vam_tokens(cfg: VAMConfig, b: BatchConfig) -> int:
    """Video tokens plus the action chunk and the state token."""
    return video_tokens(cfg, b) + cfg.action.horizon + 1


def acvs_tokens(cfg: ACVSConfig, b: BatchConfig) -> int:
    """Video tokens plus the action tokens."""
    return video_tokens(cfg, b) + cfg.action_horizon
