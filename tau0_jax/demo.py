"""`make demo`: the whole job end to end on the 2-device CPU mesh, through the real CLIs.

    python -m tau0_jax.demo [--out runs/demo] [--quick] [--force] [--only STAGE[,STAGE]] [--list]

Stages (the table `STAGES` below; each is one or two subprocesses, printed live):

    corpus        python -m data_pipeline synthetic     SYNTHETIC MCAP (ROS 2 + Foxglove) + MP4 logs
    ingest        python -m data_pipeline ingest        raw logs -> episode files
    shards        python -m data_pipeline build         tiny Wan VAE + hash text -> ArrayRecord shards
    train         tau0 train, side by side:             experiments/vam_tiny_demo.py (SIGTERM half-way,
                                                        then resumed) + experiments/acvs_tiny_demo.py
    score-input   python -m tau0_jax.demo --step ...    held-out windows + candidates (inference.score)
    score         tau0 score                            RCS + ACVS value per candidate -> scores.parquet
    ttc           python -m tau0_jax.demo --step ...    select_action (RCS -> γ -> ACVS -> LAR)
    export        tau0 export-torch                     PyTorch exports of both models
    export-check  python -m tau0_jax.demo --step ...    PyTorch vs JAX on held-out inputs
    report        python -m tau0_jax.demo --step ...    REPORT.md + PNG plots (tau0_jax.report)

Re-running reuses what is done: a stage is skipped when its completion record
(`<out>/.demo/<stage>.json`) and its outputs exist; `--force` redoes the stages that run
(their outputs are removed first), and once a stage is redone every later stage is redone
too. `--only a,b` runs just those stages (skipping the done ones unless --force).
`--quick` is the reduced demo the CI test runs (fewer episodes and steps, same stages).
Measured on the shared 2-core machine: full 4.7 min (load average ~4) to 6.8 min (~8).

Every subprocess runs on CPU with 2 host devices (JAX_PLATFORMS / XLA_FLAGS are set
before JAX is imported, here and in the children). Stage output goes to the terminal as it
happens and to `<out>/logs/<stage>.log`.
"""

from __future__ import annotations

import argparse
import dataclasses
import json
import os
import re
import shutil
import signal
import subprocess
import sys
import time
from pathlib import Path
from typing import Callable


def cpu_environment(env: dict | None = None) -> dict:
    """`env` (default os.environ) with the 2-device CPU platform set, for this process or a child."""
    env = dict(os.environ if env is None else env)
    env["JAX_PLATFORMS"] = "cpu"
    flags = env.get("XLA_FLAGS", "")
    if "xla_force_host_platform_device_count" not in flags:
        env["XLA_FLAGS"] = (flags + " --xla_force_host_platform_device_count=2").strip()
    return env


# ----------------------------------------------------------------------------------------
# Sizes: the full demo and the reduced one (--quick, the CI test)
# ----------------------------------------------------------------------------------------


@dataclasses.dataclass(frozen=True)
class Sizes:
    name: str
    train_corpus: tuple[int, int, int, int]  # robot, failure, umi, ego episodes
    heldout_corpus: tuple[int, int, int, int]
    vam_steps: int
    acvs_steps: int
    checkpoint_every: int
    score_contexts: int  # held-out windows in scores.parquet
    sampled: int  # VAM-sampled candidates per scored context (plus 1 logged + `perturbed`)
    perturbed: int
    ttc_candidates: int  # N proposals per select_action decision (one decision per scored context)


FULL = Sizes("full", (8, 4, 2, 2), (3, 2, 0, 0), vam_steps=300, acvs_steps=300, checkpoint_every=50,
             score_contexts=16, sampled=3, perturbed=2, ttc_candidates=4)
QUICK = Sizes("quick", (4, 2, 1, 1), (2, 1, 0, 0), vam_steps=80, acvs_steps=80, checkpoint_every=20,
              score_contexts=8, sampled=2, perturbed=2, ttc_candidates=4)
SIZES = {s.name: s for s in (FULL, QUICK)}


# ----------------------------------------------------------------------------------------
# Running one stage's commands
# ----------------------------------------------------------------------------------------


