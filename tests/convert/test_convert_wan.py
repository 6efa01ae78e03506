"""Wan weights in and out: mapping table, round trips, safetensors directories, CLI."""

import json
import os
import sys

import jax
import ml_dtypes
import numpy as np
import pytest
import torch
from jax.sharding import NamedSharding

sys.path.insert(0, os.path.join(os.path.dirname(os.path.abspath(__file__)), "..", "models"))
from wan_reference import random_diffusers_model, run_diffusers

from tau0_jax.commands import cli
from tau0_jax.configs import WanConfig
from tau0_jax.convert import safetensors_io as st
from tau0_jax.convert import wan as convert
from tau0_jax.models import params as P
from tau0_jax.models import sharding, wan

CFG = WanConfig.tiny()


def _random_params(cfg, seed=0):
    """Every leaf random (no zero-init), so a swapped or dropped tensor cannot hide."""
    rng = np.random.default_rng(seed)
    abstract = P.abstract_params(wan.init_boxed, cfg)
    return jax.tree.map(lambda a: rng.standard_normal(a.shape).astype(a.dtype), abstract)


@pytest.fixture(scope="module")
def model():
    return random_diffusers_model(CFG, seed=3)


def _inputs(b=1):
    rng = np.random.default_rng(0)
    latents = rng.standard_normal((b, 2, 4, 4, CFG.in_channels)).astype(np.float32)
    text = rng.standard_normal((b, CFG.text_len, CFG.text_dim)).astype(np.float32)
    u = np.array([[0.0, 0.6]] * b, np.float32)
    return latents, u, text


def _assert_same_outputs(params, model, cfg=CFG):
    latents, u, text = _inputs()
    ref = run_diffusers(model, latents, u, text)
    ours = np.asarray(wan.forward(cfg, params, latents, u, text))
    assert np.max(np.abs(ours - ref)) <= 1e-4 * np.max(np.abs(ref))


@pytest.mark.parametrize("fmt", ["diffusers", "wan"])
def test_round_trip_is_bit_exact(fmt):
    params = _random_params(CFG)
    state = convert.to_state_dict(params, CFG, fmt)
    back = convert.from_state_dict(state, CFG, fmt)
    for path, leaf in P.flatten(params).items():
        assert np.array_equal(np.asarray(leaf), np.asarray(P.flatten(back)[path])), path


def test_every_reference_key_mapped_and_every_param_used(model):
    reference = {k: tuple(v.shape) for k, v in model.state_dict().items()}
    ours = {k: v.shape for k, v in convert.to_diffusers(_random_params(CFG), CFG).items()}
    assert ours == reference
    used = {row[0] for row in convert._rows(CFG, "diffusers")}
    assert used == set(P.flatten(P.abstract_params(wan.init_boxed, CFG)))


def test_wan_names_agree_with_diffusers_own_converter(model):
    """Our Wan2.2 naming, run through diffusers' single-file Wan converter, gives exactly our
    diffusers state dict (an independent check of the norm2/norm3 swap and every name)."""
    from diffusers.loaders.single_file_utils import convert_wan_transformer_to_diffusers

    params = _random_params(CFG, seed=1)
    via_diffusers = convert_wan_transformer_to_diffusers(
        {k: torch.from_numpy(v) for k, v in convert.to_wan(params, CFG).items()}
    )
    direct = convert.to_diffusers(params, CFG)
    assert set(via_diffusers) == set(direct)
    for k, v in direct.items():
        assert np.array_equal(via_diffusers[k].numpy(), v), k


def test_torch_state_dict_gives_diffusers_outputs(model):
    params = convert.from_diffusers(model.state_dict(), CFG)  # torch tensors in
    _assert_same_outputs(params, model)
    # ... and our export loads back into diffusers' model strictly
    exported = convert.to_diffusers(params, CFG)
    model.load_state_dict({k: torch.from_numpy(v) for k, v in exported.items()}, strict=True)


