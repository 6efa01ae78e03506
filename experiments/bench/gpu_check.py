"""One GPU check of the real models: matmul peak, a 5 B-width Wan train step and its MFU, the
attention kernels, the VAM action-query latency and the Wan2.2 VAE's streaming encode rate.

It runs tau0_jax's own models (`tau0_jax.models.wan`, `action_dit`, `vam`, `vae`, the kernel
dispatcher `attention`) at their real configs, so what it times is what training and
deployment run. Run it from the repository root of a plain copy of the working tree (it puts
that root on sys.path itself; nothing needs installing but the packages below):

    python experiments/bench/gpu_check.py --out gpu_check.json             # ~4 min on one H100
    python experiments/bench/gpu_check.py --sections matmul_peak,attention  # a subset
    JAX_PLATFORMS=cpu python experiments/bench/gpu_check.py --tiny         # CPU smoke run, ~1 min

Packages: jax (with its CUDA plugin), optax, numpy and what tau0_jax.models imports, which is
jax, flax, numpy and einops alone (tests/models/test_import_surface.py keeps it so). A
machine without flax can take it as a wheel carried with the tree: here
`pip download flax==<the version in requirements.lock> --no-deps -d wheels/`, there
`pip install --no-deps wheels/*.whl` (flax.linen also imports msgpack, PyYAML and rich; carry
those the same way where they are missing). The script names what is missing and stops.

It writes one JSON (`--out`) and prints a short summary. Every section is guarded: a failure
is recorded as {"error": ...} and the other sections still run. Every section has a
wall-time budget (`--budget-s`): timing loops stop early and later variants are skipped
once it is spent (a compilation in flight is never interrupted). Times are medians of
several calls after one warm-up call (the warm-up, which includes compilation, is
`first_call_s`). Weights are random (the models' own initialisation at the real sizes);
every number is recorded beside its sizes.

Sections and what their numbers mean:

matmul_peak   measured bf16 n×n @ n×n matmul FLOP/s (2n³ per call): the denominator of every
              MFU here. `nominal_peak_flops` is the vendor's dense bf16 figure where known.
train_step    forward + backward + optax AdamW update of `wan.forward` with `--layers`
              Wan2.2-TI2V-5B blocks (WanConfig.ti2v_5b: dim 3072, 24 heads × 128, ffn 14336;
              the text embedding 4096 → 3072 of 512 text tokens; patch embedding and head)
              on `--batch` samples of 1,471 tokens (the pod's VAM sample: 6 latent frames ×
              240 canvas tokens + 31 action tokens, run here as one latent frame of 1 × 1,471
              tokens, so one flow time and one AdaLN group per sample). fp32 master weights,
              bf16 matmuls (dtype bfloat16), fp32 norms/softmax/residual stream, remat "full"
              (jax.checkpoint per block, nothing saved), lax.scan over the stacked blocks.
              `model_flops` is `wan.forward_flops` (matmuls only, 2·m·n·k each, attention QKᵀ
              and PV included) × 3 for forward + backward; the remat recomputation is NOT
              counted. MFU = model FLOP/s / measured matmul peak. One entry per attention
              kernel (`--train-attention`, WanConfig.attention).
attention     [B, N, H, Dh] attention through `tau0_jax.models.attention.attention` at
              N = 1,471 in two cases: self-attention with a per-sample key bias [B, 1, 1, N]
              (0 / MISSING_KEY_BIAS, a different masked span per sample) and
              cross-attention to text keys with Wan's one-pad-key bias [1, 1, 1, L+1] (0 for
              the L tokens, log(512 − L) for the pad key). One row per kernel of
              `attention.IMPLS`: `xla` (einsum, fp32 softmax), `blockwise` (online softmax,
              recomputing VJP), `cudnn` (jax.nn.dot_product_attention's cuDNN kernel; odd
              lengths with a bias padded to even), `pallas` (TPU only) and `auto`; a kernel
              the dispatcher runs as another (`pallas` with a bias, `auto`) says which
              (`runs_as`). Errors are against the `xla` kernel of the fp32-cast inputs at
              HIGHEST matmul precision: `*_max_abs_err` = max |x − ref|, `*_rel_err` =
              max |x − ref| / max |ref|, for the output and the gradients of Σ out·g (fixed
              random g) w.r.t. q, k, v. `fwd_ms`, `fwd_bwd_ms`: jitted forward, and forward
              + those gradients.
vam_query     one VAM action-only query at the paper's sizes (VAMConfig with the 5 B video
              branch and ActionConfig.tau0_0p5b): `vam.video_pass`, the 30-block video DiT
              over 1 clean context + 5 pure-noise future latent frames (6 × 240 = 1,440
              tokens, 3 views all present; text K/V cached once per task by `vam.text_cache`,
              `text_cache_ms`), producing each action block's cross-attention K/V, then 10
              Euler flow steps of `action_dit.forward_from_kv` (30 blocks of 14 heads × 64 =
              896, ffn 3584, 1 state + 30 action tokens, A = S = 37) for C candidates.
              `query_ms` = `video_pass_ms` + `action_steps_ms`, bf16 weights and matmuls.
              `paper_rtx5090_ms` holds the paper's RTX 5090 figures.
vae_encode    `vae.encode_stream` of the Wan2.2 VAE (VAEConfig.wan22: z 48, base 160,
              dim_mult [1, 2, 4, 4], 2 res blocks per stage, patch 2, causal 3D convs, temporal
              downsampling in stages 2 and 3, the mid attention block) in bf16, streaming: the
              first frame alone, then 4-frame chunks carrying each causal conv's cache.
              Timed: the steady-state 4-frame chunk (the first frame's call is not).
              `frames_per_s` = batch · 4 / median chunk time at 256×320; `shard_build`
              turns it into GPU-hours for 4.5–5.9 billion view-frames.
"""

