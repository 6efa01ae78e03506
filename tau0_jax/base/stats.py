"""Statistics for closed-loop benchmarks and offline scoring: paired comparisons of policy
variants on the same layouts, multiple-comparison corrections, and rank diagnostics of
test-time scores (the simulator oracle, tau0_jax.sim.oracle, and `tau0 score` with outcomes,
tau0_jax.inference.score_output.rank_correlation). A base-layer module: numpy only, so every
layer may use it.

    lo, hi = wilson_interval(12, 20)                 # 95 % interval of a success rate
    test = mcnemar_exact(rcs_success, vam_success)   # same layouts, paired boolean arrays
    adjusted = holm([test.p_value, ...])             # several variants against one baseline
    rho = spearman(scores, outcomes)                 # do the scores rank like the outcomes?
    top = top1_agreement(scores, outcomes)           # one decision: does argmax pick a best candidate?
    auc = auroc(scores, labels)                      # do the scores separate successes from failures?
    mean, (lo, hi) = mean_interval(values, groups)   # a mean and its bootstrap interval over groups

Every function but `mean_interval` (a seeded bootstrap) is exact (integer binomial sums,
average ranks) and needs only numpy. Ties are exact equality of the given values.
"""

from __future__ import annotations

import dataclasses
import math
from fractions import Fraction

import numpy as np

__all__ = [
    "McNemar",
    "Top1",
    "auroc",
    "holm",
    "mcnemar_exact",
    "mean_interval",
    "paired_difference_interval",
    "spearman",
    "top1_agreement",
    "wilson_interval",
]


def wilson_interval(successes: int, n: int, z: float = 1.959963984540054) -> tuple[float, float]:
    """The Wilson score interval of a binomial proportion (95 % for the default z).

    With p = successes / n (Wilson 1927; Brown, Cai & DasGupta 2001, Statist. Sci. 16):

        centre = (p + z²/2n) / (1 + z²/n)
        half   = z / (1 + z²/n) · sqrt(p(1 − p)/n + z²/4n²)

    and the interval is [centre − half, centre + half], its ends exactly 0 when
    successes = 0 and exactly 1 when successes = n. With no trials (n = 0) it is [0, 1]."""
    if n <= 0:
        return 0.0, 1.0
    if not 0 <= successes <= n:
        raise ValueError(f"successes={successes} must be in [0, n={n}]")
    p = successes / n
    denom = 1 + z * z / n
    centre = (p + z * z / (2 * n)) / denom
    half = z * math.sqrt(p * (1 - p) / n + z * z / (4 * n * n)) / denom
    lo, hi = max(0.0, centre - half), min(1.0, centre + half)
    return (0.0 if successes == 0 else lo), (1.0 if successes == n else hi)  # exact ends, no rounding


# ----------------------------------------------------------------------------------------
# Paired comparisons
# ----------------------------------------------------------------------------------------


def _binary(name: str, values) -> np.ndarray:
    """A 1-D array of booleans (or 0/1) -> bool array; anything else is an error naming it."""
    a = np.asarray(values)
    if a.ndim != 1:
        raise ValueError(f"{name} must be 1-D (one entry per pair or sample), got shape {a.shape}")
    if a.dtype != bool and not np.isin(a, (0, 1)).all():
        raise ValueError(f"{name} must be booleans or 0/1, got values {np.unique(a).tolist()}")
    return a.astype(bool)


@dataclasses.dataclass(frozen=True)
class McNemar:
    """An exact McNemar test of two variants run on the same episodes."""

    n: int  # pairs
    b10: int  # pairs where a succeeded and b failed
    b01: int  # pairs where a failed and b succeeded
    p_value: float  # two-sided exact binomial p-value (1 without discordant pairs)
    discordance: float  # (b10 + b01) / n: how often the two variants disagree (nan without pairs)
    difference: float  # (b10 − b01) / n: a's success rate minus b's on the same pairs (nan without pairs)
    difference_ci95: tuple[float, float]  # its 95 % interval (`paired_difference_interval`)


