"""The train step, the same code for every kind: loss -> grads (accumulated over micro-batches
with `lax.scan`) -> AdamW update, with non-finite steps skipped.

    make_train_step(cfg, mesh) -> TrainStep;   state, metrics = train_step(state, batch)

Gradient accumulation: the global batch [B, ...] is split into k micro-batches of B/k
(sample j goes to micro-batch j mod k, so each device keeps its own rows and no data moves),
grads and metrics are averaged over them. For a loss that is a plain mean over samples this
equals one step on the whole batch; a masked-mean term is averaged per micro-batch. Every
micro-batch gets the step's key, fold_in(state.rng, step): the losses draw each sample's
noise from fold_in(key, sample_id) (tau0_jax.tasks.losses.sample_keys), so the draws do not
depend on the split (nor on how many processes assembled the batch). A batch lacking a
field of the batch spec (`sample_id` included) raises `MissingBatchFieldError`.

A step whose loss or global gradient norm is not finite leaves params and optimiser state
untouched, still advances `step` (the data moved on) and increments `skipped`. The learning
rate schedule follows the applied updates (optax's own count), i.e. `step - skipped`.
"""

from __future__ import annotations

import dataclasses
from typing import Any

import jax
import jax.numpy as jnp
import optax
from jax.sharding import Mesh, NamedSharding, PartitionSpec

from tau0_jax.configs import ExperimentConfig
from tau0_jax.models import sharding
from tau0_jax.tasks import registry
from tau0_jax.train.optimizer import schedule
from tau0_jax.train.state import TrainState, make_tx, state_shardings


def cast_for_compute(params: Any, dtype: str | None) -> Any:
    """bf16 compute with fp32 masters: floating params of rank >= 2 (matmul weights) -> dtype."""
    if dtype is None:
        return params
    dt = jnp.dtype(dtype)
    return jax.tree.map(lambda p: p.astype(dt) if p.ndim >= 2 and jnp.issubdtype(p.dtype, jnp.floating) else p, params)


