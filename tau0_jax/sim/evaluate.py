"""Closed-loop evaluation of policy variants on Meta-World tasks (`tau0 eval`).

    results = evaluate({"random": RandomPolicy(), "expert": ScriptedExpert()}, ["reach-v3"],
                       episodes=10, out="runs/eval")

Protocol: receding horizon (tau0_jax.sim.rollout): a policy returns H actions, the first
`execute` run, then it replans; the privileged baselines (expert, perturbed) replan every
step whatever `execute` is (`rollout.execute_of`). Defaults: the benchmark's 8 of 16
(`tau0_jax.sim.EXECUTE`, `HORIZON`). Episode i of a task uses layout seed `seed + i`
(default seed 10000: layouts disjoint from `tau0 sim-demos`' training layouts), the same
for every variant. An episode ends at the first success (info["success"]) or after
`max_steps`. Recorded per episode: success, steps, time to success (steps / control_hz),
decisions, their latency (wall time of `policy.infer`, plus any `record["timings"]`
entries) and the JIT programs compiled during each.

Latency summaries are warm: a decision during which the policy compiled a program (its
first, and for TTC the first that takes ACVS + LAR) is left out of mean / p95 and counted
under `compile` (decisions, programs, their wall time) instead. `log` gets a line before a
compiling variant's first decision and one for every decision that compiled, with its time.
For policies whose decisions record a TTC branch (`VAMPolicy`): γ, how it was set
(`gamma_calibration`) and the fraction of decisions that took the LAR branch.

`oracle=True` (`tau0 eval --set oracle=true`, tau0_jax.sim.oracle): at every decision of a policy
that records its candidates (the VAM variants), before it executes, every candidate chunk is
tried from a snapshot of the simulator for the same `execute` steps without rendering, its
true outcome recorded, and the simulator restored; the `vam-oracle` row then executes the
best proposal. Recorded per decision (episode detail `oracle`) and summarised per variant
(`oracle`: outcome ties, Spearman and top-1 agreement of S_RCS and ACVS J with the outcome,
regret, the LAR chunk against the proposals, the gate's AUROC, proposal diversity).

With a `vam` row, every other row gets the exact McNemar test against it (`mcnemar_vs_vam`:
episodes paired by task and layout seed), per task and overall.

Variants that do not look (`needs_images = False`: random, scripted experts) are never
rendered for their decisions; the contact sheet renders the first episode of each task
on the video clock for every variant (`sheets=False` skips it, and it is skipped with a
note when no OpenGL context opens).

Outputs in `out`:
- `results.json`: settings, per variant: execute / horizon, per task and overall success
  rate with its 95 % Wilson interval, mean time to success, warm latency mean / p95, compile,
  γ and branch counts (`ttc`), the McNemar test against `vam` and the oracle diagnostics
  when run; every episode (with `oracle=True` every decision's candidate outcomes);
- `results.md`: the same as tables;
- `success.png`: success rate per task and variant with the Wilson intervals;
- `sheet-<variant>.png`: one row per task (its first episode, first camera view), frames
  evenly spaced over the episode.
"""

from __future__ import annotations

import dataclasses
import json
import time
from collections import Counter
from collections.abc import Callable
from pathlib import Path
from typing import Any

import numpy as np
from tqdm.auto import tqdm

from tau0_jax.base import video_io
from tau0_jax.base.stats import mcnemar_exact, wilson_interval
from tau0_jax.policy.api import compiled_programs
from tau0_jax.sim import EXECUTE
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
from tau0_jax.sim.oracle import LARGE_REGRET, Oracle, diagnostics
from tau0_jax.sim.rollout import execute_of, run_episode

__all__ = ["EVAL_SEED", "evaluate", "markdown", "plot_success", "summary", "wilson_interval", "write_report"]

EVAL_SEED = 10_000
SHEET_FRAMES = 8
BASELINE = "vam"  # the row every other is tested against (McNemar)


def _latency(values: list[float]) -> dict[str, float | int | None]:
    if not values:
        return {"n": 0, "mean_s": None, "p95_s": None}
    v = np.asarray(values, np.float64)
    return {"n": int(v.size), "mean_s": float(v.mean()), "p95_s": float(np.percentile(v, 95))}


