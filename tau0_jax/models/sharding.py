"""Meshes, the logical-axis rules table, and the helpers that apply it.

Model code names *logical* axes only (`embed`, `mlp`, `heads`, `activation_batch`, ...);
`LOGICAL_RULES` below is the one table that maps them to the mesh axes `data`, `fsdp` and
`tensor`. Changing parallelism means changing the mesh or this table, never a model.

- Parameters carry their logical names through `flax.linen.with_logical_partitioning` at
  their initialiser; `param_shardings` turns an (abstract, boxed) params tree into
  `NamedSharding`s.
- Activations are constrained with `constrain(x, names)`, which is a no-op unless a mesh
  is active (`with use_mesh(mesh): ...`).
- Global batches are assembled from per-process numpy batches with `global_batch`.
"""

from __future__ import annotations

import contextlib
import contextvars
import os
from collections.abc import Iterator, Sequence
from typing import Any

import jax
import numpy as np
from flax import linen as nn
from jax.experimental import mesh_utils
from jax.sharding import Mesh, NamedSharding, PartitionSpec

from tau0_jax.configs import MeshConfig, MeshError

MESH_AXES = ("data", "fsdp", "tensor")

# logical name -> mesh axis (or axes, or None for replicated). First match wins.
LOGICAL_RULES: tuple[tuple[str, Any], ...] = (
    # activations
    ("activation_batch", ("data", "fsdp")),
    ("activation_length", None),
    ("activation_embed", None),
    ("activation_heads", "tensor"),
    ("activation_mlp", "tensor"),
    ("activation_kv", None),
    # parameters
    ("layers", None),  # the stacked-blocks axis of a layer scan
    ("embed", "fsdp"),  # model width
    ("mlp", "tensor"),  # FFN hidden width
    ("heads", "tensor"),  # attention heads x head_dim, fused
    ("kv", None),  # per-head dim when kept separate
    ("text_embed", None),  # text encoder width (4096 for umT5-XXL)
    ("patch", None),  # flattened patch (pt*ph*pw*C)
    ("freq", None),  # sinusoid width of the time embedding
    ("modulation", None),  # the 6 (or 2) AdaLN chunks
    ("action", None),  # unified action / state width
    ("conv_in", None),  # VAE conv input channels
    ("conv_out", "tensor"),  # VAE conv output channels
    ("conv_kernel", None),
    ("norm", None),
)


def make_mesh(
    cfg: MeshConfig | None = None,
    devices: Sequence[jax.Device] | None = None,  # pyright: ignore[reportInvalidTypeForm]  # jax.Device aliases a compiled class
) -> Mesh:
    """Build the (data, fsdp, tensor) mesh over `devices` (default: all devices)."""
    cfg = cfg or MeshConfig()
    devices = list(jax.devices() if devices is None else devices)
    shape = cfg.axis_sizes(len(devices))
    # An irregular device set falls back to a plain reshape: create_device_mesh raises
    # NotImplementedError when the shape does not factor into the physical topology,
    # AssertionError for a TPU device set with holes, and other types on other backends.
    try:
        arr = mesh_utils.create_device_mesh(shape, devices=devices)
    except Exception:  # noqa: BLE001 - any failure of the topology-aware layout means: plain reshape
        arr = np.asarray(devices).reshape(shape)
    return Mesh(arr, MESH_AXES)


# ----------------------------------------------------------------------------------------
# Logical -> mesh
# ----------------------------------------------------------------------------------------


def logical_to_spec(names: Sequence[str | None] | None, rules=LOGICAL_RULES, mesh: Mesh | None = None) -> PartitionSpec:
    """Map a tuple of logical axis names to a PartitionSpec.

    A mesh axis is used at most once per spec (later dims that want it are replicated), and
    axes of size 1 are dropped so specs stay readable.
    """
    if names is None:
        return PartitionSpec()
    table = dict(rules)
    used: set[str] = set()
    out = []
    for name in names:
        target = table.get(name) if name is not None else None
        if name is not None and name not in table:
            raise KeyError(f"logical axis {name!r} has no rule in tau0_jax.models.sharding.LOGICAL_RULES")
        axes = (target,) if isinstance(target, str) else tuple(target or ())
        if mesh is not None:
            axes = tuple(a for a in axes if mesh.shape[a] > 1)
        axes = tuple(a for a in axes if a not in used)
        used.update(axes)
        out.append(None if not axes else axes[0] if len(axes) == 1 else axes)
    return PartitionSpec(*out)


def logical_specs(boxed_tree: Any) -> Any:
    """Logical PartitionSpecs (of names) of a tree boxed with `nn.with_logical_partitioning`."""
    return nn.get_partition_spec(boxed_tree)


def _is_spec(x):
    return isinstance(x, PartitionSpec)


def param_shardings(boxed_tree: Any, mesh: Mesh, rules=LOGICAL_RULES) -> Any:
    """NamedShardings for every leaf of a boxed (possibly abstract) params tree."""
    specs = logical_specs(boxed_tree)
    return jax.tree.map(lambda s: NamedSharding(mesh, logical_to_spec(tuple(s), rules, mesh)), specs, is_leaf=_is_spec)


