"""Policies: observations in, action chunks out (see `tau0_jax.policy.api`).

    from tau0_jax.policy import VAMPolicy, Observation
    policy = VAMPolicy.from_checkpoint("runs/vam", acvs="runs/acvs")   # JAX, on a device mesh
    policy = VAMPolicy.from_export("export/vam_policy")                # PyTorch (export_policy)
    policy.reset("pick up the red block")
    chunk = policy.infer(Observation(images={...}, state=..., timestamp=t))

`from_checkpoint` / `from_export` are also functions of this package (= VAMPolicy's). The
API types load at once; the VAM policy (JAX, the data pipeline) on first attribute access,
so `tau0_jax.policy.api` stays light for scripted policies.
"""

from __future__ import annotations

import importlib
from typing import TYPE_CHECKING

from tau0_jax.policy.api import ActionChunk, Observation, Policy, compiled_programs, observe

if TYPE_CHECKING:  # loaded on first attribute access, see __getattr__
    from tau0_jax.policy.export import export_policy
    from tau0_jax.policy.robot import RobotInterface, UnknownEmbodimentError
    from tau0_jax.policy.spec import PolicySpec, SpecError, spec_from_checkpoint
    from tau0_jax.policy.streaming import context_indices
    from tau0_jax.policy.vam_policy import PolicyError, UnknownCameraError, VAMPolicy

_LAZY = {
    "export_policy": "tau0_jax.policy.export",
    "RobotInterface": "tau0_jax.policy.robot",
    "UnknownEmbodimentError": "tau0_jax.policy.robot",
    "PolicySpec": "tau0_jax.policy.spec",
    "SpecError": "tau0_jax.policy.spec",
    "spec_from_checkpoint": "tau0_jax.policy.spec",
    "context_indices": "tau0_jax.policy.streaming",
    "PolicyError": "tau0_jax.policy.vam_policy",
    "UnknownCameraError": "tau0_jax.policy.vam_policy",
    "VAMPolicy": "tau0_jax.policy.vam_policy",
}

__all__ = [
    "ActionChunk",
    "Observation",
    "Policy",
    "PolicyError",
    "PolicySpec",
    "RobotInterface",
    "SpecError",
    "UnknownCameraError",
    "UnknownEmbodimentError",
    "VAMPolicy",
    "compiled_programs",
    "context_indices",
    "export_policy",
    "from_checkpoint",
    "from_export",
    "observe",
    "spec_from_checkpoint",
]


def from_checkpoint(*args, **kwargs):
    """`VAMPolicy.from_checkpoint`."""
    return __getattr__("VAMPolicy").from_checkpoint(*args, **kwargs)


def from_export(*args, **kwargs):
    """`VAMPolicy.from_export`."""
    return __getattr__("VAMPolicy").from_export(*args, **kwargs)


def __getattr__(name: str):
    if name in _LAZY:
        return getattr(importlib.import_module(_LAZY[name]), name)
    raise AttributeError(f"module {__name__!r} has no attribute {name!r}")
