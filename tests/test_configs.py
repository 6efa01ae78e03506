import re

import pytest

import experiments
from tau0_jax.configs import ConfigError, MeshConfig, WanConfig, apply_overrides, from_dict, register, to_dict
from tau0_jax.train.experiment import load_experiment


@register
class _Outer:
    video: WanConfig = WanConfig.tiny()
    mesh: MeshConfig = MeshConfig()
    name: str = "x"
    lr: float = 1e-3
    frozen: tuple[str, ...] = ()


def test_nested_override_parses_by_type():
    cfg = apply_overrides(
        _Outer(),
        [
            "video.num_layers=3",
            "lr=5e-5",
            "video.cross_attn_norm=false",
            "mesh.tensor=2",
            "frozen=(a, b)",
            "video.patch_size=(1,4,4)",
        ],
    )
    assert cfg.video.num_layers == 3 and isinstance(cfg.video.num_layers, int)
    assert cfg.lr == 5e-5
    assert cfg.video.cross_attn_norm is False
    assert cfg.mesh.tensor == 2
    assert cfg.frozen == ("a", "b")
    assert cfg.video.patch_size == (1, 4, 4)
    assert _Outer().video.num_layers == WanConfig.tiny().num_layers  # frozen original untouched


def test_unknown_key_names_the_key():
    with pytest.raises(ConfigError, match=r"video\.num_layerz"):
        apply_overrides(_Outer(), ["video.num_layerz=2"])
    with pytest.raises(ConfigError, match="nope"):
        apply_overrides(_Outer(), ["nope=1"])


def test_bad_values_raise():
    with pytest.raises(ConfigError, match=r"video\.num_layers"):
        apply_overrides(_Outer(), ["video.num_layers=two"])
    with pytest.raises(ConfigError, match="key=value"):
        apply_overrides(_Outer(), ["video.num_layers"])
    with pytest.raises(ConfigError, match="attention"):
        apply_overrides(_Outer(), ["video.attention=flash3"])
    with pytest.raises(ConfigError, match="nested config"):
        apply_overrides(_Outer(), ["video=3"])


def test_dict_round_trip():
    cfg = apply_overrides(_Outer(), ["video.num_layers=5", "frozen=(a,)"])
    assert from_dict(to_dict(cfg)) == cfg


def test_wan_from_diffusers_config():
    d = {
        "_class_name": "WanTransformer3DModel",
        "patch_size": [1, 2, 2],
        "num_attention_heads": 24,
        "attention_head_dim": 128,
        "in_channels": 48,
        "out_channels": 48,
        "text_dim": 4096,
        "freq_dim": 256,
        "ffn_dim": 14336,
        "num_layers": 30,
        "cross_attn_norm": True,
        "qk_norm": "rms_norm_across_heads",
        "eps": 1e-6,
        "image_dim": None,
        "added_kv_proj_dim": None,
        "rope_max_seq_len": 1024,
        "pos_embed_seq_len": None,
    }
    assert WanConfig.from_diffusers_config(d) == WanConfig.ti2v_5b()
    with pytest.raises(ConfigError, match="image_dim"):
        WanConfig.from_diffusers_config({**d, "image_dim": 1280})


@register
class _Linked:
    horizon: int = 4
    frames: int = 2

    def __post_init__(self):
        if self.horizon % self.frames:
            raise ConfigError(f"horizon={self.horizon} does not divide into frames={self.frames}")


@register
class _HasLinked:
    geo: _Linked = _Linked()


def test_linked_fields_change_together():
    # 4/2 -> 9/3 passes through no invalid intermediate config
    cfg = apply_overrides(_HasLinked(), ["geo.horizon=9", "geo.frames=3"])
    assert (cfg.geo.horizon, cfg.geo.frames) == (9, 3)
    with pytest.raises(ConfigError, match="horizon=9 does not divide into frames=2"):
        apply_overrides(_HasLinked(), ["geo.horizon=9"])


def test_last_override_wins():
    assert apply_overrides(_Outer(), ["lr=1", "lr=2"]).lr == 2.0


@pytest.mark.parametrize(
    "override,message",
    [
        ("train.steps=0", "TrainConfig.steps must be >= 1, got 0"),
        ("train.global_batch=0", "TrainConfig.global_batch must be >= 1, got 0"),
        ("train.micro_batches=3", "global_batch=4 is not divisible by micro_batches=3"),
        ("optimizer.learning_rate=-1e-4", "OptimizerConfig.learning_rate must be a finite number >= 0, got -0.0001"),
        ("optimizer.learning_rate=nan", "OptimizerConfig.learning_rate must be a finite number >= 0, got nan"),
    ],
)
def test_impossible_training_settings_are_refused_at_startup(override, message):
    with pytest.raises(ConfigError, match=re.escape(message)):
        load_experiment(str(experiments.path("vam_tiny.py")), [override])
