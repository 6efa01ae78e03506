"""Multi-view canvas helpers."""

import numpy as np
import pytest

from tau0_jax.models import canvas


def test_views_canvas_round_trip_and_layout():
    rng = np.random.default_rng(0)
    views = rng.standard_normal((2, 3, 4, 5, 6, 7)).astype(np.float32)  # [B, V, T, H, W, C]
    c = np.asarray(canvas.views_to_canvas(views))
    assert c.shape == (2, 4, 5, 18, 7)
    for v in range(3):  # view v owns columns v*W .. (v+1)*W - 1
        np.testing.assert_array_equal(c[:, :, :, v * 6 : (v + 1) * 6], views[:, v])
    np.testing.assert_array_equal(np.asarray(canvas.canvas_to_views(c, 3)), views)


def test_token_view_mask_matches_per_token_loop():
    view_mask = np.array([[1, 0, 1], [0, 1, 1]], np.float32)
    grid = (2, 2, 6)  # Tp, Hp, Wp on a 3-view canvas: 2 token columns per view
    mask = np.asarray(canvas.token_view_mask(view_mask, grid, 3))
    expected = np.zeros((2, 24), np.float32)
    for b in range(2):
        n = 0
        for _t in range(2):
            for _h in range(2):
                for w in range(6):
                    expected[b, n] = view_mask[b, w // 2]
                    n += 1
    np.testing.assert_array_equal(mask, expected)


def test_bad_shapes_raise():
    with pytest.raises(ValueError, match=r"\(2, 3, 4, 5, 6\)"):
        canvas.views_to_canvas(np.zeros((2, 3, 4, 5, 6)))
    with pytest.raises(ValueError, match=r"num_views=4.*\(1, 2, 3, 18, 5\)"):
        canvas.canvas_to_views(np.zeros((1, 2, 3, 18, 5)), 4)
    with pytest.raises(ValueError, match=r"grid width 5"):
        canvas.token_view_mask(np.ones((1, 2)), (1, 1, 5), 2)
