"""acvs_loss: masks (reward steps, all-masked batches), λ weighting, sharded == unsharded."""

import dataclasses
import functools

import jax
import numpy as np
import pytest
from tiny_models import nonzero_params

from tau0_jax.base import fields
from tau0_jax.base.fields import SOURCE_ID, batch_shapes, sample_ids
from tau0_jax.configs import ACVSConfig
from tau0_jax.models import acvs, sharding
from tau0_jax.models import params as P
from tau0_jax.tasks.losses import acvs_loss

CFG = ACVSConfig.tiny()
VIEWS = 2


def _batch(seed=0):
    rng = np.random.default_rng(seed)
    shapes = batch_shapes(
        batch=2,
        frames=CFG.num_frames,
        height=4,
        width=4,
        views=VIEWS,
        channels=CFG.video.in_channels,
        text_len=5,
        text_dim=CFG.video.text_dim,
        state_dim=4,
        action_horizon=CFG.action_horizon,
        action_dim=CFG.action_dim,
    )
    out: dict[str, np.ndarray] = {
        k: rng.standard_normal(s).astype(np.float32) for k, s in shapes.items() if k not in fields.INT_FIELDS
    }
    for k in ("view_mask", "text_mask", "state_mask", "action_mask", "action_loss_mask"):
        out[k] = np.ones(shapes[k], np.float32)
    out["video_mask"] = np.ones(shapes["video_mask"], np.float32)
    out["video_mask"][:, : CFG.n_context] = 0.0
    out["reward_mask"] = (rng.random(shapes["reward_mask"]) > 0.4).astype(np.float32)
    out["reward_mask"][:, 0] = 1.0
    out["source"] = np.array([SOURCE_ID["robot"], SOURCE_ID["failure"]], np.int32)
    out["embodiment"] = np.zeros(shapes["embodiment"], np.int32)
    out["sample_id"] = sample_ids(0, np.arange(2))
    return out


@pytest.fixture(scope="module")
def params():
    """Initialised ACVS with Wan's head, ψ and the reward head randomised (all paths live)."""
    p = jax.jit(functools.partial(acvs.init_params, CFG))(jax.random.key(0))
    head = dict(p["video"]["head"], head=nonzero_params(p["video"]["head"]["head"], 1))
    return dict(
        p,
        video=dict(p["video"], head=head),
        action_cond=nonzero_params(p["action_cond"], 2),
        reward_head=nonzero_params(p["reward_head"], 3),
    )


loss_and_grad = jax.jit(jax.value_and_grad(functools.partial(acvs_loss, CFG), has_aux=True))
RNG = jax.random.key(5)


def test_reward_loss_ignores_masked_steps(params):
    batch = _batch()
    (loss, metrics), grads = loss_and_grad(params, batch, RNG)
    assert float(metrics["reward"]) > 0 and float(metrics["video"]) > 0
    garbage = dict(batch, rewards=np.where(batch["reward_mask"] > 0, batch["rewards"], 1e4).astype(np.float32))
    (loss2, metrics2), grads2 = loss_and_grad(params, garbage, RNG)
    assert float(loss2) == float(loss)
    for k in metrics:
        assert float(metrics2[k]) == float(metrics[k]), k
    jax.tree.map(lambda a, b: np.testing.assert_array_equal(np.asarray(a), np.asarray(b)), grads, grads2)
    # a labelled step does count
    labelled = dict(batch, rewards=batch["rewards"] + 10.0 * batch["reward_mask"])
    assert float(loss_and_grad(params, labelled, RNG)[0][1]["reward"]) != float(metrics["reward"])


def test_all_masked_batch_gives_zero_not_nan(params):
    batch = dict(
        _batch(),
        reward_mask=np.zeros((2, CFG.action_horizon), np.float32),
        video_mask=np.zeros((2, CFG.num_frames, VIEWS), np.float32),
    )
    (loss, metrics), grads = loss_and_grad(params, batch, RNG)
    assert float(loss) == 0.0
    for k, v in metrics.items():
        assert np.isfinite(float(v)) and float(v) == 0.0, k
    for g in jax.tree.leaves(grads):
        assert np.all(np.asarray(g) == 0.0)


