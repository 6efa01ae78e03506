"""`tau0 sim-demos --out DIR --set tasks=reach-v3,push-v3 --set episodes=N --set perturbed=M`:
roll out demonstrators in Meta-World (N episodes per task: the scripted expert by default, or
a mix of demonstrators with other habits, `--set demonstrators=mix`) and perturbed experts (M per task)
and write each episode as a ROS 2 MCAP log with a topic map and a labels sidecar, which
`python -m data_pipeline ingest DIR --out EPISODES` reads like a robot's logs (format and
labels: tau0_jax.sim.demos, docs/data.md "Simulated demonstrations").

Every knob is a field of `SimDemosConfig` (tau0_jax.configs; `--help` lists them with their
defaults). Two checks write nothing: `check=demonstrators` (each demonstrator's success per
task, physics only) and `check=visibility` (the goal's pixels per task, camera and marker
size, and whether they cover a latent cell)."""

from __future__ import annotations

import argparse
import json
import sys

# the config modules are light (dataclasses only): `tau0 sim-demos --help` lists the fields
# without loading MuJoCo
from tau0_jax.configs import SimDemosConfig
from tau0_jax.configs.cli import Alias, ConfigSurface, same_name

# The demonstrators' names, repeated here so that `--help` does not load MuJoCo
# (tests/sim/test_sim_demos.py checks them against tau0_jax.sim.demonstrators)
DEMONSTRATOR_HELP = "expert, detour, overshoot, slow, hesitant, noisy; mix = all six"

NOTE = f"""demonstrators: a name or a comma list ({DEMONSTRATOR_HELP}); default expert (Meta-World's
scripted policy). check=demonstrators: write nothing, each demonstrator's success on each task
(`episodes` layouts, no rendering). check=visibility: write nothing, the goal's pixels per task,
camera and goal_marker_size (a comma list, default default,0.05,0.08) at reset, and whether they
cover a latent cell (at least half of one 4×4 / 16×16 px cell)."""

SURFACE = ConfigSurface(
    SimDemosConfig,
    aliases=(
        *same_name("--tasks", "--episodes", "--perturbed", "--seed", "--demonstrators", "--perturbation"),
        *same_name("--cameras", "--goal-marker-size", "--image-size", "--control-hz", "--render-every"),
        *same_name("--max-steps", "--hold-steps", "--image-format"),
        Alias("--no-progress", "progress", value="false"),
        Alias("--check-demonstrators", "check", value="demonstrators"),
        Alias("--check-visibility", "check", value="visibility"),
    ),
)


def add_arguments(p: argparse.ArgumentParser) -> None:
    p.add_argument(
        "--out", help="output directory (<demonstrator>/, perturbed/, sim-demos-summary.json); not with a check"
    )
    SURFACE.add_arguments(p, note=NOTE)


def _marker_sizes(spec: str | None, several: bool) -> list[float | None]:
    """`goal_marker_size`: "0.05" or, for the visibility check, "default,0.05,0.08"."""
    if spec is None:
        return [None, 0.05, 0.08] if several else [None]
    out: list[float | None] = []
    for part in (s.strip() for s in spec.split(",") if s.strip()):
        try:
            size = None if part == "default" else float(part)
        except ValueError:
            raise ValueError(f"goal_marker_size: {part!r} is not a number (metres) or 'default'") from None
        if size is not None and not size > 0:
            raise ValueError(f"goal_marker_size: {part!r} must be > 0")
        out.append(size)
    if not out or (len(out) > 1 and not several):
        raise ValueError(f"goal_marker_size {spec!r}: give one size (several only with check=visibility)")
    return out


def run(args: argparse.Namespace) -> int:
    cfg = SURFACE.resolve(args, "tau0 sim-demos")
    tasks = list(cfg.require_tasks())
    sizes = _marker_sizes(cfg.goal_marker_size, several=cfg.check == "visibility")
    # Imported here, not at the top: `tau0 sim-demos --help` should not load MuJoCo and
    # Meta-World
    from tau0_jax.sim import demonstrators, demos, metaworld_env

    if cfg.check == "demonstrators":
        names = demonstrators.parse_demonstrators(cfg.demonstrators)
        rows = demonstrators.success_table(tasks, names, cfg.episodes, seed=cfg.seed, max_steps=cfg.max_steps)
        print(demonstrators.format_success(rows), flush=True)
        print(json.dumps(rows), flush=True)
        return 0
    if cfg.check == "visibility":
        rows = metaworld_env.visibility_table(
            tasks, cfg.cameras, tuple(sizes), layouts=cfg.episodes, seed=cfg.seed, image_size=cfg.image_size
        )
        print(metaworld_env.format_visibility(rows), flush=True)
        print(json.dumps(rows), flush=True)
        return 0
    if not args.out:
        raise ValueError("--out: the output directory is required (unless check=demonstrators / visibility)")
    summary = demos.write_demos(
        args.out,
        tasks,
        cfg.episodes,
        cfg.perturbed,
        seed=cfg.seed,
        cameras=cfg.cameras,
        image_size=cfg.image_size,
        control_hz=cfg.control_hz,
        render_every=cfg.render_every,
        max_steps=cfg.max_steps,
        hold_steps=cfg.hold_steps,
        perturbation=cfg.perturbation,
        demonstrators=cfg.demonstrators,
        goal_marker_size=sizes[0],
        image_format=cfg.image_format,
        progress=cfg.progress,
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