def _compile(decisions: list[dict[str, Any]]) -> dict[str, Any]:
    """The decisions during which a JIT program compiled: how many, the programs, their wall time."""
    cold = [d for d in decisions if d["compiled"]]
    return {
        "decisions": len(cold),
        "programs": int(sum(d["compiled"] for d in cold)),
        "seconds": float(sum(d["latency_s"] for d in cold)),
    }


# the TTCConfig fields a row's results record (what tells two RCS rows apart)
_TTC_SETTINGS = (
    "num_candidates",
    "rcs_times",
    "rcs_grid",
    "rcs_weighting",
    "rcs_contrast",
    "rcs_scale",
    "rcs_pick",
    "gate",
    "rectify",
    "num_steps",
    "shift",
)


def _ttc(policy: Any, records: list[dict[str, Any]]) -> dict[str, Any] | None:
    """γ, the branches taken, the policy's TTC settings and which proposal each "rcs" decision
    executed, for a policy whose decision records name a TTC branch (`VAMPolicy`: "sample",
    "rcs", "lar", "acvs-select" or "critic"); None for the others.
    The LAR rate counts every decision below γ: "lar" or "acvs-select", and "critic" when a
    finite γ gates the critic."""
    branches = Counter(str(r["branch"]) for r in records if r.get("branch") is not None)
    if not branches:
        return None
    n = sum(branches.values())
    gammas = sorted({float(r["gamma"]) for r in records if r.get("gamma") is not None})
    calibration = getattr(policy, "gamma_calibration", None)
    if len(gammas) != 1:
        gamma, source = None, f"changed during the run: {gammas}" if gammas else "not recorded"
    elif gammas[0] == float("-inf"):
        gamma, source = None, "−inf: the ACVS + LAR branch is never taken"
    elif calibration is not None and calibration.get("gamma") == gammas[0]:
        gamma, source = gammas[0], "calibrated"
    else:
        gamma, source, calibration = gammas[0], "given (not calibrated here)", None
    below = (
        branches.get("lar", 0)
        + branches.get("acvs-select", 0)
        + (branches.get("critic", 0) if gamma is not None else 0)
    )
    picks = Counter(int(r["best"]) for r in records if r.get("branch") == "rcs" and r.get("best") is not None)
    ttc = getattr(policy, "ttc", None)
    return {
        "decisions": n,
        "branches": dict(sorted(branches.items())),
        "settings": None if ttc is None else {k: getattr(ttc, k) for k in _TTC_SETTINGS},
        "rcs_picks": {str(i): picks[i] for i in sorted(picks)},  # the executed proposal of each "rcs" decision
        "rcs_picks_proposal_0": picks[0] / sum(picks.values()) if picks else None,
        "lar_decisions": below,
        "lar_rate": below / n,
        "gamma": gamma,
        "gamma_source": source,
        "gamma_calibration": calibration,
    }


def _say(line: str) -> None:
    """A log line above the progress bar."""
    tqdm.write(line)  # keeps an active progress bar below the line


def _compile_notes(log: Callable[[str], None], name: str, where: str, first_episode: bool):
    """The `on_decision` callback of a compiling variant's episode: says how long each
    decision that compiled took (and, on the variant's first decision, when none did)."""
    count = [0]

    def note(d: dict[str, Any]) -> None:
        j = count[0]
        count[0] += 1
        branch = d["record"].get("branch")
        at = f"{where}, decision {j}" + (f", branch {branch}" if branch else "")
        if d["compiled"]:
            log(f"eval: {name}: compiled {d['compiled']} program(s) in {d['latency_s']:.1f} s ({at})")
        elif first_episode and j == 0:
            log(f"eval: {name}: nothing left to compile (compiled earlier); first decision {d['latency_s']:.2f} s")

    return note


def _replans_every_step(policy: Any) -> bool:
    """The policy fixes its own execute to 1 (the privileged baselines, tau0_jax.sim.policies)."""
    return getattr(policy, "execute", None) == 1


def _receding_horizon(executes: dict[str, int], horizons: dict[str, int | None], policies: dict[str, Any]) -> str:
    """One line: what each variant executes of how long a chunk."""
    parts = []
    for name, k in executes.items():
        own = " (privileged: replans every step)" if _replans_every_step(policies[name]) else ""
        parts.append(f"{name} {k}/{horizons[name] if horizons[name] is not None else '?'}{own}")
    return "eval: actions executed per decision / chunk length H: " + ", ".join(parts)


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


