"""The demo's stages, each one or two subprocesses of the real CLIs, and the runner that
skips the stages already done (see tau0_jax.demo for the list)."""

from __future__ import annotations

import json
import os
import re
import signal
import subprocess
import sys
import time
from collections.abc import Callable
from concurrent.futures import ThreadPoolExecutor
from pathlib import Path

from tau0_jax.configs.cli import set_args
from tau0_jax.demo import stage_runner
from tau0_jax.demo.records import RECORD_DIR, STAGE_NAMES, Sizes
from tau0_jax.demo.stage_runner import Context, Stage

# ----------------------------------------------------------------------------------------
# Running one stage's commands
# ----------------------------------------------------------------------------------------


class Demo(Context):
    """The run directory, the sizes and the subprocess runner that every stage uses."""

    def __init__(self, out: Path, sizes: Sizes):
        super().__init__(out, sizes)
        self.cwd = Path.cwd()  # commands run where the demo was started; every path they get is absolute

    def python(self, *args: str) -> list[str]:
        return [sys.executable, *args]

    def step(self, name: str) -> list[str]:
        """A demo step with no CLI of its own, in a fresh interpreter like the others."""
        return [
            sys.executable,
            "-m",
            "tau0_jax.demo",
            "--step",
            name,
            "--out",
            str(self.out),
            "--sizes",
            self.sizes.name,
        ]

    def sh(
        self, argv: list[str], *, tag: str = "", on_line: Callable[[str, subprocess.Popen], None] | None = None
    ) -> list[str]:
        """Run argv, streaming its output live (prefixed, with `tag` when commands run side by
        side) and into the stage's log; returns its lines. Raises SystemExit naming the command
        and its log when it fails."""
        shown = " ".join(_short(a, self.cwd) for a in argv)
        prefix = f"  {tag}| " if tag else "  | "
        print(f"  {tag}$ {shown}", flush=True)
        log_path = self.out / "logs" / f"{self.stage}{'-' + tag if tag else ''}.log"
        lines = []
        with open(log_path, "a") as log:
            log.write(f"$ {shown}\n")
            proc = subprocess.Popen(
                argv, cwd=self.cwd, env=self.env, stdout=subprocess.PIPE, stderr=subprocess.STDOUT, text=True, bufsize=1
            )
            assert proc.stdout is not None  # stdout=PIPE
            for line in proc.stdout:
                line = line.rstrip("\n")
                lines.append(line)
                log.write(line + "\n")
                print(prefix + line.split("\r")[-1], flush=True)
                if on_line is not None:
                    on_line(line, proc)
            rc = proc.wait()
        if rc != 0:
            raise SystemExit(
                f"demo: command failed with exit code {rc}: {shown}\n  (full output: {_short(str(log_path), self.cwd)})"
            )
        return lines


def _short(text: str, cwd: Path) -> str:
    text = str(text).replace(str(cwd) + os.sep, "")
    return text.replace(sys.executable, "python")


# ----------------------------------------------------------------------------------------
# The stages
# ----------------------------------------------------------------------------------------

SOURCES = ("robot", "failure", "umi", "ego")


def _counts(counts: tuple[int, ...]) -> list[str]:
    return set_args(*(f"{name}={n}" for name, n in zip(SOURCES, counts, strict=True)))


def stage_corpus(d: Demo) -> None:
    s = d.sizes
    d.sh(
        d.python(
            "-m",
            "data_pipeline",
            "synthetic",
            "--out",
            str(d.path("raw", "train")),
            *set_args("seed=0"),
            *_counts(s.train_corpus),
        )
    )
    # held-out episodes: other seeds (robot 100+, failure 1100+), never seen in training
    d.sh(
        d.python(
            "-m",
            "data_pipeline",
            "synthetic",
            "--out",
            str(d.path("raw", "heldout")),
            *set_args("seed=100"),
            *_counts(s.heldout_corpus),
        )
    )
    d.path("raw", "README.txt").write_text(
        "SYNTHETIC DEMO DATA (tau0_jax.demo): procedurally rendered table scenes with a scripted\n"
        "gripper policy (data_pipeline.synthetic). Not real robot data. MCAP logs in ROS 2 and\n"
        "Foxglove encodings (robot_ros2/, robot_foxglove/, failure/, umi/) and egocentric MP4s\n"
        "with JSON sidecars (ego/).\n"
    )
    d.info["files"] = sorted(str(p.relative_to(d.out)) for p in d.path("raw").rglob("*") if p.is_file())


