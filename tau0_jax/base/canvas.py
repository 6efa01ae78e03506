"""What training saw, as functions a deployed policy calls too: the multi-view latent canvas,
action/state normalisation and text padding. The loader (`data_pipeline.loader`) and the
policy (`tau0_jax.policy`) share this one implementation, so the model sees the same inputs
on the robot as in training.

    canvas, present = assemble_canvas(latents_by_view, views, (T, h, w, z))
    table = norm_table(stats, "mean_std")            # embodiment -> kind -> (shift, scale)
    x_n = normalize(x, *table[emb]["state"]);  x = unnormalize(x_n, *table[emb]["action"])
    text, text_mask = pad_text(embedding, text_len, text_dim)

Normalisation (per embodiment, per dim of the unified 37-vector, float32 arithmetic):

    x_n = (x − shift) / scale,   mean_std: shift = mean, scale = std + eps
                                 quantile: shift = (q01 + q99)/2, scale = (q99 − q01)/2 + eps

with eps = NORM_EPS; `stats` is a stats.json table (`data_pipeline.stats`).
"""

from __future__ import annotations

from collections.abc import Mapping, Sequence

import numpy as np

__all__ = ["NORMALIZATIONS", "NORM_EPS", "assemble_canvas", "norm_table", "normalize", "pad_text", "unnormalize"]

NORM_EPS = 1e-6
NORMALIZATIONS = ("mean_std", "quantile")


def assemble_canvas(
    latents: Mapping[str, np.ndarray], views: Sequence[str], shape: tuple[int, int, int, int]
) -> tuple[np.ndarray, np.ndarray]:
    """Per-view latents -> (canvas [T, h, V·w, z] float32, present [V] bool).

    View i of `views` owns canvas columns i·w .. (i+1)·w − 1; a view missing from `latents`
    is zeros with present = False. `shape` is (T, h, w, z) per view. Raises ValueError naming
    the view whose latents have another shape, or when the canvas is not finite."""
    T, h, w, z = shape
    V = len(views)
    canvas = np.zeros((T, h, V * w, z), np.float32)
    present = np.zeros(V, bool)
    for i, view in enumerate(views):
        if view not in latents:
            continue
        x = latents[view]
        if x.shape != (T, h, w, z):
            raise ValueError(f"latents/{view} has shape {x.shape}, expected {(T, h, w, z)}")
        canvas[:, :, i * w : (i + 1) * w] = x
        present[i] = True
    if not np.isfinite(canvas).all():
        raise ValueError("latents are not finite")
    return canvas, present


def norm_table(stats: dict, mode: str) -> dict[str, dict[str, tuple[np.ndarray, np.ndarray]]]:
    """embodiment -> "action"|"state" -> (shift, scale) float32 [37] of a stats.json table."""
    if mode not in NORMALIZATIONS:
        raise ValueError(f"normalization {mode!r} is not one of {NORMALIZATIONS}")
    table: dict[str, dict[str, tuple[np.ndarray, np.ndarray]]] = {}
    for emb, kinds in stats["embodiments"].items():
        table[emb] = {}
        for kind in ("action", "state"):
            s = {k: np.asarray(v, np.float32) for k, v in kinds[kind].items()}
            if mode == "mean_std":
                shift, scale = s["mean"], s["std"] + NORM_EPS
            else:
                shift, scale = (s["q01"] + s["q99"]) / 2, (s["q99"] - s["q01"]) / 2 + NORM_EPS
            table[emb][kind] = (shift, scale)
    return table


def normalize(x: np.ndarray, shift: np.ndarray, scale: np.ndarray) -> np.ndarray:
    """Robot units -> model units, float32 (the loader's arithmetic)."""
    return ((x - shift) / scale).astype(np.float32)


def unnormalize(x: np.ndarray, shift: np.ndarray, scale: np.ndarray) -> np.ndarray:
    """Model units -> robot units, float32."""
    return (np.asarray(x, np.float32) * scale + shift).astype(np.float32)


def pad_text(embedding: np.ndarray | None, text_len: int, text_dim: int) -> tuple[np.ndarray, np.ndarray]:
    """An instruction embedding [L, D] at its true length -> (text [text_len, D] zero-padded or
    truncated, text_mask [text_len] float32, 1 on real tokens). None (no instruction) gives
    zeros with mask 0. Raises ValueError when the embedding is not [L, text_dim]."""
    text, mask = np.zeros((text_len, text_dim), np.float32), np.zeros(text_len, np.float32)
    if embedding is None:
        return text, mask
    if embedding.ndim != 2 or embedding.shape[1] != text_dim:
        raise ValueError(f"embedding shape {embedding.shape}, expected [L, {text_dim}]")
    n = min(text_len, embedding.shape[0])
    text[:n], mask[:n] = embedding[:n], 1.0
    return text, mask