class Demo:
    """The run directory, the sizes and the subprocess runner that every stage uses."""

    def __init__(self, out: Path, sizes: Sizes):
        self.out, self.sizes = out, sizes
        self.env = cpu_environment()
        # No persistent XLA cache for the JAX children: a resumed `tau0 train` whose sharded step
        # came from the cache deadlocked in a CPU collective (all-reduce vs all-to-all) here.
        self.env.update(PYTHONUNBUFFERED="1")
        self.env.pop("JAX_COMPILATION_CACHE_DIR", None)
        repo = str(Path(__file__).resolve().parent.parent)  # experiments/ and the package, from any cwd
        self.env["PYTHONPATH"] = os.pathsep.join(p for p in (repo, self.env.get("PYTHONPATH")) if p)
        self.repo = Path(repo)
        self.stage = ""  # the current stage: its output goes to logs/<stage>[-<tag>].log
        self.info: dict = {}  # what the current stage records in its completion file

    def path(self, *parts: str) -> Path:
        return self.out.joinpath(*parts)

    @staticmethod
    def tau0() -> list[str]:
        """The `tau0` console script next to this interpreter (what a user types), else `-m`."""
        script = Path(sys.executable).with_name("tau0")
        return [str(script)] if script.exists() else [sys.executable, "-m", "tau0_jax.cli"]

    def python(self, *args: str) -> list[str]:
        return [sys.executable, *args]

    def step(self, name: str) -> list[str]:
        """A demo step with no CLI of its own, in a fresh interpreter like the others."""
        return [sys.executable, "-m", "tau0_jax.demo", "--step", name, "--out", str(self.out),
                "--sizes", self.sizes.name]

    def sh(self, argv: list[str], *, tag: str = "",
           on_line: Callable[[str, subprocess.Popen], None] | None = None) -> list[str]:
        """Run argv, streaming its output live (prefixed, with `tag` when commands run side by
        side) and into the stage's log; returns its lines. Raises SystemExit naming the command
        and its log when it fails."""
        shown = " ".join(_short(a, self.repo) for a in argv)
        prefix = f"  {tag}| " if tag else "  | "
        print(f"  {tag}$ {shown}", flush=True)
        log_path = self.out / "logs" / f"{self.stage}{'-' + tag if tag else ''}.log"
        lines = []
        with open(log_path, "a") as log:
            log.write(f"$ {shown}\n")
            proc = subprocess.Popen(argv, cwd=self.repo, env=self.env, stdout=subprocess.PIPE,
                                    stderr=subprocess.STDOUT, text=True, bufsize=1)
            for line in proc.stdout:
                line = line.rstrip("\n")
                lines.append(line)
                log.write(line + "\n")
                print(prefix + line.split("\r")[-1], flush=True)
                if on_line is not None:
                    on_line(line, proc)
            rc = proc.wait()
        if rc != 0:
            raise SystemExit(f"demo: command failed with exit code {rc}: {shown}\n"
                             f"  (full output: {_short(str(log_path), self.repo)})")
        return lines


def _short(text: str, repo: Path) -> str:
    text = str(text).replace(str(repo) + os.sep, "")
    return text.replace(sys.executable, "python")


# ----------------------------------------------------------------------------------------
# The stages
# ----------------------------------------------------------------------------------------

SOURCES_ARGS = ("--robot", "--failure", "--umi", "--ego")


def _counts(counts: tuple[int, ...]) -> list[str]:
    return [x for flag, n in zip(SOURCES_ARGS, counts) for x in (flag, str(n))]


def stage_corpus(d: Demo) -> None:
    s = d.sizes
    d.sh(d.python("-m", "data_pipeline", "synthetic", "--out", str(d.path("raw", "train")), "--seed", "0",
                  *_counts(s.train_corpus)))
    # held-out episodes: other seeds (robot 100+, failure 1100+), never seen in training
    d.sh(d.python("-m", "data_pipeline", "synthetic", "--out", str(d.path("raw", "heldout")), "--seed", "100",
                  *_counts(s.heldout_corpus)))
    d.path("raw", "README.txt").write_text(
        "SYNTHETIC DEMO DATA (tau0_jax.demo): procedurally rendered table scenes with a scripted\n"
        "gripper policy (data_pipeline.synthetic). Not real robot data. MCAP logs in ROS 2 and\n"
        "Foxglove encodings (robot_ros2/, robot_foxglove/, failure/, umi/) and egocentric MP4s\n"
        "with JSON sidecars (ego/).\n")
    d.info["files"] = sorted(str(p.relative_to(d.out)) for p in d.path("raw").rglob("*") if p.is_file())


def stage_ingest(d: Demo) -> None:
    for split in ("train", "heldout"):
        d.sh(d.python("-m", "data_pipeline", "ingest", str(d.path("raw", split)), "--out",
                      str(d.path("episodes", split)), "--workers", "2", "--no-progress"))


