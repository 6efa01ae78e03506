"""Closed-loop evaluation of policy variants on Meta-World tasks (`tau0 eval`).

    results = evaluate({"random": RandomPolicy(), "expert": ScriptedExpert()}, ["reach-v3"],
                       episodes=10, out="runs/eval")

Protocol: receding horizon (tau0_jax.sim.rollout): a policy returns H actions, the first
`execute` run, then it replans. Episode i of a task uses layout seed `seed + i` (default
seed 10000: layouts disjoint from `tau0 sim-demos`' training layouts), the same for every
variant. An episode ends at the first success (info["success"]) or after `max_steps`.
Recorded per episode: success, steps, time to success (steps / control_hz), decisions and
their latency (wall time of `policy.infer`, plus any `record["timings"]` entries).

Variants that do not look (`needs_images = False`: random, scripted experts) are never
rendered for their decisions; the contact sheet renders the first episode of each task
on the video clock for every variant (`sheets=False` skips it, and it is skipped with a
note when no OpenGL context opens).

Outputs in `out`:
- `results.json`: settings, per variant: per task and overall success rate with its 95 %
  Wilson interval, mean time to success, latency mean / p95; every episode;
- `results.md`: the same as tables;
- `success.png`: success rate per task and variant with the Wilson intervals;
- `sheet-<variant>.png`: one row per task (its first episode, first camera view), frames
  evenly spaced over the episode.
"""

from __future__ import annotations

import json
import math
import time
from pathlib import Path
from typing import Any

import numpy as np

from tau0_jax import video_io
from tau0_jax.sim.metaworld_env import (
    CONTROL_HZ,
    IMAGE_SIZE,
    MAX_STEPS,
    RENDER_EVERY,
    MetaWorldSim,
    check_tasks,
    parse_cameras,
    rendering_available,
)
from tau0_jax.sim.rollout import run_episode

__all__ = ["EVAL_SEED", "evaluate", "markdown", "plot_success", "wilson_interval", "write_report"]

EVAL_SEED = 10_000
SHEET_FRAMES = 8


def wilson_interval(successes: int, n: int, z: float = 1.959963984540054) -> tuple[float, float]:
    """The Wilson score interval of a binomial proportion (95 % for the default z)."""
    if n <= 0:
        return 0.0, 1.0
    p = successes / n
    denom = 1 + z * z / n
    centre = (p + z * z / (2 * n)) / denom
    half = z * math.sqrt(p * (1 - p) / n + z * z / (4 * n * n)) / denom
    lo, hi = max(0.0, centre - half), min(1.0, centre + half)
    return (0.0 if successes == 0 else lo), (1.0 if successes == n else hi)  # exact ends, no rounding


def _latency(values: list[float]) -> dict[str, float | int | None]:
    if not values:
        return {"n": 0, "mean_s": None, "p95_s": None}
    v = np.asarray(values, np.float64)
    return {"n": int(v.size), "mean_s": float(v.mean()), "p95_s": float(np.percentile(v, 95))}


def _rate(episodes: list[dict[str, Any]]) -> dict[str, Any]:
    k, n = sum(e["success"] for e in episodes), len(episodes)
    times = [e["time_to_success_s"] for e in episodes if e["success"]]
    lo, hi = wilson_interval(k, n)
    return {
        "episodes": n,
        "successes": k,
        "success_rate": k / n if n else None,
        "ci95": [lo, hi],
        "mean_time_to_success_s": float(np.mean(times)) if times else None,
    }