def _mcnemar(per: dict[str, dict[str, list[dict[str, Any]]]], name: str, tasks: list[str]) -> dict[str, Any]:
    """The exact McNemar test of `name` against BASELINE, episodes paired by (task, layout seed):
    b10 counts the pairs only `name` succeeded on, b01 those only BASELINE did."""

    def test(task_list: list[str]) -> dict[str, Any]:
        a = {(t, e["seed"]): e["success"] for t in task_list for e in per[name][t]}
        b = {(t, e["seed"]): e["success"] for t in task_list for e in per[BASELINE][t]}
        pairs = sorted(a.keys() & b.keys())
        return dataclasses.asdict(mcnemar_exact([a[k] for k in pairs], [b[k] for k in pairs]))

    return {"against": BASELINE, "overall": test(tasks), "tasks": {t: test([t]) for t in tasks}}


def evaluate(
    policies: dict[str, Any],
    tasks: list[str],
    *,
    episodes: int = 10,
    seed: int = EVAL_SEED,
    policy_seed: int | None = None,
    execute: int = EXECUTE,
    max_steps: int = MAX_STEPS,
    cameras: dict[str, str] | str | None = None,
    image_size: int = IMAGE_SIZE,
    control_hz: float = CONTROL_HZ,
    render_every: int = RENDER_EVERY,
    out: str | Path | None = None,
    sheets: bool = True,
    progress: bool | None = None,
    log: Callable[[str], None] | None = None,
    oracle: bool = False,
    goal_marker_size: float | None = None,
) -> dict[str, Any]:
    """Run every variant on every task (module docstring); write the report when `out` is set.
    `log` receives the progress lines (default: printed above the progress bar). `oracle`:
    try every candidate of every decision first (tau0_jax.sim.oracle). `goal_marker_size`:
    the goal marker's radius [m] (None: Meta-World's), as the demonstrations were rendered.
    `policy_seed`: the seed the policies were built with, recorded in the settings (None: `seed`)."""
    if not policies or not tasks or episodes < 1:
        raise ValueError(
            f"evaluate needs variants, tasks and episodes >= 1 (got {list(policies)}, {tasks}, {episodes})"
        )
    check_tasks(tasks)
    choosing = [n for n, p in policies.items() if getattr(p, "choose_by_oracle", False)]
    if choosing and not oracle:
        raise ValueError(f"variants {choosing} execute the oracle's choice: evaluate with oracle=True (--oracle)")
    cams = parse_cameras(cameras)
    can_render, render_note = rendering_available()
    sheets = sheets and can_render
    looking = [n for n, p in policies.items() if getattr(p, "needs_images", True)]
    if looking and not can_render:
        raise RuntimeError(f"variants {looking} look at images, but {render_note}")
    say = log if log is not None else _say
    first_view = next(iter(cams))
    executes = {n: execute_of(p, execute) for n, p in policies.items()}
    horizons = {n: getattr(p, "horizon", None) for n, p in policies.items()}
    say(_receding_horizon(executes, horizons, policies))
    compiling = {n for n, p in policies.items() if compiled_programs(p) is not None}
    per: dict[str, dict[str, list[dict[str, Any]]]] = {v: {t: [] for t in tasks} for v in policies}
    decisions: dict[str, list[dict[str, Any]]] = {v: [] for v in policies}  # every decision, in order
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
                goal_marker_size=goal_marker_size,
            ) as sim:
                for name, policy in policies.items():
                    for i in range(episodes):
                        views = (first_view,) if sheets and i == 0 else ()
                        notes = None
                        if name in compiling:
                            first = not decisions[name]
                            if first:
                                say(f"eval: {name}: first decision ({task}): compiling its programs not compiled yet …")
                            notes = _compile_notes(say, name, f"{task} episode {i}", first)
                        trial = Oracle(choose=name in choosing) if oracle else None
                        rec = run_episode(
                            sim, policy, seed + i, execute=execute, video_views=views, on_decision=notes, oracle=trial
                        )
                        decisions[name].extend(rec.decisions)
                        if views:
                            sheet_frames[name][task] = rec.frames[first_view]
                        timings: dict[str, list[float]] = {}
                        for d in rec.decisions:
                            for key, val in (d["record"].get("timings") or {}).items():
                                if isinstance(val, (int, float)):
                                    timings.setdefault(key, []).append(float(val))
                        detail: dict[str, Any] = {
                            "episode": i,
                            "seed": seed + i,
                            "success": rec.success,
                            "steps": rec.steps,
                            "success_step": rec.success_step,
                            "time_to_success_s": None if rec.success_step is None else rec.success_step / control_hz,
                            "decisions": len(rec.decisions),
                            "latency_s": [d["latency_s"] for d in rec.decisions],
                            "compiled": [d["compiled"] for d in rec.decisions],
                            "timings": timings,
                        }
                        if oracle:  # every decision's candidates and their outcomes
                            detail["oracle"] = [d["oracle"].to_json() for d in rec.decisions if "oracle" in d]
                        per[name][task].append(detail)
                        bar.update(1)
                        bar.set_postfix_str(f"{task} {name} {'ok' if rec.success else 'fail'}")
    finally:
        bar.close()
    results: dict[str, Any] = {
        "settings": {
            "tasks": list(tasks),
            "episodes": episodes,
            "seeds": [seed, seed + episodes - 1],
            "policy_seed": seed if policy_seed is None else policy_seed,
            "execute": execute,
            "horizon": horizons,
            "max_steps": max_steps,
            "control_hz": control_hz,
            "video_fps": control_hz / render_every,
            "cameras": cams,
            "image_size": image_size,
            "sheets": "written" if sheets else f"skipped ({render_note if not can_render else 'sheets=False'})",
            "oracle": oracle,
        },
        "variants": {},
        "seconds": round(time.perf_counter() - t_start, 1),
    }
    for name, policy in policies.items():
        all_eps = [e for t in tasks for e in per[name][t]]
        warm = [d for d in decisions[name] if not d["compiled"]]
        warm_timings: dict[str, list[float]] = {}
        for d in warm:
            for key, val in (d["record"].get("timings") or {}).items():
                if isinstance(val, (int, float)):
                    warm_timings.setdefault(key, []).append(float(val))
        results["variants"][name] = {
            "needs_images": bool(getattr(policy, "needs_images", True)),
            "execute": executes[name],
            "horizon": horizons[name],
            "replans_every_step": _replans_every_step(policy),
            "overall": _rate(all_eps),
            "latency": _latency([d["latency_s"] for d in warm]),
            "compile": _compile(decisions[name]),
            "timings": {k: _latency(v) for k, v in sorted(warm_timings.items())},
            "ttc": _ttc(policy, [d["record"] for d in decisions[name]]),
            "mcnemar_vs_vam": _mcnemar(per, name, tasks) if BASELINE in policies and name != BASELINE else None,
            "oracle": diagnostics([d["oracle"] for d in decisions[name] if "oracle" in d]) if oracle else None,
            "tasks": {t: {**_rate(per[name][t]), "episodes_detail": per[name][t]} for t in tasks},
        }
    if out is not None:
        write_report(results, out, sheet_frames if sheets else None)
    return results