from __future__ import annotations

import argparse
import dataclasses
import functools
import importlib.metadata
import json
import math
import platform
import re
import statistics
import sys
import time
import traceback
from collections.abc import Callable
from pathlib import Path
from typing import Any

REPO = Path(__file__).resolve().parents[2]
if str(REPO) not in sys.path:  # run as a script from a copy of the working tree, nothing installed
    sys.path.insert(0, str(REPO))


def locked_version(package: str) -> str:
    """`package`'s version in requirements.lock ("<version>" when the lock is not there)."""
    lock = REPO / "requirements.lock"
    text = lock.read_text() if lock.exists() else ""
    found = re.search(rf"^{re.escape(package)}==(\S+)", text, flags=re.MULTILINE | re.IGNORECASE)
    return found.group(1) if found else "<version>"


def missing_package(e: ModuleNotFoundError) -> str:
    """What to do when an import fails on a bare machine, naming the package."""
    name = (e.name or str(e)).split(".")[0]
    wheel = f"{name}=={locked_version(name)}"
    return (
        f"gpu_check needs the package {name!r} ({e}). Install it (pip install {wheel}), or, on a "
        f"machine without network, carry it as a wheel with the working tree: here "
        f"`pip download {wheel} --no-deps -d wheels/`, there `pip install --no-deps wheels/*.whl`. "
        "The script needs jax, optax, numpy, and flax and einops for tau0_jax.models "
        "(flax.linen also imports msgpack, PyYAML and rich)."
    )


try:
    import jax
    import jax.numpy as jnp
    import numpy as np
    import optax

    # from this repository: found through the sys.path entry set above
    from tau0_jax.configs import ActionConfig, VAEConfig, VAMConfig, WanConfig
    from tau0_jax.models import action_dit, attention, params, vae, vam, wan
except ModuleNotFoundError as e:
    raise SystemExit(missing_package(e)) from e

F32 = jnp.float32
COMPUTE = "bfloat16"  # matmul dtype of every model here; norms, softmax, residuals stay fp32

# Vendor dense bf16 peaks (no sparsity), matched against device_kind in this order.
NOMINAL_BF16_FLOPS = (("H100 PCIe", 756e12), ("H100", 989e12), ("H200", 989e12), ("A100", 312e12))
PAPER_RTX5090_MS = (220, 180, 140)  # τ0-WM paper, VAM action-query latency on an RTX 5090
SHARD_VIEW_FRAMES = (4.5e9, 5.9e9)  # view-frames the pretraining shards encode (low, high estimate)


# ----------------------------------------------------------------------------------------
# Sizes: the real configs and a tiny CPU set
# ----------------------------------------------------------------------------------------


@dataclasses.dataclass(frozen=True)
class Plan:
    """Every size the sections use (FULL on a GPU, TINY for the CPU smoke run). The model
    widths are the models' own configs; each section sets their dtype, depth and kernel."""

    matmul_n: int = 8192
    repeats: int = 10
    wan: WanConfig = dataclasses.field(default_factory=WanConfig.ti2v_5b)
    action: ActionConfig = dataclasses.field(default_factory=ActionConfig.tau0_0p5b)
    vae: VAEConfig = dataclasses.field(default_factory=VAEConfig.wan22)
    grid_hw: tuple[int, int] = (8, 30)  # canvas tokens per latent frame: 3 views × (8 × 10)
    views: int = 3
    # train_step
    train_tokens: int = 1471
    train_text_tokens: int = 512
    train_batch: int = 2
    train_layers: int = 4
    train_attention: tuple[str, ...] = ("cudnn", "xla")
    # attention
    attn_batch: int = 2
    attn_tokens: int = 1471
    attn_text_tokens: int = 64  # real text tokens; + 1 pad key (Wan pads to wan.text_len)
    attn_dtypes: tuple[str, ...] = ("bfloat16",)
    block: int = 512  # blockwise attention's largest query and key tile
    # vam_query
    vam_layers: int = 30
    vam_frames: int = 6  # 1 context + 5 future latent frames
    vam_text_tokens: int = 64
    vam_candidates: tuple[int, ...] = (1, 8)
    vam_steps: int = 10
    vam_attention: str = "cudnn"
    # vae_encode
    vae_batch: int = 8  # view clips encoded together
    vae_height: int = 256
    vae_width: int = 320
    # seconds per section
    budgets: tuple[tuple[str, float], ...] = (
        ("matmul_peak", 20),
        ("train_step", 80),
        ("attention", 75),
        ("vam_query", 60),
        ("vae_encode", 40),
    )


FULL = Plan()
TINY = Plan(
    matmul_n=256,
    repeats=3,
    wan=WanConfig.tiny(),
    action=ActionConfig.tiny(),
    vae=VAEConfig.tiny(),
    grid_hw=(2, 6),
    train_tokens=37,
    train_text_tokens=8,
    train_layers=2,
    train_attention=("xla",),
    attn_tokens=37,
    attn_text_tokens=8,
    attn_dtypes=("float32", "bfloat16"),
    block=16,
    vam_layers=2,
    vam_frames=2,
    vam_text_tokens=8,
    vam_candidates=(2,),
    vam_attention="xla",
    vae_batch=1,
    vae_height=32,
    vae_width=32,
    budgets=tuple((name, 300.0) for name, _ in FULL.budgets),  # a safety net only: tiny runs everything
)

SECTIONS = ("matmul_peak", "train_step", "attention", "vam_query", "vae_encode")


# ----------------------------------------------------------------------------------------
# Timing and budgets
# ----------------------------------------------------------------------------------------