def paired_difference_interval(b10: int, b01: int, n: int, z: float = 1.959963984540054) -> tuple[float, float]:
    """The 95 % interval of a paired difference of success rates (b10 − b01)/n: the adjusted
    Wald interval of Agresti & Min (2005, Statistics in Medicine 24:729), which adds ½ to each
    of the four cells of the paired 2×2 table before the Wald formula,

        d̃ = (b̃10 − b̃01)/ñ,   se = √((b̃10 + b̃01) − (b̃10 − b̃01)²/ñ) / ñ,   ñ = n + 2,

    clipped to [−1, 1]; its coverage is close to nominal for small n where the plain Wald
    interval's is not. (nan, nan) without pairs."""
    if n <= 0:
        return math.nan, math.nan
    if not (0 <= b10 and 0 <= b01 and b10 + b01 <= n):
        raise ValueError(f"discordant counts b10={b10}, b01={b01} must be >= 0 and sum to at most n={n}")
    nt, x, y = n + 2, b10 + 0.5, b01 + 0.5
    d = (x - y) / nt
    se = math.sqrt(max((x + y) - (x - y) ** 2 / nt, 0.0)) / nt
    return max(-1.0, d - z * se), min(1.0, d + z * se)


def mcnemar_exact(a_success, b_success) -> McNemar:
    """The exact (binomial) McNemar test of paired successes `a_success[i]`, `b_success[i]`
    (the same layout i run by variants a and b).

    Only the discordant pairs carry information: b10 (a succeeded, b failed) and b01 (a
    failed, b succeeded). Under the null hypothesis that a and b succeed equally often, b10
    ~ Bin(b10 + b01, 1/2); the two-sided exact conditional p-value (McNemar 1947; the exact
    form as in Fagerland, Lydersen & Laake 2013, BMC Med. Res. Methodol. 13:91) is

        p = min(1, 2 · P[X ≤ min(b10, b01)]),   X ~ Bin(b10 + b01, 1/2),

    computed with integer binomial coefficients, and p = 1 when there are no discordant pairs."""
    a, b = _binary("a_success", a_success), _binary("b_success", b_success)
    if a.shape != b.shape:
        raise ValueError(f"paired arrays differ in length: a_success {a.shape}, b_success {b.shape}")
    b10, b01 = int((a & ~b).sum()), int((~a & b).sum())
    m, k = b10 + b01, min(b10, b01)
    if m == 0:
        p = 1.0
    else:
        tail = Fraction(sum(math.comb(m, i) for i in range(k + 1)), 2**m)
        p = float(min(Fraction(1), 2 * tail))
    n = int(a.size)
    return McNemar(
        n=n,
        b10=b10,
        b01=b01,
        p_value=p,
        discordance=(m / n) if n else math.nan,
        difference=((b10 - b01) / n) if n else math.nan,
        difference_ci95=paired_difference_interval(b10, b01, n),
    )


def holm(pvalues) -> np.ndarray:
    """Holm–Bonferroni adjusted p-values (Holm 1979), in the order given.

    With the m p-values sorted ascending, p(1) ≤ … ≤ p(m), the adjusted value of the i-th is

        p̃(i) = max_{j ≤ i} min(1, (m − j + 1) · p(j)),

    so rejecting every hypothesis with p̃ ≤ α controls the family-wise error rate at α."""
    p = np.asarray(pvalues, np.float64)
    if p.ndim != 1:
        raise ValueError(f"pvalues must be 1-D, got shape {p.shape}")
    if not (np.isfinite(p).all() and ((p >= 0) & (p <= 1)).all()):
        raise ValueError(f"p-values must be in [0, 1], got {p.tolist()}")
    m = p.size
    order = np.argsort(p, kind="stable")
    scaled = np.minimum(1.0, (m - np.arange(m)) * p[order])
    out = np.empty(m, np.float64)
    out[order] = np.maximum.accumulate(scaled)
    return out


# ----------------------------------------------------------------------------------------
# Rank diagnostics
# ----------------------------------------------------------------------------------------


def _finite_vector(name: str, values) -> np.ndarray:
    a = np.asarray(values, np.float64)
    if a.ndim != 1:
        raise ValueError(f"{name} must be 1-D, got shape {a.shape}")
    if not np.isfinite(a).all():
        raise ValueError(f"{name} must be finite, got {a.tolist()}")
    return a


def _average_ranks(a: np.ndarray) -> np.ndarray:
    """Ranks 1..n of a 1-D array; tied values share the mean of the ranks they span."""
    order = np.argsort(a, kind="stable")
    sorted_a = a[order]
    starts = np.flatnonzero(np.r_[True, sorted_a[1:] != sorted_a[:-1]])  # first index of each tie group
    ends = np.r_[starts[1:], a.size]  # one past the last
    mean_rank = (starts + 1 + ends) / 2.0  # mean of the ranks starts+1 .. ends
    ranks = np.empty(a.size, np.float64)
    ranks[order] = np.repeat(mean_rank, ends - starts)
    return ranks