def _fmt(x: float | None, scale: float = 1.0, digits: int = 2) -> str:
    return "—" if x is None else f"{x * scale:.{digits}f}"


def _gamma(ttc: dict[str, Any] | None) -> str:
    if ttc is None:
        return "—"
    if ttc["gamma"] is None:
        return ttc["gamma_source"]
    return f"{ttc['gamma']:.4g} ({ttc['gamma_source']})"


def _lar(ttc: dict[str, Any] | None) -> str:
    if ttc is None:
        return "—"
    return f"{ttc['lar_decisions']}/{ttc['decisions']} ({100 * ttc['lar_rate']:.0f} %)"


def _compiled(c: dict[str, Any]) -> str:
    return "—" if not c["decisions"] else f"{c['decisions']} decision(s), {c['seconds']:.1f} s"


def _calibration_line(name: str, ttc: dict[str, Any] | None) -> str | None:
    cal = None if ttc is None else ttc["gamma_calibration"]
    if cal is None:
        return None
    rcs = cal["best_rcs"]
    return (
        f"γ of {name} = {cal['gamma']:.4g}: the {cal['quantile']:g} quantile of the best S_RCS of {cal['windows']}"
        f" held-out windows of {', '.join(cal['shard_dirs'])} (seed {cal['seed']}; best S_RCS"
        f" {rcs['min']:.4g} … {rcs['max']:.4g})."
    )


def _mcnemar_cell(test: dict[str, Any] | None, task: str | None) -> str:
    """A variant's McNemar test against BASELINE on one task (None: overall), as "p (b10:b01)"."""
    if test is None:
        return "—"
    t = test["overall"] if task is None else test["tasks"][task]
    return f"{t['p_value']:.3g} ({t['b10']}:{t['b01']})"


