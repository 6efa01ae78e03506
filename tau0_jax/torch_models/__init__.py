"""Self-contained PyTorch inference for τ0 exports (`tau0 export-torch`): torch, diffusers,
safetensors, json and the standard-library `tau0_jax.base.context` only, no JAX, so it runs on a
robot's GPU box.

    from tau0_jax.torch_models import from_pretrained
    model = from_pretrained("export_dir", device="cuda")     # Tau0VAM or Tau0ACVS, from tau0_config.json
    ctx = Context(context_latents, text, state, state_mask, view_mask, action_mask)  # tau0_jax.base.Context
    actions = model.sample_actions(ctx, action_noise, future_noise)

Layout of the directory and tensor names: tau0_jax.torch_models.layout. The video backbone
is a plain diffusers `WanTransformer3DModel` directory (`export_dir/transformer`). The model
classes are imported on first use, so `tau0_jax.torch_models.layout` can be read without torch.
"""

from __future__ import annotations

import importlib
from pathlib import Path
from typing import TYPE_CHECKING

from tau0_jax.torch_models.layout import read_config

if TYPE_CHECKING:  # the model classes (and torch) load on first attribute access, see __getattr__
    from tau0_jax.torch_models.acvs import Tau0ACVS
    from tau0_jax.torch_models.vam import Tau0VAM

__all__ = ["MODEL_CLASSES", "Tau0ACVS", "Tau0VAM", "from_pretrained"]

# kind (tau0_config.json) -> "module:class"
MODEL_CLASSES = {"vam": "tau0_jax.torch_models.vam:Tau0VAM", "acvs": "tau0_jax.torch_models.acvs:Tau0ACVS"}


def _class(kind: str):
    module, name = MODEL_CLASSES[kind].split(":")
    return getattr(importlib.import_module(module), name)


def from_pretrained(path: str | Path, **kwargs):
    """The model of an export directory, its class picked by tau0_config.json's `kind`
    (kwargs: dtype, device; see Tau0VAM.from_pretrained)."""
    return _class(read_config(path)["kind"]).from_pretrained(path, **kwargs)


def __getattr__(name: str):
    if name == "Tau0VAM":
        return _class("vam")
    if name == "Tau0ACVS":
        return _class("acvs")
    raise AttributeError(f"module {__name__!r} has no attribute {name!r}")