def stage_shards(d: Demo) -> None:
    for split in ("train", "heldout"):
        d.sh(d.python("-m", "data_pipeline", "build", str(d.path("episodes", split)), "--out",
                      str(d.path("shards", split)), "--encoder", "vae-tiny:0", "--text-encoder", "hash",
                      "--compile-cache", str(d.path("_xla_cache")), "--no-progress"))
        d.sh(d.python("-m", "data_pipeline", "inspect", str(d.path("shards", split))))


_STEP_LINE = re.compile(r"^step (\d+):")


def train_args(d: Demo, experiment: str, run: str, steps: int) -> list[str]:
    return d.tau0() + ["train", "--config", experiment, "--set", f"data.shard_dirs={d.path('shards', 'train')}",
                       "--set", f"train.run_dir={d.path(run)}", "--set", f"train.steps={steps}",
                       "--set", f"train.checkpoint_every={d.sizes.checkpoint_every}", "--set", "train.log_every=10",
                       "--set", "train.progress_bar=false"]


def train_with_interruption(d: Demo, experiment: str, run: str, steps: int) -> dict:
    """`tau0 train` once until half-way, where it gets SIGTERM (a preemption: it saves a
    checkpoint and exits), then the same command again: it must resume from that checkpoint
    and continue the step counter to `steps`. Returns what happened."""
    argv = train_args(d, experiment, run, steps)
    half = steps // 2
    sent = {}

    def preempt_half_way(line: str, proc: subprocess.Popen) -> None:
        m = _STEP_LINE.match(line)
        if m and int(m.group(1)) >= half and not sent:
            sent["at_step"] = int(m.group(1))
            print(f"  {run}>> sending SIGTERM (preemption) after step {m.group(1)}", flush=True)
            proc.send_signal(signal.SIGTERM)

    first = _summary(d.sh(argv, tag=run, on_line=preempt_half_way))
    if not first.get("preempted"):
        raise SystemExit(f"demo: {run}: the first run was not interrupted (it finished {first.get('step')} steps "
                         f"before SIGTERM arrived); rerun with --force")
    print(f"  {run}>> interrupted at step {first['step']} (checkpoint {first['checkpoint_step']}); resuming",
          flush=True)
    lines = d.sh(argv, tag=run)
    second = _summary(lines)
    resumed = [ln for ln in lines if ln.startswith("resumed from")]
    resumed_step = int(resumed[0].rstrip("/").split("/")[-1]) if resumed else None
    if resumed_step != first["checkpoint_step"] or second.get("step") != steps:
        raise SystemExit(f"demo: {run}: resume check failed: first run checkpointed step "
                         f"{first['checkpoint_step']}, second run says {resumed[:1]} and ended at {second.get('step')}")
    _check_metrics_steps(d, run, steps)
    print(f"  {run}>> resumed from step {resumed_step}, finished at step {second['step']}", flush=True)
    return {"sigterm_after_step": sent.get("at_step"), "interrupted_at_step": first["step"],
            "checkpoint_step": first["checkpoint_step"], "resumed_from_step": resumed_step,
            "final_step": second["step"], "final_metrics": second.get("metrics", {})}


def train_straight(d: Demo, experiment: str, run: str, steps: int) -> dict:
    summary = _summary(d.sh(train_args(d, experiment, run, steps), tag=run))
    _check_metrics_steps(d, run, steps)
    return {"final_step": summary["step"], "checkpoint_step": summary["checkpoint_step"],
            "final_metrics": summary.get("metrics", {})}


def _check_metrics_steps(d: Demo, run: str, steps: int) -> None:
    logged = [json.loads(x)["step"] for x in d.path(run, "metrics.jsonl").read_text().splitlines()]
    if logged != sorted(set(logged)) or logged[-1] != steps:
        raise SystemExit(f"demo: {run}/metrics.jsonl steps are not one increasing sequence ending at {steps}: {logged}")


def _summary(lines: list[str]) -> dict:
    for line in reversed(lines):
        if line.startswith("summary: "):
            return json.loads(line[len("summary: "):])
    raise SystemExit("demo: tau0 train printed no 'summary:' line")