def _oracle_row(name: str, o: dict[str, Any]) -> str:
    def rank(r: dict[str, Any] | None) -> list[str]:
        if r is None:
            return ["—", "—"]
        return [_fmt(r["spearman"]), f"{_fmt(r['top1'])} ({_fmt(r['top1_chance'])})"]

    reg, lar, gate, lr, div = o["regret"], o["lar"], o["gate"], o["long_run"], o["diversity"]
    cells = [
        name,
        str(o["decisions"]),
        str(o["proposals"]),
        f"{o['distinct']['decisions']} ({_fmt(o['distinct']['share'], 100, 0)} %)",
        *rank(o["rcs"]),
        *rank(o["acvs"]),
        _fmt(reg["mean"]),
        f"{reg['large']} ({_fmt(reg['large_share'], 100, 0)} %)",
        "—" if lar is None else f"{_fmt(lar['minus_best'])} / {_fmt(lar['minus_mean'])}",
        "—" if gate is None else _fmt(gate["auroc"]),
        "—" if gate is None else f"{_fmt(gate['lar_rate'], 100, 0)} %",
        f"{_fmt(lr['chosen'], 100, 0)} % / {_fmt(lr['best'], 100, 0)} %",
        f"{_fmt(div['within_rms'], digits=3)} / {_fmt(div['across_rms'], digits=3)}",
    ]
    return "| " + " | ".join(cells) + " |"


def _oracle_table(variants: dict[str, Any]) -> list[str]:
    rows = [_oracle_row(name, v["oracle"]) for name, v in variants.items() if v.get("oracle")]
    if not rows:
        return []
    return [
        "",
        'Oracle (every candidate tried from a snapshot, docs/inference.md "The per-decision oracle"):',
        "",
        (
            "| variant | decisions | N | outcomes differ | ρ(S_RCS) | top-1 S_RCS (chance) | ρ(J) | top-1 J (chance) |"
            " regret mean | large regret | LAR − best / − mean | gate AUROC | LAR rate | long-run chosen / best |"
            " diversity within / across |"
        ),
        "|---|---|---|---|---|---|---|---|---|---|---|---|---|---|---|",
        *rows,
        "",
        (
            "Outcome of a chunk: (success within its executed steps, max dense reward) ranked lexicographically;"
            " value = max reward + 10 · success. ρ and top-1: within a decision, over the decisions whose"
            " proposals' outcomes differ (chance: share of best proposals). Regret: value of the best proposal"
            f" minus the chosen chunk's; large: ≥ {LARGE_REGRET:g}. Gate AUROC: −max S_RCS against a large regret of"
            " the RCS pick. Long-run: the chunk succeeded or the scripted expert finishes the episode after it."
            " Diversity: RMS between a decision's proposals (Meta-World action units) / between proposals of"
            " different decisions of the same task."
        ),
    ]


