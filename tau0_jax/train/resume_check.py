"""What a resumed run may change: the saved experiment config against the new one, and the
shard sets' build records against the ones the checkpoint saw.

A resumed run continues the saved one exactly (parameters, optimiser, loader position), so
a change of what the steps compute or which samples they see (model dtypes, global batch,
micro-batches, window geometry, seeds, optimiser hyperparameters, shard sets, worker count,
or shards rebuilt with another encoder or view size: `check_shard_builds`) would silently
make it another run: that is an error unless the user says `--allow-config-change`. What
the code supports on resume is allowed: the mixture weights (the loader continues at the
same global position of the new mixture), the total steps, and logging, checkpoint and
buffering settings. Every change is printed.

Two kinds of change cannot resume even with `--allow-config-change`, and are refused with a
ConfigError before anything is restored or moved (tau0_jax.train.checkpoint.check_array_shapes):
a change of a parameter's shape (e.g. `model.hidden`), or of which parameters exist or which
have optimiser state, because orbax restores an array only into its stored shape. A dtype
change (e.g. a model's `param_dtype`) does restore with the flag: orbax casts each stored
array to the new dtype as it reads it (rounding, e.g. float32 -> bfloat16; a float -> int
cast truncates), and the cast parameters are printed.
"""

from __future__ import annotations

from typing import Any

from tau0_jax.configs import ConfigError

__all__ = ["RESUMABLE", "check_resume_config", "check_shard_builds", "config_changes"]

# dotted config keys whose change keeps a resumed run the same run
RESUMABLE = frozenset(
    {
        "name",
        "train.steps",
        "train.log_every",
        "train.checkpoint_every",
        "train.keep_checkpoints",
        "train.async_checkpointing",
        "train.tensorboard",
        "train.progress_bar",
        "train.peak_flops_per_device",
        "train.run_dir",
        "train.resume",
        "train.restart_from_scratch",  # read only when no checkpoint is left
        "train.init_from",  # read only when a run starts, never on resume
        "train.init_video_from",
        "data.weights",
        "data.read_threads",
        "data.worker_buffer_size",
    }
)


def _flatten(d: Any, prefix: str = "") -> dict[str, Any]:
    if not isinstance(d, dict):
        return {prefix.rstrip("."): d}
    out: dict[str, Any] = {}
    for k, v in d.items():
        out.update(_flatten(v, f"{prefix}{k}."))
    return out


def config_changes(saved: dict, new: dict) -> list[tuple[str, Any, Any]]:
    """(dotted key, saved value, new value) for every leaf that differs (to_dict JSON)."""
    a, b = _flatten(saved), _flatten(new)
    return [(k, a.get(k), b.get(k)) for k in sorted(set(a) | set(b)) if a.get(k) != b.get(k)]


def check_resume_config(saved: dict, new: dict, *, allow: bool = False, log=print) -> list[tuple[str, Any, Any]]:
    """Log every change; raise ConfigError naming the changes that break the resumed run
    unless `allow`. Returns the changes."""
    changes = config_changes(saved, new)
    for key, old, value in changes:
        log(f"resume: config {key} changed from {old!r} to {value!r}")
    breaking = [c for c in changes if c[0] not in RESUMABLE]
    if breaking and not allow:
        listed = "; ".join(f"{k}: {old!r} -> {value!r}" for k, old, value in breaking)
        raise ConfigError(
            f"resuming would change what the run computes ({listed}); run with --allow-config-change to "
            "resume anyway, or use a new train.run_dir"
        )
    return changes


def check_shard_builds(
    saved_stats: dict, new_stats: dict, *, allow: bool = False, log=print, where: str = "the checkpoint"
) -> list[tuple[str, dict]]:
    """Compare the shard sets' build records (what encoded them: `build.json`, see
    data_pipeline.pipeline.build_record) in the checkpoint's stats item (`saved_stats`, from
    `where`) with the shard sets' now (`new_stats`, train.data source.stats()). A shard set
    rebuilt otherwise (encoder, its weights, text encoder, view sizes) holds other latents
    for the same samples: logged, and refused with a ConfigError naming the shard dir and
    each change (old, new) unless `allow`. A checkpoint written before build records were
    stored has nothing to compare (said in one line). Returns [(shard dir, changes)]."""
    new = new_stats.get("builds")
    if new is None:  # synthetic data
        return []
    saved = saved_stats.get("builds")
    if saved is None:
        log(
            f"resume: {where} records no shard build records (written before checkpoints held them): "
            "the shards' encoders and view sizes are not compared"
        )
        return []
    rebuilt = []
    for directory in sorted(set(saved) & set(new)):  # shard dirs not in both: a data.shard_dirs change
        old, now = saved[directory], new[directory]
        if old == now:
            continue
        if old is None or now is None:
            changed = {"build record": (old, now)}
        else:
            changed = {k: (old.get(k), now.get(k)) for k in sorted(set(old) | set(now)) if old.get(k) != now.get(k)}
        log(f"resume: shard set {directory} was rebuilt since {where}; changed (old, new): {changed}")
        rebuilt.append((directory, changed))
    if rebuilt and not allow:
        listed = "; ".join(f"{d}: {changed}" for d, changed in rebuilt)
        raise ConfigError(
            f"resuming would train on shard sets encoded otherwise than in {where} (changed (old, new): {listed}); "
            "run with --allow-config-change to resume anyway, or use a new train.run_dir"
        )
    return rebuilt
