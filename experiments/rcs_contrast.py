"""Does a contrastive RCS rank a decision's candidates by outcome? A probe on a decision bank.

S_RCS (paper §6.1) is minus the re-denoising error of a candidate under the full condition C.
It measures how probable the candidate is under VAM's learned p(a | C), and the bank shows
it ranks by typicality: closeness to the decision's mean proposal, and small, still chunks
(experiments/results/rcs_typicality.json), while the outcome favours large ones.

A contrastive score asks how much the condition explains the candidate instead:

    S_c⁽ⁱ⁾ = E⁽ⁱ⁾(C without c) − E⁽ⁱ⁾(C),    c = the state, the text, or both,

the re-denoising estimate of log p(a | C) − log p(a | C∖c) (Diffusion Classifier's
difference of ELBOs). A chunk VAM would make whatever the state gains nothing; a chunk that
heads for this layout's target gains. VAM trained the fields
without text and without state by condition dropout (experiments/vam_metaworld.py).

The pick rules (`ttc.PICKS`: the argmax, and the filter that keeps proposal 0 unless it scores
lowest) are reported on the paper's and the relative S_RCS, with all K times and with a
K = 4 grid taken from them.

Every score is also reported on the relative scale (TTCConfig.rcs_scale = "relative": divided
by the chunk's energy masked_mean(ā²)), which removes S_RCS's preference for small chunks
another way.

Per bank decision, with K shared stratified times and noises (as RCS), the velocity errors
of the N candidates under four conditions (full, no state, no text, neither) -> the
within-decision Spearman and top-1 agreement of every score with the oracle's value, over
all decisions and over the bank's held-out (odd) episodes.

    python -m experiments.rcs_contrast --bank runs/critic_curve \
        --run runs/eval_metaworld_headroom --json experiments/results/rcs_contrast.json
"""

from __future__ import annotations

import argparse
import json
import os
import time
from pathlib import Path
from typing import Any

import numpy as np

CONDITIONS = ("full", "no_state", "no_text", "neither")


def scores(errors: dict[str, np.ndarray], times: np.ndarray, weighting: str) -> dict[str, np.ndarray]:
    """Every score [D, N] from the errors [D, N, K] under each condition and the times [D, K]."""
    from experiments.decision_bank import weighted_scores  # loads tau0_jax: after main() set the CPU environment

    s = {c: weighted_scores(e, times, weighting) for c, e in errors.items()}
    return {
        "S_RCS (the paper's)": s["full"],
        "contrast: state": s["full"] - s["no_state"],
        "contrast: text": s["full"] - s["no_text"],
        "contrast: both": s["full"] - s["neither"],
    }


def errors_on_bank(bank: Path, run: Path, K: int, limit: int | None, seed: int = 0) -> dict[str, np.ndarray]:
    import jax  # loaded after main() set the CPU environment
    import jax.numpy as jnp  # loaded after main() set the CPU environment

    from experiments.decision_bank import BankConfig, banking_policy, bench_settings, reproposed  # after CPU env
    from tau0_jax.inference import rcs  # loaded after main() set the CPU environment
    from tau0_jax.inference import vam as vam_inference  # loaded after main() set the CPU environment
    from tau0_jax.models import sharding  # loaded after main() set the CPU environment

    bench, _ = bench_settings(run)
    policy = banking_policy(run, bench, BankConfig())
    backend = policy.backend
    z = dict(np.load(bank / "bank.npz"))
    d_count = len(z["t"]) if limit is None else min(limit, len(z["t"]))
    h, a = policy.action_horizon, policy.action_dim
    errors_fn = jax.jit(rcs.time_errors_from_cache)

    def replicated(x):
        return jax.device_put(np.asarray(x, np.float32), sharding.replicated(backend.mesh))

    cache_fn = jax.jit(lambda vam, ctx, fn: vam_inference.build_cache(vam, ctx, future_noise=fn))
    out = {c: np.zeros((d_count, z["candidates"].shape[1], K)) for c in CONDITIONS}
    times = np.zeros((d_count, K))
    t_start = time.perf_counter()
    for i in range(d_count):
        _, (cache, ctx) = reproposed(backend, z, i)
        rng = np.random.default_rng([seed, i])
        q = (np.arange(K) + rng.uniform(size=K)) / K  # the stratified grid, as RCS draws it
        u = np.asarray(rcs.time_quantile(q.astype(np.float32), policy.time_cfg), np.float32)
        eps = rng.standard_normal((K, h, a)).astype(np.float32)
        no_state = ctx._replace(state_mask=jnp.zeros_like(ctx.state_mask))
        no_text_ctx = ctx._replace(text=jnp.zeros_like(ctx.text))
        with sharding.use_mesh(backend.mesh):
            no_text_cache = cache_fn(backend.vam, no_text_ctx, replicated(z["future_noise"][i][None]))
            pairs = {
                "full": (cache, ctx),
                "no_state": (cache, no_state),
                "no_text": (no_text_cache, no_text_ctx),
                "neither": (no_text_cache, no_text_ctx._replace(state_mask=no_state.state_mask)),
            }
            for c, (cc, cx) in pairs.items():
                out[c][i] = np.asarray(errors_fn(backend.vam, cc, cx, z["candidates"][i][None], u, eps))[0]
        times[i] = u
        if i % 100 == 0:
            print(f"rcs_contrast: decision {i + 1}/{d_count} ({time.perf_counter() - t_start:.0f} s)", flush=True)
    return {**out, "times": times}


