"""Shared tiny models for the inference tests; makes inference_helpers.py importable
(pytest runs with --import-mode=importlib)."""

import os
import sys

sys.path.insert(0, os.path.dirname(os.path.abspath(__file__)))

import dataclasses

import jax
import jax.numpy as jnp
import pytest

from tau0_jax.configs import ACVSConfig, VAMConfig
from tau0_jax.models import acvs, vam


def fill_zero_leaves(params, rng, scale=0.2):
    """Replace the zero-initialised leaves (output projections, ψ_D/ψ_6D last layers, AdaLN
    tables) by random values, as training would: at initialisation the action branch
    ignores the video K/V and ACVS ignores the actions, which would make the tests blind."""
    leaves, treedef = jax.tree.flatten(params)
    keys = jax.random.split(rng, len(leaves))
    leaves = [
        scale * jax.random.normal(k, x.shape, x.dtype) if not bool(jnp.any(x)) else x for k, x in zip(keys, leaves)
    ]
    return jax.tree.unflatten(treedef, leaves)


@pytest.fixture(scope="session")
def tiny_vam():
    cfg = VAMConfig.tiny()
    params = jax.jit(vam.init_params, static_argnums=0)(cfg, jax.random.key(0))
    return cfg, fill_zero_leaves(params, jax.random.key(10))


@pytest.fixture(scope="session")
def tiny_acvs(tiny_vam):
    """The tiny ACVS with the tiny VAM's action dim (they score the same chunks)."""
    cfg = dataclasses.replace(ACVSConfig.tiny(), action_dim=tiny_vam[0].action.action_dim)
    params = jax.jit(acvs.init_params, static_argnums=0)(cfg, jax.random.key(1))
    return cfg, fill_zero_leaves(params, jax.random.key(11))
