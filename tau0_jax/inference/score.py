"""Offline batch scoring of candidate action chunks: the loop that scores an input file with
RCS (and optionally the ACVS value) into a Parquet table.

The input format is tau0_jax.inference.score_input (built from shards by score_shards), the
output table and its resume record tau0_jax.inference.score_output, and models come from
training checkpoints via tau0_jax.inference.checkpoints; this module re-exports the names of
those that callers use (see `__all__`).

Data parallel: each batch of contexts is sharded over the mesh's (data, fsdp) axes; with
several processes, process p scores parts p, p + P, p + 2P, … on its local devices.
Resumable: parts are written atomically and existing parts are skipped, so an interrupted
run restarted with the same arguments writes each candidate exactly once. Every context gets
the same `rcs_times` (K) flow times and noises (one rng for the whole run, no batch dimension), so no random
draw depends on batch size, mesh or process count; the scores themselves agree across
batch sizes and meshes up to float32 reassociation in the batched matmuls, not bit for bit
(docs/scoring.md, "Batch size, mesh and bit-exactness").

Outcomes: an input that carries each candidate's true `outcome` gets an `outcome` column,
and the run reports how well each score column ranks the candidates by it
(score_output.rank_correlation over the whole table written so far, so a resumed run
reports over every part), written to OUT/rank_correlation.json.
"""

from __future__ import annotations

import dataclasses
import os
import warnings
from collections.abc import Callable
from pathlib import Path

import jax
import numpy as np
from tqdm import tqdm

from tau0_jax.configs import ACVSConfig, ScoreConfig, VAMConfig, register
from tau0_jax.inference import rcs, ttc
from tau0_jax.inference.checkpoints import load_model, params_on_mesh
from tau0_jax.inference.rcs import Contrast, Scale, TimeGrid, Weighting
from tau0_jax.inference.score_input import FIELDS, KINDS, SCHEMA_VERSION, ScoreInput, batch_context, write_input
from tau0_jax.inference.score_output import (
    RANK_FILE,
    check_record,
    part_path,
    part_table,
    rank_correlation,
    read_table,
    write_part,
    write_rank_correlation,
)
from tau0_jax.inference.score_shards import build_input_from_shards
from tau0_jax.models import params as P
from tau0_jax.models import sharding
from tau0_jax.models.acvs import ACVS
from tau0_jax.models.vam import VAM

__all__ = [
    "FIELDS",
    "KINDS",
    # re-exported from score_input, score_shards, score_output and checkpoints
    "RANK_FILE",
    "SCHEMA_VERSION",
    "ScoreInput",
    "ScoreSpec",
    "batch_context",
    "build_input_from_shards",
    "load_model",
    "part_path",
    "rank_correlation",
    "read_table",
    "score",
    "upgrade_record",
    "write_input",
]


@register
class ScoreSpec:
    """What determines the table (stored in `_score.json`; a resumed run must match it): the
    part of `tau0 score`'s ScoreConfig that the scores depend on, under the record's own keys
    (`ScoreSpec.of` maps them; the table format keeps them so that every table resumes).

    rcs_times: the K flow times each candidate is re-noised at (TTCConfig.rcs_times); grid:
    the RCS time grid (TTCConfig.rcs_grid); weighting: how the K errors are averaged
    (rcs.WEIGHTINGS, TTCConfig.rcs_weighting); contrast: the paper's score or minus the score
    without the state (rcs.CONTRASTS, TTCConfig.rcs_contrast); scale: the paper's score or the
    score over the chunk's energy (rcs.SCALES, TTCConfig.rcs_scale).
    `K=` is the deprecated name of rcs_times in the constructor (DeprecationWarning;
    removed in the next release); read `spec.rcs_times` (`spec.K` is the InitVar's None)."""

    rcs_times: int = 4
    seed: int = 0
    grid: TimeGrid = "stratified"
    part_size: int = 64
    acvs_num_steps: int = 10
    weighting: Weighting = "velocity"
    contrast: Contrast = "none"
    scale: Scale = "absolute"
    K: dataclasses.InitVar[int | None] = None  # deprecated alias of rcs_times

    def __post_init__(self, K: int | None) -> None:
        if K is not None:
            warnings.warn(
                "ScoreSpec(K=...) is deprecated: use ScoreSpec(rcs_times=...)", DeprecationWarning, stacklevel=3
            )
            if self.rcs_times not in (K, ScoreSpec.__dataclass_fields__["rcs_times"].default):
                raise ValueError(f"ScoreSpec: K={K} and rcs_times={self.rcs_times} disagree (K is rcs_times' old name)")
            object.__setattr__(self, "rcs_times", K)
        if self.weighting not in rcs.WEIGHTINGS:
            raise ValueError(f"ScoreSpec: RCS weighting {self.weighting!r} is not one of {rcs.WEIGHTINGS}")
        if self.contrast not in rcs.CONTRASTS:
            raise ValueError(f"ScoreSpec: RCS contrast {self.contrast!r} is not one of {rcs.CONTRASTS}")
        if self.scale not in rcs.SCALES:
            raise ValueError(f"ScoreSpec: RCS scale {self.scale!r} is not one of {rcs.SCALES}")

    @classmethod
    def of(cls, cfg: ScoreConfig) -> ScoreSpec:
        """The spec of a `tau0 score` config."""
        return cls(
            rcs_times=cfg.rcs_times,
            seed=cfg.seed,
            grid=cfg.rcs_grid,
            part_size=cfg.part_size,
            acvs_num_steps=cfg.acvs_num_steps,
            weighting=cfg.rcs_weighting,
            contrast=cfg.rcs_contrast,
            scale=cfg.rcs_scale,
        )

    def to_json(self) -> dict:
        return dataclasses.asdict(self)  # the fields (rcs_times, ...); the InitVar K is not one


