"""`tau0 sim-demos --tasks reach-v3,push-v3 --episodes N --perturbed M --out DIR`: roll out
demonstrators in Meta-World (N episodes per task: the scripted expert by default, or a mix
of demonstrators with other habits, `--demonstrators mix`) and perturbed experts (M per task)
and write each episode as a ROS 2 MCAP log with a topic map and a labels sidecar, which
`python -m data_pipeline ingest DIR --out EPISODES` reads like a robot's logs (format and
labels: tau0_jax.sim.demos, docs/data.md "Simulated demonstrations").

Two checks write nothing: `--check-demonstrators` (each demonstrator's success per task,
physics only) and `--check-visibility` (the goal's pixels per task, camera and marker size,
and whether they cover a latent cell)."""

from __future__ import annotations

import argparse
import json
import sys

# The demonstrators' names, repeated here so that `--help` does not load MuJoCo
# (tests/sim/test_sim_demos.py checks them against tau0_jax.sim.demonstrators)
DEMONSTRATOR_HELP = "expert, detour, overshoot, slow, hesitant, noisy; mix = all six"


def add_arguments(p: argparse.ArgumentParser) -> None:
    p.add_argument("--tasks", required=True, help="comma-separated Meta-World tasks, e.g. reach-v3,push-v3")
    p.add_argument(
        "--episodes",
        type=int,
        default=10,
        help="demonstrations per task (with --check-*: layouts per task and demonstrator)",
    )
    p.add_argument("--perturbed", type=int, default=0, help="perturbed-expert episodes per task (failures)")
    p.add_argument(
        "--out", help="output directory (<demonstrator>/, perturbed/, sim-demos-summary.json); not for --check-*"
    )
    p.add_argument("--seed", type=int, default=0, help="first layout seed (perturbed episodes use seed + 1000 + j)")
    p.add_argument(
        "--demonstrators",
        default="expert",
        help=f"who demonstrates, in turn per episode: a name or comma list ({DEMONSTRATOR_HELP}); "
        "default expert (Meta-World's scripted policy)",
    )
    p.add_argument(
        "--perturbation",
        default="mix",
        choices=("mix", "offset", "noise", "early_release"),
        help="perturbation of the perturbed expert (mix: offset / noise / early_release in turn)",
    )
    p.add_argument("--cameras", default="head=corner,left_wrist=gripperPOV", help="VIEW=CAMERA,... (MuJoCo cameras)")
    p.add_argument(
        "--goal-marker-size",
        help="radius [m] of the goal marker (Meta-World's: 0.02; a site, no physics); "
        "with --check-visibility a comma list, default default,0.05,0.08",
    )
    p.add_argument("--image-size", type=int, default=64, help="square image size in pixels")
    p.add_argument("--control-hz", type=float, default=20.0, help="control clock of the logs")
    p.add_argument("--render-every", type=int, default=2, help="control steps per video frame")
    p.add_argument("--max-steps", type=int, default=150, help="episode cap in control steps")
    p.add_argument("--hold-steps", type=int, default=10, help="steps kept after the first success")
    p.add_argument("--image-format", default="png", choices=("png", "jpeg"), help="CompressedImage encoding")
    p.add_argument("--no-progress", action="store_true", help="no progress bar")
    check = p.add_mutually_exclusive_group()
    check.add_argument(
        "--check-demonstrators",
        action="store_true",
        help="write nothing: each of --demonstrators on each task (--episodes layouts, no rendering), success table",
    )
    check.add_argument(
        "--check-visibility",
        action="store_true",
        help="write nothing: goal pixels per task, camera and --goal-marker-size at reset (--episodes layouts) "
        "and whether they cover a latent cell (at least half of one 4×4 / 16×16 px cell)",
    )


def _marker_sizes(spec: str | None, several: bool) -> list[float | None]:
    """`--goal-marker-size`: "0.05" or, for the visibility check, "default,0.05,0.08"."""
    if spec is None:
        return [None, 0.05, 0.08] if several else [None]
    out: list[float | None] = []
    for part in (s.strip() for s in spec.split(",") if s.strip()):
        try:
            size = None if part == "default" else float(part)
        except ValueError:
            raise ValueError(f"--goal-marker-size: {part!r} is not a number (metres) or 'default'") from None
        if size is not None and not size > 0:
            raise ValueError(f"--goal-marker-size: {part!r} must be > 0")
        out.append(size)
    if not out or (len(out) > 1 and not several):
        raise ValueError(f"--goal-marker-size {spec!r}: give one size (several only with --check-visibility)")
    return out


def run(args: argparse.Namespace) -> int:
    # Imported here, not at the top: `tau0 sim-demos --help` should not load MuJoCo and
    # Meta-World
    from tau0_jax.sim import demonstrators, demos, metaworld_env

    tasks = [t.strip() for t in args.tasks.split(",") if t.strip()]
    sizes = _marker_sizes(args.goal_marker_size, several=args.check_visibility)
    if args.check_demonstrators:
        names = demonstrators.parse_demonstrators(args.demonstrators)
        rows = demonstrators.success_table(tasks, names, args.episodes, seed=args.seed, max_steps=args.max_steps)
        print(demonstrators.format_success(rows), flush=True)
        print(json.dumps(rows), flush=True)
        return 0
    if args.check_visibility:
        rows = metaworld_env.visibility_table(
            tasks, args.cameras, tuple(sizes), layouts=args.episodes, seed=args.seed, image_size=args.image_size
        )
        print(metaworld_env.format_visibility(rows), flush=True)
        print(json.dumps(rows), flush=True)
        return 0
    if not args.out:
        raise ValueError("--out: the output directory is required (unless --check-demonstrators / --check-visibility)")
    summary = demos.write_demos(
        args.out,
        tasks,
        args.episodes,
        args.perturbed,
        seed=args.seed,
        cameras=args.cameras,
        image_size=args.image_size,
        control_hz=args.control_hz,
        render_every=args.render_every,
        max_steps=args.max_steps,
        hold_steps=args.hold_steps,
        perturbation=args.perturbation,
        demonstrators=args.demonstrators,
        goal_marker_size=sizes[0],
        image_format=args.image_format,
        progress=False if args.no_progress else None,
    )
    print(demos.summary_line(summary), flush=True)
    rate = summary["perturbed_failure_rate"]
    if rate is not None and rate < 0.25:
        print(
            f"sim-demos: warning: only {100 * rate:.0f}% of the perturbed rollouts failed (info['success']); "
            "the rest are labelled as the successes they are",
            file=sys.stderr,
        )
    print(json.dumps({k: v for k, v in summary.items() if k != "episodes"}), flush=True)
    return 0
