"""tau0_jax.base.stats against hand-computed cases (tie rules included) and, where scipy is
installed, against scipy on random data."""

import dataclasses
import math

import numpy as np
import pytest

from tau0_jax.base import stats


def test_wilson_interval_hand_values_and_the_one_implementation():
    # 8 / 10, z = 1.96: centre = (0.8 + 0.19208) / 1.38416, half = 1.96 · sqrt(0.016 + 0.009604) / 1.38416
    lo, hi = stats.wilson_interval(8, 10, z=1.96)
    centre, half = 0.99208 / 1.38416, 1.96 * math.sqrt(0.025604) / 1.38416
    assert lo == pytest.approx(centre - half, abs=1e-12) and hi == pytest.approx(centre + half, abs=1e-12)
    assert (round(lo, 4), round(hi, 4)) == (0.4902, 0.9433)
    assert stats.wilson_interval(0, 7)[0] == 0.0 and stats.wilson_interval(7, 7)[1] == 1.0  # exact ends
    assert stats.wilson_interval(0, 0) == (0.0, 1.0)
    with pytest.raises(ValueError, match=r"successes=11 must be in \[0, n=10\]"):
        stats.wilson_interval(11, 10)


def test_the_evaluation_report_uses_this_wilson_interval():
    from tau0_jax.sim import evaluate

    assert evaluate.wilson_interval is stats.wilson_interval


def test_mcnemar_exact_hand_values():
    # b10 = 8 (a only), b01 = 2 (b only), 5 concordant pairs: p = 2 · P[X ≤ 2 | 10, 1/2] = 2 · 56 / 1024
    a = np.array([1] * 8 + [0] * 2 + [1] * 3 + [0] * 2, bool)
    b = np.array([0] * 8 + [1] * 2 + [1] * 3 + [0] * 2, bool)
    test = stats.mcnemar_exact(a, b)
    assert (test.n, test.b10, test.b01) == (15, 8, 2)
    assert test.p_value == 0.109375 == 2 * (1 + 10 + 45) / 1024
    assert test.discordance == 10 / 15
    swapped = stats.mcnemar_exact(b, a)
    assert (swapped.b10, swapped.b01, swapped.p_value) == (2, 8, 0.109375)  # two-sided: symmetric
    # no discordant pairs: p = 1
    same = stats.mcnemar_exact([True, False, True], [1, 0, 1])
    assert (same.b10, same.b01, same.p_value, same.discordance) == (0, 0, 1.0, 0.0)
    # balanced discordance: 2 · P[X ≤ 5 | 10] = 2 · 638 / 1024 > 1, capped at 1
    assert stats.mcnemar_exact([1] * 5 + [0] * 5, [0] * 5 + [1] * 5).p_value == 1.0
    # all 6 discordant pairs one way: 2 / 64
    assert stats.mcnemar_exact([1] * 6, [0] * 6).p_value == 2 / 64
    assert math.isnan(stats.mcnemar_exact([], []).discordance)
    with pytest.raises(dataclasses.FrozenInstanceError):
        test.p_value = 0.0  # pyright: ignore[reportAttributeAccessIssue]


def test_paired_difference_interval_hand_values():
    # b10 = 8, b01 = 2 of n = 30: +½ per cell -> 8.5, 2.5 of 32; d = 6/32, se = √(11 − 36/32)/32
    lo, hi = stats.paired_difference_interval(8, 2, 30)
    assert lo == pytest.approx(0.1875 - 1.959964 * math.sqrt(9.875) / 32, abs=1e-6)
    assert hi == pytest.approx(0.1875 + 1.959964 * math.sqrt(9.875) / 32, abs=1e-6)
    assert (round(lo, 4), round(hi, 4)) == (-0.005, 0.38)
    test = stats.mcnemar_exact([1] * 8 + [0] * 2 + [1] * 20, [0] * 8 + [1] * 2 + [1] * 20)
    assert test.difference == pytest.approx(0.2) and test.difference_ci95 == (lo, hi)
    assert stats.paired_difference_interval(0, 0, 10)[0] < 0 < stats.paired_difference_interval(0, 0, 10)[1]
    assert stats.paired_difference_interval(5, 0, 5)[1] == 1.0  # clipped
    assert all(math.isnan(x) for x in stats.paired_difference_interval(0, 0, 0))
    with pytest.raises(ValueError, match="b10=4, b01=3"):
        stats.paired_difference_interval(4, 3, 5)


