"""Wan2.2 VAE converter: diffusers / Wan2.2 names <-> our params, errors, `tau0 convert-vae`."""

import json

import jax
import numpy as np
import pytest
import torch

from tau0_jax.commands.cli import main as cli_main
from tau0_jax.configs import ConfigError, VAEConfig
from tau0_jax.convert import vae as convert
from tau0_jax.models import params as P
from tau0_jax.models import vae

CFG = VAEConfig.tiny()


def _diffusers_kwargs(cfg):
    return {
        "base_dim": cfg.base_dim,
        "decoder_base_dim": cfg.decoder_base_dim,
        "z_dim": cfg.z_dim,
        "dim_mult": list(cfg.dim_mult),
        "num_res_blocks": cfg.num_res_blocks,
        "temperal_downsample": list(cfg.temperal_downsample),
        "latents_mean": list(cfg.latents_mean),
        "latents_std": list(cfg.latents_std),
        "is_residual": True,
        "in_channels": cfg.in_channels,
        "out_channels": cfg.out_channels,
        "patch_size": cfg.patch_size,
        "scale_factor_spatial": 16,
    }


@pytest.fixture(scope="module")
def params():
    """Our random params with every leaf (gammas and biases too) random, so a swap shows."""
    rng = np.random.default_rng(0)
    abstract = P.abstract_params(vae.init_boxed, CFG)
    return jax.tree.map(lambda a: rng.standard_normal(a.shape).astype(a.dtype), abstract)


def _assert_same(a, b):
    fa, fb = P.flatten(a), P.flatten(b)
    assert set(fa) == set(fb)
    for k in fa:
        np.testing.assert_array_equal(np.asarray(fa[k]), np.asarray(fb[k]), err_msg=k)


def test_jax_diffusers_jax_bit_exact(params):
    from diffusers.models.autoencoders.autoencoder_kl_wan import AutoencoderKLWan

    sd = convert.to_diffusers(params, CFG)
    model = AutoencoderKLWan(**_diffusers_kwargs(CFG))
    theirs = model.state_dict()
    assert set(sd) == set(theirs)  # no key left unmapped, none invented
    assert all(tuple(sd[k].shape) == tuple(theirs[k].shape) for k in sd)
    model.load_state_dict({k: torch.from_numpy(v.copy()) for k, v in sd.items()}, strict=True)
    back = convert.from_diffusers(model.state_dict(), CFG)
    _assert_same(back, params)


def test_jax_wan_jax_bit_exact(params):
    sd = convert.to_wan(params, CFG)
    assert len(sd) == len(P.flatten(params))  # one Wan name per leaf, no collisions
    _assert_same(convert.from_wan(sd, CFG), params)


def test_wan22_names_and_shapes_match_diffusers_meta():
    """Full-size check without allocating: every diffusers tensor has exactly our shape."""
    from diffusers.models.autoencoders.autoencoder_kl_wan import AutoencoderKLWan

    cfg = VAEConfig.wan22()
    with torch.device("meta"):
        model = AutoencoderKLWan(**_diffusers_kwargs(cfg))
    theirs = {k: tuple(v.shape) for k, v in model.state_dict().items()}
    abstract = P.flatten(P.abstract_params(vae.init_boxed, cfg))
    ours = {name: shape for name, (_, shape) in convert._expected(cfg, "diffusers", abstract).items()}
    assert ours == theirs


def test_wan22_original_names():
    """Names and torch shapes of the original Wan2.2_VAE.pth (wan/modules/vae2_2.py layout)."""
    cfg = VAEConfig.wan22()
    abstract = P.flatten(P.abstract_params(vae.init_boxed, cfg))
    names = {name: shape for name, (_, shape) in convert._expected(cfg, "wan", abstract).items()}
    assert names["encoder.conv1.weight"] == (160, 12, 3, 3, 3)
    assert names["encoder.downsamples.0.downsamples.0.residual.0.gamma"] == (160, 1, 1, 1)
    assert names["encoder.downsamples.1.downsamples.0.shortcut.weight"] == (320, 160, 1, 1, 1)
    assert names["encoder.downsamples.0.downsamples.2.resample.1.weight"] == (160, 160, 3, 3)
    assert names["encoder.downsamples.1.downsamples.2.time_conv.weight"] == (320, 320, 3, 1, 1)
    assert names["encoder.middle.1.to_qkv.weight"] == (1920, 640, 1, 1)
    assert names["encoder.middle.1.norm.gamma"] == (640, 1, 1)
    assert names["encoder.head.2.weight"] == (96, 640, 3, 3, 3)
    assert names["conv1.weight"] == (96, 96, 1, 1, 1) and names["conv2.weight"] == (48, 48, 1, 1, 1)
    assert names["decoder.upsamples.0.upsamples.3.time_conv.weight"] == (2048, 1024, 3, 1, 1)
    assert names["decoder.upsamples.2.upsamples.3.resample.1.weight"] == (512, 512, 3, 3)
    assert names["decoder.upsamples.3.upsamples.2.residual.6.weight"] == (256, 256, 3, 3, 3)
    assert names["decoder.head.2.weight"] == (12, 256, 3, 3, 3)
    assert not any(".downsamples.3.downsamples.2." in n for n in names)  # last block has no resampler


