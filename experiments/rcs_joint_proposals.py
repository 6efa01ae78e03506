"""Do VAM's rollout-enabled proposals give RCS something to reject? A probe on a decision bank.

RCS (paper §6.1) can only pay where some of a decision's proposals are off the learned
manifold: the habits probe (experiments/rcs_habits.py) shows S_RCS scores a shaky hand's
chunks 0.31 and failures 2.15 below VAM's proposals, while a decision's own four proposals
span 0.06. The policy samples its proposals action-only (`tau0_jax.inference.vam`, mode (a):
the future held at pure noise). A video-action model can also sample each proposal jointly
with its own imagined future (mode (b), `sample_rollout`, u_z = u_a = u): the proposals then
come from another source, and an action that follows a poorly imagined future might be the
unreliable proposal RCS is built to catch.

Per bank decision (the banked inputs and action noises): the 4 action-only proposals (the
banked candidates) and 4 rollout-enabled ones (the same action noises, fresh future noises),
all 8 scored together by the policy's estimator with K shared stratified times and noises
(the paper's S_RCS, K = 16 by default). Reported, over decisions and per task, with
intervals bootstrapped over episodes (`stats.mean_interval`):
- the joint proposals' mean S_RCS minus the action-only ones' (within the decision);
- the within-decision range of S_RCS among each set's 4 proposals;
- how often the lowest-scoring of the 8 is a joint proposal (chance 0.5);
- how far the imagined future moves a chunk: the RMS between the joint and the action-only
  proposal of the same action noise, beside the RMS between two action-only proposals.

    python -m experiments.rcs_joint_proposals --bank runs/critic_curve \\
        --run runs/eval_metaworld_headroom --decisions 400 --json experiments/results/rcs_joint_proposals.json
"""

from __future__ import annotations

import argparse
import json
import os
import time
from pathlib import Path
from typing import Any

import numpy as np


def _rms(a: np.ndarray, b: np.ndarray, mask: np.ndarray) -> float:
    """RMS difference of two chunks [H_a, A] over the embodiment's dims."""
    return float(np.sqrt(((a - b) ** 2 * mask).sum() / mask.sum()))


def measure(bank: Path, run: Path, bench: dict, decisions: int, K: int, seed: int) -> dict[str, np.ndarray]:
    """The arrays of the module docstring for `decisions` random bank decisions; `bench`: the
    run's settings (decision_bank.bench_settings)."""
    import jax  # loaded after main() set the CPU environment

    from experiments.decision_bank import BankConfig, banking_policy, reproposed  # after CPU env
    from tau0_jax.inference import rcs  # loaded after main() set the CPU environment
    from tau0_jax.inference import vam as vam_inference  # loaded after main() set the CPU environment
    from tau0_jax.models import sharding  # loaded after main() set the CPU environment

    policy = banking_policy(run, bench, BankConfig())
    backend, n_steps = policy.backend, policy.ttc.num_steps
    z = dict(np.load(bank / "bank.npz"))
    total = len(z["t"])
    picked = np.sort(np.random.default_rng(seed).choice(total, min(decisions, total), replace=False))
    h, a = policy.action_horizon, policy.action_dim
    errors_fn = jax.jit(rcs.time_errors_from_cache)
    rollout_fn = jax.jit(
        lambda vam, ctx, noise, future: vam_inference.sample_rollout(vam, ctx, noise, future, num_steps=n_steps)
    )

    def replicated(x):
        return jax.device_put(np.asarray(x, np.float32), sharding.replicated(backend.mesh))

    n = z["candidates"].shape[1]
    out: dict[str, list] = {k: [] for k in ("S_action", "S_joint", "moved", "between")}
    t0 = time.perf_counter()
    for count, i in enumerate(picked):
        _, (cache, ctx) = reproposed(backend, z, int(i))
        action_only = z["candidates"][i]
        rng = np.random.default_rng([seed, int(i)])
        with sharding.use_mesh(backend.mesh):
            joint = []
            for j in range(n):
                future = rng.standard_normal(z["future_noise"][i].shape).astype(np.float32)
                noise = replicated(z["action_noise"][i][j][None])
                _, actions = rollout_fn(backend.vam, ctx, noise, replicated(future[None]))
                joint.append(np.asarray(actions)[0])
            q = (np.arange(K) + rng.uniform(size=K)) / K  # the stratified grid, as RCS draws it
            u = np.asarray(rcs.time_quantile(q.astype(np.float32), policy.time_cfg), np.float32)
            eps = rng.standard_normal((K, h, a)).astype(np.float32)
            both = np.concatenate([action_only, np.stack(joint)])[None]
            e = np.asarray(errors_fn(backend.vam, cache, ctx, replicated(both), replicated(u), replicated(eps)))[0]
        s = -e.mean(axis=1)  # the paper's S_RCS of the 2N candidates
        mask = z["action_mask"][i]
        out["S_action"].append(s[:n])
        out["S_joint"].append(s[n:])
        out["moved"].append([_rms(joint[j], action_only[j], mask) for j in range(n)])
        out["between"].append([_rms(action_only[j], action_only[k], mask) for j in range(n) for k in range(j + 1, n)])
        if count % 50 == 0:
            took = time.perf_counter() - t0
            print(f"rcs_joint_proposals: decision {count + 1}/{len(picked)} ({took:.0f} s)", flush=True)
    arrays: dict[str, np.ndarray] = {k: np.asarray(v, np.float64) for k, v in out.items()}
    arrays.update(
        decision=picked,
        task=z["task"][picked],
        episode=z["episode"][picked],
        seconds_per_decision=np.asarray((time.perf_counter() - t0) / len(picked)),
    )
    return arrays