class Budget:
    """A section's wall-time budget, checked between calls (compilation is never cut short)."""

    def __init__(self, seconds: float):
        self.seconds = seconds
        self.start = time.perf_counter()

    def elapsed(self) -> float:
        return time.perf_counter() - self.start

    def over(self) -> bool:
        return self.elapsed() > self.seconds

    def skipped(self) -> dict:
        return {"skipped": f"section budget of {self.seconds:g} s spent"}


def time_calls(fn: Callable[[], Any], budget: Budget, repeats: int) -> dict:
    """One warm-up call (compiles), then up to `repeats` timed calls (at least one) while the
    budget lasts. Times in ms; the result of the last call under "value"."""
    t0 = time.perf_counter()
    value = jax.block_until_ready(fn())
    first = time.perf_counter() - t0
    times: list[float] = []
    while len(times) < repeats and not (times and budget.over()):
        t = time.perf_counter()
        value = jax.block_until_ready(fn())
        times.append(time.perf_counter() - t)
    return {
        "median_ms": 1e3 * statistics.median(times),
        "min_ms": 1e3 * min(times),
        "runs": len(times),
        "first_call_s": round(first, 3),
        "value": value,
    }


def timing_record(t: dict) -> dict:
    return {k: (round(v, 4) if isinstance(v, float) else v) for k, v in t.items() if k != "value"}


def error_record(e: BaseException) -> dict:
    lines = traceback.format_exception(type(e), e, e.__traceback__)
    return {"error": f"{type(e).__name__}: {e}"[:2000], "traceback_tail": "".join(lines)[-3000:]}


HOST_INIT_MAX = 2**22  # param trees up to this many numbers are drawn on the host (the --tiny sizes)


def random_params(init_boxed: Callable, cfg: Any, seed: int) -> Any:
    """Random params of a model (`init_boxed` as `tau0_jax.models.params` takes it).

    At the real sizes: the model's own init, one jit-compiled call on the device. Up to
    HOST_INIT_MAX numbers: numpy draws of the same shapes and dtypes (XLA:CPU spends tens of
    seconds compiling a model's init, longer than the tiny run itself): kernels
    N(0, 1/fan_in), AdaLN `modulation` N(0, 1/dim), norm `scale`/`gamma` 1, biases 0."""
    shapes = params.abstract_params(init_boxed, cfg)
    if params.count(shapes) > HOST_INIT_MAX:
        return jax.jit(functools.partial(params.init_params, init_boxed, cfg))(jax.random.key(seed))
    rng = np.random.default_rng(seed)

    def draw(path, leaf):
        name, shape = str(getattr(path[-1], "key", path[-1])), leaf.shape
        if name == "kernel":  # dense [(L,) in, out] or conv [(kt,) kh, kw, in, out]
            fan_in = math.prod(shape[:-1]) if len(shape) >= 4 else shape[-2]
        elif name == "modulation":
            fan_in = shape[-1]
        else:
            return jnp.full(shape, 1.0 if name in ("scale", "gamma") else 0.0, leaf.dtype)
        return jnp.asarray(rng.standard_normal(shape, np.float32) / math.sqrt(fan_in), leaf.dtype)

    return jax.tree_util.tree_map_with_path(draw, shapes)


def text_keys(cfg: WanConfig, length: int) -> int:
    """Keys the cross-attention attends for `length` text tokens (`wan.text_context`)."""
    if length == cfg.text_len or cfg.text_pad == "full":
        return cfg.text_len
    return length + 1  # one pad key standing for text_len − length padded rows


# ----------------------------------------------------------------------------------------
# Section 1: matmul peak
# ----------------------------------------------------------------------------------------


def nominal_peak(device_kind: str) -> float | None:
    for name, flops in NOMINAL_BF16_FLOPS:
        if name.lower() in device_kind.lower():
            return flops
    return None


def section_matmul_peak(plan: Plan, budget: Budget, _results: dict) -> dict:
    n = plan.matmul_n
    ka, kb = jax.random.split(jax.random.key(0))
    a = jax.random.normal(ka, (n, n), COMPUTE)
    b = jax.random.normal(kb, (n, n), COMPUTE)
    mm = jax.jit(jnp.matmul)
    t = time_calls(lambda: mm(a, b), budget, 2 * plan.repeats)
    flops = 2.0 * n**3
    kind = jax.devices()[0].device_kind
    return {
        "sizes": {"m": n, "n": n, "k": n, "dtype": "bfloat16"},
        "device_kind": kind,
        "flops_per_call": flops,
        **timing_record(t),
        "peak_flops": flops / (t["median_ms"] / 1e3),
        "nominal_peak_flops": nominal_peak(kind),
    }


# ----------------------------------------------------------------------------------------
# Section 2: train step
# ----------------------------------------------------------------------------------------


def train_config(plan: Plan, impl: str) -> WanConfig:
    """The 5 B widths at `train_layers` blocks: fp32 master weights, bf16 matmuls, full remat."""
    return dataclasses.replace(
        plan.wan,
        num_layers=plan.train_layers,
        dtype=COMPUTE,
        param_dtype="float32",
        attention=impl,
        remat="full",
        remat_group=1,
    )


def train_batch(plan: Plan) -> dict:
    """`train_batch` samples of one latent frame of 1 × train_tokens tokens (patch (1, 2, 2)),
    one flow time each, `train_text_tokens` text tokens and a velocity target."""
    s, n, bsz = plan.wan, plan.train_tokens, plan.train_batch
    _, ph, pw = s.patch_size
    rng = np.random.default_rng(0)
    shape = (bsz, 1, ph, pw * n, s.in_channels)
    return {
        "latents": jnp.asarray(rng.standard_normal(shape), F32),
        "u": jnp.asarray(rng.uniform(size=(bsz, 1)), F32),
        "text": jnp.asarray(rng.standard_normal((bsz, plan.train_text_tokens, s.text_dim)), F32),
        "target": jnp.asarray(rng.standard_normal(shape), F32),
    }


