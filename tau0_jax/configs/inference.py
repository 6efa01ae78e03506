"""Inference configs: test-time computation."""

from __future__ import annotations

from tau0_jax.configs.base import register


@register
class TTCConfig:
    """Knobs of one TTC decision. The paper uses N = 4 proposals (§7, TTC ablation)."""

    num_candidates: int = 4  # N
    rcs_times: int = 4  # K
    rcs_grid: str = "stratified"
    gamma: float = float("-inf")  # reliability threshold on max RCS (calibrate_gamma); −inf: never ACVS
    num_steps: int = 10  # VAM action sampling steps (proposals and the LAR query)
    shift: float = 1.0  # VAM sampling schedule shift
    acvs_num_steps: int = 10  # ACVS rollout steps (schedule shift: ACVSConfig.sampling_shift)
