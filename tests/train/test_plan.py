"""`tau0 plan`: AOT compile on N simulated devices, per-device memory that matches the shards."""

import os
import re

import pytest

from train_helpers import REPO, subprocess_env, tau0

PEAK = re.compile(r"^per-device peak memory: ([0-9.e+-]+) GiB$", re.M)


def _plan(experiment: str, devices: int, *overrides: str, timeout: int = 120) -> str:
    args = ["plan", "--config", os.path.join(REPO, "experiments", experiment), "--devices", str(devices)]
    for o in overrides:
        args += ["--set", o]
    p = tau0(args, env=subprocess_env(2))  # fewer devices than asked: the command spawns its own process
    out, _ = p.communicate(timeout=timeout)
    assert p.returncode == 0, out
    return out


def test_plan_mlp_on_4_simulated_devices():
    out = _plan("mlp_tiny.py", 4, "model.hidden=64", "train.global_batch=16")
    assert "mesh: {'data': 1, 'fsdp': 4, 'tensor': 1} (4 devices)" in out
    # w1 [16, 64] and w2 [64, 16] split 4 ways over fsdp, b1 [64] replicated: (256+256+64) fp32 values
    assert "parameters per device:        0.002197 MiB" in out, out
    assert "optimizer state per device:   0.004402 MiB" in out, out  # Adam mu+nu + 2 int32 counts
    assert out.strip().splitlines()[-1].startswith("per-device peak memory:")
    assert float(PEAK.search(out).group(1)) > 0


def test_plan_help_says_cpu_figure_is_an_estimate():
    p = tau0(["plan", "--help"], env=subprocess_env(1))
    out, _ = p.communicate(timeout=60)
    assert p.returncode == 0 and "estimate of what a TPU/GPU compile" in out.replace("\n", " ")