def pick_summary(scores: np.ndarray, value: np.ndarray, task: np.ndarray) -> dict[str, Any]:
    """Per pick rule (ttc.PICKS): the regret of the candidate it runs from `scores` [D, N], the
    share of decisions where that is not proposal 0, and the regret per task."""
    from tau0_jax.inference import ttc  # loads jax: after main() set the CPU environment

    out: dict[str, Any] = {}
    for rule in ttc.PICKS:
        chosen = np.array([ttc.rcs_pick(row, rule) for row in scores])
        regret = value.max(axis=1) - value[np.arange(len(value)), chosen]
        out[rule] = {
            "regret": float(regret.mean()),
            "overrules_proposal_0": float(np.mean(chosen != 0)),
            "per_task": {str(int(t)): float(regret[task == t].mean()) for t in np.unique(task)},
        }
    return out


def spread(scores: np.ndarray) -> dict[str, float]:
    """How far apart a decision's candidates score [D, N], against how far apart decisions do:
    the mean within-decision range and standard deviation, and the standard deviation of the
    decisions' mean scores."""
    return {
        "within_decision_range": float(np.ptp(scores, axis=1).mean()),
        "within_decision_std": float(scores.std(axis=1, ddof=1).mean()),
        "across_decisions_std": float(scores.mean(axis=1).std()),
    }


def picks(errors: np.ndarray, times: np.ndarray, c, m, value, task) -> dict[str, Any]:
    """The pick rules on the paper's and the relative S_RCS (velocity weighting), with all K
    times and, for K = 16, with one time of each quarter (a K = 4 stratified grid, as the
    policy draws it; four ways to take them)."""
    from experiments.decision_bank import weighted_scores  # loads tau0_jax: after main() set the CPU environment
    from tau0_jax.inference import rcs  # loads jax: after main() set the CPU environment

    K = times.shape[1]
    subsets = {f"K={K}": slice(None)}
    if K == 16:
        subsets |= {f"K=4, times {j}::4": slice(j, None, 4) for j in range(4)}
    out: dict[str, Any] = {}
    for name, sl in subsets.items():
        s = weighted_scores(errors[..., sl], times[:, sl], "velocity")
        for scale in rcs.SCALES:
            out[f"{scale}, {name}"] = pick_summary(np.asarray(rcs.rescaled(s, c, m, scale)), value, task)
    return out