def evaluate(
    policies: dict[str, Any],
    tasks: list[str],
    *,
    episodes: int = 10,
    seed: int = EVAL_SEED,
    execute: int = 4,
    max_steps: int = MAX_STEPS,
    cameras: dict[str, str] | str | None = None,
    image_size: int = IMAGE_SIZE,
    control_hz: float = CONTROL_HZ,
    render_every: int = RENDER_EVERY,
    out: str | Path | None = None,
    sheets: bool = True,
    progress: bool | None = None,
) -> dict[str, Any]:
    """Run every variant on every task (module docstring); write the report when `out` is set."""
    # tqdm draws the progress bar only; loaded with the command that shows it
    from tqdm.auto import tqdm

    if not policies or not tasks or episodes < 1:
        raise ValueError(
            f"evaluate needs variants, tasks and episodes >= 1 (got {list(policies)}, {tasks}, {episodes})"
        )
    check_tasks(tasks)
    cams = parse_cameras(cameras)
    can_render, render_note = rendering_available()
    sheets = sheets and can_render
    looking = [n for n, p in policies.items() if getattr(p, "needs_images", True)]
    if looking and not can_render:
        raise RuntimeError(f"variants {looking} look at images, but {render_note}")
    first_view = next(iter(cams))
    per: dict[str, dict[str, list[dict[str, Any]]]] = {v: {t: [] for t in tasks} for v in policies}
    sheet_frames: dict[str, dict[str, list[np.ndarray]]] = {v: {} for v in policies}
    bar = tqdm(total=len(policies) * len(tasks) * episodes, desc="eval", unit="episode", disable=progress is False)
    t_start = time.perf_counter()
    try:
        for task in tasks:
            with MetaWorldSim(
                task,
                cameras=cams,
                image_size=image_size,
                control_hz=control_hz,
                render_every=render_every,
                max_steps=max_steps,
            ) as sim:
                for name, policy in policies.items():
                    for i in range(episodes):
                        views = (first_view,) if sheets and i == 0 else ()
                        rec = run_episode(sim, policy, seed + i, execute=execute, video_views=views)
                        if views:
                            sheet_frames[name][task] = rec.frames[first_view]
                        timings: dict[str, list[float]] = {}
                        for d in rec.decisions:
                            for key, val in (d["record"].get("timings") or {}).items():
                                if isinstance(val, (int, float)):
                                    timings.setdefault(key, []).append(float(val))
                        per[name][task].append(
                            {
                                "episode": i,
                                "seed": seed + i,
                                "success": rec.success,
                                "steps": rec.steps,
                                "success_step": rec.success_step,
                                "time_to_success_s": None
                                if rec.success_step is None
                                else rec.success_step / control_hz,
                                "decisions": len(rec.decisions),
                                "latency_s": [d["latency_s"] for d in rec.decisions],
                                "timings": timings,
                            }
                        )
                        bar.update(1)
                        bar.set_postfix_str(f"{task} {name} {'ok' if rec.success else 'fail'}")
    finally:
        bar.close()
    results: dict[str, Any] = {
        "settings": {
            "tasks": list(tasks),
            "episodes": episodes,
            "seeds": [seed, seed + episodes - 1],
            "execute": execute,
            "horizon": {n: getattr(p, "horizon", None) for n, p in policies.items()},
            "max_steps": max_steps,
            "control_hz": control_hz,
            "video_fps": control_hz / render_every,
            "cameras": cams,
            "image_size": image_size,
            "sheets": "written" if sheets else f"skipped ({render_note if not can_render else 'sheets=False'})",
        },
        "variants": {},
        "seconds": round(time.perf_counter() - t_start, 1),
    }
    for name, policy in policies.items():
        all_eps = [e for t in tasks for e in per[name][t]]
        timing_keys = sorted({k for e in all_eps for k in e["timings"]})
        results["variants"][name] = {
            "needs_images": bool(getattr(policy, "needs_images", True)),
            "overall": _rate(all_eps),
            "latency": _latency([x for e in all_eps for x in e["latency_s"]]),
            "timings": {k: _latency([x for e in all_eps for x in e["timings"].get(k, [])]) for k in timing_keys},
            "tasks": {t: {**_rate(per[name][t]), "episodes_detail": per[name][t]} for t in tasks},
        }
    if out is not None:
        write_report(results, out, sheet_frames if sheets else None)
    return results


def _fmt(x: float | None, scale: float = 1.0, digits: int = 2) -> str:
    return "—" if x is None else f"{x * scale:.{digits}f}"


