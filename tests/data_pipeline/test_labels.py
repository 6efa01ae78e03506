"""Dense reward labels (data_pipeline.labels) against the docstring formula, edge cases included."""

import numpy as np
import pytest

from data_pipeline.labels import dense_rewards
from tau0_jax.base.schema import SchemaError, Segment


def reference(segments, T, gamma, c):
    """Straight float64 loop over steps, written from the formula in the docstring."""
    r, m, b = np.zeros(T), np.zeros(T), 0.0
    for s in sorted(segments, key=lambda s: s.start):
        for t in range(s.start, s.end):
            r[t] = b + gamma ** (s.end - 1 - t) * (s.progress - b) if s.success else -c
            m[t] = 1
        if s.success:
            b = s.progress
    return r, m


def test_matches_reference_with_gap_and_failure():
    segs = [
        Segment("reach", 0, 10, 0.3),
        Segment("grasp", 10, 14, 0.5, success=False),
        Segment("place", 16, 30, 0.9),
        Segment("release", 30, 33, 1.0),
    ]
    r, m = dense_rewards(segs, 36, gamma=0.9, failure_value=0.5)
    rr, mm = reference(segs, 36, 0.9, 0.5)
    np.testing.assert_allclose(r, rr, rtol=1e-6)
    np.testing.assert_array_equal(m, mm)
    assert m[14:16].sum() == 0 and m[33:].sum() == 0  # uncovered steps are unlabelled
    assert np.all(np.diff(r[0:10]) > 0) and r[9] == pytest.approx(0.3)  # rises to the breakpoint
    # after the failed grasp, place starts from the last *successful* breakpoint (0.3)
    assert r[16] == pytest.approx(0.3 + 0.9**13 * 0.6, rel=1e-6)
    np.testing.assert_allclose(r[10:14], -0.5)


def test_single_frame_segment_gets_its_breakpoint():
    r, m = dense_rewards([Segment("a", 0, 4, 0.4), Segment("b", 4, 5, 0.7)], 5, gamma=0.5)
    assert r[4] == pytest.approx(0.7) and m[4] == 1
    r, m = dense_rewards([Segment("only", 2, 3, 0.25)], 6)
    np.testing.assert_allclose(r, [0, 0, 0.25, 0, 0, 0])
    np.testing.assert_array_equal(m, [0, 0, 1, 0, 0, 0])


def test_failure_in_the_first_segment():
    r, m = dense_rewards(
        [Segment("reach", 0, 5, 0.5, success=False), Segment("grasp", 5, 8, 1.0)], 8, gamma=1.0, failure_value=2.0
    )
    np.testing.assert_allclose(r[:5], -2.0)
    np.testing.assert_allclose(r[5:], 1.0)  # gamma 1: flat at the end value, baseline still 0
    assert m.sum() == 8


def test_no_labels_gives_zero_mask_and_outcome_only_episodes():
    r, m = dense_rewards([], 10, "unknown")
    assert m.sum() == 0 and not r.any()
    r, m = dense_rewards([], 10, "failure")
    np.testing.assert_allclose(r, -1.0)
    np.testing.assert_array_equal(m, 1)
    r, m = dense_rewards([], 10, "success", gamma=0.5)
    assert r[-1] == pytest.approx(1.0) and r[0] == pytest.approx(0.5**9)


def test_bad_segments_are_rejected():
    with pytest.raises(SchemaError, match="outside"):
        dense_rewards([Segment("a", 0, 11, 1.0)], 10)
    with pytest.raises(SchemaError, match="overlaps"):
        dense_rewards([Segment("a", 0, 6, 0.5), Segment("b", 5, 8, 1.0)], 10)
    with pytest.raises(ValueError, match="gamma"):
        dense_rewards([], 3, gamma=0.0)