def stage_ingest(d: Demo) -> None:
    for split in ("train", "heldout"):
        d.sh(
            d.python(
                "-m",
                "data_pipeline",
                "ingest",
                str(d.path("raw", split)),
                "--out",
                str(d.path("episodes", split)),
                *set_args("workers=2", "progress=false"),
            )
        )


def stage_shards(d: Demo) -> None:
    for split in ("train", "heldout"):
        d.sh(
            d.python(
                "-m",
                "data_pipeline",
                "build",
                str(d.path("episodes", split)),
                "--out",
                str(d.path("shards", split)),
                *set_args("encoder=vae-tiny:0", "text_encoder=hash", f"compile_cache={d.path('_xla_cache')}"),
                *set_args("progress=false"),
            )
        )
        d.sh(d.python("-m", "data_pipeline", "inspect", str(d.path("shards", split))))


_STEP_LINE = re.compile(r"^step (\d+):")


def train_args(d: Demo, experiment: str, run: str, steps: int) -> list[str]:
    return d.tau0() + [
        "train",
        "--config",
        experiment,
        "--set",
        f"data.shard_dirs={d.path('shards', 'train')}",
        "--set",
        f"train.run_dir={d.path(run)}",
        "--set",
        f"train.steps={steps}",
        "--set",
        f"train.checkpoint_every={d.sizes.checkpoint_every}",
        "--set",
        "train.log_every=10",
        "--set",
        "train.progress_bar=false",
    ]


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
        raise SystemExit(
            f"demo: {run}: the first run was not interrupted (it finished {first.get('step')} steps "
            f"before SIGTERM arrived); rerun with --force"
        )
    print(
        f"  {run}>> interrupted at step {first['step']} (checkpoint {first['checkpoint_step']}); resuming", flush=True
    )
    lines = d.sh(argv, tag=run)
    second = _summary(lines)
    resumed = [ln for ln in lines if ln.startswith("resumed from")]
    resumed_step = int(resumed[0].rstrip("/").split("/")[-1]) if resumed else None
    if resumed_step != first["checkpoint_step"] or second.get("step") != steps:
        raise SystemExit(
            f"demo: {run}: resume check failed: first run checkpointed step "
            f"{first['checkpoint_step']}, second run says {resumed[:1]} and ended at {second.get('step')}"
        )
    _check_metrics_steps(d, run, steps)
    print(f"  {run}>> resumed from step {resumed_step}, finished at step {second['step']}", flush=True)
    return {
        "sigterm_after_step": sent.get("at_step"),
        "interrupted_at_step": first["step"],
        "checkpoint_step": first["checkpoint_step"],
        "resumed_from_step": resumed_step,
        "final_step": second["step"],
        "final_metrics": second.get("metrics", {}),
    }


def train_straight(d: Demo, experiment: str, run: str, steps: int) -> dict:
    summary = _summary(d.sh(train_args(d, experiment, run, steps), tag=run))
    _check_metrics_steps(d, run, steps)
    return {
        "final_step": summary["step"],
        "checkpoint_step": summary["checkpoint_step"],
        "final_metrics": summary.get("metrics", {}),
    }


def _check_metrics_steps(d: Demo, run: str, steps: int) -> None:
    logged = [json.loads(x)["step"] for x in d.path(run, "metrics.jsonl").read_text().splitlines()]
    if logged != sorted(set(logged)) or logged[-1] != steps:
        raise SystemExit(f"demo: {run}/metrics.jsonl steps are not one increasing sequence ending at {steps}: {logged}")


def _summary(lines: list[str]) -> dict:
    for line in reversed(lines):
        if line.startswith("summary: "):
            return json.loads(line[len("summary: ") :])
    raise SystemExit("demo: tau0 train printed no 'summary:' line")


def stage_train(d: Demo) -> None:
    """VAM (interrupted by SIGTERM half-way, then resumed) and ACVS, side by side: two
    processes on the two cores (XLA compiles each program on one thread)."""
    with ThreadPoolExecutor(2) as pool:
        vam = pool.submit(
            _timed, train_with_interruption, d, "tau0_jax.demo.configs:vam_tiny_demo", "vam", d.sizes.vam_steps
        )
        acvs = pool.submit(
            _timed, train_straight, d, "tau0_jax.demo.configs:acvs_tiny_demo", "acvs", d.sizes.acvs_steps
        )
        d.info["vam"], d.info["acvs"] = vam.result(), acvs.result()
    d.info["resume"] = d.info["vam"]