def test_errors_name_missing_unknown_and_misshaped(params):
    sd = convert.to_diffusers(params, CFG)
    sd.pop("decoder.conv_in.bias")
    sd["encoder.extra.weight"] = np.zeros(3, np.float32)
    sd["quant_conv.weight"] = np.zeros((1, 2, 1, 1, 1), np.float32)
    with pytest.raises(convert.ConversionError) as e:
        convert.from_diffusers(sd, CFG)
    msg = str(e.value)
    assert "1 missing: decoder.conv_in.bias" in msg
    assert "1 unknown: encoder.extra.weight" in msg
    assert "quant_conv.weight: (1, 2, 1, 1, 1) (expected (16, 16, 1, 1, 1))" in msg


def test_unmapped_params_path_raises():
    with pytest.raises(convert.ConversionError, match="encoder/bogus/kernel"):
        convert.checkpoint_name("encoder/bogus/kernel", CFG, "diffusers")


def test_from_diffusers_config_roundtrip():
    from diffusers.models.autoencoders.autoencoder_kl_wan import AutoencoderKLWan

    with torch.device("meta"):
        model = AutoencoderKLWan(**_diffusers_kwargs(VAEConfig.wan22()))
    d = dict(model.config)
    d["clip_output"] = False  # present in the released Wan2.2-TI2V-5B-Diffusers config
    assert VAEConfig.from_diffusers_config(d) == VAEConfig.wan22()
    with pytest.raises(ConfigError, match="is_residual=False"):
        VAEConfig.from_diffusers_config({**d, "is_residual": False})
    with pytest.raises(ConfigError, match="scale_factor_spatial"):
        VAEConfig.from_diffusers_config({**d, "scale_factor_spatial": 8})


def test_cli_converts_diffusers_dir_and_wan_pth(params, tmp_path):
    from diffusers.models.autoencoders.autoencoder_kl_wan import AutoencoderKLWan

    model = AutoencoderKLWan(**_diffusers_kwargs(CFG))
    model.load_state_dict({k: torch.from_numpy(v.copy()) for k, v in convert.to_diffusers(params, CFG).items()})
    model.save_pretrained(tmp_path / "vae")  # config.json + diffusion_pytorch_model.safetensors
    assert cli_main(["convert-vae", "--in", str(tmp_path / "vae"), "--out", str(tmp_path / "ckpt")]) == 0
    assert convert.load_config(tmp_path / "ckpt") == CFG
    restored = convert.load_params(tmp_path / "ckpt")
    _assert_same(restored, params)
    assert json.loads((tmp_path / "ckpt" / "config.json").read_text())["z_dim"] == CFG.z_dim

    # the original release: a torch state dict in vae2_2 names without a config (so a preset)
    torch.save({k: torch.from_numpy(v.copy()) for k, v in convert.to_wan(params, CFG).items()}, tmp_path / "vae.pth")
    argv = ["convert-vae", "--in", str(tmp_path / "vae.pth"), "--out", str(tmp_path / "ckpt2"), "--preset", "tiny"]
    assert cli_main(argv) == 0
    _assert_same(convert.load_params(tmp_path / "ckpt2"), params)


def _cli_error(capsys, src, tmp_path) -> str:
    assert cli_main(["convert-vae", "--in", str(src), "--out", str(tmp_path / "out"), "--preset", "tiny"]) == 2
    lines = [line for line in capsys.readouterr().err.splitlines() if "error:" in line]
    assert len(lines) == 1, lines  # one line, no traceback
    return lines[0]


def test_truncated_non_finite_and_non_float_checkpoints_are_named(params, tmp_path, capsys):
    from safetensors.numpy import save_file

    from tau0_jax.convert import safetensors_io as st

    sd = convert.to_diffusers(params, CFG)
    file = tmp_path / "vae.safetensors"
    save_file(sd, str(file))
    header, _ = st.read_header(file)
    last = max(header, key=lambda k: header[k]["data_offsets"][1])
    file.write_bytes(file.read_bytes()[:-10])
    assert f"SafetensorsError: {file}: truncated: " in (line := _cli_error(capsys, file, tmp_path))
    assert f"tensor '{last}' ends at byte" in line

    bad = dict(sd, **{"decoder.conv_in.bias": sd["decoder.conv_in.bias"].copy()})
    bad["decoder.conv_in.bias"][:2] = [np.nan, -np.inf]
    save_file(bad, str(file))
    line = _cli_error(capsys, file, tmp_path)
    n = sd["decoder.conv_in.bias"].size
    assert f"ConversionError: weights with NaN or inf values (1, not converted): {file}: " in line
    assert f"tensor 'decoder.conv_in.bias' holds 2 NaN/inf value(s) of {n}" in line

    save_file(dict(sd, **{"encoder.conv_in.bias": sd["encoder.conv_in.bias"].astype(np.int32)}), str(file))
    line = _cli_error(capsys, file, tmp_path)
    assert f"{file}: tensor 'encoder.conv_in.bias' has dtype int32" in line

    # the original release's .pth: truncated, it is a named error too (not torch's traceback)
    pth = tmp_path / "vae.pth"
    torch.save({k: torch.from_numpy(v.copy()) for k, v in convert.to_wan(params, CFG).items()}, pth)
    pth.write_bytes(pth.read_bytes()[:1000])
    assert f"ConversionError: {pth}: not a readable torch checkpoint" in _cli_error(capsys, pth, tmp_path)
