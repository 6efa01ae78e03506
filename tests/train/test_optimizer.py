"""Optimiser: weight-decay and freezing by parameter path, schedule, clipping."""

import dataclasses

import jax
import jax.numpy as jnp
import numpy as np
import optax
import pytest

from tau0_jax.configs import OptimizerConfig, WanConfig
from tau0_jax.models import mlp, wan
from tau0_jax.models import params as P
from tau0_jax.train.optimizer import decay_mask, make_optimizer, schedule


def test_no_decay_on_wan_norms_biases_modulation():
    params = P.abstract_params(wan.init_boxed, WanConfig.tiny())
    mask = P.flatten(decay_mask(OptimizerConfig(), params))
    for name in (
        "blocks/modulation",
        "head/modulation",
        "blocks/norm3/scale",
        "blocks/norm3/bias",
        "blocks/self_attn/norm_q/scale",
        "blocks/cross_attn/norm_k/scale",
        "blocks/ffn_0/bias",
        "head/head/bias",
    ):
        assert mask[name] is False, name
    for name in (
        "blocks/self_attn/q/kernel",
        "blocks/ffn_2/kernel",
        "patch_embedding/kernel",
        "time_projection_1/kernel",
    ):
        assert mask[name] is True, name


def _params():
    return P.init_params(mlp.init_boxed, mlp.MLPConfig(), jax.random.key(0))


def _tree(x) -> dict[str, jax.Array]:
    """The MLP's params (or updates) as the dict they are: optax types them as ArrayTree, a
    union that admits scalars."""
    assert isinstance(x, dict), type(x)
    return x


def _update(cfg: OptimizerConfig, params, grads, steps=1) -> tuple[dict[str, jax.Array], optax.OptState]:
    tx = make_optimizer(cfg, params, total_steps=100)
    opt = tx.init(params)
    for _ in range(steps):
        updates, opt = tx.update(grads, opt, params)
        params = optax.apply_updates(params, updates)
    return _tree(params), opt


def test_weight_decay_follows_the_mask():
    params = _params()
    zero = jax.tree.map(jnp.zeros_like, params)
    cfg = OptimizerConfig(
        learning_rate=0.1, warmup_steps=0, schedule="constant", weight_decay=0.5, no_decay_patterns=(r"^b\d",)
    )
    new, _ = _update(cfg, params, zero)
    np.testing.assert_array_equal(new["b1"], params["b1"])  # excluded by path
    np.testing.assert_allclose(new["w1"], params["w1"] * (1 - 0.1 * 0.5), rtol=1e-6)  # decoupled decay


def test_freeze_patterns_keep_params_and_carry_no_moments():
    params = _params()
    grads = jax.tree.map(jnp.ones_like, params)
    cfg = OptimizerConfig(learning_rate=0.1, warmup_steps=0, schedule="constant", freeze_patterns=("w1",))
    new, opt = _update(cfg, params, grads)
    np.testing.assert_array_equal(new["w1"], params["w1"])
    assert not np.allclose(new["w2"], params["w2"]) and not np.allclose(new["b1"], params["b1"])
    moment_sizes = sum(x.size for x in jax.tree.leaves(opt) if getattr(x, "ndim", 0) >= 1)
    assert moment_sizes == 2 * (params["w2"].size + params["b1"].size)  # Adam mu+nu, none for w1


def test_train_patterns_train_only_matching():
    params = _params()
    grads = jax.tree.map(jnp.ones_like, params)
    cfg = OptimizerConfig(learning_rate=0.1, warmup_steps=0, schedule="constant", train_patterns=("^w2$",))
    new, _ = _update(cfg, params, grads)
    assert not np.allclose(new["w2"], params["w2"])
    np.testing.assert_array_equal(new["w1"], params["w1"])
    np.testing.assert_array_equal(new["b1"], params["b1"])


def test_nothing_trainable_is_an_error():
    with pytest.raises(ValueError, match="no trainable parameter"):
        make_optimizer(OptimizerConfig(freeze_patterns=(".",)), _params(), 10)


def test_warmup_then_cosine_and_constant():
    cfg = OptimizerConfig(learning_rate=1.0, warmup_steps=10, schedule="cosine", end_lr_fraction=0.1)
    lr = schedule(cfg, total_steps=110)
    np.testing.assert_allclose(np.array([lr(0), lr(5), lr(10)]), [0.0, 0.5, 1.0], atol=1e-6)
    np.testing.assert_allclose(lr(60), 0.1 + 0.9 * 0.5, atol=1e-6)  # half-way down the cosine
    np.testing.assert_allclose(lr(110), 0.1, atol=1e-6)
    const = schedule(dataclasses.replace(cfg, schedule="constant"), total_steps=110)
    np.testing.assert_allclose(np.array([const(5), const(10), const(1000)]), [0.5, 1.0, 1.0], atol=1e-6)


def test_global_norm_clipping():
    """With a large Adam eps the first update is ≈ -lr·g/(|g|+eps): it sees the clipped grads."""
    params = _params()
    grads = jax.tree.map(lambda p: jnp.full_like(p, 100.0), params)
    n = P.count(params)
    cfg = OptimizerConfig(
        learning_rate=1.0, warmup_steps=0, schedule="constant", clip_norm=1.0, weight_decay=0.0, eps=1e3
    )
    tx = make_optimizer(cfg, params, 10)
    updates = _tree(tx.update(grads, tx.init(params), params)[0])
    g = 100.0 / (100.0 * np.sqrt(n))  # each element after clipping the global norm to 1
    np.testing.assert_allclose(updates["w1"], -g / (g + 1e3), rtol=1e-5)
    unclipped = make_optimizer(dataclasses.replace(cfg, clip_norm=0.0), params, 10)
    updates = _tree(unclipped.update(grads, unclipped.init(params), params)[0])
    np.testing.assert_allclose(updates["w1"], -100.0 / (100.0 + 1e3), rtol=1e-5)