def upgrade_record(record: dict) -> dict:
    """A `_score.json` record of an older release in the current names: "K" is "rcs_times",
    and a record without "weighting", "contrast" or "scale" was scored with the paper's estimator
    ("velocity", "none", "absolute")."""
    record = dict(record)
    if "K" in record and "rcs_times" not in record:
        record["rcs_times"] = record.pop("K")
    record.setdefault("weighting", "velocity")
    record.setdefault("contrast", "none")
    record.setdefault("scale", "absolute")
    return record


def _pad(batch: dict, size: int) -> dict:
    """Pad the leading dim to `size` by repeating the last context (rows are dropped after)."""
    n = batch["context_id"].shape[0]
    if n == size:
        return batch
    return {k: np.concatenate([v, np.repeat(v[-1:], size - n, axis=0)]) for k, v in batch.items()}


def _score_batch(vam_cfg, vam_params, acvs_cfg, acvs_params, batch: dict, mesh, spec: ScoreSpec):
    put = lambda x: jax.device_put(np.asarray(x), sharding.batch_sharding(mesh, np.ndim(x)))
    context = batch_context(batch, put)
    candidates = put(batch["candidates"].astype(np.float32))
    key = jax.random.key(spec.seed)
    with sharding.use_mesh(mesh):
        scores = rcs.rcs_scores(
            VAM(vam_cfg, vam_params),
            ttc.vam_context(vam_cfg, context),
            candidates,
            K=spec.rcs_times,
            rng=key,
            grid=spec.grid,
            weighting=spec.weighting,
            contrast=spec.contrast,
            scale=spec.scale,
        )
        values = None
        if acvs_cfg is not None:
            _, _, values = ttc.rollout_values(
                ACVS(acvs_cfg, acvs_params),
                context,
                candidates,
                jax.random.fold_in(key, 1),
                vam_cfg=vam_cfg,
                num_steps=spec.acvs_num_steps,
            )
    return np.asarray(scores, np.float64), None if values is None else np.asarray(values, np.float64)


