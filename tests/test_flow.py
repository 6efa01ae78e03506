"""tau0_jax.tasks.flow: the rectified-flow convention, time samplers and the Euler loop."""

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from tau0_jax.configs import TimeSamplerConfig
from tau0_jax.tasks import flow


def test_noise_endpoints_and_velocity_is_the_time_derivative():
    k1, k2 = jax.random.split(jax.random.key(0))
    x0 = jax.random.normal(k1, (3, 4, 5))
    eps = jax.random.normal(k2, (3, 4, 5))
    np.testing.assert_allclose(flow.noise(x0, eps, jnp.zeros(3)), x0)
    np.testing.assert_allclose(flow.noise(x0, eps, jnp.ones(3)), eps)
    u = jnp.array([0.1, 0.5, 0.9])
    _, dxdu = jax.jvp(lambda u: flow.noise(x0, eps, u), (u,), (jnp.ones(3),))
    np.testing.assert_allclose(dxdu, flow.velocity_target(x0, eps), atol=1e-6)
    # per-(sample, frame) times broadcast from the leading dims
    u2 = jnp.array([[0.0, 0.5, 1.0, 0.25]] * 3)
    ref = (1 - np.asarray(u2)[..., None]) * np.asarray(x0) + np.asarray(u2)[..., None] * np.asarray(eps)
    np.testing.assert_allclose(flow.noise(x0, eps, u2), ref, atol=1e-6)


def test_time_shape_mismatch_raises():
    with pytest.raises(ValueError, match=r"\(4,\).*\(3, 4, 5\)"):
        flow.noise(jnp.zeros((3, 4, 5)), jnp.zeros((3, 4, 5)), jnp.zeros(4))


def test_shift_and_schedule():
    u = jnp.linspace(0, 1, 11)
    np.testing.assert_allclose(flow.shift_time(u, 5.0), 5 * u / (1 + 4 * u), rtol=1e-6)
    np.testing.assert_allclose(flow.shift_time(u, 1.0), u)
    s = flow.sampling_schedule(4, 5.0)
    assert s.shape == (5,) and s[0] == 1.0 and s[-1] == 0.0 and np.all(np.diff(s) < 0)
    np.testing.assert_allclose(s, 5 * np.linspace(1, 0, 5) / (1 + 4 * np.linspace(1, 0, 5)), rtol=1e-6)
    with pytest.raises(ValueError, match="num_steps"):
        flow.sampling_schedule(0)


@pytest.mark.parametrize(
    "cfg,mean",
    [
        (TimeSamplerConfig(kind="uniform"), 0.5),
        (TimeSamplerConfig(kind="logit_normal"), 0.5),
        # π0: x ~ Beta(1.5, 1) has mean 0.6, u = 1 - 0.999 (1 - x)
        (TimeSamplerConfig(kind="beta"), 1 - 0.999 * 0.4),
    ],
)
def test_time_samplers_range_and_mean(cfg, mean):
    u = np.asarray(flow.sample_time(jax.random.key(1), (20000,), cfg))
    assert u.dtype == np.float32 and u.min() >= 0 and u.max() <= 1
    assert abs(u.mean() - mean) < 0.01


def test_shifted_sampler_is_noisier():
    base = flow.sample_time(jax.random.key(2), (5000,), TimeSamplerConfig(kind="uniform"))
    shifted = flow.sample_time(jax.random.key(2), (5000,), TimeSamplerConfig(kind="uniform", shift=3.0))
    np.testing.assert_allclose(shifted, 3 * base / (1 + 2 * base), rtol=1e-5)
    assert float(shifted.mean()) > float(base.mean()) + 0.1


def test_euler_recovers_a_point_mass_exactly():
    """For data = one point x0 the true field is v(x, u) = (x − x0)/u; Euler steps stay on
    the straight path, so any grid lands exactly on x0 (u = 0 is never evaluated)."""
    x0 = jnp.array([1.5, -2.0, 0.25])
    eps = jnp.array([0.3, 0.7, -1.1])
    sample = jax.jit(lambda e, schedule: flow.euler_sample(lambda x, u: (x - x0) / u, e, schedule))
    for shift in (1.0, 5.0):
        out = sample(eps, flow.sampling_schedule(7, shift))
        np.testing.assert_allclose(out, x0, atol=1e-5)


def test_euler_matches_numpy_on_a_pytree():
    sched = flow.sampling_schedule(5, 2.0)
    fn = lambda x, u: {"a": x["a"] * u, "b": -x["b"]}
    out = flow.euler_sample(fn, {"a": jnp.ones(2), "b": jnp.full(3, 2.0)}, sched)
    a, b = np.ones(2), np.full(3, 2.0)
    for k in range(5):
        h = sched[k + 1] - sched[k]
        a, b = a + h * a * sched[k], b + h * (-b)
    np.testing.assert_allclose(out["a"], a, rtol=1e-6)
    np.testing.assert_allclose(out["b"], b, rtol=1e-6)
