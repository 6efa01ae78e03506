"""experiments/bench/gpu_check.py at its --tiny sizes on CPU: every section runs and records
its numbers, the blockwise attention agrees with the einsum reference (fp32: to 1e-5 in the
output and in the gradients), cuDNN is reported as skipped, the MFU is a positive number,
and the script imports nothing but jax, flax, optax, numpy, einops and the standard library
(it must start on a bare GPU machine)."""

from __future__ import annotations

import ast
import dataclasses
import json
import math
import os
import subprocess
import sys
from pathlib import Path

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from experiments.bench import gpu_check as g
from tau0_jax.configs import ActionConfig, VAEConfig, WanConfig
from tau0_jax.models import action_dit, vae, wan

SCRIPT = Path(__file__).resolve().parents[2] / "experiments" / "bench" / "gpu_check.py"
ALLOWED = {"jax", "flax", "optax", "numpy", "einops"}
SECTIONS = ("matmul_peak", "train_step", "attention", "vam_query", "vae_encode")


@pytest.fixture(scope="module")
def report(tmp_path_factory) -> dict:
    out = tmp_path_factory.mktemp("gpu_check") / "gpu_check.json"
    env = {**os.environ, "JAX_PLATFORMS": "cpu"}  # XLA_FLAGS as tests/conftest.py set them
    proc = subprocess.run(
        [sys.executable, str(SCRIPT), "--tiny", "--out", str(out)],
        check=False,  # a failure is reported below with the script's output
        env=env,
        cwd=out.parent,
        capture_output=True,
        text=True,
        timeout=900,
    )
    assert proc.returncode == 0, proc.stdout[-3000:] + proc.stderr[-3000:]
    assert "vae_encode" in proc.stdout  # the printed summary
    return json.loads(out.read_text())


def _finite_positive(x) -> bool:
    return isinstance(x, (int, float)) and math.isfinite(x) and x > 0


@pytest.mark.slow
def test_every_section_runs(report):
    assert report["mode"] == "tiny" and report["env"]["platform"] == "cpu"
    assert set(SECTIONS) <= set(report["sections"])
    for name in SECTIONS:
        section = report["sections"][name]
        assert "error" not in section, (name, section.get("error"), section.get("traceback_tail"))
        assert "sizes" in section and section["wall_s"] >= 0 and section["budget_s"] > 0
    s = report["sections"]
    assert _finite_positive(s["matmul_peak"]["peak_flops"])
    assert _finite_positive(s["vam_query"]["video_pass_ms"])
    assert all(_finite_positive(q["query_ms"]) and q["finite"] for q in s["vam_query"]["by_candidates"].values())
    assert _finite_positive(s["vae_encode"]["frames_per_s"])
    assert all(_finite_positive(h) for h in s["vae_encode"]["shard_build"]["gpu_hours"])


@pytest.mark.slow
def test_train_step_mfu_is_positive(report):
    train = report["sections"]["train_step"]
    (xla,) = train["by_attention"].values()
    assert _finite_positive(xla["mfu"]) and _finite_positive(xla["median_ms"]) and math.isfinite(xla["loss"])
    assert train["mfu"] == xla["mfu"] and "NOT counted" in train["flops_note"]


@pytest.mark.slow
def test_blockwise_attention_agrees_with_the_reference(report):
    cases = report["sections"]["attention"]["cases"]
    for case in ("self_key_mask", "cross_text_pad"):
        fp32 = cases["float32"][case]
        for impl in ("einsum", "blockwise"):
            row = fp32[impl]
            for key in ("out_rel_err", "grad_q_rel_err", "grad_k_rel_err", "grad_v_rel_err"):
                assert row[key] <= 1e-5, (case, impl, key, row[key])
            assert _finite_positive(row["fwd_ms"]) and _finite_positive(row["fwd_bwd_ms"])
        bf16 = cases["bfloat16"][case]["blockwise"]
        for key in ("out_rel_err", "grad_q_rel_err", "grad_k_rel_err", "grad_v_rel_err"):
            assert bf16[key] <= 5e-2, (case, key, bf16[key])  # bf16 inputs: rounding, not a bug
        for dtype in ("float32", "bfloat16"):
            for impl in ("cudnn", "cudnn_pad_even"):
                assert cases[dtype][case][impl] == {"skipped": "no GPU"}


