"""tau0_jax.tasks.losses: masked means (empty -> 0, never NaN), per-source metrics, and vam_loss
(source rules via masks, missing data cannot leak, sharded == unsharded)."""

import dataclasses
import functools

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from tau0_jax.base.context import Context
from tau0_jax.base.fields import SOURCE_ID, batch_shapes, sample_ids
from tau0_jax.configs import VAMConfig
from tau0_jax.models import params as P
from tau0_jax.models import sharding, vam
from tau0_jax.tasks import losses

CFG = VAMConfig.tiny()
B, T, H, W, V = 4, CFG.num_frames, 4, 4, 2  # W per view; canvas width V·W
L_TEXT = 5


# ----------------------------------------------------------------------------------------
# masked means
# ----------------------------------------------------------------------------------------


def test_masked_mean_matches_numpy_with_weights():
    rng = np.random.default_rng(0)
    x = rng.normal(size=(3, 4, 5)).astype(np.float32)
    m = (rng.uniform(size=(3, 4, 5)) > 0.5) * 0.5  # UMI-style down-weight
    np.testing.assert_allclose(losses.masked_mean(jnp.asarray(x), jnp.asarray(m)), (x * m).sum() / m.sum(), rtol=1e-6)
    m2 = (rng.uniform(size=(3, 4)) > 0.3).astype(np.float32)  # lower-rank mask aligns with leading dims
    ref = (x * m2[..., None]).sum() / (m2.sum() * 5)
    np.testing.assert_allclose(losses.masked_mean(jnp.asarray(x), jnp.asarray(m2)), ref, rtol=1e-6)


def test_empty_mask_is_zero_and_masked_nan_cannot_leak():
    x = jnp.array([[1.0, jnp.nan], [jnp.inf, 2.0]])
    m = jnp.array([[1.0, 0.0], [0.0, 0.0]])
    val, grad = jax.value_and_grad(lambda x: losses.masked_mse(x, jnp.zeros_like(x), m))(x)
    assert float(val) == 1.0
    np.testing.assert_array_equal(grad, [[2.0, 0.0], [0.0, 0.0]])
    val, grad = jax.value_and_grad(lambda x: losses.masked_mse(x, jnp.zeros_like(x), 0 * m))(x)
    assert float(val) == 0.0 and np.all(np.asarray(grad) == 0)


def test_source_metrics_per_source():
    err = jnp.array([[1.0, 3.0], [2.0, 2.0], [5.0, 7.0]])
    mask = jnp.array([[1.0, 1.0], [1.0, 0.0], [0.0, 0.0]])
    source = jnp.array([SOURCE_ID["robot"], SOURCE_ID["umi"], SOURCE_ID["robot"]])
    val, m = losses.masked_mse_term("action", err, jnp.zeros_like(err), mask, source)
    np.testing.assert_allclose(val, (1 + 9 + 4) / 3)
    np.testing.assert_allclose(m["action/robot"], (1 + 9) / 2)
    np.testing.assert_allclose(m["action/umi"], 4.0)
    assert float(m["action/ego"]) == 0.0 and float(m["action/failure"]) == 0.0
    assert float(m["action/weight"]) == 3.0


def test_video_term_excludes_a_views_columns():
    rng = np.random.default_rng(1)
    pred = rng.normal(size=(2, 3, 2, 2 * 4, 3)).astype(np.float32)
    vmask = np.ones((2, 3, 2), np.float32)
    vmask[0, :, 1] = 0  # sample 0: view 1 missing
    val, _ = losses.video_term(jnp.asarray(pred), jnp.zeros_like(pred), jnp.asarray(vmask), jnp.zeros(2, jnp.int32))
    sq = pred**2
    ref = (sq[0, :, :, :4].sum() + sq[1].sum()) / (sq[0, :, :, :4].size + sq[1].size)
    np.testing.assert_allclose(val, ref, rtol=1e-5)


# ----------------------------------------------------------------------------------------
# vam_loss
# ----------------------------------------------------------------------------------------


