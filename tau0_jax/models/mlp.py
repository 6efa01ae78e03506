"""A two-layer MLP with logical axis names: the smallest model that exercises sharding.

Used by the foundation tests and by `tau0 mesh` to show how logical names become shardings.
"""

from __future__ import annotations

import jax
import jax.numpy as jnp
from flax import linen as nn

from tau0_jax.configs import MLPConfig
from tau0_jax.models.layers import apply_params


class MLP(nn.Module):
    cfg: MLPConfig

    @nn.compact
    def __call__(self, x):  # x: [B, features]
        init = nn.initializers.lecun_normal()
        w1 = self.param(
            "w1", nn.with_logical_partitioning(init, ("embed", "mlp")), (self.cfg.features, self.cfg.hidden), unbox=True
        )
        b1 = self.param(
            "b1", nn.with_logical_partitioning(nn.initializers.normal(0.1), ("mlp",)), (self.cfg.hidden,), unbox=True
        )
        w2 = self.param(
            "w2", nn.with_logical_partitioning(init, ("mlp", "embed")), (self.cfg.hidden, self.cfg.features), unbox=True
        )
        h = jax.nn.gelu(x @ w1 + b1)
        return h @ w2


def init_boxed(cfg: MLPConfig, rng: jax.Array):
    return MLP(cfg).init(rng, jnp.zeros((1, cfg.features)))["params"]


def forward(cfg: MLPConfig, params, x: jax.Array) -> jax.Array:
    return apply_params(MLP(cfg), params, x)
