"""Resumable stages, shared by the demo (`make demo`, records in `<out>/.demo/`) and the
benchmark experiments/eval_metaworld.py (records in `<out>/.bench/`).

A stage that finishes writes `<out>/<record_dir>/<stage>.json` (its seconds, what it made);
a rerun skips the stages whose record and outputs all exist, and redoes every stage after
one it redid (their inputs changed).
"""

from __future__ import annotations

import argparse
import dataclasses
import json
import os
import shutil
import sys
import time
from collections.abc import Callable
from pathlib import Path
from typing import Any


def cpu_environment(env: dict | None = None) -> dict:
    """`env` (default os.environ) with the 2-device CPU platform set, for this process or a child."""
    env = dict(os.environ if env is None else env)
    env["JAX_PLATFORMS"] = "cpu"
    flags = env.get("XLA_FLAGS", "")
    if "xla_force_host_platform_device_count" not in flags:
        env["XLA_FLAGS"] = (flags + " --xla_force_host_platform_device_count=2").strip()
    return env


class Context:
    """The run directory, the sizes and the child environment every stage of a run uses."""

    def __init__(self, out: Path, sizes: Any):
        self.out, self.sizes = out, sizes
        self.env = cpu_environment()
        # No persistent XLA cache for the JAX children: a resumed `tau0 train` whose sharded step
        # came from the cache deadlocked in a CPU collective (all-reduce vs all-to-all) here.
        self.env.update(PYTHONUNBUFFERED="1")
        self.env.pop("JAX_COMPILATION_CACHE_DIR", None)
        self.stage = ""  # the current stage: its output goes to logs/<stage>[-<tag>].log
        self.info: dict[str, Any] = {}  # what the current stage records in its completion file

    def path(self, *parts: str) -> Path:
        return self.out.joinpath(*parts)

    @staticmethod
    def tau0() -> list[str]:
        """The `tau0` console script next to this interpreter (what a user types), else `-m`."""
        script = Path(sys.executable).with_name("tau0")
        return [str(script)] if script.exists() else [sys.executable, "-m", "tau0_jax.commands.cli"]


@dataclasses.dataclass(frozen=True)
class Stage:
    name: str
    what: str
    outputs: tuple[str, ...]  # paths under --out; all must exist for the stage to count as done
    run: Callable[[Any], None]  # given the runner object (it has .stage and .info)
    resumes: bool = False  # an unfinished run keeps its outputs (and continues them) unless forced


def record_path(out: Path, name: str, record_dir: str) -> Path:
    return out / record_dir / f"{name}.json"


def read_records(out: Path, names: tuple[str, ...], record_dir: str) -> dict[str, dict]:
    """Completion records of the stages done so far (name -> record), in stage order."""
    records = {}
    for name in names:
        f = record_path(out, name, record_dir)
        if f.exists():
            records[name] = json.loads(f.read_text())
    return records


def is_done(out: Path, stage: Stage, record_dir: str) -> bool:
    return record_path(out, stage.name, record_dir).exists() and all((out / o).exists() for o in stage.outputs)


def remove(path: Path) -> None:
    if path.is_dir():
        shutil.rmtree(path)
    elif path.exists():
        path.unlink()


def run_stages(
    out: Path,
    sizes: Any,
    stages: tuple[Stage, ...],
    runner: Callable[[Path, Any], Any],
    *,
    record_dir: str,
    label: str,
    program: str,
    name_width: int,
    force: bool = False,
    only: tuple[str, ...] = (),
    seconds_digits: int | None = None,
) -> dict[str, dict]:
    """Run the stages not done yet (all of `only`'s with `force`), each given `runner(out, sizes)`;
    `label` prefixes the progress lines, `program` the errors. Returns every done stage's record."""
    out.mkdir(parents=True, exist_ok=True)
    sizes_file = out / record_dir / "sizes.json"
    if sizes_file.exists() and json.loads(sizes_file.read_text())["name"] != sizes.name and not force:
        old = json.loads(sizes_file.read_text())["name"]
        raise SystemExit(f"{program}: {out} holds a {old!r} run, this is {sizes.name!r}: --force or another --out")
    sizes_file.parent.mkdir(parents=True, exist_ok=True)
    sizes_file.write_text(json.dumps(dataclasses.asdict(sizes)))
    (out / "logs").mkdir(exist_ok=True)
    run = runner(out, sizes)
    redo_rest = force
    digits = len(str(len(stages)))
    for i, stage in enumerate(stages, 1):
        head = f"[{label} {i:>{digits}}/{len(stages)}] {stage.name:<{name_width}} {stage.what}"
        if only and stage.name not in only:
            continue
        record = record_path(out, stage.name, record_dir)
        if not redo_rest and is_done(out, stage, record_dir):
            print(f"{head}: done before, reused ({record.relative_to(out)})", flush=True)
            continue
        clean = redo_rest or not stage.resumes  # inputs changed, or nothing to continue
        redo_rest = True  # a redone stage invalidates every later one
        print(head + ("" if clean else " (continuing what an earlier run left)"), flush=True)
        remove(record)
        if clean:
            for o in stage.outputs:
                remove(out / o)
            for old_log in [out / "logs" / f"{stage.name}.log", *(out / "logs").glob(f"{stage.name}-*.log")]:
                remove(old_log)
        run.stage, run.info = stage.name, {}
        t0 = time.perf_counter()
        stage.run(run)
        seconds = time.perf_counter() - t0
        done = {
            "stage": stage.name,
            "what": stage.what,
            "seconds": seconds if seconds_digits is None else round(seconds, seconds_digits),
            "sizes": sizes.name,
            "finished": time.strftime("%Y-%m-%dT%H:%M:%SZ", time.gmtime()),
            **run.info,
        }
        record.write_text(json.dumps(done, indent=1))
        print(f"[{label}] {stage.name} done in {seconds:.1f} s", flush=True)
    return read_records(out, tuple(s.name for s in stages), record_dir)


def parse_command_line(
    parser: argparse.ArgumentParser, argv: list[str] | None, sizes: dict[str, Any], quick: Any, full: Any
) -> tuple[argparse.Namespace, Path, Any]:
    """Set the CPU environment (before anything imports JAX), parse argv; returns the arguments,
    --out made absolute and the sizes (--sizes NAME, else --quick's, else the full ones)."""
    os.environ.update(cpu_environment())
    args = parser.parse_args(argv)
    chosen = sizes[args.sizes] if args.sizes else (quick if args.quick else full)
    return args, Path(args.out).absolute(), chosen


def parse_only(text: str, names: tuple[str, ...], program: str) -> tuple[str, ...]:
    """The comma-separated stage names of --only / --stages; SystemExit on an unknown one."""
    only = tuple(x for x in text.split(",") if x)
    unknown = [x for x in only if x not in names]
    if unknown:
        raise SystemExit(f"{program}: unknown stages {unknown}; stages: {', '.join(names)}")
    return only