def flow_loss(cfg: WanConfig, p: dict, batch: dict):
    """Mean squared error of `wan.forward`'s velocity against the target."""
    v = wan.forward(cfg, p, batch["latents"], batch["u"], batch["text"])
    return jnp.mean(jnp.square(v - batch["target"]))


def time_train_steps(jitted, p, opt_state, batch, budget: Budget, repeats: int) -> dict:
    """time_calls of `jitted(params, opt_state, batch) -> (params, opt_state, loss)`, each call
    continuing from the previous one's (donated) state; "value" is the last loss."""
    state = [p, opt_state]

    def call():
        state[0], state[1], loss = jitted(state[0], state[1], batch)
        return loss

    return time_calls(call, budget, repeats)


def section_train_step(plan: Plan, budget: Budget, results: dict) -> dict:
    s, n, lt, bsz, layers = plan.wan, plan.train_tokens, plan.train_text_tokens, plan.train_batch, plan.train_layers
    batch = train_batch(plan)
    optimizer = optax.adamw(1e-4, weight_decay=0.01)
    keys = text_keys(s, lt)
    model_flops = 3.0 * wan.forward_flops(train_config(plan, "xla"), n, keys, batch=bsz)
    peak = results.get("matmul_peak", {}).get("peak_flops")
    nominal = results.get("matmul_peak", {}).get("nominal_peak_flops")
    out: dict[str, Any] = {
        "sizes": {
            "layers": layers,
            "batch": bsz,
            "tokens_per_sample": n,
            "text_tokens": lt,
            "text_keys": keys,
            "dim": s.dim,
            "heads": s.num_attention_heads,
            "head_dim": s.attention_head_dim,
            "ffn": s.ffn_dim,
            "text_dim": s.text_dim,
            "params": "fp32 master weights, bf16 matmuls; norms, softmax, residual stream fp32",
            "remat": "jax.checkpoint per block (remat full: nothing saved), lax.scan over stacked blocks",
            "optimizer": "optax.adamw(1e-4, weight_decay=0.01)",
        },
        "model_flops_per_step": model_flops,
        "flops_note": "wan.forward_flops: matmuls only (2·m·n·k; attention QKᵀ and PV included), "
        "forward × 3 for forward + backward; the remat recomputation of the forward is NOT counted",
        "mfu_denominator": "matmul_peak.peak_flops (measured in this run)",
    }

    def step(p, opt_state, batch, cfg):
        loss, grads = jax.value_and_grad(functools.partial(flow_loss, cfg))(p, batch)
        updates, opt_state = optimizer.update(grads, opt_state, p)
        return optax.apply_updates(p, updates), opt_state, loss

    variants: dict[str, Any] = {}
    for impl in plan.train_attention:
        if budget.over():
            variants[impl] = budget.skipped()
            continue
        try:
            cfg = train_config(plan, impl)
            p = random_params(wan.init_boxed, cfg, 0)  # fresh for each kernel: the steps donate them
            out["param_count"] = params.count(p)
            jitted = jax.jit(functools.partial(step, cfg=cfg), donate_argnums=(0, 1))
            t = time_train_steps(jitted, p, optimizer.init(p), batch, budget, plan.repeats)
            step_s = t["median_ms"] / 1e3
            rec = {**timing_record(t), "loss": float(t["value"]), "model_flops_per_s": model_flops / step_s}
            rec["mfu"] = model_flops / step_s / peak if peak else None
            rec["mfu_vs_nominal"] = model_flops / step_s / nominal if nominal else None
            variants[impl] = rec
        except Exception as e:  # noqa: BLE001 - one kernel failing (e.g. cuDNN refusing a shape) must not stop the others
            variants[impl] = error_record(e)
    out["by_attention"] = variants
    good = {k: v for k, v in variants.items() if v.get("mfu") is not None}
    if good:
        best = max(good, key=lambda k: good[k]["mfu"])
        out.update(best_attention=best, step_ms=good[best]["median_ms"], mfu=good[best]["mfu"])
    return out


# ----------------------------------------------------------------------------------------
# Section 3: attention kernels, agreement and speed
# ----------------------------------------------------------------------------------------


def _errors(x, ref) -> tuple[float, float]:
    x, ref = np.asarray(x, np.float64), np.asarray(ref, np.float64)
    err = float(np.max(np.abs(x - ref)))
    return err, err / max(float(np.max(np.abs(ref))), 1e-30)