def test_the_script_imports_only_jax_and_the_standard_library():
    tree = ast.parse(SCRIPT.read_text())
    roots = set()
    for node in ast.walk(tree):
        if isinstance(node, ast.Import):
            roots |= {alias.name.split(".")[0] for alias in node.names}
        elif isinstance(node, ast.ImportFrom):
            assert node.level == 0, f"relative import at line {node.lineno}"
            roots.add((node.module or "").split(".")[0])
    outside = sorted(roots - ALLOWED - set(sys.stdlib_module_names) - {"__future__"})
    assert not outside, f"experiments/bench/gpu_check.py imports {outside}: it must run without this repository"
    assert {"jax", "numpy", "optax"} <= roots


# ----------------------------------------------------------------------------------------
# The script's compact model pieces compute what tau0_jax's models compute
# ----------------------------------------------------------------------------------------


def _rand(rng, *shape, scale: float = 1.0):
    return jnp.asarray(scale * rng.standard_normal(shape), jnp.float32)


def test_the_wan_block_matches_tau0_jax():
    """Same params (the script keeps Wan's names) -> the same block as wan.block: 2 latent
    frames of 3 x 4 tokens, per-frame AdaLN, text of 4 tokens + 1 pad key, bf16 matmuls."""
    rng = np.random.default_rng(0)
    s = g.WanSizes(heads=2, head_dim=16, ffn=64, text_dim=32, in_features=16, freq_dim=16)
    cfg = dataclasses.replace(WanConfig.tiny(), attention_head_dim=16, ffn_dim=64, dtype="bfloat16")
    grid = (2, 3, 4)
    p = g.init_params(g.wan_block_spec(s), jnp.float32)
    x, e0, context = _rand(rng, 2, 24, s.dim), _rand(rng, 2, 2, 6, s.dim, scale=0.1), _rand(rng, 2, 5, s.dim)
    text_bias = jnp.asarray([0.0, 0.0, 0.0, 0.0, 1.5])
    rope = g.rope_3d(24, grid[1:], s.head_dim)
    np.testing.assert_array_equal(np.asarray(rope[0]), np.asarray(wan.rope_tables(cfg, grid)[0]))

    @jax.jit
    def ours(p, x, e0, context):
        kv = g.kv_of(p["cross_attn"], context)
        return g.wan_block(p, x, e0, kv, rope, s, "xla", text_bias=text_bias[None, None, None])

    ref = jax.jit(
        lambda p, x, e0, c: wan.block(cfg, p, x, e0, c, wan.rope_tables(cfg, grid), grid, text_bias=text_bias)
    )
    np.testing.assert_allclose(np.asarray(ours(p, x, e0, context)), np.asarray(ref(p, x, e0, context)), atol=1e-5)


def test_the_action_block_matches_tau0_jax():
    """3 candidates of 1 state + 6 action tokens against 24 video keys (4 masked), as action_dit.block."""
    rng = np.random.default_rng(1)
    a = g.ActionSizes(heads=2, head_dim=8, ffn=32, horizon=6, action_dim=5, state_dim=4, freq_dim=16)
    cfg = dataclasses.replace(ActionConfig.tiny(), horizon=6, dtype="bfloat16")
    video_dim = 32
    p = g.init_params(g.action_block_spec(a, video_dim), jnp.float32, 1)
    hidden, y, e0 = _rand(rng, 2, 24, video_dim), _rand(rng, 2, 3, 7, a.dim), _rand(rng, 2, 3, 2, 6, a.dim, scale=0.1)
    key_bias = jnp.asarray(np.where(np.arange(24) < 20, 0.0, -1e9)[None].repeat(2, 0), jnp.float32)  # [B, N]

    @jax.jit
    def ours(p, y, e0, hidden):
        k, v = g.kv_of(p["cross_attn"], hidden)
        return g.action_block(p, y, e0, g.rope_1d(7, a.head_dim), k, v, key_bias[:, None, None], a, "xla")

    @jax.jit
    def ref(p, y, e0, hidden):
        k, v = action_dit.block_kv(cfg, p, hidden)
        return action_dit.block(cfg, p, y, e0, action_dit.rope_table(cfg), k, v, key_bias)

    np.testing.assert_allclose(np.asarray(ours(p, y, e0, hidden)), np.asarray(ref(p, y, e0, hidden)), atol=1e-5)