def test_mcnemar_rejects_unpaired_or_non_binary_input():
    with pytest.raises(ValueError, match=r"differ in length: a_success \(3,\), b_success \(2,\)"):
        stats.mcnemar_exact([1, 0, 1], [1, 0])
    with pytest.raises(ValueError, match=r"booleans or 0/1, got values \[0, 2\]"):
        stats.mcnemar_exact([0, 2], [1, 0])
    with pytest.raises(ValueError, match=r"must be 1-D .* shape \(2, 2\)"):
        stats.mcnemar_exact([[1, 0], [0, 1]], [1, 0, 0, 1])


def test_holm_hand_values():
    # sorted: 0.005·4 = 0.02, 0.01·3 = 0.03, 0.03·2 = 0.06, 0.04·1 = 0.04 -> running max 0.06
    np.testing.assert_allclose(stats.holm([0.01, 0.04, 0.03, 0.005]), [0.03, 0.06, 0.06, 0.02], rtol=1e-12)
    np.testing.assert_array_equal(stats.holm([0.5, 0.6]), [1.0, 1.0])  # capped at 1, monotone
    np.testing.assert_array_equal(stats.holm([0.2]), [0.2])  # one hypothesis: unchanged
    np.testing.assert_array_equal(stats.holm([0.01, 0.01]), [0.02, 0.02])  # tied p-values
    assert stats.holm([]).shape == (0,)
    with pytest.raises(ValueError, match=r"in \[0, 1\], got \[0.5, 1.5\]"):
        stats.holm([0.5, 1.5])


def test_spearman_with_ties_by_hand():
    # ranks [1, 2.5, 2.5, 4] and [1, 3, 2, 4]; centred [-1.5, 0, 0, 1.5], [-1.5, 0.5, -0.5, 1.5]:
    # ρ = 4.5 / sqrt(4.5 · 5) = sqrt(0.9)
    assert stats.spearman([1, 2, 2, 3], [1, 3, 2, 4]) == pytest.approx(math.sqrt(0.9), abs=1e-15)
    assert stats.spearman([1, 2, 3], [10, 20, 30]) == pytest.approx(1.0)
    assert stats.spearman([1, 2, 3], [3, 2, 1]) == pytest.approx(-1.0)
    assert math.isnan(stats.spearman([1, 1, 1], [1, 2, 3]))  # a constant side
    assert math.isnan(stats.spearman([1, 2, 3], [5, 5, 5]))
    assert math.isnan(stats.spearman([1.0], [2.0]))
    with pytest.raises(ValueError, match=r"differ in length: \(3,\) vs \(2,\)"):
        stats.spearman([1, 2, 3], [1, 2])
    with pytest.raises(ValueError, match="finite"):
        stats.spearman([1, np.nan], [1, 2])


