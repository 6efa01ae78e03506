"""experiments/bench/gpu_check.py runs the real models and nothing of its own.

Its source imports tau0_jax.models and defines no model block, attention kernel or encoder:
no function or class named like one, none that computes the model maths itself (softmax,
einsum, convolutions, norms); the checker is shown to catch a planted copy. A fresh
interpreter importing the script loads, of the project, only the models, their configs and
contracts, and none of the heavy packages, so it starts on a bare GPU machine with jax,
flax, optax, numpy and einops; without flax it says how to carry it. At its --tiny sizes on
CPU every section runs and records its numbers, the blockwise kernel agrees with the xla
one (fp32: to 1e-5 in the output and in the gradients), cuDNN is reported as skipped and
the MFU is a positive number.
"""

from __future__ import annotations

import ast
import json
import math
import os
import subprocess
import sys

import pytest
from import_surface import NOT_LOADED, REPO, loaded_after, project_module_allowed, run_fresh

SCRIPT = REPO / "experiments" / "bench" / "gpu_check.py"
THIRD_PARTY = {"jax", "flax", "optax", "numpy", "einops"}
SECTIONS = ("matmul_peak", "train_step", "attention", "vam_query", "vae_encode")
MODELS_TIMED = {"wan", "action_dit", "vam", "vae", "attention"}

# A def or class so named is a model piece (the section runners `section_<name>` excepted).
MODEL_WORDS = ("block", "attention", "attend", "encode", "decode", "softmax", "rope", "norm", "conv", "flash")
# Calls that compute model maths: a script that only drives the models has no use for them.
MODEL_MATH = frozenset(
    {
        "softmax",
        "log_softmax",
        "einsum",
        "dot",
        "dot_product_attention",
        "conv_general_dilated",
        "rsqrt",
        "gelu",
        "silu",
        "custom_vjp",
        "flash_attention",
    }
)


def _called_name(call: ast.Call) -> str:
    f = call.func
    return f.attr if isinstance(f, ast.Attribute) else f.id if isinstance(f, ast.Name) else ""


def model_code(source: str) -> list[str]:
    """The model pieces `source` defines itself: 'line: name (why)' for each function or class
    named like a block/attention/encoder, and each function that calls model maths."""
    found = []
    for node in ast.walk(ast.parse(source)):
        if not isinstance(node, (ast.FunctionDef, ast.AsyncFunctionDef, ast.ClassDef)):
            continue
        lowered = node.name.lower()
        if node.name not in {f"section_{s}" for s in SECTIONS} and any(w in lowered for w in MODEL_WORDS):
            found.append(f"{node.lineno}: {node.name} (named like a model piece)")
        if isinstance(node, ast.ClassDef):
            continue
        calls = {_called_name(c) for c in ast.walk(node) if isinstance(c, ast.Call)} & MODEL_MATH
        if calls:
            found.append(f"{node.lineno}: {node.name} (calls {', '.join(sorted(calls))})")
    return found


def imports(source: str) -> list[str]:
    """Every imported module (`from a import b` as a.b for the project's modules)."""
    out = []
    for node in ast.walk(ast.parse(source)):
        if isinstance(node, ast.Import):
            out += [alias.name for alias in node.names]
        elif isinstance(node, ast.ImportFrom):
            assert node.level == 0, f"relative import at line {node.lineno}"
            base = node.module or ""
            out += [f"{base}.{a.name}" for a in node.names] if base.startswith("tau0_jax") else [base]
    return out


def test_the_script_imports_the_real_models_and_nothing_heavy():
    names = imports(SCRIPT.read_text())
    roots = {n.split(".")[0] for n in names}
    outside = sorted(roots - THIRD_PARTY - set(sys.stdlib_module_names) - {"__future__", "tau0_jax"})
    assert not outside, f"gpu_check imports {outside}: a bare GPU machine has only {sorted(THIRD_PARTY)}"
    project = [n for n in names if n.startswith("tau0_jax")]
    assert all(n.startswith(("tau0_jax.models.", "tau0_jax.configs.")) for n in project), project
    assert MODELS_TIMED <= {n.split(".")[2] for n in project if n.startswith("tau0_jax.models.")}


def test_the_script_defines_no_model_piece_of_its_own():
    assert model_code(SCRIPT.read_text()) == []


def test_the_checker_finds_planted_copies():
    planted = """
import jax, jax.numpy as jnp

def einsum_attention(q, k, v):
    logits = jnp.einsum("bqhd,bkhd->bhqk", q, k)
    return jnp.einsum("bhqk,bkhd->bqhd", jax.nn.softmax(logits, axis=-1), v)

def helper(x, p):
    return x * jax.lax.rsqrt(jnp.mean(x * x, -1, keepdims=True)) * p

class WanBlock:
    pass

def section_attention(plan):
    return plan
"""
    assert model_code(planted) == [
        "4: einsum_attention (named like a model piece)",
        "4: einsum_attention (calls einsum, softmax)",
        "8: helper (calls rsqrt)",
        "11: WanBlock (named like a model piece)",
    ]


