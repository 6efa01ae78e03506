"""Ahead-of-time plan of a train step: compile it for a mesh with abstract inputs (nothing is
allocated) and read per-device memory and FLOPs from the compiled executable.

    report = plan(cfg, mesh)   # dict; format_report(report) -> printable lines

Peak memory per device = arguments + outputs − donated aliases + temporaries, from
`compiled.memory_analysis()` (the state is donated, so its outputs alias its inputs).
"""

from __future__ import annotations

from typing import Any

import jax
import numpy as np
from jax.sharding import Mesh

from tau0_jax.configs import ExperimentConfig
from tau0_jax.models import registry
from tau0_jax.train.state import abstract_sharded_state
from tau0_jax.train.step import make_train_step

GiB = 1024**3


def per_device_bytes(tree: Any) -> int:
    """Bytes one device holds of a tree of sharded ShapeDtypeStructs (largest shard per leaf)."""
    total = 0
    for leaf in jax.tree.leaves(tree):
        shape = leaf.sharding.shard_shape(leaf.shape)
        total += int(np.prod(shape)) * np.dtype(leaf.dtype).itemsize
    return total


def _cost(compiled) -> dict:
    cost = compiled.cost_analysis()
    if isinstance(cost, (list, tuple)):
        cost = cost[0] if cost else {}
    return dict(cost or {})


def plan(cfg: ExperimentConfig, mesh: Mesh) -> dict[str, Any]:
    task = registry.trainable(cfg.kind)
    # every trainable kind in tau0_jax.models.registry.KINDS defines both
    assert task.tokens_per_sample is not None and task.train_flops_per_sample is not None
    train_step = make_train_step(cfg, mesh)
    abstract = abstract_sharded_state(cfg, train_step.tx, mesh)
    compiled = train_step.lower(abstract).compile()
    mem = compiled.memory_analysis()
    n = mesh.devices.size
    batch_ways = mesh.shape["data"] * mesh.shape["fsdp"]
    out = {
        "devices": n,
        "mesh": dict(mesh.shape),
        "remat": getattr(getattr(cfg.model, "video", cfg.model), "remat", "n/a"),
        "compute_dtype": cfg.train.compute_dtype,
        "global_batch": cfg.train.global_batch,
        "micro_batches": cfg.train.micro_batches,
        "per_device_micro_batch": cfg.train.global_batch / batch_ways / cfg.train.micro_batches,
        "param_bytes": per_device_bytes(abstract.params),
        "opt_state_bytes": per_device_bytes(abstract.opt_state),
        "batch_bytes": per_device_bytes(train_step.batch_spec()),
        "argument_bytes": mem.argument_size_in_bytes,
        "output_bytes": mem.output_size_in_bytes,
        "alias_bytes": mem.alias_size_in_bytes,
        "temp_bytes": mem.temp_size_in_bytes,
        "code_bytes": mem.generated_code_size_in_bytes,
        "compiled_flops_per_device": float(_cost(compiled).get("flops", float("nan"))),
        "model_flops_per_device": task.train_flops_per_sample(cfg.model, cfg.batch) * cfg.train.global_batch / n,
        "tokens_per_sample": task.tokens_per_sample(cfg.model, cfg.batch),
    }
    out["peak_bytes"] = out["argument_bytes"] + out["output_bytes"] - out["alias_bytes"] + out["temp_bytes"]
    return out


def format_report(r: dict[str, Any]) -> list[str]:
    g = lambda b: f"{b / GiB:.4g} GiB" if b >= GiB / 100 else f"{b / 1024**2:.4g} MiB"
    return [
        f"mesh: {r['mesh']} ({r['devices']} devices)",
        f"remat policy: {r['remat']}   compute dtype: {r['compute_dtype'] or 'model default'}",
        (
            f"global batch {r['global_batch']} = {r['micro_batches']} micro-batches; "
            f"per-device micro-batch {r['per_device_micro_batch']:g} samples x {r['tokens_per_sample']} tokens"
        ),
        f"parameters per device:        {g(r['param_bytes'])}",
        f"optimizer state per device:   {g(r['opt_state_bytes'])}",
        f"batch per device:             {g(r['batch_bytes'])}",
        f"activations/temporaries:      {g(r['temp_bytes'])}",
        f"arguments {g(r['argument_bytes'])}, outputs {g(r['output_bytes'])}, donated aliases {g(r['alias_bytes'])}",
        (
            f"FLOPs per step per device:    {r['model_flops_per_device']:.4g} (analytic model FLOPs); "
            f"XLA cost analysis {r['compiled_flops_per_device']:.4g} (counts each loop body once: "
            "the layer and micro-batch scans are not multiplied out)"
        ),
        f"per-device peak memory: {r['peak_bytes'] / GiB:.4g} GiB",
    ]
