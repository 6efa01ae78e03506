"""Probes of the decision bank: is the ranking of a decision's candidates by true outcome
learnable from what the policy sees, and from which inputs?

`experiments/decision_bank.py` measured that no score of the policy ranks a decision's N = 4
proposals by their oracle outcome (Spearman ≈ 0 for RCS, 0.12 for the counterfactual ACVS's
J). This script fits small scorers on the calibration decisions (even episodes) of a bank
and measures them on the held-out ones (odd episodes), with the bank's own statistics
(`decision_bank.rank_summary`: within-decision Spearman, top-1 with ties split, regret):

    inputs   state+action   the robot state, the candidate chunk (masked dims), the task
             +context       ... and the clean context latents the policy conditions on
             +J             ... and the counterfactual ACVS's J of the candidate
    loss     pairwise       logistic loss on every pair of a decision's candidates whose
                            outcomes differ, weighted by the difference (a ranking loss)
             regression     squared error on the outcome (the reward head's kind of target)

A probe is the ranking critic's MLP (tau0_jax.inference.critic: one hidden layer of
`--hidden` units, weight decay, z-scored features, full-batch Adam) with either loss; 20 % of
the calibration decisions choose the step count (early stopping on their Spearman). Each
probe is fitted with `--seeds` seeds and reported as mean ± sd over seeds. Nothing here
changes the bank.

    python -m experiments.bank_probe --bank runs/bank_cf --out experiments/results/bank_probe.json
"""

from __future__ import annotations

import argparse
import json
import os
import time
from pathlib import Path
from typing import Any

import numpy as np

INPUTS = ("state+action", "+context", "+J")
LOSSES = ("pairwise", "regression")


def dims(z: dict[str, np.ndarray]) -> dict[str, Any]:
    """What `features` selects, fixed by the bank: the embodiment's state and action dims
    and the number of tasks."""
    return {
        "state_dims": np.nonzero(z["state_mask"].max(0) > 0)[0],
        "action_dims": np.nonzero(z["action_mask"].max((0, 1)) > 0)[0],
        "num_tasks": int(z["task"].max()) + 1,
    }


def features(z: dict[str, np.ndarray], cf_j: np.ndarray | None, inputs: str, sel: dict[str, Any]) -> np.ndarray:
    """[D, N, F] per-candidate features (tau0_jax.inference.critic.features), with the
    counterfactual ACVS's J (centred per decision) appended for `+J`."""
    from tau0_jax.inference import critic  # loaded after main() set the CPU environment

    context = z["context_latents"] if inputs in ("+context", "+J") else None
    x = critic.features(z["state"], z["task"], z["candidates"], context, **sel)
    if inputs == "+J":
        assert cf_j is not None
        x = np.concatenate([x, (cf_j - cf_j.mean(1, keepdims=True))[..., None].astype(np.float32)], 2)
    return x


def splits(z: dict[str, np.ndarray]) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Decision indices: (train, early stopping, held out). The held-out ones are the odd
    episodes' (as in decision_bank); a fixed fifth of the even episodes stops early."""
    even = z["episode"] % 2 == 0
    cal, held = np.nonzero(even)[0], np.nonzero(~even)[0]
    key = z["episode"] * 100 + z["task"]
    cal_episodes = np.unique(key[cal])
    val_eps = np.random.default_rng(0).choice(cal_episodes, size=max(1, len(cal_episodes) // 5), replace=False)
    is_val = np.isin(key, val_eps)
    return cal[~is_val[cal]], cal[is_val[cal]], held


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--bank", required=True, help="a decision bank directory (bank.npz; bank_cf.npz for +J)")
    p.add_argument("--out", default=None, help="write the results as JSON here")
    p.add_argument("--hidden", type=int, default=32)
    p.add_argument("--steps", type=int, default=1500)
    p.add_argument("--lr", type=float, default=3e-3)
    p.add_argument("--weight-decay", type=float, default=1e-3)
    p.add_argument("--seeds", type=int, default=3)
    args = p.parse_args(argv)
    os.environ.setdefault("JAX_PLATFORMS", "cpu")
    from experiments.decision_bank import rank_summary  # loaded after main() set the CPU environment
    from tau0_jax.configs import CriticConfig  # loaded after main() set the CPU environment
    from tau0_jax.inference import critic  # loaded after main() set the CPU environment

    bank = Path(args.bank)
    z = dict(np.load(bank / "bank.npz"))
    cf = bank / "bank_cf.npz"
    cf_j = np.load(cf)["J"] if cf.exists() else None
    v = z["value"].astype(np.float32)
    train, val, held = splits(z)
    print(f"bank {bank}: {len(v)} decisions; train {len(train)}, early-stopping {len(val)}, held out {len(held)}")
    rows: list[dict[str, Any]] = []
    reference = {"plain (proposal 0)": np.tile(-np.arange(4.0), (len(v), 1)), "policy's RCS": z["policy_scores"]}
    if cf_j is not None:
        reference["counterfactual ACVS J"] = cf_j
    for name, s in reference.items():
        rows.append({"probe": name, "seeds": 1, **rank_summary(s[held], v[held])})
    for inputs in INPUTS:
        if inputs == "+J" and cf_j is None:
            continue
        x = features(z, cf_j, inputs, dims(z))
        for loss in LOSSES:
            t0 = time.perf_counter()
            summaries, steps = [], []
            cfg = CriticConfig(
                loss=loss, hidden=args.hidden, steps=args.steps, lr=args.lr, weight_decay=args.weight_decay
            )
            for seed in range(args.seeds):
                member, kept, _ = critic.pairwise_fit(cfg, x, v, train, val, seed)
                summaries.append(rank_summary(critic.member_scores(member, x)[held], v[held]))
                steps.append(kept)
            row: dict[str, Any] = {"probe": f"{inputs}, {loss}", "seeds": args.seeds, "features": int(x.shape[-1])}
            for key in ("spearman", "top1", "regret"):
                vals = np.array([m[key] for m in summaries], float)
                row[key], row[f"{key}_sd"] = float(vals.mean()), float(vals.std())
            row["top1_chance"] = summaries[0]["top1_chance"]
            row["early_stop_steps"] = steps
            row["seconds"] = round(time.perf_counter() - t0, 1)
            rows.append(row)
            print(
                f"{row['probe']:<28} Spearman {row['spearman']:.3f} ± {row['spearman_sd']:.3f}  top-1 "
                f"{row['top1']:.3f}  regret {row['regret']:.4f}  (steps {steps}, {row['seconds']} s)",
                flush=True,
            )
    for r in rows[: len(reference)]:
        print(f"{r['probe']:<28} Spearman {r['spearman']:.3f}  top-1 {r['top1']:.3f}  regret {r['regret']:.4f}")
    result = {
        "bank": str(bank),
        "decisions": len(v),
        "train": len(train),
        "early_stopping": len(val),
        "held_out": len(held),
        "settings": {k: getattr(args, k) for k in ("hidden", "steps", "lr", "weight_decay", "seeds")},
        "rows": rows,
    }
    if args.out:
        Path(args.out).write_text(json.dumps(result, indent=1))
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
