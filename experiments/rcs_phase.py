"""Where in an episode does an RCS row fall behind plain VAM? Closed-loop oracle records by
decision index.

Each `tau0 eval --set oracle=true` results file holds, for every decision of every episode,
the outcome of each proposal tried from that state (tau0_jax.sim.oracle). This reads one
task's episodes of several rows and reports, per decision index t (t·execute control steps
into the episode), over the episodes still running at t:

- `value`: the 8-step value of the executed chunk (max shaped reward + 10·success);
- `long_run`: the share of decisions after which the scripted expert can still finish;
- `pick_regret` and `proposal0_regret`: the 8-step regret of the executed chunk and of
  proposal 0 (the chunk plain VAM would run in that state), where a row has N > 1.

A row whose picks are no worse than proposal 0 at every t, and whose long run still falls
behind plain VAM's from some t on, loses across decisions, not at any one of them.

Per window of decision indices (`--windows`, e.g. 0-2,3-8,9-), the pick's regret minus
proposal 0's, pooled over the window's decisions, with a 95 % bootstrap interval over episodes
(the unit that is independent).

    python -m experiments.rcs_phase --task drawer-open-v3 \
        --row plain=runs/plain_oracle/drawer-open-v3/results.json \
        --row relative=runs/rcs_relative_row/drawer-open-v3/results.json \
        --windows 0-2,3-8,9- --json experiments/results/rcs_phase.json
"""

from __future__ import annotations

import argparse
import json
from pathlib import Path
from typing import Any

import numpy as np

from experiments.paired_rows import read_results


def decisions_by_index(file: str, task: str) -> tuple[int, list[list[dict[str, Any]]]]:
    """(successes, [per episode: its oracle records in decision order]) of the one row of the
    results file `file` on `task`."""
    results = read_results(file)
    if len(results["variants"]) != 1:
        raise SystemExit(f"rcs_phase: one row per results file, {file} has {sorted(results['variants'])}")
    row = next(iter(results["variants"].values()))
    if task not in row["tasks"]:
        raise SystemExit(f"rcs_phase: no {task} in {file} (tasks: {sorted(row['tasks'])})")
    episodes = row["tasks"][task]["episodes_detail"]
    if any("oracle" not in e for e in episodes):
        raise SystemExit(f"rcs_phase: {file} has no oracle records (run tau0 eval with --set oracle=true)")
    return sum(bool(e["success"]) for e in episodes), [e["oracle"] for e in episodes]


def by_index(episodes: list[list[dict[str, Any]]]) -> dict[str, list[float | None]]:
    """Per decision index: the means listed in the module docstring (None where no episode
    reached that index, or no proposal but the executed one exists)."""
    T = max(len(e) for e in episodes)
    out: dict[str, list[float | None]] = {
        k: [] for k in ("episodes", "value", "long_run", "pick_regret", "proposal0_regret")
    }
    for t in range(T):
        at = [e[t] for e in episodes if len(e) > t]
        values = [np.array([o["value"] for o in d["outcomes"]]) for d in at]
        chosen = [d["chosen"] for d in at]
        out["episodes"].append(len(at))
        out["value"].append(float(np.mean([v[c] for v, c in zip(values, chosen, strict=True)])))
        out["long_run"].append(float(np.mean([d["outcomes"][d["chosen"]]["long_run"] for d in at])))
        several = [(v, c) for v, c in zip(values, chosen, strict=True) if len(v) > 1]
        out["pick_regret"].append(float(np.mean([v.max() - v[c] for v, c in several])) if several else None)
        out["proposal0_regret"].append(float(np.mean([v.max() - v[0] for v, _ in several])) if several else None)
    return out


def window_difference(episodes: list[list[dict[str, Any]]], lo: int, hi: int | None, draws: int = 2000) -> dict:
    """Mean over the decisions with index in [lo, hi] (hi None: to the end) of the pick's regret
    minus proposal 0's (= value of proposal 0 − value of the pick), and its 95 % bootstrap
    interval over episodes; None without decisions of N > 1 there."""
    sums = np.zeros(len(episodes))
    counts = np.zeros(len(episodes))
    for i, e in enumerate(episodes):
        for t, d in enumerate(e):
            if t < lo or (hi is not None and t > hi) or len(d["outcomes"]) < 2:
                continue
            sums[i] += d["outcomes"][0]["value"] - d["outcomes"][d["chosen"]]["value"]
            counts[i] += 1
    if counts.sum() == 0:
        return {"decisions": 0, "difference": None, "ci95": None}
    rng = np.random.default_rng(0)
    idx = rng.integers(0, len(episodes), size=(draws, len(episodes)))
    with np.errstate(invalid="ignore", divide="ignore"):
        boots = sums[idx].sum(axis=1) / counts[idx].sum(axis=1)
    lo95, hi95 = np.nanpercentile(boots, [2.5, 97.5])
    return {"decisions": int(counts.sum()), "difference": float(sums.sum() / counts.sum()), "ci95": [lo95, hi95]}


def parse_windows(text: str) -> list[tuple[int, int | None]]:
    """ "0-2,3-8,9-" -> [(0, 2), (3, 8), (9, None)]."""
    out = []
    for part in text.split(","):
        a, sep, b = part.partition("-")
        if not sep or not a.isdigit() or (b and not b.isdigit()):
            raise SystemExit(f"rcs_phase: window {part!r} is not LO-HI or LO- (decision indices)")
        out.append((int(a), int(b) if b else None))
    return out


def markdown(report: dict[str, Any]) -> str:
    rows = report["rows"]
    T = max(len(r["long_run"]) for r in rows.values())
    lines = [f"{report['task']}: the expert's long run after the executed chunk, by decision index", ""]
    lines += ["| row (successes) | " + " | ".join(str(t) for t in range(T)) + " |", "|---|" + "---|" * T]
    for name, r in rows.items():
        cells = [f"{x:.2f}" for x in r["long_run"]] + [""] * (T - len(r["long_run"]))
        lines.append(f"| {name} ({r['successes']}) | " + " | ".join(cells) + " |")
    for name, r in rows.items():
        for w, d in r.get("windows", {}).items():
            if d["difference"] is not None:
                lines.append(
                    f"- {name}, decisions {w}: pick's regret − proposal 0's {d['difference']:+.4f} "
                    f"[{d['ci95'][0]:+.4f}, {d['ci95'][1]:+.4f}] over {d['decisions']} decisions"
                )
    return "\n".join(lines)


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--task", required=True, help="the task whose episodes are read")
    p.add_argument("--row", action="append", required=True, help="NAME=FILE: a tau0 eval results.json, repeatable")
    p.add_argument("--windows", default="0-2,3-8,9-", help="windows of decision indices, LO-HI or LO-")
    p.add_argument("--json", default=None, help="write the report here")
    args = p.parse_args(argv)
    windows = parse_windows(args.windows)
    rows: dict[str, Any] = {}
    for spec in args.row:
        name, sep, file = spec.partition("=")
        if not sep or not file:
            raise SystemExit(f"rcs_phase: {spec!r} is not NAME=FILE")
        successes, episodes = decisions_by_index(file, args.task)
        rows[name] = {"file": file, "successes": successes, **by_index(episodes)}
        rows[name]["windows"] = {
            f"{lo}-{'' if hi is None else hi}": window_difference(episodes, lo, hi) for lo, hi in windows
        }
    report = {"task": args.task, "rows": rows}
    if args.json:
        Path(args.json).write_text(json.dumps(report, indent=1))
    print(markdown(report))
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
