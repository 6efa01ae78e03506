"""The tiny models every test module shares, and the one helper that makes parameters non-zero.

At initialisation several leaves are zero (Wan's output head, the ψ_D / ψ_6D last layers, the
reward head's last layer, AdaLN tables), so the action branch ignores the video K/V and ACVS
ignores the actions: a test on such parameters would be blind. `nonzero_params` adds
scale·N(0, 1) noise to every leaf, as training would move them. The root conftest's session
fixtures `tiny_vam` and `tiny_acvs` hold these parameters once per pytest process; with the
persistent compilation cache (tests/conftest.py) their jitted programs compile once per run.
"""

from __future__ import annotations

import dataclasses

import jax
import jax.numpy as jnp
import numpy as np

from tau0_jax.configs import ACVSConfig, VAMConfig
from tau0_jax.models import acvs, vam


def nonzero_params(params, seed: int, scale: float = 0.2):
    """params + scale·N(0, 1) on every leaf (numpy draws from `seed`, each leaf's dtype kept)."""
    rng = np.random.default_rng(seed)
    return jax.tree.map(
        lambda x: jnp.asarray(np.asarray(x, np.float32) + scale * rng.standard_normal(x.shape), x.dtype), params
    )


def tiny_vam_model() -> tuple[VAMConfig, dict]:
    cfg = VAMConfig.tiny()
    return cfg, nonzero_params(jax.jit(vam.init_params, static_argnums=0)(cfg, jax.random.key(0)), 10)


def tiny_acvs_model(vam_cfg: VAMConfig) -> tuple[ACVSConfig, dict]:
    """The tiny ACVS with the tiny VAM's action dim (they score the same chunks)."""
    cfg = dataclasses.replace(ACVSConfig.tiny(), action_dim=vam_cfg.action.action_dim)
    return cfg, nonzero_params(jax.jit(acvs.init_params, static_argnums=0)(cfg, jax.random.key(1)), 11)