def replicated(mesh: Mesh) -> NamedSharding:
    return NamedSharding(mesh, PartitionSpec())


# ----------------------------------------------------------------------------------------
# Activation constraints
# ----------------------------------------------------------------------------------------

_ACTIVE: contextvars.ContextVar[tuple[Mesh, Any] | None] = contextvars.ContextVar("tau0_mesh", default=None)


@contextlib.contextmanager
def use_mesh(mesh: Mesh, rules=LOGICAL_RULES) -> Iterator[Mesh]:
    """Make `constrain` active for code traced inside this block."""
    token = _ACTIVE.set((mesh, rules))
    try:
        yield mesh
    finally:
        _ACTIVE.reset(token)


def constrain(x: jax.Array, names: Sequence[str | None]) -> jax.Array:
    """`with_sharding_constraint` by logical names; identity when no mesh is active."""
    cur = _ACTIVE.get()
    if cur is None:
        return x
    mesh, rules = cur
    if len(names) != x.ndim:
        raise ValueError(f"constrain: {len(names)} logical names {tuple(names)} for an array of shape {x.shape}")
    spec = logical_to_spec(names, rules, mesh)
    # Only shard dims that divide; anything else stays replicated on that dim.
    fixed = []
    for dim, axes in zip(x.shape, spec, strict=True):
        if axes is None:
            fixed.append(None)
            continue
        size = int(np.prod([mesh.shape[a] for a in ((axes,) if isinstance(axes, str) else axes)]))
        fixed.append(axes if dim % size == 0 else None)
    return jax.lax.with_sharding_constraint(x, NamedSharding(mesh, PartitionSpec(*fixed)))


# ----------------------------------------------------------------------------------------
# Batches
# ----------------------------------------------------------------------------------------

BATCH_AXES = ("data", "fsdp")


def batch_sharding(mesh: Mesh, ndim: int) -> NamedSharding:
    """Leading dim over (data, fsdp), the rest replicated."""
    axes = tuple(a for a in BATCH_AXES if mesh.shape[a] > 1)
    lead = None if not axes else axes[0] if len(axes) == 1 else axes
    return NamedSharding(mesh, PartitionSpec(lead, *([None] * (ndim - 1))))


def global_batch(local_batch: Any, mesh: Mesh) -> Any:
    """Assemble global arrays, batch-sharded over (data, fsdp), from this process's numpy batch.

    Each process passes its own slice (leading dim = global batch / process count).
    """

    def make(x):
        x = np.asarray(x)
        sharding = batch_sharding(mesh, x.ndim)
        return jax.make_array_from_process_local_data(sharding, x)

    return jax.tree.map(make, local_batch)


# ----------------------------------------------------------------------------------------
# Multi-process
# ----------------------------------------------------------------------------------------

_DIST_ENV = ("TAU0_COORDINATOR", "TAU0_NUM_PROCESSES", "TAU0_PROCESS_ID")


def initialize_distributed() -> bool:
    """Call `jax.distributed.initialize` when a multi-process environment is configured.

    Recognised: `TAU0_COORDINATOR` (host:port), `TAU0_NUM_PROCESSES`, `TAU0_PROCESS_ID`; or
    the cluster environments JAX detects itself: multi-task SLURM jobs, multi-host TPU VMs
    (`TPU_WORKER_HOSTNAMES` with several hosts), or an explicit `JAX_COORDINATOR_ADDRESS`.
    CPU processes use gloo collectives. Returns True when it initialised, False otherwise.
    """
    env = os.environ
    if all(k in env for k in _DIST_ENV):
        if int(env["TAU0_NUM_PROCESSES"]) <= 1:
            return False
        if jax.config.values.get("jax_platforms") in (None, "", "cpu") or env.get("JAX_PLATFORMS", "") == "cpu":
            jax.config.update("jax_cpu_collectives_implementation", "gloo")
        jax.distributed.initialize(
            coordinator_address=env["TAU0_COORDINATOR"],
            num_processes=int(env["TAU0_NUM_PROCESSES"]),
            process_id=int(env["TAU0_PROCESS_ID"]),
        )
        return True
    multi_host_tpu = len([h for h in env.get("TPU_WORKER_HOSTNAMES", "").split(",") if h]) > 1
    multi_task_slurm = "SLURM_JOB_ID" in env and int(env.get("SLURM_NTASKS", "1")) > 1
    if "JAX_COORDINATOR_ADDRESS" in env or multi_task_slurm or multi_host_tpu:
        jax.distributed.initialize()
        return True
    return False


def describe(mesh: Mesh) -> str:
    return "Mesh(" + ", ".join(f"{k}={v}" for k, v in mesh.shape.items()) + f"; {mesh.devices.size} devices)"


__all__ = [
    "LOGICAL_RULES",
    "MESH_AXES",
    "MeshConfig",
    "MeshError",
    "batch_sharding",
    "constrain",
    "describe",
    "global_batch",
    "initialize_distributed",
    "logical_specs",
    "logical_to_spec",
    "make_mesh",
    "param_shardings",
    "replicated",
    "use_mesh",
]
