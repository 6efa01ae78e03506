import jax
import jax.numpy as jnp
import numpy as np
import pytest

from tau0_jax.models import mlp, sharding
from tau0_jax.models import params as P

MESHES = {
    "data": sharding.MeshConfig(data=2, fsdp=1, tensor=1),
    "fsdp": sharding.MeshConfig(data=1, fsdp=2, tensor=1),
    "tensor": sharding.MeshConfig(data=1, fsdp=1, tensor=2),
}


@pytest.mark.parametrize("name", list(MESHES))
def test_meshes_build(name):
    mesh = sharding.make_mesh(MESHES[name])
    assert mesh.shape[name] == 2 and mesh.devices.size == 2


@pytest.mark.parametrize(
    "cfg,expected",
    [
        (sharding.MeshConfig(data=-1, fsdp=1, tensor=1), (2, 1, 1)),
        (sharding.MeshConfig(data=1, fsdp=-1, tensor=1), (1, 2, 1)),
        (sharding.MeshConfig(data=1, fsdp=1, tensor=-1), (1, 1, 2)),
    ],
)
def test_fill_axis(cfg, expected):
    mesh = sharding.make_mesh(cfg)
    assert tuple(mesh.shape.values()) == expected


@pytest.mark.parametrize(
    "cfg",
    [
        sharding.MeshConfig(data=4, fsdp=1, tensor=1),
        sharding.MeshConfig(data=3, fsdp=-1, tensor=1),
        sharding.MeshConfig(data=-1, fsdp=-1, tensor=1),
    ],
)
def test_impossible_mesh_raises(cfg):
    with pytest.raises(sharding.MeshError, match=r"data=.*fsdp=.*tensor=.*"):
        sharding.make_mesh(cfg)
    try:
        sharding.make_mesh(cfg)
    except sharding.MeshError as e:
        assert "2" in str(e)  # names the device count


def _loss(params, x):
    return jnp.mean(mlp.forward(mlp.MLPConfig(), params, x) ** 2)


@pytest.mark.parametrize("name", list(MESHES))
def test_mlp_sharded_equals_unsharded(name):
    cfg = mlp.MLPConfig()
    mesh = sharding.make_mesh(MESHES[name])
    rng = jax.random.key(1)
    ref_params = P.init_params(mlp.init_boxed, cfg, rng)
    x = jax.random.normal(jax.random.key(2), (8, cfg.features))
    ref_out = mlp.forward(cfg, ref_params, x)
    ref_loss, ref_grads = jax.value_and_grad(_loss)(ref_params, x)

    params = P.init_sharded(mlp.init_boxed, cfg, mesh, rng)
    xs = sharding.global_batch(np.asarray(x), mesh)
    with sharding.use_mesh(mesh):
        out = jax.jit(lambda p, x: mlp.forward(cfg, p, x))(params, xs)
        loss, grads = jax.jit(jax.value_and_grad(_loss))(params, xs)
    np.testing.assert_allclose(out, ref_out, atol=1e-6)
    np.testing.assert_allclose(loss, ref_loss, atol=1e-6)
    jax.tree.map(lambda a, b: np.testing.assert_allclose(a, b, atol=1e-6), grads, ref_grads)


def test_weights_really_split_on_fsdp():
    cfg = mlp.MLPConfig()
    mesh = sharding.make_mesh(MESHES["fsdp"])
    params = P.init_sharded(mlp.init_boxed, cfg, mesh, jax.random.key(0))
    w1 = params["w1"]  # logical ("embed", "mlp"): embed -> fsdp
    shard = w1.addressable_shards[0].data
    assert w1.shape == (cfg.features, cfg.hidden)
    assert shard.shape == (cfg.features // 2, cfg.hidden)
    w2 = params["w2"]  # ("mlp", "embed"): second dim split
    assert w2.addressable_shards[0].data.shape == (cfg.hidden, cfg.features // 2)


def test_weights_really_split_on_tensor():
    cfg = mlp.MLPConfig()
    mesh = sharding.make_mesh(MESHES["tensor"])
    params = P.init_sharded(mlp.init_boxed, cfg, mesh, jax.random.key(0))
    assert params["w1"].addressable_shards[0].data.shape == (cfg.features, cfg.hidden // 2)
    assert params["b1"].addressable_shards[0].data.shape == (cfg.hidden // 2,)


def test_logical_to_spec_uses_each_mesh_axis_once():
    mesh = sharding.make_mesh(MESHES["fsdp"])
    spec = sharding.logical_to_spec(("embed", "embed"), mesh=mesh)
    assert tuple(spec) == ("fsdp", None)
    with pytest.raises(KeyError, match="no_such_axis"):
        sharding.logical_to_spec(("no_such_axis",))


def test_constrain_is_identity_without_mesh_and_shards_with_mesh():
    x = jnp.ones((4, 6))
    assert sharding.constrain(x, ("activation_batch", "activation_embed")) is x
    mesh = sharding.make_mesh(MESHES["data"])
    with sharding.use_mesh(mesh):
        y = jax.jit(lambda x: sharding.constrain(x, ("activation_batch", "activation_embed")))(x)
    assert y.sharding.spec[0] == "data"


def test_global_batch_is_batch_sharded():
    mesh = sharding.make_mesh(MESHES["fsdp"])
    batch = {"x": np.arange(8 * 3, dtype=np.float32).reshape(8, 3)}
    g = sharding.global_batch(batch, mesh)
    assert g["x"].shape == (8, 3)
    assert g["x"].addressable_shards[0].data.shape == (4, 3)
    np.testing.assert_array_equal(np.asarray(g["x"]), batch["x"])


def test_initialize_distributed_noop_without_env(monkeypatch):
    for k in (
        "TAU0_COORDINATOR",
        "TAU0_NUM_PROCESSES",
        "TAU0_PROCESS_ID",
        "JAX_COORDINATOR_ADDRESS",
        "SLURM_JOB_ID",
        "TPU_WORKER_HOSTNAMES",
    ):
        monkeypatch.delenv(k, raising=False)
    assert sharding.initialize_distributed() is False