def test_a_fresh_import_of_the_script_loads_only_the_models_and_their_contracts():
    modules = loaded_after("import experiments.bench.gpu_check\nRESULT = {}")["modules"]
    project = [m for m in modules if m.split(".")[0] == "tau0_jax"]
    assert [m for m in project if not project_module_allowed(m)] == []
    assert {f"tau0_jax.models.{m}" for m in MODELS_TIMED} <= set(project)
    assert {m for m in modules if m.split(".")[0] == "experiments"} == {
        "experiments",
        "experiments.bench",
        "experiments.bench.gpu_check",
    }
    assert sorted({m.split(".")[0] for m in modules} & set(NOT_LOADED) - {"optax"}) == []  # optax: the train step


BLOCK_FLAX = """
import runpy, sys

class NoFlax:  # a machine without flax: its import fails as it would there
    def find_spec(self, name, path=None, target=None):
        if name.split(".")[0] == "flax":
            raise ModuleNotFoundError(f"No module named {name!r}", name=name)
        return None

sys.meta_path.insert(0, NoFlax())
sys.argv = [sys.argv[1], "--help"]
runpy.run_path(sys.argv[0], run_name="__main__")
"""


def test_without_flax_the_script_says_how_to_carry_it():
    proc = run_fresh(BLOCK_FLAX, str(SCRIPT))
    lock = (REPO / "requirements.lock").read_text()
    version = next(line.split("==")[1] for line in lock.splitlines() if line.startswith("flax=="))
    assert proc.returncode == 1, proc.stdout[-2000:] + proc.stderr[-2000:]
    assert f"pip download flax=={version} --no-deps -d wheels/" in proc.stderr
    assert "pip install --no-deps wheels/*.whl" in proc.stderr


# ----------------------------------------------------------------------------------------
# The --tiny run on CPU
# ----------------------------------------------------------------------------------------


@pytest.fixture(scope="module")
def report(tmp_path_factory) -> dict:
    out = tmp_path_factory.mktemp("gpu_check") / "gpu_check.json"
    env = {**os.environ, "JAX_PLATFORMS": "cpu"}  # XLA_FLAGS as tests/conftest.py set them
    proc = subprocess.run(
        [sys.executable, str(SCRIPT), "--tiny", "--out", str(out)],
        check=False,  # a failure is reported below with the script's output
        env=env,
        cwd=out.parent,  # not the repository root: the script finds it itself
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
    assert _finite_positive(s["vam_query"]["video_pass_ms"]) and _finite_positive(s["vam_query"]["text_cache_ms"])
    assert _finite_positive(s["vam_query"]["video_pass"]["matmul_flops"])
    assert all(_finite_positive(q["query_ms"]) and q["finite"] for q in s["vam_query"]["by_candidates"].values())
    assert _finite_positive(s["vae_encode"]["frames_per_s"]) and _finite_positive(s["vae_encode"]["encoder_params"])
    assert all(_finite_positive(h) for h in s["vae_encode"]["shard_build"]["gpu_hours"])


@pytest.mark.slow
def test_train_step_mfu_is_positive(report):
    train = report["sections"]["train_step"]
    (xla,) = train["by_attention"].values()
    assert _finite_positive(xla["mfu"]) and _finite_positive(xla["median_ms"]) and math.isfinite(xla["loss"])
    assert train["mfu"] == xla["mfu"] and "NOT counted" in train["flops_note"]
    assert _finite_positive(train["model_flops_per_step"]) and train["param_count"] > 0


@pytest.mark.slow
def test_blockwise_attention_agrees_with_the_reference(report):
    cases = report["sections"]["attention"]["cases"]
    for case in ("self_key_mask", "cross_text_pad"):
        fp32 = cases["float32"][case]
        for impl in ("xla", "blockwise"):
            row = fp32[impl]
            for key in ("out_rel_err", "grad_q_rel_err", "grad_k_rel_err", "grad_v_rel_err"):
                assert row[key] <= 1e-5, (case, impl, key, row[key])
            assert _finite_positive(row["fwd_ms"]) and _finite_positive(row["fwd_bwd_ms"])
        bf16 = cases["bfloat16"][case]["blockwise"]
        for key in ("out_rel_err", "grad_q_rel_err", "grad_k_rel_err", "grad_v_rel_err"):
            assert bf16[key] <= 5e-2, (case, key, bf16[key])  # bf16 inputs: rounding, not a bug
        for dtype in ("float32", "bfloat16"):
            rows = cases[dtype][case]
            assert rows["cudnn"] == {"skipped": "no GPU"}
            assert rows["pallas"] == {"runs_as": "blockwise"}  # a biased call never runs pallas
            assert rows["auto"] == {"runs_as": "xla"}  # CPU, small logits
