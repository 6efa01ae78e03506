"""Ahead-of-time plan of a train step: compile it for a mesh with abstract inputs (nothing is
allocated) and read per-device memory and FLOPs from the compiled executable.

    report = plan(cfg, mesh)             # dict; format_report(report) -> printable lines
    split = memory_split(cfg, mesh)      # where the activation memory goes; format_split(split)

Peak memory per device = arguments + outputs − donated aliases + temporaries, from
`compiled.memory_analysis()` (the state is donated, so its outputs alias its inputs).

The split compiles the step two more times (three when the experiment's attention is neither
`xla` nor `blockwise`, e.g. `auto`). Attention logits and probabilities: the temporaries
with the einsum attention (`xla`) minus those with `blockwise` (which holds one tile). Stored
per layer: the temporaries' growth per layer between the model and one with half its
layers (blockwise), i.e. what a layer keeps for the backward pass under remat (its input,
the residual stream) plus its parameter gradients (measured apart from the parameters'
bytes). The rest is the constant part: one layer's recomputed temporaries in the backward
pass, the embeddings, the loss and the optimizer update.
"""

from __future__ import annotations

import dataclasses
from typing import Any

import jax
import numpy as np
from jax.sharding import Mesh

from tau0_jax.configs import ExperimentConfig
from tau0_jax.models import wan
from tau0_jax.tasks import registry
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


def model_flops_per_device(cfg: ExperimentConfig, devices: int) -> float:
    """Analytic model FLOPs of one train step (forward + backward, no remat recompute) per device."""
    task = registry.trainable(cfg.kind)
    assert task.train_flops_per_sample is not None  # every trainable kind defines it
    return task.train_flops_per_sample(cfg.model, cfg.batch) * cfg.train.global_batch / devices


def plan(cfg: ExperimentConfig, mesh: Mesh) -> dict[str, Any]:
    task = registry.trainable(cfg.kind)
    # every trainable kind in tau0_jax.tasks.registry.KINDS defines both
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
        "model_flops_per_device": model_flops_per_device(cfg, n),
        "tokens_per_sample": task.tokens_per_sample(cfg.model, cfg.batch),
    }
    out["peak_bytes"] = out["argument_bytes"] + out["output_bytes"] - out["alias_bytes"] + out["temp_bytes"]
    return out


def _size(b: float) -> str:
    return f"{b / GiB:.4g} GiB" if abs(b) >= GiB / 100 else f"{b / 1024**2:.4g} MiB"


def format_report(r: dict[str, Any]) -> list[str]:
    g = _size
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


def replace_everywhere(cfg: Any, field: str, value: Any) -> Any:
    """`cfg` with every nested config's `field` (e.g. each branch's `attention`) set to `value`."""
    if not dataclasses.is_dataclass(cfg) or isinstance(cfg, type):
        return cfg
    changes = {}
    for f in dataclasses.fields(cfg):
        v = getattr(cfg, f.name)
        if f.name == field:
            changes[f.name] = value
        elif dataclasses.is_dataclass(v):
            changes[f.name] = replace_everywhere(v, field, value)
    return dataclasses.replace(cfg, **changes)


def _find(cfg: Any, field: str) -> list:
    """Every value of `field` in the nested configs of `cfg`."""
    if not dataclasses.is_dataclass(cfg) or isinstance(cfg, type):
        return []
    out = []
    for f in dataclasses.fields(cfg):
        v = getattr(cfg, f.name)
        out += [v] if f.name == field else _find(v, field)
    return out


def with_layers(cfg: ExperimentConfig, n: int) -> ExperimentConfig:
    """`cfg` with an n-layer video DiT (and action branch, one block per video block); the
    remat group and an ACVS reward head's read blocks scaled to fit."""
    video = cfg.model.video  # type: ignore[union-attr]
    group = wan.remat_group_for(n, video.remat_group)
    changes: dict[str, Any] = {"video": dataclasses.replace(video, num_layers=n, remat_group=group)}
    reward = getattr(cfg.model, "reward", None)
    if reward is not None:
        blocks = tuple(sorted({b * n // video.num_layers for b in reward.read_blocks}))
        changes["reward"] = dataclasses.replace(reward, read_blocks=blocks)
    return dataclasses.replace(cfg, model=dataclasses.replace(cfg.model, **changes))


def memory_split(cfg: ExperimentConfig, mesh: Mesh, report: dict | None = None) -> dict[str, Any]:
    """Where the per-device activation memory goes (module docstring), from the compiles of
    the model with attention `xla` and `blockwise`, and with `blockwise` and half its layers.
    `report`: `plan(cfg, mesh)` if already made (reused when its attention is one of the two)."""
    impls = set(_find(cfg.model, "attention"))
    video = getattr(cfg.model, "video", None)
    if not impls or video is None:
        return {"skipped": f"{type(cfg.model).__name__} has no video DiT layers to split"}
    num_layers = video.num_layers
    with_impl = lambda impl: dataclasses.replace(cfg, model=replace_everywhere(cfg.model, "attention", impl))
    plans = {  # the given report stands for the impl it was compiled with
        impl: report if report is not None and impls == {impl} else plan(with_impl(impl), mesh)
        for impl in ("xla", "blockwise")
    }
    half = max(1, num_layers // 2)
    fewer = plan(with_layers(with_impl("blockwise"), half), mesh)
    bw = plans["blockwise"]
    removed = num_layers - half  # 0 for a 1-layer model: nothing measured per layer
    per_layer = (bw["temp_bytes"] - fewer["temp_bytes"]) / removed if removed else 0.0
    grads_per_layer = (bw["param_bytes"] - fewer["param_bytes"]) / removed if removed else 0.0
    stored = per_layer * num_layers
    return {
        "num_layers": num_layers,
        "peak_bytes": {impl: p["peak_bytes"] for impl, p in plans.items()},
        "temp_bytes": {impl: p["temp_bytes"] for impl, p in plans.items()},
        "attention_bytes": plans["xla"]["temp_bytes"] - bw["temp_bytes"],
        "stored_per_layer_bytes": per_layer,
        "stored_bytes": stored,
        "stored_param_grad_bytes": grads_per_layer * num_layers,
        "stored_residual_bytes": stored - grads_per_layer * num_layers,
        "rest_bytes": bw["temp_bytes"] - stored,
    }


def format_split(s: dict[str, Any]) -> list[str]:
    if "skipped" in s:
        return [f"memory split: skipped ({s['skipped']})"]
    g = _size
    n = s["num_layers"]
    return [
        "memory split of the activations/temporaries per device (tau0_jax.train.plan.memory_split):",
        f"  attention logits/probabilities (xla minus blockwise): {g(s['attention_bytes'])}",
        (
            f"  stored for the backward pass, {n} layers x {g(s['stored_per_layer_bytes'])}: {g(s['stored_bytes'])}"
            f" (residual stream {g(s['stored_residual_bytes'])}, parameter gradients {g(s['stored_param_grad_bytes'])})"
        ),
        f"  the rest (one layer's recompute, embeddings, loss, update): {g(s['rest_bytes'])}",
        (
            f"per-device peak memory by attention: xla {s['peak_bytes']['xla'] / GiB:.4g} GiB,"
            f" blockwise {s['peak_bytes']['blockwise'] / GiB:.4g} GiB"
        ),
    ]