def score(
    input_path: str | os.PathLike,
    output: str | os.PathLike,
    *,
    vam_cfg: VAMConfig,
    vam_params,
    acvs_cfg: ACVSConfig | None = None,
    acvs_params=None,
    spec: ScoreSpec | None = None,
    batch_size: int = 8,
    mesh=None,
    process_index: int | None = None,
    process_count: int | None = None,
    max_parts: int | None = None,
    progress: bool | None = None,
    on_part: Callable[[int], None] | None = None,
    provenance: dict | None = None,
    overwrite: bool = False,
) -> dict:
    """Score every candidate of `input_path` into the Parquet dataset `output`.

    spec: default `ScoreSpec()`. mesh: default every local device on the batch axes. batch_size is rounded up to a
    multiple of the mesh's batch shards. max_parts: stop after writing that many parts
    (a time-boxed job; rerun to continue). Returns {"parts", "written", "skipped", "rows"},
    and when the input carries outcomes also "rank_correlation": score_output.rank_correlation
    of the whole table written so far (every process's parts that exist when this one
    finishes), which process 0 writes to OUT/rank_correlation.json.

    The table's `_score.json` records the settings, the input file's identity (path, size,
    modification time), a fingerprint of each model's params and `provenance` (e.g. the
    checkpoint paths); a rerun into the same output resumes only when all of them match
    (ValueError naming what changed), or starts a new table with `overwrite`.
    """
    spec = ScoreSpec() if spec is None else spec
    output = Path(output)
    inp = ScoreInput(input_path)
    process_index = jax.process_index() if process_index is None else process_index
    process_count = jax.process_count() if process_count is None else process_count
    if mesh is None:
        mesh = sharding.make_mesh(sharding.MeshConfig(data=-1, fsdp=1, tensor=1), devices=jax.local_devices())
    shards = int(np.prod([mesh.shape[a] for a in sharding.BATCH_AXES]))
    batch_size = -(-max(batch_size, 1) // shards) * shards
    # the contexts may carry ACVS's longer memory; each model reads its last n_context frames
    need_ctx = max(vam_cfg.n_context, 0 if acvs_cfg is None else acvs_cfg.n_context)
    if inp.shapes["context_latents"][0] < need_ctx or inp.shapes["candidates"][1:] != (
        vam_cfg.action.horizon,
        vam_cfg.action.action_dim,
    ):
        acvs_note = "" if acvs_cfg is None else f", ACVS n_context={acvs_cfg.n_context}"
        raise ValueError(
            f"{inp.path}: context_latents {inp.shapes['context_latents']} / candidates "
            f"{inp.shapes['candidates']} do not match the models (VAM n_context={vam_cfg.n_context}{acvs_note}: "
            f"at least {need_ctx} context frames; H_a={vam_cfg.action.horizon}, A={vam_cfg.action.action_dim})"
        )
    vam_params = params_on_mesh("vam", vam_cfg, vam_params, mesh)
    if acvs_cfg is not None:
        acvs_params = params_on_mesh("acvs", acvs_cfg, acvs_params, mesh)
    num_parts = -(-len(inp) // spec.part_size)
    stat = Path(input_path).stat()
    check_record(
        output,
        {
            "input": str(Path(input_path).absolute()),
            "input_size": stat.st_size,
            "input_mtime_ns": stat.st_mtime_ns,
            "vam_params": P.fingerprint(vam_params),
            "acvs_params": None if acvs_params is None else P.fingerprint(acvs_params),
            **(provenance or {}),
            "contexts": len(inp),
            "candidates": inp.num_candidates,
            "acvs": acvs_cfg is not None,
            **spec.to_json(),
        },
        overwrite=overwrite,
        upgrade=upgrade_record,
    )
    has_outcome = inp.has_outcome
    mine = [i for i in range(num_parts) if i % process_count == process_index]
    todo = [i for i in mine if not part_path(output, i).exists()]
    stats = {"parts": len(mine), "written": 0, "skipped": len(mine) - len(todo), "rows": 0}
    bar = tqdm(
        total=len(mine),
        initial=stats["skipped"],
        unit="part",
        desc="tau0 score",
        disable=not (progress if progress is not None else os.isatty(1)),
    )
    try:
        for i in todo:
            if max_parts is not None and stats["written"] >= max_parts:
                break
            start, stop = i * spec.part_size, min((i + 1) * spec.part_size, len(inp))
            pieces = []
            for a in range(start, stop, batch_size):
                b = min(a + batch_size, stop)
                batch = inp.read(a, b)
                scores, values = _score_batch(
                    vam_cfg, vam_params, acvs_cfg, acvs_params, _pad(batch, batch_size), mesh, spec
                )
                pieces.append((batch, scores[: b - a], None if values is None else values[: b - a]))
            table = part_table(pieces)
            write_part(output, i, table, process_index=process_index)
            stats["written"] += 1
            stats["rows"] += table.num_rows
            bar.update(1)
            if on_part is not None:
                on_part(i)
    finally:
        bar.close()
        inp.close()
    if has_outcome and any(part_path(output, i).exists() for i in range(num_parts)):
        report = rank_correlation(read_table(output))  # the whole table: a resumed run reports over every part
        if process_index == 0:
            write_rank_correlation(output, report)
        return {**stats, "rank_correlation": report}
    return stats