def _kernel_cases(plan: Plan) -> dict:
    """The two bias patterns the models pass: (q, k, v, bias, g) in fp32, g the output cotangent."""
    b, n = plan.attn_batch, plan.attn_tokens
    h, dh = plan.wan.num_attention_heads, plan.wan.attention_head_dim
    lt = plan.attn_text_tokens
    rng = np.random.default_rng(1)
    rand = lambda *shape: jnp.asarray(rng.standard_normal(shape), F32)
    # per-sample masked key spans (a missing view): sample i masks a different third
    key_bias = np.zeros((b, 1, 1, n), np.float32)
    for i in range(b):
        start = (i * n) // 3 % n
        key_bias[i, ..., start : start + n // 3] = action_dit.MISSING_KEY_BIAS
    text_bias = np.zeros((1, 1, 1, lt + 1), np.float32)
    text_bias[..., lt] = math.log(plan.wan.text_len - lt)  # one pad key standing for text_len − L pad rows
    self_qkv = (rand(b, n, h, dh), rand(b, n, h, dh), rand(b, n, h, dh))
    cross_qkv = (rand(b, n, h, dh), rand(b, lt + 1, h, dh), rand(b, lt + 1, h, dh))
    return {
        "self_key_mask": (*self_qkv, jnp.asarray(key_bias), rand(b, n, h, dh)),
        "cross_text_pad": (*cross_qkv, jnp.asarray(text_bias), rand(b, n, h, dh)),
    }


def _kernel_fns(impl: str, block: int, bias, g):
    """(jitted forward, jitted gradients of Σ out·g w.r.t. q, k, v) of `attention.attention`
    with kernel `impl` and the case's bias."""

    def fn(q, k, v):
        return attention.attention(q, k, v, impl=impl, bias=bias, block_q=block, block_k=block)

    def grads(q, k, v):
        out, vjp = jax.vjp(fn, q, k, v)
        return vjp(g.astype(out.dtype))

    return jax.jit(fn), jax.jit(grads)


def _compare(fwd, grads, qkv, ref_out, ref_grads, budget: Budget, repeats: int) -> dict:
    """Errors against the reference and median times of one kernel on one case."""
    rec: dict[str, Any] = {}
    try:
        t = time_calls(lambda: fwd(*qkv), budget, repeats)
        rec["out_max_abs_err"], rec["out_rel_err"] = _errors(t["value"], ref_out)
        rec["fwd_ms"] = round(t["median_ms"], 4)
        rec["fwd_first_call_s"] = t["first_call_s"]
    except Exception as e:  # noqa: BLE001 - e.g. a shape or dtype cuDNN does not support
        return error_record(e)
    try:
        t = time_calls(lambda: grads(*qkv), budget, repeats)
        for which, gx, gr in zip("qkv", t["value"], ref_grads, strict=True):
            rec[f"grad_{which}_max_abs_err"], rec[f"grad_{which}_rel_err"] = _errors(gx, gr)
        rec["fwd_bwd_ms"] = round(t["median_ms"], 4)
        rec["fwd_bwd_first_call_s"] = t["first_call_s"]
    except Exception as e:  # noqa: BLE001 - the backward alone may be refused
        rec["fwd_bwd"] = error_record(e)
    return rec


def section_attention(plan: Plan, budget: Budget, _results: dict) -> dict:
    backend = jax.default_backend()
    out: dict[str, Any] = {
        "sizes": {
            "batch": plan.attn_batch,
            "tokens": plan.attn_tokens,
            "heads": plan.wan.num_attention_heads,
            "head_dim": plan.wan.attention_head_dim,
            "text_keys": plan.attn_text_tokens + 1,
            "blockwise_block": plan.block,
            "layout": "[B, N, H, Dh]",
        },
        "kernels": list(attention.IMPLS),
        "cases_note": "self_key_mask: Nq = Nk = tokens, key bias [B, 1, 1, N], 0 / MISSING_KEY_BIAS, a "
        "different third of the keys masked per sample; cross_text_pad: Nk = text tokens + 1 pad key, "
        "bias [1, 1, 1, Nk] = 0 / log(text_len − L)",
        "reference": "the xla kernel of the fp32-cast inputs, fp32 softmax, HIGHEST matmul precision",
        "error_definition": "max_abs = max |x − ref|; rel = max |x − ref| / max |ref|; grads of Σ out·g "
        "(fixed random g) w.r.t. q, k, v",
        "cases": {dtype: {} for dtype in plan.attn_dtypes},
    }
    for case, (q, k, v, bias, g) in _kernel_cases(plan).items():
        if budget.over():
            for dtype_name in plan.attn_dtypes:
                out["cases"][dtype_name][case] = budget.skipped()
            continue
        ref_fwd, ref_grads = _kernel_fns("xla", plan.block, bias, g)  # fp32: shared by every dtype
        with jax.default_matmul_precision("highest"):  # traced here, so compiled at full fp32 precision
            ref_out, ref_g = ref_fwd(q, k, v), ref_grads(q, k, v)
        for dtype_name in plan.attn_dtypes:
            dtype = jnp.dtype(dtype_name)
            qkv = tuple(x.astype(dtype) for x in (q, k, v))
            rows: dict[str, Any] = {"shapes": {"q": list(q.shape), "k": list(k.shape), "bias": list(bias.shape)}}
            for impl in attention.IMPLS:
                runs_as = attention.resolve(impl, dtype, nq=q.shape[1], nk=k.shape[1], has_bias=True)
                if runs_as != impl:
                    rows[impl] = {"runs_as": runs_as}
                elif impl == "cudnn" and backend != "gpu":
                    rows[impl] = {"skipped": "no GPU"}
                elif impl == "pallas" and backend != "tpu":
                    rows[impl] = {"skipped": "no TPU"}
                elif budget.over():
                    rows[impl] = budget.skipped()
                else:
                    fwd, grads = _kernel_fns(impl, plan.block, bias, g)
                    rows[impl] = _compare(fwd, grads, qkv, ref_out, ref_g, budget, plan.repeats)
            out["cases"][dtype_name][case] = rows
    return out


# ----------------------------------------------------------------------------------------
# Section 4: VAM action query
# ----------------------------------------------------------------------------------------


def vam_config(plan: Plan, impl: str) -> VAMConfig:
    """The deployment VAM: `vam_layers` video blocks and as many action blocks, bf16 weights."""
    bf16 = {"dtype": COMPUTE, "param_dtype": COMPUTE, "attention": impl}
    return VAMConfig(
        video=dataclasses.replace(plan.wan, num_layers=plan.vam_layers, **bf16),
        action=dataclasses.replace(plan.action, **bf16),
        n_context=1,
        future_frames=plan.vam_frames - 1,
    )


def section_vam_query(plan: Plan, budget: Budget, _results: dict) -> dict:
    """The query with `plan.vam_attention`; should that kernel fail, its error and the query
    with the xla kernel instead."""
    try:
        return vam_query(plan, budget, plan.vam_attention)
    except Exception as e:  # e.g. cuDNN refusing a shape: fall back to the xla kernel (re-raised for xla)
        if plan.vam_attention == "xla":
            raise
        return {**vam_query(plan, budget, "xla"), f"{plan.vam_attention}_error": error_record(e)}


def vam_query(plan: Plan, budget: Budget, impl: str) -> dict:
    cfg = vam_config(plan, impl)
    s, a, layers = cfg.video, cfg.action, cfg.video.num_layers
    hp, wp = plan.grid_hw
    nv, lt = plan.vam_frames * hp * wp, plan.vam_text_tokens
    p = random_params(vam.init_boxed, cfg, 1)
    rng = np.random.default_rng(3)
    b = 1
    _, ph, pw = s.patch_size
    latents = jnp.asarray(rng.standard_normal((b, plan.vam_frames, hp * ph, wp * pw, s.in_channels)), F32)
    u_z = jnp.asarray([[0.0] + [1.0] * (plan.vam_frames - 1)], F32)  # clean context, pure-noise future
    text = jnp.asarray(rng.standard_normal((b, lt, s.text_dim)), F32)
    view_mask = jnp.ones((b, plan.views), F32)  # every view present (key bias 0 on every video token)
    state = jnp.asarray(rng.standard_normal((b, a.state_dim)), F32)
    state_mask = jnp.ones((b, a.state_dim), F32)

    def video_kv(p, latents, text_kv):
        """The action-only query's video pass: every action block's cross-attention K/V."""
        return vam.video_pass(cfg, p, latents, u_z, text, view_mask=view_mask, text_kv=text_kv)[1]

    def sample(ap, kv: vam.ActionKV, noise):
        """`vam_steps` Euler steps a ← a + (u_next − u)·v̂ from u = 1 (noise) to 0."""
        us = jnp.linspace(1.0, 0.0, plan.vam_steps + 1)

        def step(actions, i):
            u_a = jnp.full(noise.shape[:2], us[i])
            v = action_dit.forward_from_kv(a, ap, (kv.k, kv.v), kv.key_bias, actions, u_a, state, state_mask)
            return actions + (us[i + 1] - us[i]) * v, None

        actions, _ = jax.lax.scan(step, noise, jnp.arange(plan.vam_steps))
        return actions

    keys = lt + 1  # the text plus one pad key (Wan's padding to text_len as one key)
    text_only = wan.forward_flops(s, 0, keys)  # per-block text K/V and the text embedding: cached
    video_flops = wan.forward_flops(s, nv, keys) - text_only + vam.action_kv_flops(cfg, nv)
    out: dict[str, Any] = {
        "sizes": {
            "video_layers": layers,
            "video_dim": s.dim,
            "video_tokens": nv,
            "latent_frames": f"{plan.vam_frames} (1 clean context + {plan.vam_frames - 1} pure noise)",
            "tokens_per_frame": hp * wp,
            "views": plan.views,
            "text_keys": f"{lt} tokens + 1 pad key (padding to {s.text_len})",
            "action_layers": layers,
            "action_dim": a.dim,
            "action_heads": a.num_attention_heads,
            "action_ffn": a.ffn_dim,
            "action_tokens": 1 + a.horizon,
            "flow_steps": plan.vam_steps,
            "batch": b,
            "attention": impl,
            "dtype": "bf16 weights and matmuls",
        },
        "video_params": params.count(p["video"]),
        "action_params": params.count(p["action"]),
        "paper_rtx5090_ms": list(PAPER_RTX5090_MS),
        "paper_note": "the τ0-WM paper's action-query latencies on an RTX 5090 (three settings)",
    }
    text_cache_fn = jax.jit(functools.partial(vam.text_cache, cfg))
    t = time_calls(lambda: text_cache_fn(p, text), budget, 1)
    out["text_cache_ms"] = round(t["median_ms"], 3)
    text_kv = t["value"]
    video_fn = jax.jit(video_kv)
    t = time_calls(lambda: video_fn(p, latents, text_kv), budget, plan.repeats)
    out["video_pass"] = {**timing_record(t), "matmul_flops": video_flops}
    out["video_pass_ms"] = round(t["median_ms"], 3)
    kv = t["value"]
    sample_fn = jax.jit(sample)
    queries: dict[str, Any] = {}
    for c in plan.vam_candidates:
        if budget.over():
            queries[str(c)] = budget.skipped()
            continue
        try:
            noise = jnp.asarray(rng.standard_normal((b, c, a.horizon, a.action_dim)), F32)
            t = time_calls(functools.partial(sample_fn, p["action"], kv, noise), budget, plan.repeats)
            rec = timing_record(t)
            rec["action_steps_ms"] = round(t["median_ms"], 3)
            rec["action_steps_matmul_flops"] = plan.vam_steps * vam.action_step_flops(cfg, nv, c)
            rec["query_ms"] = round(out["video_pass_ms"] + t["median_ms"], 3)
            rec["finite"] = bool(np.isfinite(np.asarray(t["value"])).all())
            queries[str(c)] = rec
        except Exception as e:  # noqa: BLE001 - one candidate count failing must not hide the others
            queries[str(c)] = error_record(e)
    out["by_candidates"] = queries
    return out


# ----------------------------------------------------------------------------------------
# Section 5: Wan2.2 VAE streaming encode
# ----------------------------------------------------------------------------------------


def section_vae_encode(plan: Plan, budget: Budget, _results: dict) -> dict:
    cfg = dataclasses.replace(plan.vae, dtype=COMPUTE)
    chunk_frames = cfg.temporal_compression
    p = random_params(vae.init_boxed, cfg, 4)
    rng = np.random.default_rng(4)
    frames = lambda t: jnp.asarray(rng.uniform(-1, 1, (plan.vae_batch, t, plan.vae_height, plan.vae_width, 3)), F32)
    stream = jax.jit(lambda p, state, x: vae.encode_stream(cfg, p, x, state))
    # The stream's state after a first frame: its structure from tracing the first segment
    # (nothing compiled), zeros as values (the cost of a chunk does not depend on them).
    _, cache_shapes = jax.eval_shape(lambda p, x: vae.encode_stream(cfg, p, x, None), p, frames(1))
    state = [jax.tree.map(lambda s: jnp.zeros(s.shape, s.dtype), cache_shapes)]
    chunk = frames(chunk_frames)

    def call():  # each timed call continues the stream from the previous one's cache
        out, state[0] = stream(p, state[0], chunk)
        return out

    t = time_calls(call, budget, plan.repeats)
    fps = chunk_frames * plan.vae_batch / (t["median_ms"] / 1e3)
    return {
        "sizes": {
            "batch": plan.vae_batch,
            "height": plan.vae_height,
            "width": plan.vae_width,
            "chunk_frames": chunk_frames,
            "base_dim": cfg.base_dim,
            "dim_mult": list(cfg.dim_mult),
            "z_dim": cfg.z_dim,
            "num_res_blocks": cfg.num_res_blocks,
            "temporal_down": list(cfg.temperal_downsample),
            "patch": cfg.patch_size,
            "attention": cfg.attention,
            "dtype": "bf16 convs, fp32 norms and softmax",
            "latent_shape_per_chunk": list(t["value"].shape),
        },
        "encoder_params": params.count(p["encoder"]) + params.count(p["quant_conv"]),
        "chunk": timing_record(t),
        "cache_mib": round(sum(x.size * x.dtype.itemsize for x in jax.tree.leaves(state[0])) / 2**20, 2),
        "frames_per_s": fps,
        "shard_build": {
            "view_frames": list(SHARD_VIEW_FRAMES),
            "gpu_hours": [round(n / fps / 3600, 1) for n in SHARD_VIEW_FRAMES],
            "note": "view-frames / frames_per_s, this GPU, encoder only (no decode, IO or labels)",
        },
    }


# ----------------------------------------------------------------------------------------
# Main
# ----------------------------------------------------------------------------------------

RUNNERS: dict[str, Callable[[Plan, Budget, dict], dict]] = {
    "matmul_peak": section_matmul_peak,
    "train_step": section_train_step,
    "attention": section_attention,
    "vam_query": section_vam_query,
    "vae_encode": section_vae_encode,
}


def environment() -> dict:
    dev = jax.devices()[0]
    versions = {}
    for pkg in ("jax", "jaxlib", "flax", "optax", "numpy", "einops"):
        try:
            versions[pkg] = importlib.metadata.version(pkg)
        except importlib.metadata.PackageNotFoundError:
            versions[pkg] = None
    try:
        platform_version = str(dev.client.platform_version)
    except Exception:  # noqa: BLE001 - an attribute that moves between jax versions; informative only
        platform_version = None
    return {
        "python": sys.version.split()[0],
        "host": platform.platform(),
        "versions": versions,
        "platform": dev.platform,
        "device_kind": dev.device_kind,
        "device_count": jax.device_count(),
        "platform_version": platform_version,
    }


def summary(report: dict) -> str:
    s = report["sections"]
    lines = [f"{report['env']['device_kind']} ({report['env']['platform']}), jax {report['env']['versions']['jax']}"]

    def fmt(name: str, ok: Callable[[dict], str]) -> None:
        sec = s.get(name)
        if sec is None:
            return
        try:
            text = f"error: {sec['error'][:200]}" if "error" in sec else ok(sec)
        except Exception as e:  # noqa: BLE001 - a partial section: say so rather than fail the summary
            text = f"(incomplete: {type(e).__name__}: {e})"
        lines.append(f"{name:12s} {text}")

    fmt("matmul_peak", lambda r: f"{r['peak_flops'] / 1e12:.1f} TFLOP/s (bf16 {r['sizes']['m']}^3)")

    def train(r):
        parts = []
        for impl, v in r["by_attention"].items():
            if "mfu" in v:
                mfu = f"{v['mfu']:.3f}" if v["mfu"] is not None else "n/a"
                parts.append(f"{impl} {v['median_ms']:.1f} ms/step MFU {mfu}")
            else:
                parts.append(f"{impl} {v.get('error', v.get('skipped', '?'))[:80]}")
        z = r["sizes"]
        return f"{z['layers']} layers x {z['batch']} x {z['tokens_per_sample']} tok: " + "; ".join(parts)

    fmt("train_step", train)

    def kernels(r):
        parts = []
        for dtype, cases in r["cases"].items():
            for case, rows in cases.items():
                for impl in attention.IMPLS:
                    x = rows.get(impl, {})
                    if "out_rel_err" in x:
                        bwd = f"{x['fwd_bwd_ms']:.2f}" if "fwd_bwd_ms" in x else "err"
                        parts.append(
                            f"{dtype[:4]}/{case}/{impl}: rel {x['out_rel_err']:.1e} "
                            f"(grad q {x.get('grad_q_rel_err', float('nan')):.1e}), {x['fwd_ms']:.2f}/{bwd} ms"
                        )
        return "\n             ".join(parts)

    fmt("attention", kernels)

    def vam_summary(r):
        q = "; ".join(
            f"C={c}: {x['query_ms']:.1f} ms" if "query_ms" in x else f"C={c}: {x.get('error', x.get('skipped'))}"
            for c, x in r["by_candidates"].items()
        )
        return f"video pass {r['video_pass_ms']:.1f} ms, query {q} (paper RTX 5090: {r['paper_rtx5090_ms']} ms)"

    fmt("vam_query", vam_summary)
    fmt(
        "vae_encode",
        lambda r: (
            f"{r['frames_per_s']:.1f} frames/s at {r['sizes']['height']}x{r['sizes']['width']}; "
            f"shards {r['shard_build']['gpu_hours']} GPU-h"
        ),
    )
    return "\n".join(lines)


def parse_args(argv: list[str] | None) -> argparse.Namespace:
    kernels = ",".join(attention.IMPLS)
    p = argparse.ArgumentParser(description="One GPU check of the real models (see the module docstring).")
    p.add_argument("--out", default="gpu_check.json", help="the JSON written")
    p.add_argument("--tiny", action="store_true", help="tiny sizes: the whole script on CPU in about a minute")
    p.add_argument("--sections", default=",".join(SECTIONS), help=f"comma-separated subset of {','.join(SECTIONS)}")
    p.add_argument("--budget-s", type=float, default=None, help="wall-time budget per section (default: per section)")
    p.add_argument("--batch", type=int, default=None, help="train_step samples (default 2)")
    p.add_argument("--layers", type=int, default=None, help="train_step Wan blocks (default 4)")
    p.add_argument("--train-attention", default=None, help=f"train_step kernels, comma-separated, of {kernels}")
    p.add_argument("--candidates", default=None, help="vam_query candidate counts, e.g. 1,8")
    p.add_argument("--steps", type=int, default=None, help="vam_query flow steps (default 10)")
    p.add_argument("--vam-attention", default=None, choices=attention.IMPLS, help="vam_query kernel")
    p.add_argument("--vae-batch", type=int, default=None, help="vae_encode view clips per call (default 8)")
    p.add_argument("--repeats", type=int, default=None, help="timed calls per measurement")
    return p.parse_args(argv)


def make_plan(args: argparse.Namespace) -> Plan:
    plan = TINY if args.tiny else FULL
    if not args.tiny and jax.devices()[0].platform != "gpu":
        plan = dataclasses.replace(plan, train_attention=("xla",), vam_attention="xla")  # cuDNN needs a GPU
    overrides: dict[str, Any] = {}
    if args.batch is not None:
        overrides["train_batch"] = args.batch
    if args.layers is not None:
        overrides["train_layers"] = args.layers
    if args.train_attention is not None:
        chosen = tuple(args.train_attention.split(","))
        unknown = sorted(set(chosen) - set(attention.IMPLS))
        if unknown:
            raise SystemExit(f"--train-attention: unknown kernels {unknown}; expected some of {list(attention.IMPLS)}")
        overrides["train_attention"] = chosen
    if args.candidates is not None:
        overrides["vam_candidates"] = tuple(int(c) for c in args.candidates.split(","))
    if args.steps is not None:
        overrides["vam_steps"] = args.steps
    if args.vam_attention is not None:
        overrides["vam_attention"] = args.vam_attention
    if args.vae_batch is not None:
        overrides["vae_batch"] = args.vae_batch
    if args.repeats is not None:
        overrides["repeats"] = args.repeats
    if args.budget_s is not None:
        overrides["budgets"] = tuple((name, args.budget_s) for name in SECTIONS)
    return dataclasses.replace(plan, **overrides)


def _json_safe(x: Any) -> Any:
    """numpy scalars to Python numbers, non-finite floats to strings (strict JSON)."""
    if isinstance(x, dict):
        return {str(k): _json_safe(v) for k, v in x.items()}
    if isinstance(x, (list, tuple)):
        return [_json_safe(v) for v in x]
    if isinstance(x, (np.floating, float)):
        return float(x) if math.isfinite(x) else str(x)
    if isinstance(x, np.integer):
        return int(x)
    return x


def main(argv: list[str] | None = None) -> dict:
    args = parse_args(argv)
    chosen = [s.strip() for s in args.sections.split(",") if s.strip()]
    unknown = sorted(set(chosen) - set(SECTIONS))
    if unknown:
        raise SystemExit(f"unknown sections {unknown}; expected a subset of {list(SECTIONS)}")
    plan = make_plan(args)
    budgets = dict(plan.budgets)
    report: dict[str, Any] = {
        "script": "experiments/bench/gpu_check.py",
        "mode": "tiny" if args.tiny else "full",
        "started": time.strftime("%Y-%m-%dT%H:%M:%S%z"),
        "env": environment(),
        "sections": {},
    }
    t0 = time.perf_counter()
    for name in SECTIONS:
        if name not in chosen:
            continue
        budget = Budget(budgets[name])
        try:
            result = RUNNERS[name](plan, budget, report["sections"])
        except Exception as e:  # noqa: BLE001 - a failed section is recorded; the others still run
            result = error_record(e)
        result["wall_s"] = round(budget.elapsed(), 2)
        result["budget_s"] = budget.seconds
        report["sections"][name] = result
        print(f"[gpu_check] {name}: {result['wall_s']} s{' (error)' if 'error' in result else ''}", flush=True)
    report["total_wall_s"] = round(time.perf_counter() - t0, 2)
    report = _json_safe(report)
    with open(args.out, "w") as f:
        json.dump(report, f, indent=1)
    print(summary(report))
    print(f"wrote {args.out} ({report['total_wall_s']} s)")
    return report


if __name__ == "__main__":
    main()