def markdown(results: dict[str, Any]) -> str:
    s = results["settings"]
    lines = [
        "# Closed-loop evaluation (Meta-World)",
        "",
        (
            f"Tasks {', '.join(s['tasks'])}; {s['episodes']} episodes per task (layout seeds"
            f" {s['seeds'][0]}..{s['seeds'][1]}, shared by every variant); execute {s['execute']} actions per"
            f" decision; at most {s['max_steps']} steps at {s['control_hz']:g} Hz; cameras {s['cameras']} at"
            f" {s['image_size']}×{s['image_size']}."
        ),
        "",
        "| variant | task | success | 95 % CI (Wilson) | mean time to success [s] |",
        "|---|---|---|---|---|",
    ]
    for name, v in results["variants"].items():
        for task, r in list(v["tasks"].items()) + [("**all**", v["overall"])]:
            lo, hi = r["ci95"]
            lines.append(
                f"| {name} | {task} | {r['successes']}/{r['episodes']} ({_fmt(r['success_rate'], 100, 0)} %) |"
                f" [{100 * lo:.0f} %, {100 * hi:.0f} %] | {_fmt(r['mean_time_to_success_s'])} |"
            )
    lines += ["", "| variant | looks | decisions | latency mean [ms] | latency p95 [ms] |", "|---|---|---|---|---|"]
    for name, v in results["variants"].items():
        lat = v["latency"]
        lines.append(
            f"| {name} | {'yes' if v['needs_images'] else 'no'} | {lat['n']} | {_fmt(lat['mean_s'], 1e3)} |"
            f" {_fmt(lat['p95_s'], 1e3)} |"
        )
    lines += ["", f"Contact sheets: {s['sheets']}. Wall time {results['seconds']} s.", ""]
    return "\n".join(lines)


def plot_success(results: dict[str, Any], path: str | Path) -> Path:
    """Grouped bars: success rate per task (and overall) per variant, Wilson 95 % intervals."""
    # matplotlib loads only when a plot is drawn, and its Agg backend must be chosen before pyplot loads
    import matplotlib

    matplotlib.use("Agg")
    # pyplot only now, after the backend is chosen
    import matplotlib.pyplot as plt

    variants = list(results["variants"])
    groups = [*results["settings"]["tasks"], "all"]
    width = 0.8 / len(variants)
    fig, ax = plt.subplots(figsize=(1.6 + 1.3 * len(groups), 3.2))
    for j, name in enumerate(variants):
        v = results["variants"][name]
        rows = [v["tasks"][g] for g in groups[:-1]] + [v["overall"]]
        rate = np.array([r["success_rate"] for r in rows], np.float64)
        lo = np.array([r["ci95"][0] for r in rows])
        hi = np.array([r["ci95"][1] for r in rows])
        x = np.arange(len(groups)) + (j - (len(variants) - 1) / 2) * width
        ax.bar(x, rate, width, label=name, yerr=np.clip(np.stack([rate - lo, hi - rate]), 0, None), capsize=3)
    ax.set_xticks(np.arange(len(groups)), groups, fontsize=8)
    ax.set_ylim(0, 1.05)
    ax.set_ylabel("success rate")
    ax.set_title(f"{results['settings']['episodes']} episodes per task, 95 % Wilson intervals", fontsize=9)
    ax.legend(fontsize=8)
    fig.tight_layout()
    path = Path(path)
    fig.savefig(path, dpi=110)
    plt.close(fig)
    return path


def write_report(
    results: dict[str, Any], out: str | Path, sheet_frames: dict[str, dict[str, list[np.ndarray]]] | None = None
) -> Path:
    """results.json, results.md, success.png and (with frames) sheet-<variant>.png in `out`."""
    out = Path(out)
    out.mkdir(parents=True, exist_ok=True)
    (out / "results.json").write_text(json.dumps(results, indent=1))
    (out / "results.md").write_text(markdown(results))
    plot_success(results, out / "success.png")
    for name, by_task in (sheet_frames or {}).items():
        rows = []
        for task in results["settings"]["tasks"]:
            frames = by_task.get(task)
            if not frames:
                continue
            idx = np.linspace(0, len(frames) - 1, min(SHEET_FRAMES, len(frames))).round().astype(int)
            picked = [frames[i] for i in idx]
            picked += [picked[-1]] * (SHEET_FRAMES - len(picked))
            rows.append(np.stack(picked))  # [F, H, W, 3]
        if rows:
            canvas = np.concatenate(rows, axis=2)  # [F, H, tasks·W, 3]: one sheet row per task
            video_io.write_contact_sheet(out / f"sheet-{name}.png", canvas, num_views=len(rows))
    return out