def spearman(x, y) -> float:
    """Spearman's rank correlation: the Pearson correlation of the average ranks of x and y
    (Spearman 1904; tied values get the mean of the ranks they span, the mid-rank form):

        ρ = Σ (r_i − r̄)(s_i − s̄) / sqrt(Σ (r_i − r̄)² · Σ (s_i − s̄)²)

    nan when either side is constant (including fewer than two samples)."""
    a, b = _finite_vector("x", x), _finite_vector("y", y)
    if a.shape != b.shape:
        raise ValueError(f"x and y differ in length: {a.shape} vs {b.shape}")
    if a.size < 2 or (a == a[0]).all() or (b == b[0]).all():
        return math.nan
    r, s = _average_ranks(a), _average_ranks(b)
    r, s = r - r.mean(), s - s.mean()
    return float((r @ s) / math.sqrt((r @ r) * (s @ s)))


@dataclasses.dataclass(frozen=True)
class Top1:
    """Does the best-scored candidate of one decision have the best outcome?"""

    agreement: float  # the chosen candidates' mass that falls on a best outcome, in [0, 1]
    chance: float  # the same for a uniformly random choice: |best outcomes| / N


def top1_agreement(scores, outcomes) -> Top1:
    """Top-1 agreement of one decision's N candidates: the score picks argmax(scores), the
    oracle picks argmax(outcomes).

    Ties in the score split the choice evenly: each of the k candidates with the maximal
    score carries mass 1/k. Ties in the outcome widen the oracle's choice to the set O of
    candidates with the maximal outcome. The agreement is the chosen mass inside O,

        agreement = |argmax scores ∩ O| / |argmax scores|,

    and `chance` = |O| / N is its expectation for a choice uniformly at random (the
    baseline a score must beat)."""
    s, o = _finite_vector("scores", scores), _finite_vector("outcomes", outcomes)
    if s.shape != o.shape or s.size == 0:
        raise ValueError(f"scores {s.shape} and outcomes {o.shape} must have the same, non-zero length")
    chosen, best = s == s.max(), o == o.max()
    return Top1(agreement=float((chosen & best).sum() / chosen.sum()), chance=float(best.sum() / s.size))


def auroc(scores, labels) -> float:
    """The area under the ROC curve of `scores` for the boolean `labels`: the probability that
    a positive scores above a negative, ties counted 1/2 (the Mann–Whitney U statistic over
    n₁ n₀; Mann & Whitney 1947, Hanley & McNeil 1982):

        AUROC = (R₁ − n₁(n₁ + 1)/2) / (n₁ n₀),

    R₁ the sum of the positives' average ranks among all scores. nan when only one class
    is present."""
    s, y = _finite_vector("scores", scores), _binary("labels", labels)
    if s.shape != y.shape:
        raise ValueError(f"scores {s.shape} and labels {y.shape} differ in length")
    n1 = int(y.sum())
    n0 = int(y.size) - n1
    if n1 == 0 or n0 == 0:
        return math.nan
    r1 = float(_average_ranks(s)[y].sum())
    return (r1 - n1 * (n1 + 1) / 2) / (n1 * n0)


def mean_interval(
    values, groups=None, *, draws: int = 2000, seed: int = 0, level: float = 0.95
) -> tuple[float, tuple[float, float]]:
    """The mean of `values` and its percentile bootstrap interval (Efron & Tibshirani 1993,
    ch. 13). With `groups` (one label per value, e.g. the episode of each decision) the
    bootstrap resamples whole groups and the mean is taken over their pooled values: decisions
    of one episode are not independent, so the interval is over episodes. Seeded: the same
    inputs give the same interval."""
    v = _finite_vector("values", values)
    if v.size == 0:
        raise ValueError("mean_interval needs at least one value")
    g = np.arange(v.size) if groups is None else np.asarray(groups)
    if g.shape != v.shape:
        raise ValueError(f"groups {g.shape} and values {v.shape} differ in length")
    _, inverse = np.unique(g, return_inverse=True)
    sums = np.bincount(inverse, weights=v)
    counts = np.bincount(inverse).astype(np.float64)
    idx = np.random.default_rng(seed).integers(0, sums.size, size=(draws, sums.size))
    boots = sums[idx].sum(axis=1) / counts[idx].sum(axis=1)
    tail = 100 * (1 - level) / 2
    lo, hi = np.percentile(boots, [tail, 100 - tail])
    return float(v.mean()), (float(lo), float(hi))
