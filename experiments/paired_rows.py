"""Pair rows of several `tau0 eval` / benchmark runs by (task, layout seed, policy seed) against a baseline
row: successes with Wilson intervals, the exact McNemar test and the paired difference, per
task and overall, and each row's closed-loop oracle diagnostics when its run had `--oracle`.

    python -m experiments.paired_rows --baseline vam=runs/bench/table/vam/results.json \\
        --row vam-rcs=runs/rcs_row/push-v3/results.json,runs/rcs_row/drawer-open-v3/results.json \\
        --out experiments/results/metaworld_rcs_300.json

A row may come from several results files (tasks run in separate processes, layouts in
batches, or replicates with another `--set policy_seed=`); only the (task, layout seed,
policy seed) triples present in both the row and the baseline count. A file without a policy
seed was run when the policies' seed was the first layout seed.
`LABEL:NAME=...` names a row LABEL in the output (two runs of one variant).
With two rows or more, `holm` holds each row's overall McNemar p adjusted over the rows
compared with the baseline (Holm 1979), the family the done-when of a table row names.
"""

from __future__ import annotations

import argparse
import json
from pathlib import Path
from typing import Any

from tau0_jax.base.stats import holm, mcnemar_exact, wilson_interval

Key = tuple[str, int, int]  # (task, layout seed, policy seed)


def read_results(file: str) -> dict[str, Any]:
    """A `tau0 eval` results.json, or a refusal that names the file (missing, truncated, not JSON)."""
    try:
        return json.loads(Path(file).read_text())
    except (OSError, json.JSONDecodeError) as e:
        raise SystemExit(f"cannot read the results file {file}: {e}") from e


def policy_seed_of(file: str, results: dict[str, Any]) -> int:
    """The policies' seed a results file ran with; a file without one ran when it was the first
    layout seed. Refuses, naming the file, a file that records neither."""
    settings = results.get("settings", {})
    if "policy_seed" not in settings and "seeds" not in settings:
        raise SystemExit(f"paired_rows: {file} has neither settings.policy_seed nor settings.seeds (a tau0 eval file?)")
    return int(settings["policy_seed"] if "policy_seed" in settings else settings["seeds"][0])


def load_row(spec: str) -> tuple[str, dict[Key, bool], list[dict[str, Any]]]:
    """`[LABEL:]NAME=FILE[,FILE...]` -> (LABEL or NAME, {(task, layout seed, policy seed):
    success}, the files' oracle diagnostics). NAME is the row in the files; LABEL tells apart two runs of one row
    (e.g. the same variant with another setting); neither holds "=" or ":"."""
    head, sep, files = spec.partition("=")
    if not sep or not files:
        raise SystemExit(f"paired_rows: {spec!r} is not [LABEL:]NAME=FILE[,FILE...]")
    label, _, name = head.rpartition(":")
    label = label or name
    outcomes: dict[Key, bool] = {}
    oracle = []
    for file in files.split(","):
        results = read_results(file)
        variants = results["variants"]
        policy_seed = policy_seed_of(file, results)
        if name not in variants:
            raise SystemExit(f"paired_rows: {file} has no row {name!r} (rows: {sorted(variants)})")
        row = variants[name]
        for task, t in row["tasks"].items():
            for e in t["episodes_detail"]:
                key = (task, int(e["seed"]), policy_seed)
                if key in outcomes:
                    raise SystemExit(f"paired_rows: {file} repeats {name} on {key} (task, layout, policy seed)")
                outcomes[key] = bool(e["success"])
        if row.get("oracle"):
            oracle.append({"file": file, **row["oracle"]})
    return label, outcomes, oracle


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--baseline", required=True, help="NAME=FILE[,FILE...]: the row the others are paired with")
    p.add_argument("--row", action="append", required=True, help="[LABEL:]NAME=FILE[,FILE...], repeatable")
    p.add_argument("--out", default=None, help="write the JSON here")
    args = p.parse_args(argv)
    base_name, base, _ = load_row(args.baseline)
    out: dict[str, Any] = {"baseline": base_name, "rows": {}}
    for spec in args.row:
        name, row, oracle = load_row(spec)
        keys = sorted(row.keys() & base.keys())
        if not keys:
            raise SystemExit(f"paired_rows: {name} and {base_name} share no (task, layout seed, policy seed)")
        tasks = sorted({k[0] for k in keys})

        def cell(ks: list[Key], r: dict = row) -> dict[str, Any]:
            a, b = [r[k] for k in ks], [base[k] for k in ks]
            test = mcnemar_exact(a, b)
            lo, hi = wilson_interval(sum(a), len(a))
            return {
                "episodes": len(ks),
                "successes": sum(a),
                "baseline_successes": sum(b),
                "ci95": [lo, hi],
                "difference": test.difference,
                "difference_ci95": list(test.difference_ci95),
                "b10": test.b10,
                "b01": test.b01,
                "p_value": test.p_value,
            }

        out["rows"][name] = {
            "overall": cell(keys),
            "tasks": {t: cell([k for k in keys if k[0] == t]) for t in tasks},
            "policy_seeds": {str(s): cell([k for k in keys if k[2] == s]) for s in sorted({k[2] for k in keys})},
            "oracle_diagnostics": oracle,
        }
        o = out["rows"][name]["overall"]
        print(
            f"{name}: {o['successes']}/{o['episodes']} against {base_name} {o['baseline_successes']}/{o['episodes']}, "
            f"Δ {100 * o['difference']:+.1f} pt, McNemar p = {o['p_value']:.3g} ({o['b10']}:{o['b01']})"
        )
        for t in tasks:
            c = out["rows"][name]["tasks"][t]
            print(f"  {t}: {c['successes']} vs {c['baseline_successes']} of {c['episodes']}, p = {c['p_value']:.3g}")
    names = list(out["rows"])
    if len(names) > 1:
        adjusted = holm([out["rows"][n]["overall"]["p_value"] for n in names])
        out["holm"] = {n: float(p) for n, p in zip(names, adjusted, strict=True)}
        print("Holm over the rows: " + ", ".join(f"{n} {p:.3g}" for n, p in out["holm"].items()))
    if args.out:
        Path(args.out).write_text(json.dumps(out, indent=1))
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