@functools.cache
def tiny_params(seed=0):
    """VAM tiny params with a random (not zero-initialised) Wan output head, so the video
    loss depends on the inputs."""
    params = jax.jit(lambda r: vam.init_params(CFG, r))(jax.random.key(seed))
    kernel = params["video"]["head"]["head"]["kernel"]
    params["video"]["head"]["head"]["kernel"] = 0.2 * jax.random.normal(jax.random.key(seed + 1), kernel.shape)
    return params


def make_batch(sources, seed=0):
    """A batch obeying the source rules of docs/data.md "Supervision masks per source" (robot: video+action+state; umi:
    video + the first two action dims at weight 0.5; ego: video only; failure: video)."""
    a, s = CFG.action, CFG.action
    shapes = batch_shapes(
        batch=len(sources),
        frames=T,
        height=H,
        width=W,
        views=V,
        channels=CFG.video.in_channels,
        text_len=L_TEXT,
        text_dim=CFG.video.text_dim,
        state_dim=s.state_dim,
        action_horizon=a.horizon,
        action_dim=a.action_dim,
    )
    rng = np.random.default_rng(seed)
    batch: dict[str, np.ndarray] = {k: rng.normal(size=v).astype(np.float32) for k, v in shapes.items()}
    n = len(sources)
    batch["view_mask"] = np.ones((n, V), np.float32)
    batch["video_mask"] = np.ones((n, T, V), np.float32)
    batch["video_mask"][:, : CFG.n_context] = 0
    batch["text_mask"] = np.ones((n, L_TEXT), np.float32)
    batch["state_mask"] = np.ones((n, s.state_dim), np.float32)
    batch["action_mask"] = np.ones((n, a.horizon, a.action_dim), np.float32)
    batch["action_loss_mask"] = np.ones((n, a.horizon, a.action_dim), np.float32)
    batch["reward_mask"] = np.zeros((n, a.horizon), np.float32)
    for i, src in enumerate(sources):
        if src == "umi":
            batch["action_loss_mask"][i] = 0
            batch["action_loss_mask"][i, :, :2] = 0.5
            batch["state_mask"][i, 2:] = 0
        if src in ("ego", "failure"):
            batch["action_loss_mask"][i] = 0
            batch["state_mask"][i] = 0
    batch["source"] = np.array([SOURCE_ID[s] for s in sources], np.int32)
    batch["embodiment"] = np.zeros(n, np.int32)
    batch["sample_id"] = sample_ids(0, np.arange(n))
    return {k: jnp.asarray(v) for k, v in batch.items()}


@functools.cache
def _loss_and_grads_fn(cfg):
    return jax.jit(jax.value_and_grad(lambda p, b: losses.vam_loss(cfg, p, b, jax.random.key(3)), has_aux=True))


def loss_and_grads(cfg, params, batch):
    return _loss_and_grads_fn(cfg)(params, batch)


def _max_abs(tree):
    return max(float(jnp.max(jnp.abs(x))) for x in jax.tree.leaves(tree))


def test_ego_batch_gives_exactly_zero_action_gradients_robot_does_not():
    params = tiny_params()
    (loss, m), g = loss_and_grads(CFG, params, make_batch(["ego", "ego", "ego", "ego"]))
    assert np.isfinite(float(loss)) and float(m["action"]) == 0.0 and float(m["video"]) > 0
    assert _max_abs(g["action"]) == 0.0
    assert _max_abs(g["video"]) > 0
    (loss, m), g = loss_and_grads(CFG, params, make_batch(["robot", "ego", "umi", "robot"]))
    assert float(m["action"]) > 0 and float(m["action/robot"]) > 0 and float(m["action/umi"]) > 0
    assert float(m["action/ego"]) == 0.0
    for leaf in jax.tree.leaves(g["action"]["blocks"]):
        assert float(jnp.max(jnp.abs(leaf))) > 0


