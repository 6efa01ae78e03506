"""The train state pytree and its sharded initialisation.

    TrainState(step, params, opt_state, rng, skipped)

Shardings come from the params' logical axis names (tau0_jax.models.params / sharding.LOGICAL_RULES);
optimiser moments follow the sharding of the parameter they belong to; scalars and the rng
are replicated. `init_state` runs `jax.jit(init, out_shardings=...)` so no array is ever
materialised unsharded: `jax.eval_shape` gives the structure, the logical rules give the
shardings, and each device only ever allocates its own shards.
"""

from __future__ import annotations

import dataclasses
from typing import Any

import jax
import jax.numpy as jnp
import optax
from flax import struct
from jax.sharding import Mesh

from tau0_jax.configs import ExperimentConfig
from tau0_jax.models import params as P
from tau0_jax.models import sharding
from tau0_jax.tasks import registry
from tau0_jax.train.optimizer import make_optimizer


@struct.dataclass
class TrainState:
    step: jax.Array  # int32 []: optimizer steps taken (skipped ones included)
    params: Any  # fp32 master weights
    opt_state: Any
    rng: jax.Array  # uint32 [2]: raw PRNG key; step t uses fold_in(rng, t)
    skipped: jax.Array  # int32 []: steps whose loss or gradient was not finite (not applied)


def make_tx(cfg: ExperimentConfig) -> optax.GradientTransformation:
    """The optimiser for this experiment's params (built on abstract params: nothing allocated)."""
    task = registry.trainable(cfg.kind)
    abstract = P.abstract_params(task.init_boxed, cfg.model)
    return make_optimizer(cfg.optimizer, abstract, cfg.train.steps)


def _init_fn(cfg: ExperimentConfig, tx: optax.GradientTransformation):
    task = registry.trainable(cfg.kind)

    def init(seed_key: jax.Array) -> TrainState:
        init_key, state_key = jax.random.split(seed_key)
        params = P.unbox(task.init_boxed(cfg.model, init_key))
        return TrainState(
            step=jnp.zeros((), jnp.int32),
            params=params,
            opt_state=tx.init(params),
            rng=state_key,
            skipped=jnp.zeros((), jnp.int32),
        )

    return init


def seed_key(cfg: ExperimentConfig) -> jax.Array:
    return jax.random.PRNGKey(cfg.train.seed)  # raw uint32 [2], checkpointable as-is


def abstract_state(cfg: ExperimentConfig, tx: optax.GradientTransformation) -> TrainState:
    """ShapeDtypeStructs of the state (no shardings); nothing allocated."""
    return jax.eval_shape(_init_fn(cfg, tx), seed_key(cfg))


def state_shardings(cfg: ExperimentConfig, tx: optax.GradientTransformation, mesh: Mesh) -> TrainState:
    """NamedShardings for every leaf of the train state."""
    task = registry.trainable(cfg.kind)
    param_sh = P.shardings(task.init_boxed, cfg.model, mesh)
    abstract = abstract_state(cfg, tx)
    rep = sharding.replicated(mesh)
    opt_sh = optax.tree_map_params(
        tx,
        lambda _, s: s,
        abstract.opt_state,
        param_sh,
        transform_non_params=lambda _: rep,
        is_leaf=lambda x: isinstance(x, optax.MaskedNode),
    )
    # the state's own structure with a sharding at every leaf: step, rng and skipped replicated
    return dataclasses.replace(jax.tree.map(lambda _: rep, abstract), params=param_sh, opt_state=opt_sh)


def abstract_sharded_state(cfg: ExperimentConfig, tx: optax.GradientTransformation, mesh: Mesh) -> TrainState:
    """ShapeDtypeStructs carrying their shardings: the restore target and AOT-compile input."""
    return jax.tree.map(
        lambda a, s: jax.ShapeDtypeStruct(a.shape, a.dtype, sharding=s),
        abstract_state(cfg, tx),
        state_shardings(cfg, tx, mesh),
    )


def init_state(cfg: ExperimentConfig, mesh: Mesh, tx: optax.GradientTransformation | None = None) -> TrainState:
    """A fresh train state created directly into its shardings on `mesh`."""
    tx = tx or make_tx(cfg)
    fn = jax.jit(_init_fn(cfg, tx), out_shardings=state_shardings(cfg, tx, mesh))
    with sharding.use_mesh(mesh):
        return fn(seed_key(cfg))


def replace_params(state: TrainState, new_params: Any, subtree: str | None = None) -> TrainState:
    """`state` with params (or params[subtree]) replaced; shapes must match exactly."""
    old = state.params if subtree is None else state.params[subtree]
    old_shapes = P.flatten(jax.tree.map(lambda x: f"{tuple(x.shape)} {x.dtype}", old))
    new_shapes = P.flatten(jax.tree.map(lambda x: f"{tuple(x.shape)} {x.dtype}", new_params))
    if old_shapes != new_shapes:
        where = "params" if subtree is None else f"params[{subtree!r}]"
        diff = sorted(set(old_shapes.items()) ^ set(new_shapes.items()))[:6]
        raise ValueError(f"loaded parameters do not match {where} of the model: first differences {diff}")
    if subtree is None:
        return dataclasses.replace(state, params=new_params)
    return dataclasses.replace(state, params={**state.params, subtree: new_params})