def test_reward_only_masked_leaves_video_term(params):
    batch = dict(_batch(), reward_mask=np.zeros((2, CFG.action_horizon), np.float32))
    (loss, metrics), _ = loss_and_grad(params, batch, RNG)
    assert float(metrics["reward"]) == 0.0 and float(metrics["video"]) > 0
    np.testing.assert_allclose(float(loss), CFG.lambda_z * float(metrics["video"]), rtol=1e-6)


def test_lambda_weighting_and_sources(params):
    batch = _batch()
    (loss, metrics), _ = loss_and_grad(params, batch, RNG)
    np.testing.assert_allclose(float(loss), float(metrics["video"]) + float(metrics["reward"]), rtol=1e-6)
    cfg = dataclasses.replace(CFG, lambda_z=0.5, lambda_r=3.0)
    loss2, metrics2 = jax.jit(functools.partial(acvs_loss, cfg))(params, batch, RNG)
    np.testing.assert_allclose(
        float(loss2), 0.5 * float(metrics2["video"]) + 3.0 * float(metrics2["reward"]), rtol=1e-6
    )
    # per source: robot is sample 0, failure sample 1; no umi/ego samples -> 0
    assert float(metrics["reward/umi"]) == 0.0 and float(metrics["video/ego"]) == 0.0
    assert float(metrics["reward/robot"]) > 0 and float(metrics["reward/failure"]) > 0
    w = batch["reward_mask"].sum(1)
    np.testing.assert_allclose(
        float(metrics["reward"]),
        (w[0] * float(metrics["reward/robot"]) + w[1] * float(metrics["reward/failure"])) / w.sum(),
        rtol=1e-5,
    )


def test_each_sample_draws_from_its_own_sample_id(params):
    """Swapping the two samples (each keeps its sample_id) leaves the loss unchanged; giving
    them other ids changes it: the noise follows the sample, not its place in the array."""
    batch = _batch()
    batch["sample_id"] = sample_ids(4, [3, 1])
    loss, metrics = jax.jit(functools.partial(acvs_loss, CFG))(params, batch, RNG)
    swapped = {k: v[::-1] for k, v in batch.items()}
    loss_s, metrics_s = jax.jit(functools.partial(acvs_loss, CFG))(params, swapped, RNG)
    np.testing.assert_allclose(float(loss_s), float(loss), rtol=1e-6)
    for k in ("video/robot", "reward/failure"):
        np.testing.assert_allclose(float(metrics_s[k]), float(metrics[k]), rtol=1e-5)
    other = dict(batch, sample_id=sample_ids(5, [3, 1]))
    assert float(jax.jit(functools.partial(acvs_loss, CFG))(params, other, RNG)[0]) != pytest.approx(float(loss))


MESHES = {
    "fsdp": sharding.MeshConfig(data=1, fsdp=2, tensor=1),
    "tensor": sharding.MeshConfig(data=1, fsdp=1, tensor=2),
}


@pytest.mark.slow
@pytest.mark.parametrize("name", list(MESHES))
def test_sharded_loss_and_grads_equal_unsharded(params, name):
    batch = _batch()
    (ref_loss, ref_metrics), ref_grads = loss_and_grad(params, batch, RNG)
    mesh = sharding.make_mesh(MESHES[name])
    shardings = P.shardings(acvs.init_boxed, CFG, mesh)
    sharded_params = jax.device_put(params, shardings)
    if name == "fsdp":  # the weights really are split
        kernel = sharded_params["video"]["blocks"]["ffn_0"]["kernel"]  # ("layers", "embed", "mlp")
        assert kernel.addressable_shards[0].data.shape[1] == kernel.shape[1] // 2
    with sharding.use_mesh(mesh):
        fn = jax.jit(jax.value_and_grad(functools.partial(acvs_loss, CFG), has_aux=True))
        (loss, metrics), grads = fn(sharded_params, sharding.global_batch(batch, mesh), RNG)
    np.testing.assert_allclose(float(loss), float(ref_loss), rtol=1e-5, atol=1e-6)
    np.testing.assert_allclose(float(metrics["reward"]), float(ref_metrics["reward"]), rtol=1e-5, atol=1e-6)
    jax.tree.map(
        lambda a, b: np.testing.assert_allclose(np.asarray(a), np.asarray(b), rtol=1e-4, atol=1e-5), grads, ref_grads
    )
