"""The VAM: Wan weights drop in, the interleaved pass equals its pieces, one-way coupling,
missing views, bad input, registry and the preset parameter counts."""

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from tau0_jax.configs import ActionConfig, VAMConfig, WanConfig
from tau0_jax.models import action_dit, vam, wan
from tau0_jax.models import params as P
from tau0_jax.tasks import registry

CFG = VAMConfig.tiny()
B, T, H, W, V, L_TEXT = 2, CFG.num_frames, 4, 4, 2, 5


@pytest.fixture(scope="module")
def params():
    p = jax.jit(lambda r: vam.init_params(CFG, r))(jax.random.key(0))
    k = p["video"]["head"]["head"]["kernel"]  # Wan zero-initialises its head: make it matter
    p["video"]["head"]["head"]["kernel"] = 0.2 * jax.random.normal(jax.random.key(9), k.shape)
    return p


def inputs(seed=1):
    a = CFG.action
    r = jax.random.split(jax.random.key(seed), 6)
    latents = jax.random.normal(r[0], (B, T, H, V * W, CFG.video.in_channels))
    u_z = jnp.concatenate([jnp.zeros((B, CFG.n_context)), jnp.full((B, T - CFG.n_context), 0.6)], 1)
    text = jax.random.normal(r[1], (B, L_TEXT, CFG.video.text_dim))
    actions = jax.random.normal(r[2], (B, a.horizon, a.action_dim))
    u_a = jax.random.uniform(r[3], (B,))
    state = jax.random.normal(r[4], (B, a.state_dim))
    return latents, u_z, text, actions, u_a, state, jnp.ones((B, a.state_dim))


FWD = jax.jit(lambda p, *a, view_mask=None: vam.forward(CFG, p, *a, view_mask=view_mask))


def test_video_tree_is_wans_and_wan_weights_drop_in(params):
    wan_params = wan.init_params(CFG.video, jax.random.key(5))
    shapes = lambda t: jax.tree.map(lambda x: (x.shape, x.dtype), t)
    assert shapes(params["video"]) == shapes(wan_params)
    dropped = {"video": wan_params, "action": params["action"]}
    dropped["video"]["head"]["head"]["kernel"] = params["video"]["head"]["head"]["kernel"]
    args = inputs()
    v_z, _ = FWD(dropped, *args)
    ref = wan.forward(CFG.video, dropped["video"], *args[:3])
    np.testing.assert_allclose(v_z, ref, atol=1e-5)
    assert float(jnp.std(ref)) > 0.05


def test_interleaved_pass_equals_video_hidden_then_action_branch(params):
    latents, u_z, text, actions, u_a, state, state_mask = inputs(2)
    v_z, v_a = FWD(params, latents, u_z, text, actions, u_a, state, state_mask)
    _, hidden = wan.forward(CFG.video, params["video"], latents, u_z, text, return_block_hidden=True)
    kv = jax.vmap(lambda bp, h: action_dit.block_kv(CFG.action, bp, h))(params["action"]["blocks"], hidden)
    ref = action_dit.forward_from_kv(
        CFG.action, params["action"], kv, None, actions[:, None], u_a[:, None], state, state_mask
    )[:, 0]
    np.testing.assert_allclose(v_a, ref, atol=1e-5)
    # one-way coupling: actions never change the video prediction; the video does change actions
    v_z2, _v_a2 = FWD(params, latents, u_z, text, actions + 1.0, u_a, state, state_mask)
    np.testing.assert_array_equal(v_z2, v_z)
    _, v_a3 = FWD(params, latents.at[:, -1].add(1.0), u_z, text, actions, u_a, state, state_mask)
    assert float(jnp.max(jnp.abs(v_a3 - v_a))) > 1e-4


def test_missing_view_columns_do_not_matter(params):
    args = list(inputs(3))
    view_mask = jnp.array([[1.0, 0.0], [1.0, 1.0]])
    v_z, v_a = FWD(params, *args, view_mask=view_mask)
    junk = args[0].at[0, :, :, W:].set(50.0)
    v_z2, v_a2 = FWD(params, junk, *args[1:], view_mask=view_mask)
    np.testing.assert_allclose(v_a2, v_a, atol=1e-6)
    np.testing.assert_allclose(v_z2, v_z, atol=1e-6)
    _, v_a_full = FWD(params, *args)  # without the mask the missing view is seen
    assert float(jnp.max(jnp.abs(v_a_full[0] - v_a[0]))) > 1e-4


def test_bad_inputs_raise_named_errors(params):
    latents, u_z, text, actions, u_a, state, state_mask = inputs(4)
    with pytest.raises(vam.ActionInputError, match="action dim"):
        vam.forward(CFG, params, latents, u_z, text, actions[..., :3], u_a, state, state_mask)
    with pytest.raises(vam.ActionInputError, match="horizon"):
        vam.forward(CFG, params, latents, u_z, text, actions[:, :5], u_a, state, state_mask)
    with pytest.raises(vam.ActionInputError, match="without state_mask"):
        vam.forward(CFG, params, latents, u_z, text, actions, u_a, state, None)
    with pytest.raises(vam.ActionInputError, match=r"\[B, H_a, A\]"):
        vam.forward(CFG, params, latents, u_z, text, actions[:, None], u_a, state, state_mask)
    with pytest.raises(ValueError, match="u must be"):
        vam.forward(CFG, params, latents, u_z[:, :2], text, actions, u_a, state, state_mask)


def test_registry_and_config_roundtrip():
    kind = registry.get("vam")
    assert kind.init_boxed is vam.init_boxed and kind.config_class is VAMConfig and kind.is_trainable
    cfg = registry.config("vam", "tiny", ("action.horizon=6", "regime_probs=(0.5,0.5,0.0)"))
    assert cfg.action.horizon == 6 and cfg.video == WanConfig.tiny() and cfg.regime_probs == (0.5, 0.5, 0.0)
    with pytest.raises(ValueError, match="regime_probs"):
        VAMConfig(regime_probs=(0.5, 0.2, 0.2))


def test_preset_parameter_counts():
    """Exact counts by jax.eval_shape (nothing allocated). Paper: 5.0 B + 0.5 B = 5.5 B."""
    abstract = P.abstract_params(vam.init_boxed, VAMConfig.tau0_5p5b())
    video, action = P.count(abstract["video"]), P.count(abstract["action"])
    assert video == 4_999_787_712  # Wan2.2-TI2V-5B exactly (docs/design.md "Wan2.2-TI2V-5B facts")
    assert action == 508_997_925
    assert abs(action - 0.5e9) / 0.5e9 < 0.1
    standalone = P.abstract_params(
        lambda c, r: action_dit.init_boxed(c, r, num_layers=30, context_dim=3072), ActionConfig.tau0_0p5b()
    )
    assert P.count(standalone) == action
    tiny = P.abstract_params(vam.init_boxed, CFG)
    assert jax.tree.leaves(tiny["action"]["blocks"])[0].shape[0] == CFG.video.num_layers  # one per video block