def test_bad_keys_listed_in_one_error(model):
    state = {k: v.numpy() for k, v in model.state_dict().items()}
    del state["blocks.1.attn2.norm_k.weight"]
    state["blocks.0.extra.weight"] = np.zeros(3, np.float32)
    state["proj_out.weight"] = state["proj_out.weight"][:, :-1]
    with pytest.raises(convert.ConversionError) as info:
        convert.from_diffusers(state, CFG)
    msg = str(info.value)
    assert "1 missing: blocks.1.attn2.norm_k.weight" in msg
    assert "1 unknown: blocks.0.extra.weight" in msg
    assert "proj_out.weight: (32, 31) (expected (32, 32))" in msg


def test_safetensors_dir_roundtrip_bf16_and_shards(tmp_path):
    rng = np.random.default_rng(0)
    tensors: dict[str, np.ndarray] = {f"t{i}": rng.standard_normal((8, 5 + i)).astype(np.float32) for i in range(6)}
    tensors["half"] = tensors["t0"].astype(ml_dtypes.bfloat16)
    tensors["ints"] = np.arange(7, dtype=np.int64)
    files = st.write_dir(tensors, tmp_path, basename="m", max_shard_bytes=400)
    assert (tmp_path / "m.safetensors.index.json") in files and len(files) > 3
    d = st.SafetensorsDir(tmp_path)
    assert set(d) == set(tensors)
    for k, v in tensors.items():
        assert d[k].dtype == v.dtype and np.array_equal(d[k], v), k
    # files written by the real safetensors library read the same
    from safetensors.torch import load_file

    torch_side = load_file(str(d.file_of("half")))
    assert torch.equal(torch_side["half"], torch.from_numpy(tensors["t0"]).to(torch.bfloat16))


def test_place_reads_only_each_devices_slice():
    mesh = sharding.make_mesh(sharding.MeshConfig(data=1, fsdp=2, tensor=1))
    full = np.arange(24, dtype=np.float32).reshape(4, 6)
    seen = []

    def read(index):
        seen.append(index)
        return full[index]

    arr = st.place((4, 6), np.float32, NamedSharding(mesh, sharding.logical_to_spec(("embed", None), mesh=mesh)), read)
    assert np.array_equal(np.asarray(arr), full)
    assert sorted((s[0].start, s[0].stop) for s in seen) == [(0, 2), (2, 4)]


def test_cli_converts_sharded_diffusers_checkpoint(tmp_path, model):
    src = tmp_path / "transformer"
    model.save_pretrained(src, max_shard_size="40KB", safe_serialization=True)
    assert len(list(src.glob("*.safetensors"))) >= 2 and list(src.glob("*.safetensors.index.json"))
    out = tmp_path / "orbax"
    assert cli.main(["convert-wan", "--from", "diffusers", "--in", str(src), "--out", str(out)]) == 0
    params = convert.load_params(out)  # config from out/config.json
    _assert_same_outputs(params, model)


def test_cli_converts_wan_checkpoint_into_fsdp_shardings(tmp_path, model):
    reference = convert.from_diffusers(model.state_dict(), CFG)
    src = tmp_path / "wan"
    st.write_dir(convert.to_wan(reference, CFG), src, basename="diffusion_pytorch_model", max_shard_bytes=30_000)
    (src / "config.json").write_text(
        json.dumps(
            {
                "dim": CFG.dim,
                "num_heads": CFG.num_attention_heads,
                "in_dim": CFG.in_channels,
                "out_dim": CFG.out_channels,
                "ffn_dim": CFG.ffn_dim,
                "freq_dim": CFG.freq_dim,
                "num_layers": CFG.num_layers,
                "eps": CFG.eps,
                "text_len": CFG.text_len,
                "text_dim": CFG.text_dim,
            }
        )
    )
    out = tmp_path / "orbax"
    assert cli.main(["convert-wan", "--from", "wan", "--in", str(src), "--out", str(out), "--set", "mesh.fsdp=2"]) == 0
    mesh = sharding.make_mesh(sharding.MeshConfig(data=1, fsdp=2, tensor=1))
    params = convert.load_params(out, mesh=mesh)
    kernel = params["blocks"]["ffn_0"]["kernel"]
    assert kernel.sharding.spec == P.shardings(wan.init_boxed, CFG, mesh)["blocks"]["ffn_0"]["kernel"].spec
    assert len({str(s.index) for s in kernel.addressable_shards}) == 2
    for path, leaf in P.flatten(reference).items():
        assert np.array_equal(np.asarray(P.flatten(params)[path]), np.asarray(leaf)), path
    _assert_same_outputs(params, model)


