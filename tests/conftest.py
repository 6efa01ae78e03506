"""Test setup: CPU with two host devices, set before JAX is imported anywhere."""

import json
import os
import pathlib
import shutil
import sys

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

# One persistent compilation cache for the whole run, shared by both pytest workers and every
# subprocess the tests start (they inherit these variables): the tiny models' programs are
# compiled once per run instead of once per module and per `tau0 ...` subprocess. The
# controlling process creates an empty directory for its run inside the checkout
# (.test-cache/run-<pid>) before the workers start, and removes it at the end, so every run
# begins from 0 entries and two runs never share one; TAU0_TEST_KEEP_CACHE=1 uses
# .test-cache/kept across local runs instead. JAX skips programs that compile in under a
# second unless told otherwise, and takes a file lock around each read and write only when a
# size limit is set: the limit is what keeps two workers from reading a half-written entry.
REPO = pathlib.Path(__file__).resolve().parent.parent
sys.path.insert(0, str(REPO / "tests"))  # the shared test modules: numerics, tiny_models
CACHE_ROOT = REPO / ".test-cache"
_OWNS_CACHE = "JAX_COMPILATION_CACHE_DIR" not in os.environ  # a worker inherits its controller's
if _OWNS_CACHE:
    for old in CACHE_ROOT.glob("run-*"):  # left behind by runs that were killed
        if not pathlib.Path(f"/proc/{old.name.removeprefix('run-')}").exists():
            shutil.rmtree(old, ignore_errors=True)
    keep = os.environ.get("TAU0_TEST_KEEP_CACHE") == "1"
    _cache = CACHE_ROOT / ("kept" if keep else f"run-{os.getpid()}")
    if not keep:
        shutil.rmtree(_cache, ignore_errors=True)
    _cache.mkdir(parents=True, exist_ok=True)
    os.environ["JAX_COMPILATION_CACHE_DIR"] = str(_cache)
CACHE_DIR = pathlib.Path(os.environ["JAX_COMPILATION_CACHE_DIR"])
os.environ.setdefault("JAX_PERSISTENT_CACHE_MIN_COMPILE_TIME_SECS", "0")
os.environ.setdefault("JAX_PERSISTENT_CACHE_MIN_ENTRY_SIZE_BYTES", "0")
os.environ.setdefault("JAX_COMPILATION_CACHE_MAX_SIZE", str(16 << 30))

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


@pytest.fixture(scope="session")
def tiny_vam():
    """(VAMConfig.tiny(), non-zero parameters): tests/tiny_models.py."""
    import tiny_models

    return tiny_models.tiny_vam_model()


@pytest.fixture(scope="session")
def tiny_acvs(tiny_vam):
    """(the tiny ACVS with the tiny VAM's action dim, non-zero parameters)."""
    import tiny_models

    return tiny_models.tiny_acvs_model(tiny_vam[0])


# ----------------------------------------------------------------------------------------
# Scheduling over the two workers
# ----------------------------------------------------------------------------------------
# `make test` runs `pytest -n 2 --dist loadgroup --no-loadscope-reorder`: xdist hands whole
# groups to whichever worker is free, in collection order. Each file is one group (its module
# fixtures are built once), except the tests named in OWN_GROUP: long ones that mostly run
# their own processes, each a group of its own so that the other worker goes on with the rest
# of its file. Groups run longest first, by the durations recorded in tests/durations.json
# (a test not listed there counts 1 s), so the last groups to start are short and the two
# workers finish together. `TAU0_TEST_DURATIONS=write make test` records a run's durations.
DURATIONS_FILE = REPO / "tests" / "durations.json"
OWN_GROUP = (  # node id prefixes: each test they match is a group of its own
    "tests/test_demo.py::test_quick_demo_end_to_end",
    "tests/train/test_checkpoint_resume.py::test_vam_on_real_shards_kill_9",
    "tests/train/test_multiprocess.py::test_two_process_vam_on_the_grain_loader",
    "tests/train/test_plan.py::test_plan_splits_the_activation_memory",
    "tests/train/test_plan.py::test_plan_vam_pretrain_5p5b",
    "tests/train/test_step.py::test_fsdp_step_equals_unsharded",
)