def test_top1_agreement_tie_rules():
    # no ties: candidate 2 is chosen and is the best
    assert stats.top1_agreement([0.1, 0.3, 0.9], [0.0, 0.5, 1.0]) == stats.Top1(agreement=1.0, chance=1 / 3)
    assert stats.top1_agreement([0.9, 0.3, 0.1], [0.0, 0.5, 1.0]).agreement == 0.0
    # a 2-way tie in the score (candidates 0, 1: mass 1/2 each) and a 2-way tie in the outcome
    # (candidates 0, 2 are best): half the chosen mass is in the oracle set; chance 2/4
    top = stats.top1_agreement([0.9, 0.9, 0.1, 0.5], [1.0, 0.0, 1.0, 0.0])
    assert top == stats.Top1(agreement=0.5, chance=0.5)
    # both tied candidates best
    assert stats.top1_agreement([0.9, 0.9, 0.1, 0.5], [1.0, 1.0, 0.0, 0.0]) == stats.Top1(1.0, 0.5)
    # every score tied: the choice is uniform, agreement = chance
    top = stats.top1_agreement([2.0, 2.0, 2.0], [1.0, 0.0, 0.0])
    assert top.agreement == pytest.approx(1 / 3) and top.chance == pytest.approx(1 / 3)
    with pytest.raises(ValueError, match=r"scores \(2,\) and outcomes \(3,\)"):
        stats.top1_agreement([1, 2], [1, 2, 3])
    with pytest.raises(ValueError, match="non-zero length"):
        stats.top1_agreement([], [])


def test_auroc_with_ties_by_hand():
    # positives {0.4, 0.8} vs negatives {0.1, 0.4}: 1 + 1/2 (the tie) + 1 + 1 over 4 pairs
    assert stats.auroc([0.1, 0.4, 0.4, 0.8], [0, 0, 1, 1]) == 3.5 / 4
    assert stats.auroc([0.1, 0.2, 0.3], [False, True, True]) == 1.0
    assert stats.auroc([0.3, 0.2, 0.1], [False, True, True]) == 0.0
    assert stats.auroc([0.5, 0.5, 0.5, 0.5], [0, 1, 0, 1]) == 0.5  # all tied
    assert math.isnan(stats.auroc([0.1, 0.2], [1, 1]))  # one class
    with pytest.raises(ValueError, match=r"scores \(3,\) and labels \(2,\)"):
        stats.auroc([0.1, 0.2, 0.3], [0, 1])


def test_against_scipy_on_random_data():
    sp = pytest.importorskip("scipy.stats")
    rng = np.random.default_rng(0)
    for _ in range(20):
        n = int(rng.integers(5, 40))
        x = rng.integers(0, 5, n).astype(float)  # few values: many ties
        y = x + rng.integers(0, 4, n)
        labels = rng.random(n) < 0.4
        if 0 < labels.sum() < n:
            u = sp.mannwhitneyu(x[labels], x[~labels], alternative="two-sided").statistic
            assert stats.auroc(x, labels) == pytest.approx(u / (labels.sum() * (~labels).sum()), abs=1e-12)
        if len(set(x)) > 1 and len(set(y)) > 1:
            assert stats.spearman(x, y) == pytest.approx(sp.spearmanr(x, y).statistic, abs=1e-12)
        a, b = rng.random(n) < 0.5, rng.random(n) < 0.6
        test = stats.mcnemar_exact(a, b)
        if test.b10 + test.b01:
            ref = sp.binomtest(test.b10, test.b10 + test.b01, 0.5).pvalue
            assert test.p_value == pytest.approx(ref, abs=1e-12)


def test_mean_interval_bootstraps_whole_groups():
    # four groups whose values are constant within a group: the interval is over the groups'
    # means, so it is as wide as their spread, not shrunk by the many values per group
    values = np.repeat([0.0, 1.0, 2.0, 3.0], 50)
    groups = np.repeat([0, 1, 2, 3], 50)
    mean, (lo, hi) = stats.mean_interval(values, groups, draws=4000)
    assert mean == pytest.approx(1.5)
    assert lo < 0.8 and hi > 2.2
    _, (lo_flat, hi_flat) = stats.mean_interval(values, draws=4000)  # each value its own group
    assert hi_flat - lo_flat < 0.5 * (hi - lo)
    assert stats.mean_interval(values, groups) == stats.mean_interval(values, groups)  # seeded
    assert stats.mean_interval([2.0, 2.0, 2.0]) == (2.0, (2.0, 2.0))
    with pytest.raises(ValueError, match="groups"):
        stats.mean_interval([1.0, 2.0], [0])
    with pytest.raises(ValueError, match="at least one"):
        stats.mean_interval([])
