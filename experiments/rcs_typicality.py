"""What does S_RCS rank a decision's proposals by, if not by outcome?

RCS scores how well VAM re-denoises a candidate: how typical it is of VAM's conditional
action distribution. On the decision banks it does not rank the proposals by their true
outcome (within-decision Spearman ≈ 0). This measures, within decisions, what it does rank
by: the proposal's distance from the decision's mean proposal (the medoid is the most
typical), its magnitude and its translation (the sum of |Δxyz| over the chunk), and how
the outcome relates to the same quantities, per task and overall.

    python -m experiments.rcs_typicality --bank runs/critic_curve --json experiments/results/rcs_typicality.json
"""

from __future__ import annotations

import argparse
import json
from pathlib import Path
from typing import Any

import numpy as np

from tau0_jax.base.stats import spearman


def within(a: np.ndarray, b: np.ndarray) -> dict[str, float | int]:
    """Mean within-decision Spearman of a [D, N] against b [D, N] over decisions where both vary."""
    rho = [spearman(x, y) for x, y in zip(a, b, strict=True) if np.ptp(x) > 0 and np.ptp(y) > 0]
    rho = [0.0 if np.isnan(r) else r for r in rho]
    return {"spearman": float(np.mean(rho)) if rho else 0.0, "decisions": len(rho)}


def report(bank: Path) -> dict[str, Any]:
    z = dict(np.load(bank / "bank.npz"))
    tasks = json.loads((bank / "collect.json").read_text())["tasks"]
    mask = z["action_mask"][:, None] > 0
    c = np.where(mask, z["candidates"], 0.0)
    dims = np.nonzero(z["action_mask"].max((0, 1)) > 0)[0]
    quantities = {
        "closeness to the decision's mean proposal": -np.sqrt(((c - c.mean(1, keepdims=True)) ** 2).sum((-1, -2))),
        "smallness (minus the chunk's norm)": -np.sqrt((c**2).sum((-1, -2))),
        "stillness (minus the translation, sum of |xyz|)": -np.abs(c[..., dims[:3]]).sum((-1, -2)),
    }
    s, v = z["policy_scores"], z["value"]
    groups = {"all": np.ones(len(v), bool)} | {t: z["task"] == i for i, t in enumerate(tasks)}
    rows = {}
    for g, k in groups.items():
        rows[g] = {
            "S_RCS vs outcome": within(s[k], v[k]),
            **{f"S_RCS vs {name}": within(s[k], q[k]) for name, q in quantities.items()},
            **{f"outcome vs {name}": within(v[k], q[k]) for name, q in quantities.items()},
        }
    return {"bank": str(bank), "decisions": len(v), "rows": rows}


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--bank", required=True, help="a decision bank (bank.npz with policy_scores)")
    p.add_argument("--json", default=None, help="write the report here")
    args = p.parse_args(argv)
    rep = report(Path(args.bank))
    if args.json:
        Path(args.json).write_text(json.dumps(rep, indent=1))
    names = list(rep["rows"]["all"])
    print("| within-decision Spearman | " + " | ".join(rep["rows"]) + " |")
    print("|---|" + "---|" * len(rep["rows"]))
    for n in names:
        print(f"| {n} | " + " | ".join(f"{r[n]['spearman']:+.2f}" for r in rep["rows"].values()) + " |")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
