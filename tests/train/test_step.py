"""The train step: sharded == unsharded, really split, micro-batches == one big batch, NaN skip."""

import dataclasses
import os

import jax
import jax.numpy as jnp
import numpy as np
import pytest
from train_helpers import REPO, host, mesh_of, mlp_experiment, put_batch, replace_train

from tau0_jax.configs import ConfigError
from tau0_jax.tasks import registry
from tau0_jax.train import state as S
from tau0_jax.train.experiment import load_experiment
from tau0_jax.train.step import MissingBatchFieldError, make_train_step

SLOW = pytest.mark.slow  # vam/acvs: each compiles the tiny model's step (~30 s per test on 2 idle cores)
KINDS = ["mlp", pytest.param("vam", marks=SLOW), pytest.param("acvs", marks=SLOW)]


def experiment(kind: str, **train):
    """The tiny experiment of each kind (experiments/<kind>_tiny.py), synthetic batches."""
    if kind == "mlp":
        return mlp_experiment(**train)
    # Adam's first update is lr·g/(|g| + eps): with eps=1e-8 it is a sign function of every
    # near-zero gradient, which amplifies float-summation-order differences between meshes
    # into ±lr jumps. eps=1e-3 keeps the update a smooth function of the gradient, so the
    # comparison tests the sharding, not the sign of a rounding error.
    cfg = load_experiment(
        os.path.join(REPO, "experiments", f"{kind}_tiny.py"), ["optimizer.warmup_steps=0", "optimizer.eps=1e-3"]
    )
    return replace_train(cfg, **{"global_batch": 4, **train})


def synthetic(cfg, seed=0, batch=None):
    make = registry.trainable(cfg.kind).synthetic_batch
    assert make is not None  # every trainable kind has one
    return make(cfg.model, cfg.batch, np.random.default_rng(seed), batch or cfg.train.global_batch)


def one_step(cfg, mesh, batch):
    step = make_train_step(cfg, mesh)
    state = S.init_state(cfg, mesh, step.tx)
    new_state, metrics = step(state, put_batch(batch, mesh))
    return new_state, metrics


@pytest.mark.parametrize("kind", KINDS)
def test_fsdp_step_equals_unsharded_and_is_split(kind):
    cfg = experiment(kind)
    batch = synthetic(cfg)
    ref, ref_m = one_step(cfg, mesh_of(1), batch)
    new, m = one_step(cfg, mesh_of(2, fsdp=2), batch)
    np.testing.assert_allclose(m["loss"], ref_m["loss"], atol=1e-6)
    jax.tree.map(lambda a, b: np.testing.assert_allclose(a, b, atol=1e-6), host(new.params), host(ref.params))
    jax.tree.map(lambda a, b: np.testing.assert_allclose(a, b, atol=1e-6), host(new.opt_state), host(ref.opt_state))
    # Really split: some params and Adam moments hold half of their rows/cols per device.
    split = lambda x: x.addressable_shards[0].data.size * 2 == x.size
    param_split = [split(x) for x in jax.tree.leaves(new.params)]
    opt_split = [split(x) for x in jax.tree.leaves(new.opt_state) if x.ndim >= 2]
    assert any(param_split) and any(opt_split)
    assert sum(param_split) >= len(param_split) // 2, "most parameters should be fsdp-sharded"


@pytest.mark.parametrize("kind", ["mlp"])  # vam: test_vam_micro_batches_draw_the_same_noise_as_one_big_batch
def test_micro_batches_equal_one_big_batch(kind):
    cfg = experiment(kind, global_batch=8)
    batch = synthetic(cfg)
    mesh = mesh_of(2, fsdp=2)
    big, big_m = one_step(cfg, mesh, batch)
    acc, acc_m = one_step(replace_train(cfg, micro_batches=4), mesh, batch)
    np.testing.assert_allclose(acc_m["loss"], big_m["loss"], atol=1e-6)
    np.testing.assert_allclose(acc_m["grad_norm"], big_m["grad_norm"], atol=1e-6)
    jax.tree.map(lambda a, b: np.testing.assert_allclose(a, b, atol=1e-6), host(acc.params), host(big.params))