def stage_train(d: Demo) -> None:
    """VAM (interrupted by SIGTERM half-way, then resumed) and ACVS, side by side: two
    processes on the two cores (XLA compiles each program on one thread)."""
    from concurrent.futures import ThreadPoolExecutor

    with ThreadPoolExecutor(2) as pool:
        vam = pool.submit(_timed, train_with_interruption, d, "experiments/vam_tiny_demo.py", "vam",
                          d.sizes.vam_steps)
        acvs = pool.submit(_timed, train_straight, d, "experiments/acvs_tiny_demo.py", "acvs", d.sizes.acvs_steps)
        d.info["vam"], d.info["acvs"] = vam.result(), acvs.result()
    d.info["resume"] = d.info["vam"]


def _timed(fn, *args) -> dict:
    t0 = time.perf_counter()
    out = fn(*args)
    return {**out, "seconds": time.perf_counter() - t0}


def stage_score_input(d: Demo) -> None:
    d.sh(d.step("score-input"))


def stage_score(d: Demo) -> None:
    d.sh(d.tau0() + ["score", "--checkpoint", str(d.path("vam")), "--acvs", str(d.path("acvs")),
                     "--input", str(d.path("score_input.array_record")), "--output", str(d.path("scores.parquet")),
                     "--K", "4", "--part-size", "8", "--batch-size", "4", "--no-progress"])


def stage_ttc(d: Demo) -> None:
    d.sh(d.step("ttc"))


def stage_export(d: Demo) -> None:
    for model in ("vam", "acvs"):
        d.sh(d.tau0() + ["export-torch", "--checkpoint", str(d.path(model)), "--out", str(d.path("torch", model)),
                         "--kind", model])


def stage_export_check(d: Demo) -> None:
    d.sh(d.step("export-check"))


def stage_report(d: Demo) -> None:
    d.sh(d.step("report"))


@dataclasses.dataclass(frozen=True)
class Stage:
    name: str
    what: str
    outputs: tuple[str, ...]  # paths under --out; all must exist for the stage to count as done
    run: Callable[[Demo], None]


STAGES = (
    Stage("corpus", "write the SYNTHETIC demo corpus (MCAP + MP4)", ("raw",), stage_corpus),
    Stage("ingest", "data_pipeline ingest -> episodes", ("episodes",), stage_ingest),
    Stage("shards", "data_pipeline build (tiny VAE) -> shards", ("shards",), stage_shards),
    Stage("train", "tau0 train: VAM (SIGTERM once, resumed) + ACVS", ("vam", "acvs"), stage_train),
    Stage("score-input", "held-out contexts + candidates", ("score_input.array_record", "score_input_futures.npz"),
          stage_score_input),
    Stage("score", "tau0 score (RCS + ACVS value)", ("scores.parquet",), stage_score),
    Stage("ttc", "select_action on held-out contexts", ("ttc.json", "ttc_rollouts.npz"), stage_ttc),
    Stage("export", "tau0 export-torch (VAM, ACVS)", ("torch",), stage_export),
    Stage("export-check", "PyTorch reproduces JAX", ("export_check.json",), stage_export_check),
    Stage("report", "REPORT.md + PNG plots", ("REPORT.md",), stage_report),
)
STAGE_NAMES = tuple(s.name for s in STAGES)


def record_path(out: Path, name: str) -> Path:
    return out / ".demo" / f"{name}.json"


def read_records(out: Path) -> dict[str, dict]:
    """Completion records of the stages done so far (name -> record), in stage order."""
    records = {}
    for name in STAGE_NAMES:
        f = record_path(out, name)
        if f.exists():
            records[name] = json.loads(f.read_text())
    return records


def is_done(out: Path, stage: Stage) -> bool:
    return record_path(out, stage.name).exists() and all((out / o).exists() for o in stage.outputs)


def _remove(path: Path) -> None:
    if path.is_dir():
        shutil.rmtree(path)
    elif path.exists():
        path.unlink()


