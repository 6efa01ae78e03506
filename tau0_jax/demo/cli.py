"""The demo's command line: `python -m tau0_jax.demo [--out runs/demo] [--quick] [--force] [--only ...]`."""

from __future__ import annotations

import argparse

import tau0_jax.demo as demo_package
from tau0_jax.demo.records import FULL, QUICK, SIZES, STAGE_NAMES
from tau0_jax.demo.stage_runner import parse_command_line, parse_only
from tau0_jax.demo.stages import STAGES, is_done, run_stages, where_everything_is

# the steps that run inside `python -m tau0_jax.demo --step NAME` (tau0_jax.demo.steps.STEPS)
STEP_NAMES = ("score-input", "ttc", "export-check", "report")


def build_parser() -> argparse.ArgumentParser:
    p = argparse.ArgumentParser(
        prog="python -m tau0_jax.demo",
        description=demo_package.__doc__,
        formatter_class=argparse.RawDescriptionHelpFormatter,
    )
    p.add_argument("--out", default="runs/demo", help="run directory (default: runs/demo)")
    p.add_argument("--quick", action="store_true", help="the reduced demo (CI test): fewer episodes and steps")
    p.add_argument(
        "--force",
        action="store_true",
        help="redo the stages that run (all, or those of --only), removing their outputs first",
    )
    p.add_argument("--only", default="", help=f"comma-separated stages to run (of {', '.join(STAGE_NAMES)})")
    p.add_argument("--list", action="store_true", help="list the stages and whether each is done, then exit")
    p.add_argument("--step", choices=STEP_NAMES, help=argparse.SUPPRESS)
    p.add_argument("--sizes", choices=sorted(SIZES), help=argparse.SUPPRESS)
    return p


def main(argv: list[str] | None = None) -> int:
    args, out, sizes = parse_command_line(build_parser(), argv, SIZES, QUICK, FULL)
    if args.step:
        # The in-process steps import JAX: only now, after the CPU environment above is set.
        from tau0_jax.demo.steps import STEPS

        STEPS[args.step](out, sizes)
        return 0
    if args.list:
        for s in STAGES:
            print(f"{s.name:<13} {'done' if is_done(out, s) else '-':<5} {s.what}")
        return 0
    only = parse_only(args.only, STAGE_NAMES, "demo")
    print(f"tau0-jax demo ({sizes.name}) into {out} — SYNTHETIC data, 2 CPU devices", flush=True)
    run_stages(out, sizes, force=args.force, only=only)
    print("where everything is:\n" + where_everything_is(out), flush=True)
    if (out / "REPORT.md").exists():
        print(f"\nread the report: {out / 'REPORT.md'}", flush=True)
    return 0
