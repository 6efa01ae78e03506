"""Random contexts for the inference tests."""

import jax
import jax.numpy as jnp

from tau0_jax.base.context import Context


def make_context(cfg, rng, batch=2, views=2, h=4, w=4) -> Context:
    """A random `Context` for VAM config `cfg`; the last state and action dims are masked."""
    ks = jax.random.split(rng, 4)
    a = cfg.action
    latents = jax.random.normal(ks[0], (batch, cfg.n_context, h, views * w, cfg.video.in_channels))
    text = jax.random.normal(ks[1], (batch, cfg.video.text_len, cfg.video.text_dim))
    state = jax.random.normal(ks[2], (batch, a.state_dim))
    state_mask = jnp.ones((batch, a.state_dim)).at[:, -1].set(0.0)
    action_mask = jnp.ones((batch, a.horizon, a.action_dim)).at[:, :, -1].set(0.0)
    return Context(latents, text, state, state_mask, jnp.ones((batch, views)), action_mask)
