"""Test setup: CPU with two host devices, set before JAX is imported anywhere."""

import os

os.environ["JAX_PLATFORMS"] = "cpu"
_flags = os.environ.get("XLA_FLAGS", "")
if "xla_force_host_platform_device_count" not in _flags:
    _flags = (_flags + " --xla_force_host_platform_device_count=2").strip()
if "xla_backend_optimization_level" not in _flags:
    # the tests compile far more than they run (tiny models): LLVM at -O0 halves the compile
    # time of a tiny VAM step; subprocesses inherit it (train_helpers.subprocess_env)
    _flags += " --xla_backend_optimization_level=0"
os.environ["XLA_FLAGS"] = _flags
os.environ.setdefault("TF_CPP_MIN_LOG_LEVEL", "2")

import jax
import pytest

jax.config.update("jax_default_matmul_precision", "highest")

if jax.device_count() != 2:
    raise pytest.UsageError(
        f"tests need exactly 2 host devices, found {jax.device_count()} "
        f"(XLA_FLAGS={os.environ.get('XLA_FLAGS')!r}); was JAX imported before tests/conftest.py?"
    )


@pytest.fixture(scope="session")
def devices():
    return jax.devices()


# Files with the longest tests run first, so that with `pytest -n 2 --dist loadfile` the two
# workers finish together instead of one starting the end-to-end demo last.
_HEAVY_FIRST = (
    "tests/test_demo.py",
    "tests/train/test_checkpoint_resume.py",
    "tests/train/test_step.py",
    "tests/inference/test_rcs_signal.py",
    "tests/train/test_plan.py",
)


def pytest_collection_modifyitems(config, items):
    def rank(item):
        path = item.nodeid.split("::")[0]
        return _HEAVY_FIRST.index(path) if path in _HEAVY_FIRST else len(_HEAVY_FIRST)

    items.sort(key=rank)  # stable: order within each group is unchanged
