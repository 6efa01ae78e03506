"""The one place that turns a model config into parameters, shardings and abstract shapes.

Each model module (`tau0_jax.models.wan`, `.vae`, `.vam`, `.acvs`) provides
`init_boxed(cfg, rng)`: a params pytree whose leaves are boxed with their logical axis
names (`flax.linen.with_logical_partitioning`). Everything else derives from it here:

    abstract_params(init_boxed, cfg)        -> ShapeDtypeStructs, nothing allocated
    logical_axes(init_boxed, cfg)           -> PartitionSpecs of logical names
    shardings(init_boxed, cfg, mesh)        -> NamedShardings from sharding.LOGICAL_RULES
    init_sharded(init_boxed, cfg, mesh, rng)-> params created directly in their shardings
    count(tree)                             -> number of parameters
"""

from __future__ import annotations

import hashlib
from collections.abc import Callable
from typing import Any

import jax
import numpy as np
from flax import linen as nn
from jax.sharding import Mesh

from tau0_jax.models import sharding

InitBoxed = Callable[[Any, jax.Array], Any]


def unbox(tree: Any) -> Any:
    """Strip the logical-partitioning boxes: a plain params pytree of arrays."""
    return nn.meta.unbox(tree)


def init_params(init_boxed: InitBoxed, cfg: Any, rng: jax.Array) -> Any:
    return unbox(init_boxed(cfg, rng))


def abstract_boxed(init_boxed: InitBoxed, cfg: Any) -> Any:
    return jax.eval_shape(lambda r: init_boxed(cfg, r), jax.random.key(0))


def abstract_params(init_boxed: InitBoxed, cfg: Any) -> Any:
    """ShapeDtypeStruct tree of the params; nothing is allocated."""
    return unbox(abstract_boxed(init_boxed, cfg))


def logical_axes(init_boxed: InitBoxed, cfg: Any) -> Any:
    return sharding.logical_specs(abstract_boxed(init_boxed, cfg))


def shardings(init_boxed: InitBoxed, cfg: Any, mesh: Mesh, rules=sharding.LOGICAL_RULES) -> Any:
    return sharding.param_shardings(abstract_boxed(init_boxed, cfg), mesh, rules)


def init_sharded(init_boxed: InitBoxed, cfg: Any, mesh: Mesh, rng: jax.Array, rules=sharding.LOGICAL_RULES) -> Any:
    """Initialise params directly into their shardings (never materialised unsharded)."""
    out_shardings = shardings(init_boxed, cfg, mesh, rules)
    fn = jax.jit(lambda r: unbox(init_boxed(cfg, r)), out_shardings=out_shardings)
    with sharding.use_mesh(mesh, rules):
        return fn(rng)


def count(tree: Any) -> int:
    """Number of parameters in a (possibly abstract) params tree."""
    return int(sum(int(np.prod(x.shape)) for x in jax.tree.leaves(unbox(tree))))


def flatten(tree: Any, sep: str = "/") -> dict[str, Any]:
    """{'blocks/self_attn/q/kernel': leaf, ...}"""
    flat = {}
    for path, leaf in jax.tree_util.tree_flatten_with_path(tree)[0]:
        flat[sep.join(str(getattr(k, "key", getattr(k, "idx", k))) for k in path)] = leaf
    return flat


def unflatten(flat: dict[str, Any], sep: str = "/") -> dict:
    out: dict = {}
    for key, leaf in flat.items():
        node = out
        parts = key.split(sep)
        for p in parts[:-1]:
            node = node.setdefault(p, {})
        node[parts[-1]] = leaf
    return out


def fingerprint(tree: Any) -> str:
    """A short content fingerprint of a params tree: sha256 over each leaf's path, shape,
    dtype and float64 sum and sum of squares (one reduction per leaf, on device). Two trees
    with the same fingerprint hold the same values up to a coincidence of both moments."""
    digest = hashlib.sha256()
    for name, leaf in flatten(tree).items():
        x = jax.numpy.asarray(leaf, jax.numpy.float32)
        moments = np.asarray(jax.device_get(jax.numpy.stack([x.sum(), (x * x).sum()])), np.float64)
        digest.update(f"{name}:{tuple(leaf.shape)}:{leaf.dtype}:{moments[0]!r}:{moments[1]!r};".encode())
    return digest.hexdigest()[:16]