def markdown(results: dict[str, Any]) -> str:
    s = results["settings"]
    variants = results["variants"]
    tested = any(v.get("mcnemar_vs_vam") for v in variants.values())
    own = [n for n, v in variants.items() if v["replans_every_step"]]
    replan_note = f" ({', '.join(own)}: every step, see below)" if own else ""
    lines = [
        "# Closed-loop evaluation (Meta-World)",
        "",
        (
            f"Tasks {', '.join(s['tasks'])}; {s['episodes']} episodes per task (layout seeds"
            f" {s['seeds'][0]}..{s['seeds'][1]}, shared by every variant;"
            f" policy seed {s.get('policy_seed', s['seeds'][0])}); execute {s['execute']} actions per"
            f" decision{replan_note}; at most {s['max_steps']} steps at {s['control_hz']:g} Hz; cameras"
            f" {s['cameras']} at {s['image_size']}×{s['image_size']}."
        ),
        "",
        "| variant | task | success | 95 % CI (Wilson) |"
        + (f" McNemar p vs {BASELINE} (b10:b01) |" if tested else "")
        + " mean time to success [s] |",
        "|---|---|---|---|" + ("---|" if tested else "") + "---|",
    ]
    for name, v in variants.items():
        test = v.get("mcnemar_vs_vam")
        for task, r in [*v["tasks"].items(), (None, v["overall"])]:
            lo, hi = r["ci95"]
            p = f" {_mcnemar_cell(test, task)} |" if tested else ""
            rate = f"{r['successes']}/{r['episodes']} ({_fmt(r['success_rate'], 100, 0)} %)"
            lines.append(
                f"| {name} | {task or '**all**'} | {rate} | [{100 * lo:.0f} %, {100 * hi:.0f} %] |{p}"
                f" {_fmt(r['mean_time_to_success_s'])} |"
            )
    lines += [
        "",
        "| variant | looks | execute / H | warm decisions | latency mean [ms] | latency p95 [ms] | compile | γ | LAR |",
        "|---|---|---|---|---|---|---|---|---|",
    ]
    for name, v in variants.items():
        lat = v["latency"]
        replans = " (replans every step)" if v["replans_every_step"] else ""
        lines.append(
            f"| {name} | {'yes' if v['needs_images'] else 'no'} | {v['execute']} / {v['horizon'] or '—'}{replans} |"
            f" {lat['n']} | {_fmt(lat['mean_s'], 1e3)} | {_fmt(lat['p95_s'], 1e3)} | {_compiled(v['compile'])} |"
            f" {_gamma(v['ttc'])} | {_lar(v['ttc'])} |"
        )
    notes = [
        (
            "Latency: wall time of `policy.infer` over the warm decisions (no JIT program compiled during them);"
            " compile: the decisions during which one did, with their total wall time. LAR: decisions that took"
            " the ACVS + LAR branch (best S_RCS < γ)."
        )
    ]
    if own:
        notes.append(
            f"Privileged rows ({', '.join(own)}) replan every step (execute 1) whatever the other rows execute:"
            " their chunk look-ahead holds the objects still."
        )
    if tested:
        notes.append(
            f"McNemar: the exact two-sided test of each row against {BASELINE} on the same episodes (paired by task"
            f" and layout seed); b10 = episodes only the row succeeded on, b01 = only {BASELINE}."
        )
    notes += [line for name, v in variants.items() if (line := _calibration_line(name, v["ttc"]))]
    notes.append(f"Contact sheets: {s['sheets']}. Wall time {results['seconds']} s.")
    for note in notes:
        lines += ["", note]
    lines += _oracle_table(variants)
    lines.append("")
    return "\n".join(lines)


def summary(results: dict[str, Any]) -> list[str]:
    """The console lines of a run: per variant its successes, warm latency and compile time,
    and for TTC variants γ and the LAR rate."""
    lines = []
    for name, v in results["variants"].items():
        o, lat, c = v["overall"], v["latency"], v["compile"]
        lo, hi = o["ci95"]
        compile_note = f"; compile {c['seconds']:.1f} s ({c['decisions']} decision(s))" if c["decisions"] else ""
        lines.append(
            f"eval: {name}: {o['successes']}/{o['episodes']} succeeded ({100 * o['success_rate']:.0f}%, 95% CI"
            f" {100 * lo:.0f}-{100 * hi:.0f}%); warm decision latency mean {_fmt(lat['mean_s'], 1e3, 1)} ms,"
            f" p95 {_fmt(lat['p95_s'], 1e3, 1)} ms ({lat['n']} decisions){compile_note}"
        )
        ttc = v["ttc"]
        if ttc is not None:
            cal = ttc["gamma_calibration"]
            gamma = (
                f"{cal['gamma']:.4g}, calibrated: the {cal['quantile']:g} quantile of the best S_RCS of"
                f" {cal['windows']} held-out windows"
                if cal
                else _gamma(ttc)
            )
            lines.append(f"eval: {name}: γ = {gamma}; LAR branch on {_lar(ttc)} of the decisions")
        o = v.get("oracle")
        if o:
            rcs = o["rcs"] or {}
            lines.append(
                f"eval: {name}: oracle: outcomes differ in {o['distinct']['decisions']}/{o['decisions']} decisions;"
                f" regret mean {_fmt(o['regret']['mean'])}, large {o['regret']['large']};"
                f" top-1 S_RCS {_fmt(rcs.get('top1'))} (chance {_fmt(rcs.get('top1_chance'))})"
            )
        test = v.get("mcnemar_vs_vam")
        if test:
            t = test["overall"]
            lines.append(f"eval: {name}: McNemar against {BASELINE}: p = {t['p_value']:.3g} ({t['b10']}:{t['b01']})")
    return lines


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
