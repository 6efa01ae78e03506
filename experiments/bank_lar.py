"""LAR variants judged by the oracle, offline: which rectification gives the best chunk?

A bank collected with `python -m experiments.decision_bank --set lar_future_times=(…)
--set lar_rollout_steps=(…)` holds, per decision, the true outcome of the N proposals and of
every LAR variant's chunk (ACVS rollouts of the proposals with S Euler steps, the LAR query
on the best rollout with the imagined future at u_z; `ttc.rectify`), and ACVS's J [S, N].
The oracle judged each chunk from the decision's exact simulator state; the policy executed
its RCS pick, so every variant sees the same decisions. This reports, per rectification:

- its mean value minus the best proposal's, the mean proposal's, the RCS pick's and the plain
  sample's (proposal 0), in reward units (negative: worse), with a 95 % interval of the
  difference to the RCS pick from a bootstrap over episodes (an episode's decisions are not
  independent);
- how often it is at least as good as the best proposal, and its large-regret share;
- for "ACVS select" (execute argmax J, no LAR query): the same, and J's within-decision
  Spearman and top-1 agreement against the outcome;
- with `--critic DIR`, the ranking critic's pick among the proposals, for comparison.

    python -m experiments.bank_lar --bank runs/bank_lar --critic runs/critic_select/critic \\
        --json experiments/results/bank_lar.json

This is the offline criterion docs/inference.md ("LAR variants") names: a rectification
that does not beat the RCS pick here is not worth a closed-loop row.
"""

from __future__ import annotations

import json
from pathlib import Path
from typing import Any

import numpy as np

from experiments import bank_cli

BOOTSTRAP = 2000


def _interval(diff: np.ndarray, cluster: np.ndarray, seed: int = 0) -> list[float]:
    """95 % bootstrap interval of the mean of diff [D], resampling whole clusters (episodes)."""
    ids = np.unique(cluster)
    sums = np.array([diff[cluster == c].sum() for c in ids])
    counts = np.array([(cluster == c).sum() for c in ids])
    rng = np.random.default_rng(seed)
    draws = rng.integers(0, len(ids), size=(BOOTSTRAP, len(ids)))
    means = sums[draws].sum(1) / counts[draws].sum(1)
    return [float(np.quantile(means, 0.025)), float(np.quantile(means, 0.975))]


def chunk_row(chosen: np.ndarray, value: np.ndarray, rcs_pick: np.ndarray, cluster: np.ndarray) -> dict[str, Any]:
    """Statistics of a rectification whose chunk has value `chosen` [D] at each decision."""
    from tau0_jax.sim.oracle import LARGE_REGRET  # loaded after main() set the CPU environment

    best = value.max(1)
    rcs = value[np.arange(len(value)), rcs_pick]
    vs_rcs = chosen - rcs
    return {
        "minus_best": float(np.mean(chosen - best)),
        "minus_mean": float(np.mean(chosen - value.mean(1))),
        "minus_plain": float(np.mean(chosen - value[:, 0])),
        "minus_rcs": float(np.mean(vs_rcs)),
        "minus_rcs_ci95": _interval(vs_rcs, cluster),
        "beats_rcs": float(np.mean(vs_rcs > 0)),
        "loses_to_rcs": float(np.mean(vs_rcs < 0)),
        "at_least_best": float(np.mean(chosen >= best)),
        "large_regret_share": float(np.mean(best - chosen >= LARGE_REGRET)),
    }


def report(bank: Path, critic_dir: Path | None) -> dict[str, Any]:
    from experiments.decision_bank import rank_summary  # loaded after main() set the CPU environment

    z = dict(np.load(bank / "bank.npz"))
    info = json.loads((bank / "collect.json").read_text())
    if "lar_value" not in z:
        raise SystemExit(f"bank_lar: {bank / 'bank.npz'} has no lar_value (collect with lar_future_times)")
    labels, steps = info["lar_variants"], info["config"]["lar_rollout_steps"]
    value = z["value"]
    d = np.arange(len(value))
    rcs_pick = np.argmax(z["policy_scores"], 1)
    cluster = z["episode"] * 100 + z["task"]
    rows: dict[str, Any] = {
        "plain (proposal 0)": chunk_row(value[:, 0], value, rcs_pick, cluster),
        "RCS pick (executed)": chunk_row(value[d, rcs_pick], value, rcs_pick, cluster),
    }
    for si, s in enumerate(steps):
        j = z["lar_J"][:, si]
        rows[f"ACVS select, {s} rollout steps"] = chunk_row(value[d, np.argmax(j, 1)], value, rcs_pick, cluster) | {
            "rank": rank_summary(j, value)
        }
    for ei, label in enumerate(labels):
        rows[label] = chunk_row(z["lar_value"][:, ei], value, rcs_pick, cluster)
    if critic_dir is not None:
        from tau0_jax.inference.critic import Critic  # loaded after main() set the CPU environment

        critic = Critic.load(critic_dir)
        s = critic.ensemble_scores(critic.features(z["state"], z["task"], z["candidates"], z["context_latents"]))
        rows[f"critic select ({critic_dir})"] = chunk_row(value[d, np.argmax(s, 1)], value, rcs_pick, cluster) | {
            "rank": rank_summary(s, value)
        }
    rows["oracle (best proposal)"] = chunk_row(value.max(1), value, rcs_pick, cluster)
    return {
        "bank": str(bank),
        "acvs": info["config"]["acvs"],
        "tasks": info["tasks"],
        "layouts": info["layouts"],
        "decisions": len(value),
        "episodes": len(np.unique(cluster)),
        "successes": info["successes"],
        "rows": rows,
    }


def markdown(rep: dict[str, Any]) -> str:
    lines = [
        "| chunk executed | − best | − mean | − plain | − RCS pick [95 %] | beats / loses to RCS | ≥ best | large |",
        "|---|---|---|---|---|---|---|---|",
    ]
    for name, r in rep["rows"].items():
        lo, hi = r["minus_rcs_ci95"]
        lines.append(
            f"| {name} | {r['minus_best']:+.4f} | {r['minus_mean']:+.4f} | {r['minus_plain']:+.4f} | "
            f"{r['minus_rcs']:+.4f} [{lo:+.4f}, {hi:+.4f}] | {r['beats_rcs']:.2f} / {r['loses_to_rcs']:.2f} | "
            f"{r['at_least_best']:.2f} | {r['large_regret_share']:.3f} |"
        )
    return "\n".join(lines)


def main(argv: list[str] | None = None) -> int:
    return bank_cli.report_main(
        argv,
        __doc__,
        report,
        markdown,
        bank_help="a decision bank collected with lar_future_times",
        critic_help="a critic directory (tau0_jax.inference.critic) to compare",
    )


if __name__ == "__main__":
    raise SystemExit(main())
