"""What tau0_jax.models may load, and a fresh interpreter to see what an import loads.

Shared by tests/models/test_import_surface.py (the models) and
tests/experiments/test_gpu_check.py (the GPU check that runs them on a bare machine).
"""

from __future__ import annotations

import json
import os
import subprocess
import sys
from pathlib import Path

REPO = Path(__file__).resolve().parent.parent
PROJECT = ("tau0_jax.base", "tau0_jax.configs", "tau0_jax.models")
# Packages the models must never load, directly or through the project modules they import
# (flax's own dependencies such as msgpack, yaml and rich are flax's business, not listed).
NOT_LOADED = (
    "optax",
    "orbax",
    "grain",
    "torch",
    "diffusers",
    "transformers",
    "safetensors",
    "array_record",
    "mcap",
    "av",
    "PIL",
    "cv2",
    "pyarrow",
    "pandas",
    "matplotlib",
    "mujoco",
    "metaworld",
    "gymnasium",
    "websockets",
    "tensorflow",
    "scipy",
)


def project_module_allowed(name: str) -> bool:
    """Whether the project module `name` is one the models may load: the package itself,
    base, configs or models."""
    return name == "tau0_jax" or any(name == p or name.startswith(p + ".") for p in PROJECT)


def run_fresh(code: str, *args: str) -> subprocess.CompletedProcess:
    """`code` in a new interpreter on CPU, from the repository root, this checkout's code
    first (PYTHONPATH is inherited)."""
    env = {**os.environ, "JAX_PLATFORMS": "cpu"}
    return subprocess.run(
        [sys.executable, "-c", code, *args], check=False, env=env, cwd=REPO, capture_output=True, text=True, timeout=300
    )


def loaded_after(statements: str) -> dict:
    """Run `statements` in a fresh interpreter; its last stdout line must be a JSON object,
    to which the sorted names of every loaded module are added under "modules"."""
    code = f"{statements}\nimport json as _j, sys as _s\nprint(_j.dumps({{**RESULT, 'modules': sorted(_s.modules)}}))\n"
    proc = run_fresh(code)
    assert proc.returncode == 0, proc.stderr[-3000:]
    return json.loads(proc.stdout.strip().splitlines()[-1])
