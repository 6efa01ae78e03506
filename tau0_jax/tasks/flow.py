"""Rectified-flow matching: noising, velocity targets, time samplers, Euler sampling.

Convention (docs/design.md "Flow matching", Wan's and diffusers'): flow time u ∈ [0, 1], u = 0 is data and
u = 1 is pure noise,

    x_u = (1 − u)·x0 + u·ε,        v = dx_u/du = ε − x0,

and sampling integrates from u = 1 to u = 0 with Euler steps x ← x + (u_next − u)·v̂(x, u).
The paper's L_VAM (Eq. 2) regresses both video latents and action chunks onto v.

`u` arguments broadcast against the data from its leading dims: u of shape [B] or [B, T]
applies to x [B, T, ...] per sample or per (sample, frame).
"""

from __future__ import annotations

from collections.abc import Callable
from typing import Any

import jax
import jax.numpy as jnp
import numpy as np

from tau0_jax.configs import TimeSamplerConfig

__all__ = ["euler_sample", "expand_time", "noise", "sample_time", "sampling_schedule", "shift_time", "velocity_target"]


def expand_time(u: jax.Array, x: jax.Array) -> jax.Array:
    """u [leading dims of x] -> broadcastable to x by appending singleton dims."""
    u = jnp.asarray(u, jnp.float32)
    if u.ndim > x.ndim or tuple(x.shape[: u.ndim]) != tuple(u.shape):
        raise ValueError(f"flow time of shape {u.shape} does not match the leading dims of data {x.shape}")
    return u.reshape(u.shape + (1,) * (x.ndim - u.ndim))


def noise(x0: jax.Array, eps: jax.Array, u: jax.Array) -> jax.Array:
    """x_u = (1 − u)·x0 + u·ε (u broadcast from x0's leading dims)."""
    ue = expand_time(u, x0).astype(x0.dtype)
    return (1 - ue) * x0 + ue * eps


def velocity_target(x0: jax.Array, eps: jax.Array) -> jax.Array:
    """v = ε − x0, the regression target of flow matching."""
    return eps - x0


def shift_time(u: jax.Array, shift: float) -> jax.Array:
    """Wan's timestep shift σ' = s·σ / (1 + (s − 1)·σ) (s = 1: identity; s > 1: noisier)."""
    if shift == 1.0:
        return u
    return shift * u / (1 + (shift - 1) * u)


def sample_time(rng: jax.Array, shape: tuple[int, ...], cfg: TimeSamplerConfig) -> jax.Array:
    """Training flow times of `shape`, in [0, 1] (see TimeSamplerConfig for the samplers).

    "beta" is π0's sampler written in our convention: π0 uses τ = 1 − u (τ = 1 data) with
    (s − τ)/s ~ Beta(1.5, 1), s = 0.999; hence u = 1 − s·(1 − x), x ~ Beta(a, b).
    """
    if cfg.kind == "uniform":
        u = jax.random.uniform(rng, shape)
    elif cfg.kind == "logit_normal":
        u = jax.nn.sigmoid(cfg.logit_mean + cfg.logit_std * jax.random.normal(rng, shape))
    elif cfg.kind == "beta":
        x = jax.random.beta(rng, cfg.beta_a, cfg.beta_b, shape)
        u = 1.0 - cfg.beta_max * (1.0 - x)
    else:
        raise ValueError(f"TimeSamplerConfig.kind={cfg.kind!r} is not one of uniform, logit_normal, beta")
    return shift_time(u, cfg.shift).astype(jnp.float32)


def sampling_schedule(num_steps: int, shift: float = 1.0) -> np.ndarray:
    """Euler grid [num_steps + 1] from u = 1 to u = 0: linspace, then Wan's shift (0 stays 0)."""
    if num_steps < 1:
        raise ValueError(f"num_steps must be >= 1, got {num_steps}")
    u = np.linspace(1.0, 0.0, num_steps + 1)
    if shift != 1.0:
        u = shift * u / (1 + (shift - 1) * u)
    return u.astype(np.float32)


def euler_sample(velocity_fn: Callable[[Any, jax.Array], Any], x_init: Any, schedule: jax.Array | np.ndarray) -> Any:
    """Integrate dx/du = v̂(x, u) from schedule[0] to schedule[-1] with Euler steps.

    velocity_fn(x, u) -> v with the structure of x (any pytree; u is a scalar);
    x ← x + (u_{k+1} − u_k)·v̂(x, u_k) for k = 0 .. len(schedule) − 2, in a lax.fori_loop.
    """
    schedule = jnp.asarray(schedule, jnp.float32)
    num_steps = schedule.shape[0] - 1

    def step(k, x):
        u, u_next = schedule[k], schedule[k + 1]
        v = velocity_fn(x, u)
        return jax.tree.map(lambda xi, vi: (xi + (u_next - u) * vi).astype(xi.dtype), x, v)

    return jax.lax.fori_loop(0, num_steps, step, x_init)
