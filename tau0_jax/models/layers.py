"""Neural-network layers shared by the models (Wan video DiT, action DiT, ACVS, reward head, VAE).

What lives here is generic, not tied to one model's geometry:

    dtype_of(name)            a config's dtype name ("float32", "bfloat16") -> jnp.dtype
    apply_params              a module method on plain params (flax `apply` without mutable collections)
    Dense                     y = x @ kernel + bias in a compute dtype, kernel boxed with logical axis names
    layer_norm, LayerNorm     fp32 LayerNorm over the last axis (the module optionally with scale/bias)
    RMSNorm                   fp32 RMSNorm with a `scale` over the last axis
    Rope, apply_rope          (cos, sin) tables and the rotation of interleaved channel pairs
    rope_angles, rope_from_angles   1D RoPE angles pos·θ^(−2j/d) (float64 numpy) and their fp32 tables
    sinusoid                  Wan's cos-first sinusoidal embedding of flow times
    modulation_init(dim)      the N(0, 1/dim) initialiser of the AdaLN `modulation` parameters

Parameter names (`kernel`, `bias`, `scale`) and logical axis names are part of the checkpoint
format: the converters in `tau0_jax.convert` depend on them.
"""

from __future__ import annotations

import math
from collections.abc import Callable
from typing import Any

import jax
import jax.numpy as jnp
import numpy as np
from flax import linen as nn

__all__ = [
    "Dense",
    "LayerNorm",
    "RMSNorm",
    "Rope",
    "apply_params",
    "apply_rope",
    "dtype_of",
    "layer_norm",
    "modulation_init",
    "rope_angles",
    "rope_from_angles",
    "sinusoid",
]

Rope = tuple[jax.Array, jax.Array]  # (cos, sin), each [N, head_dim // 2]


def dtype_of(name: str):
    """The jnp dtype a config names ("float32", "bfloat16", ...)."""
    return jnp.dtype(name)


def apply_params(module: nn.Module, params, *args, method: Callable[..., Any] | None = None) -> Any:
    """`module.apply({"params": params}, *args, method=method)`: the method's output. With no
    mutable collections flax returns the output alone; its `apply` annotation also allows the
    (output, updated variables) pair that `mutable=` gives, so this says which one it is."""
    return module.apply({"params": params}, *args, method=method)


# ----------------------------------------------------------------------------------------
# Dense and norms
# ----------------------------------------------------------------------------------------


class Dense(nn.Module):
    """y = x @ kernel + bias, computed in `dtype` (kernel [in, out] boxed with `names`)."""

    features: int
    names: tuple[str | None, str | None]
    dtype: Any = jnp.float32
    param_dtype: Any = jnp.float32
    kernel_init: Callable = nn.initializers.xavier_uniform()

    @nn.compact
    def __call__(self, x):
        kernel = self.param(
            "kernel",
            nn.with_logical_partitioning(self.kernel_init, self.names),
            (x.shape[-1], self.features),
            self.param_dtype,
            unbox=True,
        )
        bias = self.param(
            "bias",
            nn.with_logical_partitioning(nn.initializers.zeros, (self.names[1],)),
            (self.features,),
            self.param_dtype,
            unbox=True,
        )
        return jnp.dot(x.astype(self.dtype), kernel.astype(self.dtype)) + bias.astype(self.dtype)


def layer_norm(x, eps):
    """LayerNorm without affine over the last axis, in fp32."""
    x = x.astype(jnp.float32)
    mean = jnp.mean(x, axis=-1, keepdims=True)
    var = jnp.mean(jnp.square(x - mean), axis=-1, keepdims=True)
    return (x - mean) * jax.lax.rsqrt(var + eps)


class LayerNorm(nn.Module):
    """fp32 LayerNorm; with `affine` it has `scale` and `bias` (Wan's norm3)."""

    eps: float
    affine: bool = False
    param_dtype: Any = jnp.float32

    @nn.compact
    def __call__(self, x):
        y = layer_norm(x, self.eps)
        if self.affine:
            d = x.shape[-1]
            scale = self.param(
                "scale",
                nn.with_logical_partitioning(nn.initializers.ones, ("norm",)),
                (d,),
                self.param_dtype,
                unbox=True,
            )
            bias = self.param(
                "bias",
                nn.with_logical_partitioning(nn.initializers.zeros, ("norm",)),
                (d,),
                self.param_dtype,
                unbox=True,
            )
            y = y * scale.astype(jnp.float32) + bias.astype(jnp.float32)
        return y


class RMSNorm(nn.Module):
    """fp32 RMSNorm with a `scale`, over the last axis (all heads at once for Wan's q/k)."""

    eps: float
    param_dtype: Any = jnp.float32

    @nn.compact
    def __call__(self, x):
        scale = self.param(
            "scale",
            nn.with_logical_partitioning(nn.initializers.ones, ("norm",)),
            (x.shape[-1],),
            self.param_dtype,
            unbox=True,
        )
        x32 = x.astype(jnp.float32)
        y = x32 * jax.lax.rsqrt(jnp.mean(jnp.square(x32), axis=-1, keepdims=True) + self.eps)
        return y * scale.astype(jnp.float32)


def modulation_init(dim: int) -> Callable:
    """Initialiser of an AdaLN `modulation` parameter: N(0, 1) / sqrt(dim), as Wan's."""
    return lambda key, shape, dtype: jax.random.normal(key, shape, dtype) / math.sqrt(dim)


# ----------------------------------------------------------------------------------------
# RoPE
# ----------------------------------------------------------------------------------------


def apply_rope(x, rope: Rope):
    """Rotate interleaved channel pairs (x[2i], x[2i+1]) by the token's angles.

    x [B, N, H, Dh]; cos/sin [N, Dh/2]. Same as Wan's complex multiply / diffusers'
    `apply_rotary_emb` with repeat-interleaved tables.
    """
    cos, sin = rope
    b, n, h, d = x.shape
    pairs = x.astype(jnp.float32).reshape(b, n, h, d // 2, 2)
    x1, x2 = pairs[..., 0], pairs[..., 1]
    c, s = cos[None, :, None, :], sin[None, :, None, :]
    out = jnp.stack([x1 * c - x2 * s, x1 * s + x2 * c], axis=-1)
    return out.reshape(b, n, h, d).astype(x.dtype)


def rope_angles(num_positions: int, dim: int, theta: float) -> np.ndarray:
    """1D RoPE angles [num_positions, dim // 2] (float64 numpy, positions are static):
    pair j of position p turns by p·theta^(−2j/dim)."""
    freqs = 1.0 / theta ** (np.arange(0, dim, 2, dtype=np.float64) / dim)  # [dim/2]
    return np.arange(num_positions, dtype=np.float64)[:, None] * freqs


def rope_from_angles(angles: np.ndarray) -> Rope:
    """(cos, sin) tables in fp32 of float64 angles [N, head_dim // 2]."""
    return jnp.asarray(np.cos(angles), jnp.float32), jnp.asarray(np.sin(angles), jnp.float32)


# ----------------------------------------------------------------------------------------
# Time embedding
# ----------------------------------------------------------------------------------------


def sinusoid(positions, dim: int):
    """Wan's sinusoidal embedding, cos first: [cos(p·f_i), sin(p·f_i)], f_i = 10000^(-i/(dim/2))."""
    half = dim // 2
    freqs = jnp.exp(-math.log(10000.0) * jnp.arange(half, dtype=jnp.float32) / half)
    angles = positions.astype(jnp.float32)[..., None] * freqs
    return jnp.concatenate([jnp.cos(angles), jnp.sin(angles)], axis=-1)