def _group(nodeid: str) -> str:
    return nodeid if nodeid.startswith(OWN_GROUP) else nodeid.split("::")[0]


@pytest.hookimpl(tryfirst=True)  # before xdist reads the groups off the markers
def pytest_collection_modifyitems(config, items):
    known = json.loads(DURATIONS_FILE.read_text()) if DURATIONS_FILE.exists() else {}
    # `-m "not slow"` deselects after this hook: the slow tests' time must not rank their groups
    skips_slow = "not slow" in (config.option.markexpr or "")
    cost: dict[str, float] = {}
    for item in items:
        seconds = 0.0 if skips_slow and item.get_closest_marker("slow") else known.get(item.nodeid, 1.0)
        cost[_group(item.nodeid)] = cost.get(_group(item.nodeid), 0.0) + seconds
    first_seen = {g: i for i, g in reversed(list(enumerate(_group(it.nodeid) for it in items)))}
    items.sort(key=lambda it: (-cost[_group(it.nodeid)], first_seen[_group(it.nodeid)]))  # stable within a group
    for item in items:
        item.add_marker(pytest.mark.xdist_group(_group(item.nodeid)))


_durations: dict[str, float] = {}


def pytest_runtest_logreport(report):
    """The controller sees every test's setup, call and teardown reports (from both workers)."""
    nodeid = report.nodeid.split("@")[0] if "@" in report.nodeid.split("]")[-1] else report.nodeid
    _durations[nodeid] = _durations.get(nodeid, 0.0) + report.duration


def _write_durations() -> None:
    known = json.loads(DURATIONS_FILE.read_text()) if DURATIONS_FILE.exists() else {}
    known.update({k: round(v, 1) for k, v in _durations.items()})
    DURATIONS_FILE.write_text(json.dumps(dict(sorted(known.items())), indent=0) + "\n")


# ----------------------------------------------------------------------------------------
# The compilation cache's figures, printed at the end of the run
# ----------------------------------------------------------------------------------------

_CACHE_EVENTS = {"/jax/compilation_cache/cache_hits": "hits", "/jax/compilation_cache/cache_misses": "misses"}
_cache_counts = {"hits": 0, "misses": 0}


def _count_cache_event(event: str, **_) -> None:
    if event in _CACHE_EVENTS:
        _cache_counts[_CACHE_EVENTS[event]] += 1


jax.monitoring.register_event_listener(_count_cache_event)


def _stats_file() -> pathlib.Path:
    return CACHE_DIR / "stats" / f"{os.environ.get('PYTEST_XDIST_WORKER', 'main')}.json"


def pytest_sessionfinish(session):
    """Every pytest process (each worker, or the only one) records its in-process cache hits;
    the controlling one also the durations when asked to."""
    _stats_file().parent.mkdir(exist_ok=True)
    _stats_file().write_text(json.dumps(_cache_counts))
    if "PYTEST_XDIST_WORKER" not in os.environ and os.environ.get("TAU0_TEST_DURATIONS") == "write":
        _write_durations()


def pytest_terminal_summary(terminalreporter):
    if "PYTEST_XDIST_WORKER" in os.environ:
        return
    entries = list(CACHE_DIR.glob("*-cache"))
    counts = [json.loads(f.read_text()) for f in (CACHE_DIR / "stats").glob("*.json")]
    hits, misses = sum(c["hits"] for c in counts), sum(c["misses"] for c in counts)
    terminalreporter.write_line(
        f"JAX compilation cache {CACHE_DIR}: {len(entries)} entries "
        f"({sum(f.stat().st_size for f in entries) / 2**20:.0f} MiB); in the pytest processes "
        f"{hits} hits, {misses} misses (the subprocesses' hits are not counted)"
    )


def pytest_unconfigure(config):
    if _OWNS_CACHE and CACHE_DIR.name.startswith("run-") and "PYTEST_XDIST_WORKER" not in os.environ:
        shutil.rmtree(CACHE_DIR, ignore_errors=True)