def report(bank: Path, arrays: dict[str, np.ndarray]) -> dict[str, Any]:
    from experiments.decision_bank import rank_summary  # loads tau0_jax: after main() set the CPU environment
    from tau0_jax.inference import rcs  # loads jax: after main() set the CPU environment
    from tau0_jax.inference.critic import mean_spearman  # loads jax: after main() set the CPU environment

    z = dict(np.load(bank / "bank.npz"))
    d = len(arrays["times"])
    value = z["value"][:d]
    held_out = (z["episode"][:d] % 2) == 1
    errors = {c: arrays[c] for c in CONDITIONS}
    rows: dict[str, Any] = {}
    c, m = z["candidates"][:d], z["action_mask"][:d]
    by_weighting = {w: scores(errors, arrays["times"], w) for w in ("velocity", "x0")}
    by_weighting["velocity, relative"] = {
        name: rcs.rescaled(s, c, m, "relative") for name, s in by_weighting["velocity"].items()
    }
    for weighting, scored in by_weighting.items():
        for name, s in scored.items():
            rows[f"{name}, {weighting}"] = {
                "all": rank_summary(s, value),
                "held_out": rank_summary(s[held_out], value[held_out]),
                "per_task": {
                    str(int(t)): rank_summary(s[z["task"][:d] == t], value[z["task"][:d] == t])
                    for t in np.unique(z["task"][:d])
                },
            }
    # what the outcome favours, for reference (not scores a policy would run)
    per_candidate_mask = m[:, None]
    references = {
        "reference: the least consistent (minus S_RCS)": -by_weighting["velocity"]["S_RCS (the paper's)"],
        "reference: the largest chunk (its norm)": np.sqrt((c**2 * per_candidate_mask).sum(axis=(2, 3))),
    }
    for name, s in references.items():
        rows[name] = {"all": rank_summary(s, value), "held_out": rank_summary(s[held_out], value[held_out])}
    # the size bias: within-decision Spearman of each velocity score with smallness (minus the norm)
    smallness = -references["reference: the largest chunk (its norm)"]
    size_bias = {name: mean_spearman(s, smallness) for name, s in by_weighting["velocity"].items()}
    size_bias |= {f"{n}, relative": mean_spearman(s, smallness) for n, s in by_weighting["velocity, relative"].items()}
    size_bias["S_RCS without the state"] = mean_spearman(-errors["no_state"].mean(-1), smallness)
    size_bias["the outcome"] = mean_spearman(value, smallness)
    random_regret = (value.max(axis=1, keepdims=True) - value).mean(axis=1)
    return {
        "bank": str(bank),
        "decisions": d,
        "K": int(arrays["times"].shape[1]),
        "random_proposal_regret": {
            "all": float(random_regret.mean()),
            "held_out": float(random_regret[held_out].mean()),
        },
        "spearman_with_smallness": size_bias,
        "rows": rows,
        "picks": picks(arrays["full"], arrays["times"], c, m, value, z["task"][:d]),
        "spread_of_S_RCS": spread(by_weighting["velocity"]["S_RCS (the paper's)"]),
    }


def markdown(rep: dict[str, Any]) -> str:
    lines = [
        (
            f"{rep['decisions']} decisions, K = {rep['K']}; a random proposal's regret "
            f"{rep['random_proposal_regret']['all']:.3f}"
        ),
        "",
        "| score | ρ all | top-1 all | ρ held out | top-1 held out | regret |",
        "|---|---|---|---|---|---|",
    ]
    for name, r in rep["rows"].items():
        a, h = r["all"], r["held_out"]
        lines.append(
            f"| {name} | {a['spearman']:.3f} | {a['top1']:.3f} ({a['top1_chance']:.2f}) | {h['spearman']:.3f} "
            f"| {h['top1']:.3f} | {a['regret']:.3f} |"
        )
    lines += ["", "Within-decision Spearman with smallness (minus the chunk's norm):", ""]
    lines += [f"- {name}: {rho:.3f}" for name, rho in rep["spearman_with_smallness"].items()]
    sp = rep["spread_of_S_RCS"]
    spread_line = (
        f"The paper's S_RCS: a decision's proposals span {sp['within_decision_range']:.3f} on average "
        f"(std {sp['within_decision_std']:.3f}); decisions' means spread {sp['across_decisions_std']:.3f} (std)."
    )
    lines += ["", spread_line]
    lines += ["", "| S_RCS, times | pick | regret | overrules proposal 0 | regret per task |", "|---|---|---|---|---|"]
    for name, rules in rep["picks"].items():
        for rule, r in rules.items():
            per_task = " / ".join(f"{x:.4f}" for x in r["per_task"].values())
            lines.append(f"| {name} | {rule} | {r['regret']:.4f} | {r['overrules_proposal_0']:.2f} | {per_task} |")
    return "\n".join(lines)


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--bank", required=True, help="a decision bank (bank.npz)")
    p.add_argument("--run", required=True, help="the benchmark run whose VAM the bank was collected with")
    p.add_argument("--K", type=int, default=16, help="flow times per candidate")
    p.add_argument("--limit", type=int, default=None, help="only the first decisions")
    p.add_argument("--json", default=None, help="write the report here")
    args = p.parse_args(argv)
    os.environ.setdefault("JAX_PLATFORMS", "cpu")
    bank = Path(args.bank)
    from experiments.decision_bank import save_arrays  # loads tau0_jax: after the CPU environment is set

    cache = bank / f"contrast_errors_K{args.K}.npz"  # the errors of an earlier run on as many decisions
    total = len(np.load(bank / "bank.npz")["t"])
    wanted = total if args.limit is None else min(args.limit, total)
    arrays = dict(np.load(cache)) if cache.exists() else {}
    if len(arrays.get("times", ())) != wanted:
        arrays = errors_on_bank(bank, Path(args.run), args.K, args.limit)
        save_arrays(cache, arrays)
    rep = report(bank, arrays)
    if args.json:
        Path(args.json).write_text(json.dumps(rep, indent=1))
    print(markdown(rep))
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
