"""`train.init_video_from` takes a converted Wan checkpoint or a VAM/ACVS run: from a run only
params["video"] is read, so ACVS can start from the VAM backbone (paper §5: one backbone)."""

import dataclasses
from pathlib import Path

import jax
import numpy as np
import orbax.checkpoint as ocp
import pytest

from tau0_jax.configs import ACVSConfig, WanConfig
from tau0_jax.export import torch_export
from tau0_jax.models import acvs
from tau0_jax.models import params as P
from tau0_jax.train.checkpoint import restore_video_params

RUN = Path(__file__).resolve().parent.parent / "fixtures" / "legacy_v0" / "vam_tiny_run"


def _on_device(abstract):
    one = jax.sharding.SingleDeviceSharding(jax.devices()[0])
    return jax.tree.map(lambda s: jax.ShapeDtypeStruct(s.shape, s.dtype, sharding=one), abstract)


def _assert_same(a, b):
    fa, fb = P.flatten(a), P.flatten(b)
    assert set(fa) == set(fb) and len(fa) > 10
    for k in fa:
        np.testing.assert_array_equal(np.asarray(fa[k]), np.asarray(fb[k]), err_msg=k)


def test_acvs_video_branch_starts_from_a_vam_run_or_a_plain_checkpoint(tmp_path):
    vam_run = torch_export.load_checkpoint(RUN)  # the VAM run's full params
    acvs_cfg = dataclasses.replace(ACVSConfig.tiny(), video=vam_run.model_config.video)
    abstract_video = _on_device(P.abstract_params(acvs.init_boxed, acvs_cfg)["video"])
    for path in (RUN, RUN / "checkpoints", RUN / "checkpoints" / "1"):
        _assert_same(restore_video_params(path, abstract_video), vam_run.params["video"])
    # a plain params tree (what convert-wan writes) is read whole, as before
    plain = tmp_path / "wan"
    with ocp.StandardCheckpointer() as ckptr:
        ckptr.save(plain, vam_run.params["video"])
    _assert_same(restore_video_params(plain, abstract_video), vam_run.params["video"])


def test_a_video_branch_of_another_shape_is_named():
    other = dataclasses.replace(WanConfig.tiny(), num_layers=3)
    cfg = dataclasses.replace(ACVSConfig.tiny(), video=other)
    abstract_video = _on_device(P.abstract_params(acvs.init_boxed, cfg)["video"])
    with pytest.raises(ValueError, match=r"params\['video'\] do not match the model's video branch"):
        restore_video_params(RUN, abstract_video)
