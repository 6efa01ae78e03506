"""Multi-view canvas (docs/design.md "Multi-view canvas"): each camera view is VAE-encoded on its own and the view
latents are placed side by side along W, so the DiT sees one canvas and its 3D RoPE runs on
the canvas grid unchanged. A missing view is zeros plus a view mask.

    views  [B, V, T, H, W, C]  <->  canvas [B, T, H, V·W, C]   (view v owns columns v·W .. (v+1)·W-1)
"""

from __future__ import annotations

import jax.numpy as jnp

__all__ = ["canvas_to_views", "token_view_mask", "views_to_canvas"]


def views_to_canvas(views):
    """[B, V, T, H, W, C] -> [B, T, H, V·W, C]."""
    if views.ndim != 6:
        raise ValueError(f"views must be [B, V, T, H, W, C], got shape {tuple(views.shape)}")
    b, v, t, h, w, c = views.shape
    return views.transpose(0, 2, 3, 1, 4, 5).reshape(b, t, h, v * w, c)


def canvas_to_views(canvas, num_views: int):
    """[B, T, H, V·W, C] -> [B, V, T, H, W, C]."""
    if canvas.ndim != 5 or canvas.shape[3] % num_views:
        raise ValueError(
            f"canvas must be [B, T, H, V*W, C] with W divisible by num_views={num_views}, "
            f"got shape {tuple(canvas.shape)}"
        )
    b, t, h, vw, c = canvas.shape
    w = vw // num_views
    return canvas.reshape(b, t, h, num_views, w, c).transpose(0, 3, 1, 2, 4, 5)


def token_view_mask(view_mask, grid: tuple[int, int, int], num_views: int):
    """Per-token mask [B, N] of a canvas token grid (Tp, Hp, Wp), tokens in (t, h, w) order:
    1 where the token's canvas column belongs to a present view (view_mask [B, V])."""
    tp, hp, wp = grid
    if view_mask.ndim != 2 or view_mask.shape[1] != num_views or wp % num_views:
        raise ValueError(
            f"view_mask must be [B, V={num_views}] and the token grid width {wp} divisible by "
            f"V; got view_mask shape {tuple(view_mask.shape)}, grid {grid}"
        )
    column_view = jnp.arange(wp) // (wp // num_views)  # [Wp] view index of each token column
    per_column = view_mask[:, column_view]  # [B, Wp]
    b = view_mask.shape[0]
    return jnp.broadcast_to(per_column[:, None, None, :], (b, tp, hp, wp)).reshape(b, tp * hp * wp)
