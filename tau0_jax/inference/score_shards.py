"""Build a scoring input (tau0_jax.inference.score_input) from data-pipeline shard sets: per
window, the logged chunk, chunks sampled from VAM (action-only), and the logged chunk plus
Gaussian noise. `tau0 score-input` is the command (tau0_jax.commands.score_input)."""

from __future__ import annotations

import os
from pathlib import Path

import jax
import numpy as np

from data_pipeline.loader import Loader
from tau0_jax.base.fields import SOURCES
from tau0_jax.base.masks import SOURCE_RULES
from tau0_jax.base.schema import ACTION_DIM, STATE_DIM
from tau0_jax.configs import VAMConfig
from tau0_jax.inference import ttc
from tau0_jax.inference.score_input import batch_context, write_input
from tau0_jax.models.vam import VAM

__all__ = ["action_source_weights", "build_input_from_shards"]


def action_source_weights(loader_cfg) -> tuple[float, ...]:
    """Loader weights (fields.SOURCES order) over every source whose windows log actions (a
    chunk to score: robot, umi and failure, not ego), each weighted by its number of windows
    in the shard sets, so a one-epoch stream runs through (nearly) all of them."""
    present = Loader(loader_cfg, process_index=0, process_count=1).num_windows
    weights = tuple(float(present.get(s, 0)) if SOURCE_RULES[s].action_input else 0.0 for s in SOURCES)
    if not any(weights):
        raise ValueError(
            f"{list(loader_cfg.shard_dirs)}: no windows of a source that logs actions (windows per source: {present})"
        )
    return weights


def build_input_from_shards(
    path: str | os.PathLike,
    loader_cfg,
    *,
    vam_cfg: VAMConfig,
    vam_params,
    num_contexts: int,
    num_sampled: int = 2,
    num_perturbed: int = 2,
    perturb_scale: float = 1.0,
    num_steps: int = 10,
    seed: int = 0,
    first_context: int = 0,
) -> Path:
    """Score input from data-pipeline shards: per window, candidates = [logged chunk,
    `num_sampled` VAM action-only samples, `num_perturbed` × (logged + perturb_scale·N(0, 1))].

    loader_cfg: a data_pipeline.loader.LoaderConfig whose geometry matches vam_cfg (e.g. the
    training experiment's, with `shard_dirs` pointing at held-out shards and `weights`
    choosing the sources); its memory may be longer than VAM's (give ACVS's geometry when
    ACVS scores the input too: the contexts then carry ACVS's memory, and VAM reads the last
    `vam_cfg.n_context` frames of each); windows `first_context .. first_context + num_contexts − 1` of its
    (shuffled, mixed) sample stream become the contexts. Noise only touches observed dims.
    """
    g = loader_cfg.geometry
    # the window may hold more memory than VAM reads (ACVS's, paper Eq. 3): VAM takes the last frames
    n_ctx = g.n_context
    if (
        n_ctx < vam_cfg.n_context
        or (g.future_frames, g.action_horizon)
        != (
            vam_cfg.future_frames,
            vam_cfg.action.horizon,
        )
        or (
            vam_cfg.action.action_dim,
            vam_cfg.action.state_dim,
        )
        != (ACTION_DIM, STATE_DIM)
    ):
        raise ValueError(
            f"loader geometry (n_context={g.n_context}, H_v={g.future_frames}, H_a={g.action_horizon}, "
            f"A={ACTION_DIM}, S={STATE_DIM}) does not match the VAM (n_context={vam_cfg.n_context} or more, "
            f"H_v={vam_cfg.future_frames}, H_a={vam_cfg.action.horizon}, A={vam_cfg.action.action_dim}, "
            f"S={vam_cfg.action.state_dim})"
        )
    samples = Loader(loader_cfg, process_index=0, process_count=1).samples()
    if first_context + num_contexts > len(samples):
        raise ValueError(
            f"{list(loader_cfg.shard_dirs)}: windows {first_context} .. {first_context + num_contexts - 1} asked for, "
            f"but the sample stream (weights {loader_cfg.weights or 'by hours'}, num_epochs {loader_cfg.num_epochs}) "
            f"holds {len(samples)}"
        )
    rng = np.random.default_rng(seed)
    key = jax.random.key(seed)
    rows, meta = [], []
    for i in range(first_context, first_context + num_contexts):
        s = samples[i]
        assert s is not None  # grain gives None for elements a filter dropped; the loader's samples have none
        mask = s["action_mask"].astype(np.float32)
        logged = np.where(mask > 0, s["actions"], 0.0).astype(np.float32)
        row = {
            "context_latents": s["latents"][:n_ctx],
            "text": s["text"],
            "state": s["state"],
            "state_mask": s["state_mask"],
            "view_mask": s["view_mask"],
            "action_mask": mask,
        }
        perturbed = logged[None] + perturb_scale * rng.standard_normal((num_perturbed,) + logged.shape) * mask
        sampled = np.zeros((0,) + logged.shape, np.float32)
        if num_sampled:
            one = {k: v[None] for k, v in row.items()}
            sampled, _ = ttc.propose(
                VAM(vam_cfg, vam_params),
                ttc.vam_context(vam_cfg, batch_context(one)),
                jax.random.fold_in(key, i),
                num_candidates=num_sampled,
                num_steps=num_steps,
            )
            sampled = np.asarray(sampled[0])
        row["candidates"] = np.concatenate([logged[None], sampled, perturbed.astype(np.float32)])
        row["candidate_kind"] = np.array([0] + [1] * num_sampled + [2] * num_perturbed, np.int8)
        row["context_id"] = np.int64(i)
        rows.append(row)
        meta.append({"window": [int(x) for x in s["window"]], "source": int(s["source"])})
    batch = {k: np.stack([r[k] for r in rows]) for k in rows[0]}
    return write_input(path, batch, meta)
