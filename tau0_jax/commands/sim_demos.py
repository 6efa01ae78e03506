"""`tau0 sim-demos --tasks reach-v3,push-v3 --episodes N --perturbed M --out DIR`: roll out
Meta-World's scripted experts (N episodes per task) and perturbed experts (M per task) and
write each episode as a ROS 2 MCAP log with a topic map and a labels sidecar, which
`python -m data_pipeline ingest DIR --out EPISODES` reads like a robot's logs (format and
labels: tau0_jax.sim.demos, docs/data.md "Simulated demonstrations")."""

from __future__ import annotations

import argparse
import json
import sys


def add_arguments(p: argparse.ArgumentParser) -> None:
    p.add_argument("--tasks", required=True, help="comma-separated Meta-World tasks, e.g. reach-v3,push-v3")
    p.add_argument("--episodes", type=int, default=10, help="expert episodes per task")
    p.add_argument("--perturbed", type=int, default=0, help="perturbed-expert episodes per task (failures)")
    p.add_argument("--out", required=True, help="output directory (expert/, perturbed/, sim-demos-summary.json)")
    p.add_argument("--seed", type=int, default=0, help="first layout seed (perturbed episodes use seed + 1000 + j)")
    p.add_argument(
        "--perturbation",
        default="mix",
        choices=("mix", "offset", "noise", "early_release"),
        help="perturbation of the perturbed expert (mix: offset / noise / early_release in turn)",
    )
    p.add_argument("--cameras", default="head=corner,left_wrist=gripperPOV", help="VIEW=CAMERA,... (MuJoCo cameras)")
    p.add_argument("--image-size", type=int, default=64, help="square image size in pixels")
    p.add_argument("--control-hz", type=float, default=20.0, help="control clock of the logs")
    p.add_argument("--render-every", type=int, default=2, help="control steps per video frame")
    p.add_argument("--max-steps", type=int, default=150, help="episode cap in control steps")
    p.add_argument("--hold-steps", type=int, default=10, help="steps kept after the first success")
    p.add_argument("--image-format", default="png", choices=("png", "jpeg"), help="CompressedImage encoding")
    p.add_argument("--no-progress", action="store_true", help="no progress bar")


def run(args: argparse.Namespace) -> int:
    # Imported here, not at the top: `tau0 sim-demos --help` should not load MuJoCo and
    # Meta-World (the optional `sim` extra)
    from tau0_jax.sim import demos

    summary = demos.write_demos(
        args.out,
        [t.strip() for t in args.tasks.split(",") if t.strip()],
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