def test_the_vae_stream_matches_tau0_jax():
    """The script's encoder on the first frame, then two 4-frame chunks (carrying its cache) =
    vae.encode of the 9-frame clip (fp32; stats 0/1 since the script returns the raw mean)."""
    z = 4
    vs = g.VAESizes(base_dim=8, dim_mult=(1, 2, 2), z_dim=z, temporal_down=(True, True), height=32, width=32)
    cfg = VAEConfig(
        base_dim=8,
        dim_mult=(1, 2, 2),
        temperal_downsample=(True, True),
        z_dim=z,
        latents_mean=(0.0,) * z,
        latents_std=(1.0,) * z,
    )
    rp = _random_like(jax.eval_shape(lambda key: vae.init_params(cfg, key), jax.random.key(0)))
    params = _vae_params_for_script(rp)
    video = jnp.asarray(np.random.default_rng(2).uniform(-1, 1, (1, 9, 32, 32, 3)), jnp.float32)
    first = jax.jit(lambda p, x: g.vae_encode_segment(p, None, x, vs, True, jnp.float32))
    chunk = jax.jit(lambda p, c, x: g.vae_encode_segment(p, c, x, vs, False, jnp.float32))
    l0, cache = first(params, video[:, :1])
    l1, cache = chunk(params, cache, video[:, 1:5])
    l2, _ = chunk(params, cache, video[:, 5:9])
    ours = np.concatenate([np.asarray(l0), np.asarray(l1), np.asarray(l2)], axis=1)
    np.testing.assert_allclose(ours, np.asarray(vae.encode(cfg, rp, video)), atol=1e-4)


def _random_like(shapes):
    """Random numpy-drawn arrays with the shapes of a params tree (vae.init_params itself takes
    a minute to compile on CPU): kernels N(0, 1/fan_in), 1-D params (biases, gammas) 1 ± 0.1."""
    rng = np.random.default_rng(3)

    def draw(x):
        if len(x.shape) == 1:
            return jnp.asarray(1.0 + 0.1 * rng.standard_normal(x.shape), x.dtype)
        return jnp.asarray(rng.standard_normal(x.shape) / np.sqrt(np.prod(x.shape[:-1])), x.dtype)

    return jax.tree.map(draw, shapes)


def _vae_params_for_script(rp: dict) -> dict:
    """tau0_jax.models.vae params -> the script's layout (the same arrays, flatter names)."""
    enc = rp["encoder"]

    def res(r):
        out = {"norm1": r["norm1"]["gamma"], "conv1": r["conv1"], "norm2": r["norm2"]["gamma"], "conv2": r["conv2"]}
        return {**out, "conv_shortcut": r["conv_shortcut"]} if "conv_shortcut" in r else out

    params = {"conv_in": enc["conv_in"], "norm_out": enc["norm_out"]["gamma"], "conv_out": enc["conv_out"]}
    params["quant_conv"] = rp["quant_conv"]
    i = 0
    while f"down_blocks_{i}" in enc:
        block = enc[f"down_blocks_{i}"]
        ours = {name: res(r) for name, r in block.items() if name.startswith("resnets_")}
        ours.update(block.get("downsampler", {}))  # resample (+ time_conv)
        params[f"down_blocks_{i}"] = ours
        i += 1
    mid = enc["mid_block"]
    attn = mid["attentions_0"]
    params["mid"] = {
        "resnets_0": res(mid["resnets_0"]),
        "resnets_1": res(mid["resnets_1"]),
        "attention": {"norm": attn["norm"]["gamma"], "to_qkv": attn["to_qkv"], "proj": attn["proj"]},
    }
    return params
