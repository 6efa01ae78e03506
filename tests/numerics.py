"""Float tolerances that hold on any machine, set from how deep the computation reduces.

Two float32 evaluations of the same function differ in their last bits whenever the sums
inside are associated differently: another thread count or kernel (torch and XLA split
reductions by cores), another batch shape (batched vs separate evaluation), another process.
A sum of n terms evaluated in two orders differs by at most about n·ε·Σ|terms| (ε = 2⁻²³,
float32's machine epsilon), so a result that passes through reductions of total depth n
(the widest contraction times the layers and sampler steps it goes through) agrees to about
n·ε of its scale. `fp32_rtol(depth, gain)` is that bound, with `gain` the sum of the absolute
coefficients that combine such results afterwards (e.g. 1.5 + 2.5 = 4 for guidance at scale
2.5, v_u + 2.5·(v_c − v_u)). It is a worst case, far above the typical √n·ε, and still
orders of magnitude below what a wrong computation changes: tests that use it also show one
planted bug failing (docs/testing.md).
"""

from __future__ import annotations

import numpy as np

FP32_EPS = float(np.finfo(np.float32).eps)  # 2**-23


def fp32_rtol(depth: int, gain: float = 1.0) -> float:
    """Relative tolerance of a float32 result after reductions of total `depth`."""
    if depth < 1 or gain <= 0:
        raise ValueError(f"fp32_rtol takes depth >= 1 and gain > 0, got depth={depth}, gain={gain}")
    return gain * depth * FP32_EPS


def assert_fp32_close(got, want, *, depth: int, gain: float = 1.0, what: str = "") -> None:
    """`got` equals `want` to float32 reassociation: each element within rtol of itself plus
    rtol of the largest |want| (elements near zero carry the absolute error of their sums)."""
    got, want = np.asarray(got, np.float64), np.asarray(want, np.float64)
    rtol = fp32_rtol(depth, gain)
    np.testing.assert_allclose(got, want, rtol=rtol, atol=rtol * float(np.max(np.abs(want))), err_msg=what)