def run_stages(out: Path, sizes: Sizes, *, force: bool = False, only: tuple[str, ...] = ()) -> dict[str, dict]:
    out.mkdir(parents=True, exist_ok=True)
    sizes_file = out / ".demo" / "sizes.json"
    if sizes_file.exists() and json.loads(sizes_file.read_text())["name"] != sizes.name and not force:
        old = json.loads(sizes_file.read_text())["name"]
        raise SystemExit(f"demo: {out} holds a {old!r} demo; this is a {sizes.name!r} one: use --force or another --out")
    sizes_file.parent.mkdir(parents=True, exist_ok=True)
    sizes_file.write_text(json.dumps(dataclasses.asdict(sizes)))
    (out / "logs").mkdir(exist_ok=True)
    demo = Demo(out, sizes)
    redo_rest = force
    t_all = time.perf_counter()
    for i, stage in enumerate(STAGES, 1):
        head = f"[demo {i:>2}/{len(STAGES)}] {stage.name:<13} {stage.what}"
        if only and stage.name not in only:
            continue
        if not redo_rest and is_done(out, stage):
            print(f"{head}: done before, reused ({record_path(out, stage.name).relative_to(out)})", flush=True)
            continue
        redo_rest = True  # a redone stage invalidates everything after it
        print(f"{head}", flush=True)
        _remove(record_path(out, stage.name))
        for o in stage.outputs:
            _remove(out / o)
        demo.info = {}
        t0 = time.perf_counter()
        demo.stage = stage.name
        for old_log in [out / "logs" / f"{stage.name}.log", *(out / "logs").glob(f"{stage.name}-*.log")]:
            _remove(old_log)
        stage.run(demo)
        seconds = time.perf_counter() - t0
        record = {"stage": stage.name, "what": stage.what, "seconds": seconds, "sizes": sizes.name,
                  "finished": time.strftime("%Y-%m-%dT%H:%M:%SZ", time.gmtime()), **demo.info}
        record_path(out, stage.name).write_text(json.dumps(record, indent=1))
        print(f"[demo] {stage.name} done in {seconds:.1f} s", flush=True)
    records = read_records(out)
    print(f"\n[demo] finished in {time.perf_counter() - t_all:.1f} s this run "
          f"({sum(r['seconds'] for r in records.values()):.1f} s of stage time in all)\n", flush=True)
    return records


def where_everything_is(out: Path) -> str:
    rows = [("synthetic raw logs", "raw/"), ("episodes", "episodes/"), ("shards (per source)", "shards/train/, shards/heldout/"),
            ("VAM run (checkpoints, metrics.jsonl, tensorboard)", "vam/"), ("ACVS run", "acvs/"),
            ("candidate scores", "scores.parquet/"), ("TTC decisions", "ttc.json"),
            ("PyTorch exports", "torch/vam/, torch/acvs/"), ("export check", "export_check.json"),
            ("report + plots", "REPORT.md, plots/"), ("stage logs", "logs/")]
    width = max(len(a) for a, _ in rows)
    return "\n".join(f"  {a:<{width}}  {out}/{b}" for a, b in rows)


# ----------------------------------------------------------------------------------------
# Command line
# ----------------------------------------------------------------------------------------


def build_parser() -> argparse.ArgumentParser:
    p = argparse.ArgumentParser(prog="python -m tau0_jax.demo", description=__doc__,
                                formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--out", default="runs/demo", help="run directory (default: runs/demo)")
    p.add_argument("--quick", action="store_true", help="the reduced demo (CI test): fewer episodes and steps")
    p.add_argument("--force", action="store_true",
                   help="redo the stages that run (all, or those of --only), removing their outputs first")
    p.add_argument("--only", default="", help=f"comma-separated stages to run (of {', '.join(STAGE_NAMES)})")
    p.add_argument("--list", action="store_true", help="list the stages and whether each is done, then exit")
    p.add_argument("--step", choices=("score-input", "ttc", "export-check", "report"), help=argparse.SUPPRESS)
    p.add_argument("--sizes", choices=sorted(SIZES), help=argparse.SUPPRESS)
    return p


def main(argv: list[str] | None = None) -> int:
    os.environ.update(cpu_environment())  # before anything imports JAX
    args = build_parser().parse_args(argv)
    out = Path(args.out).absolute()
    sizes = SIZES[args.sizes] if args.sizes else (QUICK if args.quick else FULL)
    if args.step:
        from tau0_jax import demo_steps

        demo_steps.run(args.step, out, sizes)
        return 0
    if args.list:
        for s in STAGES:
            print(f"{s.name:<13} {'done' if is_done(out, s) else '-':<5} {s.what}")
        return 0
    only = tuple(x for x in args.only.split(",") if x)
    unknown = [x for x in only if x not in STAGE_NAMES]
    if unknown:
        raise SystemExit(f"demo: unknown stages {unknown}; stages: {', '.join(STAGE_NAMES)}")
    print(f"tau0-jax demo ({sizes.name}) into {out} — SYNTHETIC data, 2 CPU devices", flush=True)
    run_stages(out, sizes, force=args.force, only=only)
    print("where everything is:\n" + where_everything_is(out), flush=True)
    if (out / "REPORT.md").exists():
        print(f"\nread the report: {out / 'REPORT.md'}", flush=True)
    return 0


if __name__ == "__main__":
    sys.exit(main())