def _write_with_safetensors(tmp_path, state: dict):
    """A checkpoint dir written by the real `safetensors` library (not our writer)."""
    from safetensors.numpy import save_file

    src = tmp_path / "transformer"
    src.mkdir()
    save_file({k: np.ascontiguousarray(v) for k, v in state.items()}, str(src / "model.safetensors"))
    return src


def _cli_error(capsys, src, tmp_path) -> str:
    argv = ["convert-wan", "--from", "diffusers", "--in", str(src), "--out", str(tmp_path / "out"), "--preset", "tiny"]
    assert cli.main(argv) == 2
    lines = [line for line in capsys.readouterr().err.splitlines() if "error:" in line]
    assert len(lines) == 1, lines  # one line, no traceback
    return lines[0]


def test_truncated_safetensors_names_file_and_tensor(tmp_path, capsys):
    src = _write_with_safetensors(tmp_path, convert.to_diffusers(_random_params(CFG), CFG))
    file = src / "model.safetensors"
    header, _ = st.read_header(file)
    last = max(header, key=lambda k: header[k]["data_offsets"][1])  # the tensor stored last
    data = file.read_bytes()
    file.write_bytes(data[:-100])
    with pytest.raises(st.SafetensorsError, match=rf"model.safetensors: truncated: .* tensor '{last}' ends at byte"):
        st.SafetensorsDir(src)
    line = _cli_error(capsys, src, tmp_path)
    assert f"SafetensorsError: {file}: truncated: the file has {len(data) - 100} bytes but tensor '{last}'" in line
    file.write_bytes(data[:20])  # cut inside the header
    assert "truncated or not a safetensors file: the header claims" in _cli_error(capsys, src, tmp_path)


def test_non_finite_weights_are_refused_with_file_tensor_and_count(tmp_path, capsys):
    state = convert.to_diffusers(_random_params(CFG), CFG)
    state["blocks.1.ffn.net.0.proj.weight"].reshape(-1)[[0, 5, 9]] = np.nan
    state["proj_out.bias"][2] = np.inf
    with pytest.raises(convert.ConversionError) as info:
        convert.from_diffusers(state, CFG)
    msg = str(info.value)
    assert "weights with NaN or inf values (2, not converted)" in msg and "\n" not in msg
    size = state["blocks.1.ffn.net.0.proj.weight"].size
    assert f"state dict: tensor 'blocks.1.ffn.net.0.proj.weight' holds 3 NaN/inf value(s) of {size}" in msg
    assert "tensor 'proj_out.bias' holds 1 NaN/inf value(s)" in msg
    src = _write_with_safetensors(tmp_path, state)
    line = _cli_error(capsys, src, tmp_path)
    assert f"ConversionError: weights with NaN or inf values (2, not converted): {src / 'model.safetensors'}: " in line
    assert "'blocks.1.ffn.net.0.proj.weight' holds 3 NaN/inf" in line and "'proj_out.bias' holds 1" in line
    # bf16 weights are scanned too
    half = {k: v.astype(ml_dtypes.bfloat16) for k, v in state.items()}
    with pytest.raises(convert.ConversionError, match=r"'proj_out\.bias' holds 1 NaN/inf"):
        convert.from_diffusers(half, CFG)


def test_non_float_weights_are_refused_with_tensor_and_dtype(tmp_path, capsys):
    state = convert.to_diffusers(_random_params(CFG), CFG)
    state["scale_shift_table"] = state["scale_shift_table"].astype(np.int64)
    state["blocks.0.attn1.norm_q.weight"] = state["blocks.0.attn1.norm_q.weight"] > 0
    src = _write_with_safetensors(tmp_path, state)
    line = _cli_error(capsys, src, tmp_path)
    assert "ConversionError: weights that are not floating point (2, not converted): " in line
    assert (
        "tensor 'scale_shift_table' has dtype int64" in line and "'blocks.0.attn1.norm_q.weight' has dtype bool" in line
    )
