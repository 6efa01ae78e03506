"""What a resumed run may change: the saved experiment config against the new one.

A resumed run continues the saved one exactly (parameters, optimiser, loader position), so
a change of what the steps compute or which samples they see (model shapes and dtypes,
global batch, micro-batches, window geometry, seeds, optimiser hyperparameters, shard
sets, worker count) would silently make it another run: that is an error unless the user
says `--allow-config-change`. What the code supports on resume is allowed: the mixture
weights (the loader continues at the same global position of the new mixture), the total
steps, and logging, checkpoint and buffering settings. Every change is printed.
"""

from __future__ import annotations

from typing import Any

from tau0_jax.configs import ConfigError

__all__ = ["RESUMABLE", "check_resume_config", "config_changes"]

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