@SLOW
def test_vam_micro_batches_draw_the_same_noise_as_one_big_batch():
    """Each sample's noise is keyed by its sample_id, not by its micro-batch: with equal mask
    weights in every micro-batch (all robot samples, one regime), 2 micro-batches give the
    loss, gradient and update of one big batch (the old per-micro-batch keys did not)."""
    cfg = experiment("vam", global_batch=8)
    cfg = dataclasses.replace(cfg, model=dataclasses.replace(cfg.model, regime_probs=(1.0, 0.0, 0.0, 0.0)))
    batch = synthetic(cfg)
    for k in ("view_mask", "video_mask", "state_mask", "action_mask", "action_loss_mask", "reward_mask", "source"):
        batch[k] = np.repeat(batch[k][:1], 8, axis=0)  # every sample gets sample 0's (robot) masks
    mesh = mesh_of(2, fsdp=2)
    big, big_m = one_step(cfg, mesh, batch)
    acc, acc_m = one_step(replace_train(cfg, micro_batches=2), mesh, batch)
    np.testing.assert_allclose(acc_m["loss"], big_m["loss"], rtol=1e-5)
    np.testing.assert_allclose(acc_m["action"], big_m["action"], rtol=1e-5)
    np.testing.assert_allclose(acc_m["grad_norm"], big_m["grad_norm"], rtol=1e-4)
    jax.tree.map(lambda a, b: np.testing.assert_allclose(a, b, atol=1e-6), host(acc.params), host(big.params))


def test_a_batch_without_sample_id_is_refused_naming_it():
    cfg = experiment("vam")
    step = make_train_step(cfg, mesh_of(2, fsdp=2))
    batch = synthetic(cfg)
    del batch["sample_id"]
    with pytest.raises(MissingBatchFieldError, match=r"lacks fields \['sample_id'\].*keys each sample's noise"):
        step(None, batch)  # type: ignore[arg-type]  # refused before the state is used


def test_micro_batches_must_divide_batch():
    with pytest.raises(ConfigError, match="global_batch=8 is not divisible by micro_batches=3"):
        mlp_experiment(global_batch=8, micro_batches=3)


@pytest.mark.parametrize("kind", KINDS)
def test_nan_step_is_skipped_and_counted(kind):
    cfg = experiment(kind)
    mesh = mesh_of(2, fsdp=2)
    step = make_train_step(cfg, mesh)
    state = S.init_state(cfg, mesh, step.tx)
    before = host(state)
    bad = synthetic(cfg)
    first = next(iter(bad))
    bad[first] = bad[first].copy()
    bad[first].flat[0] = np.nan
    state, m = step(state, put_batch(bad, mesh))
    after = host(state)
    assert int(after.skipped) == 1 and float(m["step_finite"]) == 0.0 and int(after.step) == 1
    jax.tree.map(np.testing.assert_array_equal, after.params, before.params)
    jax.tree.map(np.testing.assert_array_equal, after.opt_state, before.opt_state)
    state, m = step(state, put_batch(synthetic(cfg, seed=1), mesh))  # training continues
    final = host(state)
    assert int(final.skipped) == 1 and float(m["step_finite"]) == 1.0 and int(final.step) == 2
    changed = jax.tree.leaves(jax.tree.map(lambda a, b: not np.array_equal(a, b), final.params, before.params))
    assert any(changed)  # (zero-initialised gates/heads leave some vam/acvs leaves with zero first grads)
    counts = [int(x) for x in jax.tree.leaves(final.opt_state) if np.ndim(x) == 0]
    assert counts and all(c == 1 for c in counts), counts  # exactly one update applied


def test_bf16_compute_keeps_fp32_masters():
    cfg = mlp_experiment()
    batch = synthetic(cfg)
    mesh = mesh_of(1)
    _ref, ref_m = one_step(cfg, mesh, batch)
    bf, bf_m = one_step(replace_train(cfg, compute_dtype="bfloat16"), mesh, batch)
    assert all(x.dtype == jnp.float32 for x in jax.tree.leaves(bf.params))
    assert float(bf_m["loss"]) != float(ref_m["loss"])  # the forward really ran in bf16
    np.testing.assert_allclose(bf_m["loss"], ref_m["loss"], rtol=2e-2)


def test_state_is_donated():
    cfg = mlp_experiment()
    mesh = mesh_of(1)
    step = make_train_step(cfg, mesh)
    state = S.init_state(cfg, mesh, step.tx)
    w1 = state.params["w1"]
    step(state, put_batch(synthetic(cfg), mesh))
    assert w1.is_deleted()


def test_unknown_kind_names_the_known_ones():
    with pytest.raises(KeyError, match="known: acvs, mlp, vae, vam, wan"):
        registry.trainable("nonexistent")
    with pytest.raises(KeyError, match="'wan' is not trainable; trainable kinds: acvs, mlp, vam"):
        registry.trainable("wan")
