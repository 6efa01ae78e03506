"""The optimiser: optax AdamW + warmup/cosine schedule + global-norm clipping, weight decay
and freezing chosen by parameter path.

    lr(t) = lr · t / warmup                                   for t < warmup
          = lr                                                constant schedule
          = lr · (f + (1 − f)·½(1 + cos(π·(t − warmup)/T)))   cosine, f = end_lr_fraction

Master weights are whatever the params are (fp32 by default); compute-dtype casting happens
in the train step (`TrainConfig.compute_dtype`), so updates are always applied in fp32.
"""

from __future__ import annotations

import re
from collections.abc import Callable, Sequence
from typing import Any

import jax
import optax

from tau0_jax.configs import OptimizerConfig


def path_labels(params: Any, fn: Callable[[str], Any]) -> Any:
    """A tree like `params` whose leaves are fn('/'-joined path of that leaf)."""
    return jax.tree_util.tree_map_with_path(lambda path, _: fn(key_path_str(path)), params)


def key_path_str(path: tuple) -> str:
    """('blocks', 'self_attn', 'q', 'kernel') key path -> 'blocks/self_attn/q/kernel'."""
    return "/".join(str(getattr(k, "key", getattr(k, "idx", getattr(k, "name", k)))) for k in path)


def _matches(path: str, patterns: Sequence[str]) -> bool:
    return any(re.search(p, path) for p in patterns)


def trainable_mask(cfg: OptimizerConfig, params: Any) -> Any:
    """True for parameters the optimiser updates (train_patterns minus freeze_patterns)."""

    def trainable(path: str) -> bool:
        if cfg.train_patterns and not _matches(path, cfg.train_patterns):
            return False
        return not _matches(path, cfg.freeze_patterns)

    mask = path_labels(params, trainable)
    if not any(jax.tree.leaves(mask)):
        raise ValueError(
            f"optimizer: train_patterns={cfg.train_patterns} / freeze_patterns="
            f"{cfg.freeze_patterns} leave no trainable parameter"
        )
    return mask


def decay_mask(cfg: OptimizerConfig, params: Any) -> Any:
    """True for parameters that get weight decay (not norms, biases, modulation tables)."""
    return path_labels(params, lambda path: not _matches(path, cfg.no_decay_patterns))


def schedule(cfg: OptimizerConfig, total_steps: int) -> optax.Schedule:
    warmup = max(int(cfg.warmup_steps), 0)
    if cfg.schedule == "constant":
        if warmup == 0:
            return optax.constant_schedule(cfg.learning_rate)
        return optax.join_schedules(
            [optax.linear_schedule(0.0, cfg.learning_rate, warmup), optax.constant_schedule(cfg.learning_rate)],
            [warmup],
        )
    decay = cfg.decay_steps or max(total_steps - warmup, 1)
    return optax.warmup_cosine_decay_schedule(
        init_value=0.0,
        peak_value=cfg.learning_rate,
        warmup_steps=warmup,
        decay_steps=warmup + decay,
        end_value=cfg.learning_rate * cfg.end_lr_fraction,
    )


def make_optimizer(cfg: OptimizerConfig, params: Any, total_steps: int) -> optax.GradientTransformation:
    """The full transformation for `params` (a concrete or abstract params tree).

    Frozen parameters go through `optax.set_to_zero` inside `multi_transform`, so they carry
    no Adam moments at all (the memory of a frozen video branch is just its weights).
    """
    adamw = optax.adamw(
        schedule(cfg, total_steps),
        b1=cfg.b1,
        b2=cfg.b2,
        eps=cfg.eps,
        weight_decay=cfg.weight_decay,
        mask=decay_mask(cfg, params),
    )
    tx = optax.chain(optax.clip_by_global_norm(cfg.clip_norm), adamw) if cfg.clip_norm > 0 else adamw
    labels = jax.tree.map(lambda t: "train" if t else "frozen", trainable_mask(cfg, params))
    if all(label == "train" for label in jax.tree.leaves(labels)):
        return tx
    return optax.multi_transform({"train": tx, "frozen": optax.set_to_zero()}, labels)