def test_masked_values_change_neither_loss_nor_grads():
    params = tiny_params()
    batch = make_batch(["robot", "umi", "ego", "robot"])
    batch["view_mask"] = batch["view_mask"].at[0, 1].set(0.0)
    batch["video_mask"] = batch["video_mask"].at[0, :, 1].set(0.0)
    batch["action_loss_mask"] = batch["action_loss_mask"].at[3, 5:].set(0.0)  # masked steps
    batch["state_mask"] = batch["state_mask"].at[0, 1].set(0.0)
    (loss, _m), g = loss_and_grads(CFG, params, batch)

    noisy = dict(batch)
    rng = np.random.default_rng(7)
    junk = lambda shape: jnp.asarray(100 * rng.normal(size=shape).astype(np.float32))
    lat = noisy["latents"]  # canvas columns W..2W of sample 0 belong to its missing view 1
    noisy["latents"] = lat.at[0, :, :, W:].set(junk(lat[0, :, :, W:].shape))
    keep = batch["action_loss_mask"] > 0
    noisy["actions"] = jnp.where(keep, batch["actions"], junk(batch["actions"].shape))
    st_keep = batch["state_mask"] > 0
    noisy["state"] = jnp.where(st_keep, batch["state"], junk(batch["state"].shape))
    (loss2, _m2), g2 = loss_and_grads(CFG, params, noisy)
    assert float(loss) > 0
    np.testing.assert_allclose(loss2, loss, rtol=1e-6)
    jax.tree.map(lambda a, b: np.testing.assert_allclose(a, b, rtol=1e-5, atol=1e-7), g2, g)
    # sanity: the same perturbation of a *present* view does change the loss
    seen = dict(batch)
    seen["latents"] = lat.at[1, :, :, W:].set(junk(lat[1, :, :, W:].shape))
    (loss3, _), _ = loss_and_grads(CFG, params, seen)
    assert abs(float(loss3) - float(loss)) > 1e-3


def test_all_masks_empty_gives_zero_not_nan():
    params = tiny_params()
    batch = make_batch(["ego", "failure", "ego", "failure"])
    batch["video_mask"] = jnp.zeros_like(batch["video_mask"])
    (loss, m), g = loss_and_grads(CFG, params, batch)
    assert float(loss) == 0.0 and all(np.isfinite(float(v)) for v in m.values())
    assert _max_abs(g) == 0.0


def _keys(n, seed=0):
    return jax.random.split(jax.random.key(seed), n)


def test_regimes():
    r, u_z, u_a = losses.sample_vam_times(dataclasses.replace(CFG, regime_probs=(0.0, 1.0, 0.0)), _keys(64), T)
    assert np.all(np.asarray(r) == 1)
    np.testing.assert_array_equal(u_z[:, : CFG.n_context], 0.0)
    np.testing.assert_array_equal(u_z[:, CFG.n_context :], 1.0)
    probs = (0.6, 0.1, 0.1, 0.2)
    r, u_z, u_a = losses.sample_vam_times(dataclasses.replace(CFG, regime_probs=probs), _keys(4000, 1), T)
    r, u_z, u_a = np.asarray(r), np.asarray(u_z), np.asarray(u_a)
    np.testing.assert_allclose(np.bincount(r, minlength=4) / 4000, probs, atol=0.03)
    indep = r == 0
    assert np.all(u_z[r == 2] == 0)
    assert 0.3 < float(u_z[indep, -1].mean()) < 0.7 and float(u_a.std()) > 0.1
    # tied: the future frames at the action's noise level, as inference.vam.sample_rollout runs
    tied = r == 3
    np.testing.assert_array_equal(u_z[tied, CFG.n_context :], np.repeat(u_a[tied, None], CFG.future_frames, 1))
    np.testing.assert_array_equal(u_z[:, : CFG.n_context], 0.0)


def test_a_three_entry_regime_mixture_has_no_tied_samples():
    """Configs written before the tied regime (3 probabilities) load and never draw it."""
    cfg = dataclasses.replace(CFG, regime_probs=(0.5, 0.25, 0.25))
    r = np.asarray(losses.sample_vam_times(cfg, _keys(2000, 2), T)[0])
    assert set(np.unique(r)) == {0, 1, 2}


