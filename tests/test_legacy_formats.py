"""Files written before the config restructuring still load (tests/fixtures/legacy_v0).

Those configs stored `kind` as a field of ExperimentConfig; it is derived from the model
config's class now, so a stored `kind` is checked against it instead of being set.
"""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np
import pytest

from tau0_jax.configs import ACVSConfig, ConfigError, ExperimentConfig, MLPConfig, VAMConfig, from_dict, to_dict
from tau0_jax.export import torch_export
from tau0_jax.models import params as P
from tau0_jax.train.experiment import load_experiment

LEGACY = Path(__file__).parent / "fixtures" / "legacy_v0"
REPO = Path(__file__).parent.parent


# fields added since the legacy files were written: they load with their defaults and are
# the only keys today's writer adds
ADDED = {
    "vam_tiny": {
        "data.view_slots",
        "data.rewards",
        "model.text_dropout",
        "model.state_dropout",
        "model.video.remat_group",
        "train.restart_from_scratch",
    },
    "acvs_tiny": {"data.view_slots", "data.rewards", "model.video.remat_group", "train.restart_from_scratch"},
    "mlp_tiny": {"train.restart_from_scratch"},
}


def _added_keys(stored, written, prefix=""):
    """Key paths `written` has beyond `stored`; asserts every stored value is written unchanged."""
    if not isinstance(stored, dict):
        assert written == stored, prefix
        return set()
    assert isinstance(written, dict), prefix
    extra = {prefix + k for k in written if k not in stored}
    for k, v in stored.items():
        assert k in written, prefix + k
        extra |= _added_keys(v, written[k], f"{prefix}{k}.")
    return extra


@pytest.mark.parametrize("name,cls", [("vam_tiny", VAMConfig), ("acvs_tiny", ACVSConfig), ("mlp_tiny", MLPConfig)])
def test_old_experiment_configs_load_and_equal_todays(name, cls):
    stored = json.loads((LEGACY / f"{name}_config.json").read_text())
    assert "kind" in stored  # the old format's redundant field
    cfg = from_dict(stored)
    assert isinstance(cfg, ExperimentConfig) and isinstance(cfg.model, cls) and cfg.kind == stored["kind"]
    assert cfg == load_experiment(str(REPO / "experiments" / f"{name}.py"))
    # today's writer writes the same JSON, `kind` included, plus only the fields added since
    assert _added_keys(stored, to_dict(cfg)) == ADDED[name]


def test_a_stored_kind_that_disagrees_is_named():
    stored = json.loads((LEGACY / "vam_tiny_config.json").read_text())
    stored["kind"] = "acvs"
    with pytest.raises(ConfigError, match="stored kind='acvs' disagrees with the config, which gives kind='vam'"):
        from_dict(stored)


def test_old_checkpoint_and_its_export_load():
    ckpt = torch_export.load_checkpoint(LEGACY / "vam_tiny_run")
    assert (ckpt.kind, ckpt.step, type(ckpt.model_config)) == ("vam", 1, VAMConfig)
    exported = torch_export.load_export(LEGACY / "vam_tiny_export", kind="vam")
    assert exported.model_config == ckpt.model_config
    a, b = P.flatten(ckpt.params), P.flatten(exported.params)
    assert set(a) == set(b) and len(a) > 50
    for k in a:
        np.testing.assert_array_equal(np.asarray(a[k]), np.asarray(b[k]), err_msg=k)


def test_old_export_loads_in_torch():
    torch = pytest.importorskip("torch")
    from tau0_jax.torch_models import from_pretrained

    model = from_pretrained(LEGACY / "vam_tiny_export")
    n = sum(p.numel() for p in model.parameters())
    assert n == P.count(torch_export.load_export(LEGACY / "vam_tiny_export").params)
    assert all(torch.isfinite(p).all() for p in model.parameters())
