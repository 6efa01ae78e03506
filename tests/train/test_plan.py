"""`tau0 plan`: AOT compile on N simulated devices, per-device memory that matches the shards."""

import os
import re

import pytest
from train_helpers import REPO, subprocess_env, tau0

PEAK = re.compile(r"^per-device peak memory: ([0-9.e+-]+) GiB$", re.MULTILINE)


def _plan(experiment: str, devices: int, *overrides: str, timeout: int = 120, split: bool = True) -> str:
    args = ["plan", "--config", os.path.join(REPO, "experiments", experiment), "--devices", str(devices)]
    args += [] if split else ["--no-split"]
    for o in overrides:
        args += ["--set", o]
    p = tau0(args, env=subprocess_env(2))  # fewer devices than asked: the command spawns its own process
    out, _ = p.communicate(timeout=timeout)
    assert p.returncode == 0, out
    return out


def number(pattern: str | re.Pattern, out: str) -> float:
    """The number the first group of `pattern` captures in the output."""
    m = re.search(pattern, out)
    assert m, out
    return float(m.group(1))


def test_plan_mlp_on_4_simulated_devices():
    out = _plan("mlp_tiny.py", 4, "model.hidden=64", "train.global_batch=16")
    assert "mesh: {'data': 1, 'fsdp': 4, 'tensor': 1} (4 devices)" in out
    # w1 [16, 64] and w2 [64, 16] split 4 ways over fsdp, b1 [64] replicated: (256+256+64) fp32 values
    assert "parameters per device:        0.002197 MiB" in out, out
    assert "optimizer state per device:   0.004402 MiB" in out, out  # Adam mu+nu + 2 int32 counts
    assert "memory split: skipped (MLPConfig has no video DiT layers to split)" in out
    assert number(PEAK, out) > 0


def test_plan_help_says_cpu_figure_is_an_estimate():
    p = tau0(["plan", "--help"], env=subprocess_env(1))
    out, _ = p.communicate(timeout=60)
    assert p.returncode == 0 and "estimate of what a TPU/GPU compile" in out.replace("\n", " ")


@pytest.mark.slow  # AOT compile of the 5.5 B train step for 64 simulated devices: minutes of CPU
def test_plan_vam_pretrain_5p5b_on_64_devices():
    # the headline compile only (the split's two more compiles are tested on vam_tiny)
    out = _plan("vam_pretrain_5p5b.py", 64, "train.micro_batches=48", timeout=3600, split=False)
    assert "mesh: {'data': 1, 'fsdp': 64, 'tensor': 1} (64 devices)" in out
    assert "per-device micro-batch 4 samples x 1471 tokens" in out  # 6 latent frames x 240 + 31 (paper Eq. 1)
    params = number(r"parameters per device: +([0-9.]+) GiB", out)
    # 5.5 B fp32 parameters split 64 ways ≈ 0.37 GiB (a few small replicated tables on top)
    assert 0.3 < params < 0.45, out
    assert number(PEAK, out) > 3 * params


def test_plan_splits_the_activation_memory_of_a_vam():
    out = _plan("vam_tiny.py", 2, timeout=600)
    assert "memory split of the activations/temporaries per device" in out
    split = re.search(r"peak memory by attention: xla ([0-9.e+-]+) (GiB|MiB), blockwise ([0-9.e+-]+) (GiB|MiB)", out)
    assert split, out
    stored = re.search(r"stored for the backward pass, 2 layers x ([0-9.e+-]+) MiB", out)
    assert stored and float(stored.group(1)) > 0, out
    headline = number(PEAK, out)
    assert headline > 0