def test_draws_follow_the_sample_id_not_the_array_position():
    """Per-sample keys: a permuted / split batch gives each sample the draws it had before;
    another step key or sample id gives other draws; no sample_id = (0, index)."""
    rng = jax.random.key(11)
    ids = sample_ids(7, np.arange(8))
    keys = lambda i: losses.sample_keys(rng, {"sample_id": jnp.asarray(i)})
    draws = lambda i: losses.sample_vam_times(dataclasses.replace(CFG, regime_probs=(0.4, 0.2, 0.2, 0.2)), keys(i), T)
    full = [np.asarray(x) for x in draws(ids)]
    perm = np.array([5, 0, 7, 2, 1, 6, 3, 4])
    for part in (perm, perm[:3], np.arange(1, 8, 2)):  # a permutation, a process's share, micro-batch 1 of 2
        for a, b in zip(draws(ids[part]), full, strict=True):
            np.testing.assert_array_equal(np.asarray(a), b[part])
    other = sample_ids(8, np.arange(8))
    assert not np.array_equal(np.asarray(draws(other)[2]), full[2])
    b = {"latents": jnp.zeros((3, T, H, V * W, 1))}
    np.testing.assert_array_equal(
        jax.random.key_data(losses.sample_keys(rng, b)), jax.random.key_data(keys(sample_ids(0, np.arange(3))))
    )


def test_vam_loss_is_the_same_for_a_sample_wherever_it_sits():
    """The loss of a batch does not change when its samples are reordered (each sample keeps
    its sample_id): the old whole-batch draws paired noise with array positions."""
    params = tiny_params()
    batch = make_batch(["robot", "umi", "ego", "robot"])
    batch["sample_id"] = jnp.asarray(sample_ids(3, [9, 2, 4, 0]))
    cfg = dataclasses.replace(CFG, regime_probs=(0.4, 0.2, 0.2, 0.2))
    (loss, m), _ = loss_and_grads(cfg, params, batch)
    perm = np.array([2, 0, 3, 1])
    (loss_p, m_p), _ = loss_and_grads(cfg, params, {k: v[perm] for k, v in batch.items()})
    np.testing.assert_allclose(loss_p, loss, rtol=1e-6)
    for k in m:
        np.testing.assert_allclose(m_p[k], m[k], rtol=1e-5, atol=1e-7, err_msg=k)


def test_action_loss_per_regime_recombines_into_the_action_term():
    params = tiny_params()
    cfg = dataclasses.replace(CFG, regime_probs=(0.25, 0.25, 0.25, 0.25))
    batch = make_batch(["robot", "umi", "robot", "robot", "ego", "robot", "umi", "robot"], seed=1)
    (_loss, m), _ = loss_and_grads(cfg, params, batch)
    m = {k: float(v) for k, v in m.items()}
    weights = [m[f"action_loss/{r}/weight"] for r in losses.REGIMES]
    per = [m[f"action_loss/{r}"] for r in losses.REGIMES]
    assert np.isclose(sum(weights), m["action/weight"])
    np.testing.assert_allclose(np.dot(weights, per) / sum(weights), m["action"], rtol=1e-5)
    for r, w, x in zip(losses.REGIMES, weights, per, strict=True):
        assert (w == 0) == (x == 0), r  # a regime without samples reports 0, not NaN
    assert sum(m[f"regime/{r}"] for r in losses.REGIMES) == pytest.approx(1.0)


@pytest.mark.slow
def test_clean_future_regime_has_no_video_term():
    params = tiny_params()
    cfg = dataclasses.replace(CFG, regime_probs=(0.0, 0.0, 1.0))
    (_loss, m), _ = loss_and_grads(cfg, params, make_batch(["robot", "robot", "umi", "ego"]))
    assert float(m["video"]) == 0.0 and float(m["action"]) > 0 and float(m["regime/clean_future"]) == 1.0
    assert float(m["action_loss/clean_future"]) == pytest.approx(float(m["action"]))
    assert float(m["action_loss/independent"]) == 0.0 and float(m["action_loss/independent/weight"]) == 0.0


def test_too_few_frames_raises():
    batch = make_batch(["robot"])
    batch["latents"] = batch["latents"][:, : CFG.n_context]
    with pytest.raises(ValueError, match="n_context"):
        losses.vam_loss(CFG, tiny_params(), batch, jax.random.key(0))