def split_micro_batches(batch: dict, k: int, mesh: Mesh) -> dict:
    """[B, ...] -> [k, B/k, ...] with sample j in micro-batch j mod k; keeps the batch sharding."""

    def split(x):
        if x.shape[0] % k:
            raise ValueError(f"global batch {x.shape[0]} is not divisible by micro_batches={k}")
        y = x.reshape((x.shape[0] // k, k) + x.shape[1:]).swapaxes(0, 1)
        lead = sharding.batch_sharding(mesh, x.ndim).spec[0]
        return jax.lax.with_sharding_constraint(
            y, NamedSharding(mesh, PartitionSpec(None, lead, *([None] * (x.ndim - 1))))
        )

    return jax.tree.map(split, batch)


def _train_step(cfg: ExperimentConfig, tx: optax.GradientTransformation, mesh: Mesh, param_shardings: Any):
    loss_fn = registry.trainable(cfg.kind).loss
    assert loss_fn is not None  # registry.trainable returns only kinds with a loss
    k = cfg.train.micro_batches
    lr_schedule = schedule(cfg.optimizer, cfg.train.steps)

    def loss_and_grad(params, batch, rng):
        def f(p):
            return loss_fn(cfg.model, cast_for_compute(p, cfg.train.compute_dtype), batch, rng)

        (loss, metrics), grads = jax.value_and_grad(f, has_aux=True)(params)
        return loss.astype(jnp.float32), metrics, grads

    def step(state: TrainState, batch: dict) -> tuple[TrainState, dict]:
        rng = jax.random.fold_in(state.rng, state.step)
        if k == 1:
            loss, metrics, grads = loss_and_grad(state.params, batch, rng)
        else:
            micro = split_micro_batches(batch, k, mesh)
            first = jax.tree.map(lambda x: x[0], micro)
            _, metrics_shape, _ = jax.eval_shape(loss_and_grad, state.params, first, rng)
            # the fp32 gradient accumulator lives in the params' shardings (never replicated)
            shard_like_params = lambda g: jax.lax.with_sharding_constraint(g, param_shardings)
            zeros = (
                jnp.zeros((), jnp.float32),
                jax.tree.map(lambda m: jnp.zeros(m.shape, jnp.float32), metrics_shape),
                shard_like_params(jax.tree.map(lambda p: jnp.zeros(p.shape, jnp.float32), state.params)),
            )

            def body(acc, mb):
                # every micro-batch gets the step's key: the losses key each sample by its sample_id
                out = loss_and_grad(state.params, mb, rng)
                loss_sum, metric_sums, grad_sums = jax.tree.map(lambda a, b: a + b.astype(jnp.float32), acc, out)
                return (loss_sum, metric_sums, shard_like_params(grad_sums)), None

            total, _ = jax.lax.scan(body, zeros, micro)
            loss, metrics, grads = jax.tree.map(lambda a: a / k, total)
            grads = jax.tree.map(lambda g, p: g.astype(p.dtype), grads, state.params)

        grad_norm = optax.tree.norm(grads)
        finite = jnp.isfinite(loss) & jnp.isfinite(grad_norm)
        updates, new_opt = tx.update(grads, state.opt_state, state.params)
        new_params = optax.apply_updates(state.params, updates)
        keep = lambda new, old: jax.tree.map(lambda n, o: jnp.where(finite, n, o), new, old)
        new_state = dataclasses.replace(
            state,
            step=state.step + 1,
            params=keep(new_params, state.params),
            opt_state=keep(new_opt, state.opt_state),
            skipped=state.skipped + jnp.where(finite, 0, 1).astype(jnp.int32),
        )
        metrics = {
            **metrics,
            "loss": loss,
            "grad_norm": grad_norm,
            "lr": lr_schedule(state.step - state.skipped),
            "skipped": new_state.skipped,
            "step_finite": finite.astype(jnp.float32),
        }
        return new_state, metrics

    return step


class MissingBatchFieldError(ValueError):
    """A train batch lacks a field of the kind's batch spec (e.g. `sample_id`)."""


@dataclasses.dataclass
class TrainStep:
    """A jit-compiled train step with explicit shardings; the input state is donated."""

    cfg: ExperimentConfig
    mesh: Mesh
    tx: optax.GradientTransformation
    state_shardings: TrainState
    batch_shardings: dict
    jitted: Any

    def __call__(self, state: TrainState, batch: dict) -> tuple[TrainState, dict]:
        missing = sorted(set(self.batch_shardings) - set(batch))
        if missing:
            hint = (
                " (sample_id keys each sample's noise: tau0_jax.base.fields; the loader and the "
                "synthetic source write it)"
                if "sample_id" in missing
                else ""
            )
            raise MissingBatchFieldError(f"train batch of kind {self.cfg.kind!r} lacks fields {missing}{hint}")
        with sharding.use_mesh(self.mesh):
            return self.jitted(state, batch)

    def batch_spec(self) -> dict:
        """Abstract global batch (with shardings) for AOT compilation."""
        spec = registry.trainable(self.cfg.kind).batch_spec(self.cfg.model, self.cfg.batch, self.cfg.train.global_batch)
        return {k: jax.ShapeDtypeStruct(v.shape, v.dtype, sharding=self.batch_shardings[k]) for k, v in spec.items()}

    def lower(self, abstract_state: TrainState):
        with sharding.use_mesh(self.mesh):
            return self.jitted.lower(abstract_state, self.batch_spec())


def make_train_step(cfg: ExperimentConfig, mesh: Mesh, tx: optax.GradientTransformation | None = None) -> TrainStep:
    """The jit-compiled step of experiment `cfg` (its model kind, `cfg.kind`) on `mesh`."""
    task = registry.trainable(cfg.kind)
    tx = tx or make_tx(cfg)
    st_sh = state_shardings(cfg, tx, mesh)
    spec = task.batch_spec(cfg.model, cfg.batch, cfg.train.global_batch)
    b_sh = {k: sharding.batch_sharding(mesh, len(v.shape)) for k, v in spec.items()}
    rep = sharding.replicated(mesh)
    jitted = jax.jit(
        _train_step(cfg, tx, mesh, st_sh.params),
        in_shardings=(st_sh, b_sh),
        out_shardings=(st_sh, rep),
        donate_argnums=(0,),
    )
    return TrainStep(cfg=cfg, mesh=mesh, tx=tx, state_shardings=st_sh, batch_shardings=b_sh, jitted=jitted)
