"""Timing helpers shared by the benchmarks: best-of-N wall time and a measured matmul peak
(achieved FLOP/s are reported against a peak measured in the same run)."""

from __future__ import annotations

import time

import jax
import jax.numpy as jnp


def best_of(fn, repeats: int) -> float:
    """Seconds of the fastest of `repeats` calls, after one warm-up call (compilation)."""
    fn()
    times = []
    for _ in range(repeats):
        t0 = time.perf_counter()
        fn()
        times.append(time.perf_counter() - t0)
    return min(times)


def jax_matmul_peak(n: int = 2048, repeats: int = 3) -> float:
    """FLOP/s of a jit-compiled fp32 n×n @ n×n matmul (best of `repeats`)."""
    a = jax.random.normal(jax.random.key(0), (n, n), jnp.float32)
    mm = jax.jit(lambda x: x @ x)
    return 2.0 * n**3 / best_of(lambda: mm(a).block_until_ready(), repeats)