@pytest.mark.slow
@pytest.mark.parametrize("axes", [{"data": 1, "fsdp": 2, "tensor": 1}, {"data": 1, "fsdp": 1, "tensor": 2}])
def test_sharded_loss_and_grads_equal_unsharded(axes):
    params = tiny_params()
    batch = make_batch(["robot", "umi", "ego", "robot"])
    (ref_loss, ref_m), ref_g = loss_and_grads(CFG, params, batch)
    mesh = sharding.make_mesh(sharding.MeshConfig(**axes))
    shardings = P.shardings(vam.init_boxed, CFG, mesh)
    sp = jax.device_put(params, shardings)
    sb = sharding.global_batch({k: np.asarray(v) for k, v in batch.items()}, mesh)
    with sharding.use_mesh(mesh):
        (loss, m), g = loss_and_grads(CFG, sp, sb)
    if axes["tensor"] == 2:  # the weights really are split
        assert sp["action"]["blocks"]["ffn_0"]["kernel"].addressable_shards[0].data.shape[-1] == CFG.action.ffn_dim // 2
    else:
        assert sp["action"]["blocks"]["ffn_0"]["kernel"].addressable_shards[0].data.shape[-2] == CFG.action.dim // 2
    np.testing.assert_allclose(loss, ref_loss, rtol=1e-5)
    np.testing.assert_allclose(m["action/robot"], ref_m["action/robot"], rtol=1e-5)
    jax.tree.map(lambda a, b: np.testing.assert_allclose(a, b, rtol=1e-4, atol=1e-6), g, ref_g)


# ----------------------------------------------------------------------------------------
# condition dropout (CFG)
# ----------------------------------------------------------------------------------------


def test_condition_dropout_frequencies_match_p_and_leave_the_other_draws_alone():
    cfg = dataclasses.replace(CFG, text_dropout=0.2, state_dropout=0.35)
    n = 600
    batch = {
        "text": jnp.ones((n, L_TEXT, 3)),
        "state_mask": jnp.ones((n, 4)),
        "sample_id": jnp.asarray(sample_ids(5, np.arange(n))),
    }
    keys = losses.sample_keys(jax.random.key(0), batch)
    cond = Context(context_latents=None, text=batch["text"], state=None, state_mask=batch["state_mask"])
    text, state_mask, td, sd = (np.asarray(x) for x in losses.drop_conditions(cfg, keys, cond))
    for dropped, p in ((td, 0.2), (sd, 0.35)):
        assert abs(dropped.mean() - p) < 4 * np.sqrt(p * (1 - p) / n), (dropped.mean(), p)  # 4 σ binomial
    assert abs(np.mean(td & sd) - 0.2 * 0.35) < 4 * np.sqrt(0.07 * 0.93 / n)  # independent
    assert np.all(text[td] == 0) and np.all(text[~td] == 1)
    assert np.all(state_mask[sd] == 0) and np.all(state_mask[~sd] == 1)
    off = losses.drop_conditions(CFG, keys, cond)  # both 0: untouched
    assert off[0] is batch["text"] and not np.any(np.asarray(off[2]))


def test_a_dropped_sample_is_trained_on_the_unconditional_inputs():
    """With dropout p ≈ 1 the loss equals the loss without dropout on a batch whose text is
    all zeros (the zero-length text) and whose state_mask is 0; the regime/noise draws are
    the same either way."""
    params = tiny_params()
    batch = make_batch(["robot", "umi", "robot", "ego"], seed=2)
    cfg = dataclasses.replace(CFG, text_dropout=0.999999, state_dropout=0.999999)
    (loss, m), _ = loss_and_grads(cfg, params, batch)
    assert float(m["dropout/text"]) == 1.0 and float(m["dropout/state"]) == 1.0
    uncond = dict(batch, text=jnp.zeros_like(batch["text"]), state_mask=jnp.zeros_like(batch["state_mask"]))
    (ref, _), _ = loss_and_grads(CFG, params, uncond)
    np.testing.assert_allclose(loss, ref, rtol=1e-6)
    (plain, _), _ = loss_and_grads(CFG, params, batch)
    assert abs(float(plain) - float(ref)) > 1e-6  # the conditions matter in this batch


def test_condition_dropout_outside_0_1_is_refused():
    from tau0_jax.configs.base import ConfigError

    with pytest.raises(ConfigError, match="text_dropout"):
        dataclasses.replace(CFG, text_dropout=1.0)