def summarise(arrays: dict[str, np.ndarray], task_names: list[str]) -> dict[str, Any]:
    from tau0_jax.base import stats  # numpy only

    def block(sel: np.ndarray) -> dict[str, Any]:
        groups = arrays["task"][sel] * 100_000 + arrays["episode"][sel]  # episodes, per task
        sa, sj = arrays["S_action"][sel], arrays["S_joint"][sel]
        rows = {
            "joint minus action-only S_RCS": sj.mean(axis=1) - sa.mean(axis=1),
            "S_RCS range, action-only": np.ptp(sa, axis=1),
            "S_RCS range, joint": np.ptp(sj, axis=1),
            "lowest of the 8 is joint (chance 0.5)": (sj.min(axis=1) < sa.min(axis=1)).astype(np.float64),
            "RMS joint vs action-only, same noise": arrays["moved"][sel].mean(axis=1),
            "RMS between action-only proposals": arrays["between"][sel].mean(axis=1),
        }
        summary: dict[str, Any] = {"decisions": int(sel.sum())}
        for name, v in rows.items():
            mean, (lo, hi) = stats.mean_interval(v, groups)
            summary[name] = {"mean": mean, "ci95": [lo, hi]}
        return summary

    every = np.ones(len(arrays["task"]), bool)
    per_task = {task_names[t]: block(arrays["task"] == t) for t in np.unique(arrays["task"])}
    return {
        "all": block(every),
        "per_task": per_task,
        "seconds_per_decision": float(arrays["seconds_per_decision"]),
    }


def _cell(r: dict[str, Any]) -> str:
    lo, hi = r["ci95"]
    return f"{r['mean']:+.4f} [{lo:+.4f}, {hi:+.4f}]"


def markdown(summary: dict[str, Any]) -> str:
    blocks = {"all": summary["all"], **summary["per_task"]}
    names = [k for k in summary["all"] if k != "decisions"]
    lines = ["| measure | " + " | ".join(blocks) + " |", "|---|" + "---|" * len(blocks)]
    lines.append("| decisions | " + " | ".join(str(b["decisions"]) for b in blocks.values()) + " |")
    for name in names:
        cells = [_cell(b[name]) for b in blocks.values()]
        lines.append(f"| {name} | " + " | ".join(cells) + " |")
    return "\n".join(lines)


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--bank", required=True, help="a decision bank directory (its bank.npz)")
    p.add_argument("--run", required=True, help="the benchmark run whose VAM the bank was collected with")
    p.add_argument("--decisions", type=int, default=400, help="bank decisions, drawn at random (seeded)")
    p.add_argument("--K", type=int, default=16, help="RCS flow times per candidate")
    p.add_argument("--seed", type=int, default=0, help="the decisions drawn, the future noises, the RCS draws")
    p.add_argument("--json", default=None, help="write the summary here")
    args = p.parse_args(argv)
    os.environ.setdefault("JAX_PLATFORMS", "cpu")
    from experiments.decision_bank import bench_settings  # loads tau0_jax: after the CPU environment is set

    run, bank = Path(args.run), Path(args.bank)
    bench, tasks = bench_settings(run)
    arrays = measure(bank, run, bench, args.decisions, args.K, args.seed)
    summary = {"bank": str(bank), "run": str(run), "K": args.K, "seed": args.seed, **summarise(arrays, tasks)}
    if args.json:
        Path(args.json).write_text(json.dumps(summary, indent=1) + "\n")
    print(markdown(summary))
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