def _timed(fn, *args) -> dict:
    t0 = time.perf_counter()
    out = fn(*args)
    return {**out, "seconds": time.perf_counter() - t0}


def stage_score_input(d: Demo) -> None:
    d.sh(d.step("score-input"))


def stage_score(d: Demo) -> None:
    d.sh(
        d.tau0()
        + [
            "score",
            "--checkpoint",
            str(d.path("vam")),
            "--acvs",
            str(d.path("acvs")),
            "--input",
            str(d.path("score_input.array_record")),
            "--output",
            str(d.path("scores.parquet")),
            *set_args("rcs_times=4", "part_size=8", "batch_size=4", "progress=false"),
        ]
    )


def stage_ttc(d: Demo) -> None:
    d.sh(d.step("ttc"))


def stage_export(d: Demo) -> None:
    for model in ("vam", "acvs"):
        d.sh(
            d.tau0()
            + [
                "export-torch",
                "--checkpoint",
                str(d.path(model)),
                "--out",
                str(d.path("torch", model)),
                *set_args(f"kind={model}"),
            ]
        )


def stage_export_check(d: Demo) -> None:
    d.sh(d.step("export-check"))


def stage_report(d: Demo) -> None:
    d.sh(d.step("report"))


STAGES = (
    Stage("corpus", "write the SYNTHETIC demo corpus (MCAP + MP4)", ("raw",), stage_corpus),
    Stage("ingest", "data_pipeline ingest -> episodes", ("episodes",), stage_ingest),
    Stage("shards", "data_pipeline build (tiny VAE) -> shards", ("shards",), stage_shards),
    Stage("train", "tau0 train: VAM (SIGTERM once, resumed) + ACVS", ("vam", "acvs"), stage_train),
    Stage(
        "score-input",
        "held-out contexts + candidates",
        ("score_input.array_record", "score_input_futures.npz"),
        stage_score_input,
    ),
    Stage("score", "tau0 score (RCS + ACVS value)", ("scores.parquet",), stage_score),
    Stage("ttc", "select_action on held-out contexts", ("ttc.json", "ttc_rollouts.npz"), stage_ttc),
    Stage("export", "tau0 export-torch (VAM, ACVS)", ("torch",), stage_export),
    Stage("export-check", "PyTorch reproduces JAX", ("export_check.json",), stage_export_check),
    Stage("report", "REPORT.md + PNG plots", ("REPORT.md",), stage_report),
)
assert tuple(s.name for s in STAGES) == STAGE_NAMES, "records.STAGE_NAMES lists the stages in order"


def is_done(out: Path, stage: Stage) -> bool:
    return stage_runner.is_done(out, stage, RECORD_DIR)


def run_stages(out: Path, sizes: Sizes, *, force: bool = False, only: tuple[str, ...] = ()) -> dict[str, dict]:
    t_all = time.perf_counter()
    records = stage_runner.run_stages(
        out,
        sizes,
        STAGES,
        Demo,
        record_dir=RECORD_DIR,
        label="demo",
        program="demo",
        name_width=13,
        force=force,
        only=only,
    )
    print(
        f"\n[demo] finished in {time.perf_counter() - t_all:.1f} s this run "
        f"({sum(r['seconds'] for r in records.values()):.1f} s of stage time in all)\n",
        flush=True,
    )
    return records


def where_everything_is(out: Path) -> str:
    rows = [
        ("synthetic raw logs", "raw/"),
        ("episodes", "episodes/"),
        ("shards (per source)", "shards/train/, shards/heldout/"),
        ("VAM run (checkpoints, metrics.jsonl, tensorboard)", "vam/"),
        ("ACVS run", "acvs/"),
        ("candidate scores", "scores.parquet/"),
        ("TTC decisions", "ttc.json"),
        ("PyTorch exports", "torch/vam/, torch/acvs/"),
        ("export check", "export_check.json"),
        ("report + plots", "REPORT.md, plots/"),
        ("stage logs", "logs/"),
    ]
    width = max(len(a) for a, _ in rows)
    return "\n".join(f"  {a:<{width}}  {out}/{b}" for a, b in rows)
