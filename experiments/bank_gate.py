"""Which gate value flags the decisions where the RCS pick loses much? Measured on a bank.

The paper invokes ACVS "only when the sampled candidates appear unreliable" (Alg. 1: best
S_RCS < γ). A gate is worth its threshold when its value separates the decisions whose RCS
pick has a large regret (`oracle.LARGE_REGRET`, fixed before any result) from the others.
Per candidate gate value g (low g = unreliable = take the ACVS branch), this reports the
AUROC of −g for a large regret on the held-out decisions (odd episodes), and the LAR rate
and the share of large regrets caught when γ is the q-quantile of g on the calibration
decisions (even episodes):

- `best S_RCS` (the paper's) and `margin S_RCS` (best minus the others' mean; `ttc.gate_value`);
- `proposal agreement` (`TTCConfig.gate = "agreement"`): minus the mean RMS distance between
  a decision's proposals (`ttc.proposal_disagreement`, model units, the embodiment's dims):
  when VAM's own samples disagree, which one runs matters; needs nothing but the proposals;
- with `--critic DIR`, `critic margin`: minus the spread (max − min) of the critic's scores;
- each of those reversed (`−g`): a gate may flag the opposite of what its name suggests.

The gate to use is the one with the highest AUROC on the *calibration* decisions; the held-out
AUROC (with a 95 % bootstrap interval over episodes) is the measurement.

    python -m experiments.bank_gate --bank runs/critic_curve --critic runs/critic_curve/critic \\
        --json experiments/results/bank_gate.json
"""

from __future__ import annotations

from pathlib import Path
from typing import Any

import numpy as np

from experiments import bank_cli

QUANTILES = (0.1, 0.25, 0.5)


def gate_values(z: dict[str, np.ndarray], critic_scores: np.ndarray | None) -> dict[str, np.ndarray]:
    """Each gate's value g [D] (higher = more reliable)."""
    from tau0_jax.inference.ttc import proposal_disagreement  # loaded after main() set the CPU environment

    s = z["policy_scores"].astype(np.float64)
    best = s.max(1)
    others = (s.sum(1) - best) / (s.shape[1] - 1)
    gates = {
        "best S_RCS (the paper's)": best,
        "margin S_RCS": best - others,
        "proposal agreement": -proposal_disagreement(z["candidates"], z["action_mask"]),
    }
    if critic_scores is not None:
        gates["critic margin"] = -np.ptp(critic_scores, axis=1)
    return gates | {f"{name}, reversed": -g for name, g in gates.items()}


def auroc_interval(score: np.ndarray, label: np.ndarray, cluster: np.ndarray, draws: int = 1000) -> list[float]:
    """95 % bootstrap interval of the AUROC of score for label, resampling episodes."""
    from tau0_jax.base.stats import auroc  # loaded after main() set the CPU environment

    ids = np.unique(cluster)
    rows = [np.nonzero(cluster == c)[0] for c in ids]
    rng = np.random.default_rng(0)
    out = []
    for _ in range(draws):
        idx = np.concatenate([rows[i] for i in rng.integers(0, len(ids), len(ids))])
        if 0 < label[idx].sum() < len(idx):
            out.append(auroc(list(score[idx]), list(label[idx])))
    return [float(np.quantile(out, 0.025)), float(np.quantile(out, 0.975))]


def report(bank: Path, critic_dir: Path | None) -> dict[str, Any]:
    from tau0_jax.base.stats import auroc  # loaded after main() set the CPU environment
    from tau0_jax.sim.oracle import LARGE_REGRET  # loaded after main() set the CPU environment

    z = dict(np.load(bank / "bank.npz"))
    value = z["value"]
    pick = np.argmax(z["policy_scores"], 1)
    regret = value.max(1) - value[np.arange(len(value)), pick]
    large = regret >= LARGE_REGRET
    held = z["episode"] % 2 == 1
    critic_scores = None
    if critic_dir is not None:
        from tau0_jax.inference.critic import Critic  # loaded after main() set the CPU environment

        critic = Critic.load(critic_dir)
        x = critic.features(z["state"], z["task"], z["candidates"], z["context_latents"])
        critic_scores = critic.ensemble_scores(x)
    rows = {}
    cluster = z["episode"] * 100 + z["task"]
    for name, g in gate_values(z, critic_scores).items():
        row: dict[str, Any] = {
            "auroc_calibration": float(auroc(list(-g[~held]), list(large[~held]))),
            "auroc": float(auroc(list(-g[held]), list(large[held]))),
            "auroc_ci95": auroc_interval(-g[held], large[held], cluster[held]),
        }
        for q in QUANTILES:
            gamma = float(np.quantile(g[~held], q))
            below = g[held] < gamma
            row[f"q={q}"] = {
                "gamma": gamma,  # what TTCConfig.gamma would be for this gate (TTCConfig.gate)
                "lar_rate": float(below.mean()),
                "caught": float(below[large[held]].mean()) if large[held].any() else None,
            }
        rows[name] = row
    chosen = max(rows, key=lambda k: rows[k]["auroc_calibration"])
    return {
        "chosen_by_calibration": chosen,
        "bank": str(bank),
        "critic": None if critic_dir is None else str(critic_dir),
        "held_out_decisions": int(held.sum()),
        "large_regret_threshold": LARGE_REGRET,
        "large_regrets_held_out": int(large[held].sum()),
        "large_regrets_calibration": int(large[~held].sum()),
        "gates": rows,
    }


def markdown(rep: dict[str, Any]) -> str:
    count = f"{rep['large_regrets_held_out']} large regrets among {rep['held_out_decisions']} held-out decisions"
    head = " | ".join(f"LAR rate / caught at q={q}" for q in QUANTILES)
    lines = [
        f"| gate value | AUROC calibration | AUROC held out [95 %] | {head} |",
        "|---|---|---|" + "---|" * len(QUANTILES),
    ]
    for name, r in rep["gates"].items():
        cells = []
        for q in QUANTILES:
            c = r[f"q={q}"]
            caught = "—" if c["caught"] is None else f"{c['caught']:.2f}"
            cells.append(f"{c['lar_rate']:.2f} / {caught}")
        lo, hi = r["auroc_ci95"]
        mark = " (chosen)" if name == rep["chosen_by_calibration"] else ""
        lines.append(
            f"| {name}{mark} | {r['auroc_calibration']:.2f} | {r['auroc']:.2f} [{lo:.2f}, {hi:.2f}] | "
            + " | ".join(cells)
            + " |"
        )
    return count + "\n\n" + "\n".join(lines)


def main(argv: list[str] | None = None) -> int:
    return bank_cli.report_main(
        argv,
        __doc__,
        report,
        markdown,
        bank_help="a decision bank (bank.npz)",
        critic_help="a critic directory for the critic-margin gate",
    )


if __name__ == "__main__":
    raise SystemExit(main())
