"""Which demonstrator habits does S_RCS find most consistent? A probe on training windows.

The headroom benchmark's VAM trained on demonstrations of six habits (tau0_jax.sim.demonstrators:
the expert, a detour, an overshoot, a slow hand, pauses, a shaky hand) and on perturbed
rollouts. S_RCS (paper §6.1) scores a chunk by how well VAM re-denoises it. This reads
training windows of every habit (the training loader, the checkpoint's statistics), and
scores each window's demonstrated chunk beside VAM's own N proposals for the same context,
with the policy's estimator and shared times and noises. Per habit it reports the mean S_RCS
of the demonstrated chunk minus the mean of the proposals' (a within-context comparison:
S_RCS's level is mostly the context's), the share of windows where the demonstrated chunk
out-scores every proposal, the chunk's norm, and how rough the demonstrated chunk and VAM's
proposals are (the RMS second difference over time): if VAM reproduced a habit from its
context, its proposals in a shaky hand's windows would be as rough as the hand.

    python -m experiments.rcs_habits --run runs/eval_metaworld_headroom --windows 40 \
        --json experiments/results/rcs_habits.json
"""

from __future__ import annotations

import argparse
import json
import os
import time
from pathlib import Path
from typing import Any

import numpy as np

RANGE = "proposals' S_RCS range"  # the spread of S_RCS among VAM's own proposals for the context
HABITS = ("expert", "detour", "overshoot", "slow", "hesitant", "noisy", "perturbed")


def habit_of(episode_id: str) -> str | None:
    """The habit in a sim-demos episode id (metaworld-<task>-<habit>-s<seed>-<hash>), or None."""
    parts = episode_id.split("-")
    found = [h for h in HABITS if h in parts]
    return found[0] if len(found) == 1 else None


def roughness(chunk: np.ndarray, action_mask: np.ndarray) -> float:
    """RMS of the second difference over time of a chunk [H_a, A] on the embodiment's dims
    (model units): ≈ 0 for a smooth motion, large for a shaky hand's."""
    second = np.diff(chunk, n=2, axis=0) * action_mask[2:]
    return float(np.sqrt((second**2).sum() / action_mask[2:].sum()))


def measure(
    run: Path, windows: int, num_candidates: int, rcs_times: int, seed: int, vam: Path | None = None
) -> dict[str, Any]:
    from data_pipeline.loader import Loader  # loads jax: after main() set the CPU environment
    from data_pipeline.shards import ShardSet  # loads jax: after main() set the CPU environment
    from tau0_jax.configs import TTCConfig  # loaded after main() set the CPU environment
    from tau0_jax.inference import rcs  # loaded after main() set the CPU environment
    from tau0_jax.policy.backends import window_context  # loaded after main() set the CPU environment
    from tau0_jax.policy.spec import heldout_loader_config  # loaded after main() set the CPU environment
    from tau0_jax.policy.vam_policy import VAMPolicy  # loaded after main() set the CPU environment

    ttc = TTCConfig(num_candidates=num_candidates, rcs_times=rcs_times)
    vam = run / "vam" if vam is None else vam
    policy = VAMPolicy.from_checkpoint(str(vam), ttc=ttc, seed=seed)
    shard_dirs = [str(run / "shards" / "train")]
    sets = [ShardSet.open(d) for d in shard_dirs]
    action_mask = np.broadcast_to(policy.robot.mask, (policy.action_horizon, policy.action_dim)).astype(np.float32)
    rows: dict[str, list[dict[str, float]]] = {h: [] for h in HABITS}
    t0 = time.perf_counter()
    with heldout_loader_config(policy.spec, shard_dirs, memory_frames=policy.n_keep - 1, seed=seed) as cfg:
        loader = Loader(cfg, process_index=0, process_count=1)
        refs, samples = loader.window_refs(), loader.samples()
        for i in range(len(refs)):
            if all(len(r) >= windows for r in rows.values()):
                break
            ref = refs[i]
            assert ref is not None  # a MapDataset of refs has no holes
            _, set_id, episode, _ = (int(x) for x in ref)
            habit = habit_of(sets[set_id].episodes[episode].episode_id)
            if habit is None or len(rows[habit]) >= windows:
                continue
            s = samples[i]
            if s is None or float(np.asarray(s["action_mask"]).max()) == 0.0:
                continue
            inp = window_context(s, policy.n_keep, action_mask)
            noises = policy.noises((seed, i))
            proposals, handle = policy.backend.propose(inp, noises.action, noises.future)
            demonstrated = np.where(action_mask > 0, np.asarray(s["actions"], np.float32), 0.0)
            candidates = np.concatenate([proposals, demonstrated[None]]).astype(np.float32)
            weights = np.asarray(rcs.time_weights(noises.u, ttc.rcs_weighting), np.float32)
            scores = policy.backend.score(handle, inp, candidates, noises.u, noises.eps, weights)
            rows[habit].append(
                {
                    "minus_proposals": float(scores[-1] - scores[:-1].mean()),
                    "above_every_proposal": float(scores[-1] > scores[:-1].max()),
                    "norm": float(np.sqrt((demonstrated**2).sum())),
                    "proposal_norm": float(np.sqrt((proposals**2 * action_mask).sum(axis=(1, 2))).mean()),
                    "roughness": roughness(demonstrated, action_mask),
                    "proposal_roughness": float(np.mean([roughness(c, action_mask) for c in proposals])),
                    "proposal_range": float(np.ptp(scores[:-1])),
                }
            )
            if sum(len(r) for r in rows.values()) % 50 == 0:
                print(f"rcs_habits: {sum(len(r) for r in rows.values())} windows ({time.perf_counter() - t0:.0f} s)")
    return {
        "run": str(run),
        "vam": str(vam),
        "windows_per_habit": windows,
        "N": num_candidates,
        "K": rcs_times,
        "rows": rows,
    }


def summarise(raw: dict[str, Any]) -> dict[str, Any]:
    out = {}
    for habit, rows in raw["rows"].items():
        if not rows:
            continue
        col = {k: np.array([r[k] for r in rows]) for k in rows[0]}
        d = col["minus_proposals"]
        rng = np.random.default_rng(0)
        boot = [rng.choice(d, len(d)).mean() for _ in range(2000)]
        out[habit] = {
            "windows": len(rows),
            "S_RCS demonstrated minus proposals": float(d.mean()),
            "ci95": [float(np.percentile(boot, 2.5)), float(np.percentile(boot, 97.5))],
            "demonstrated above every proposal": float(col["above_every_proposal"].mean()),
            "demonstrated chunk norm": float(col["norm"].mean()),
            "proposal norm": float(col["proposal_norm"].mean()),
            "demonstrated chunk roughness": float(col["roughness"].mean()),
            "proposal roughness": float(col["proposal_roughness"].mean()),
            RANGE: float(col["proposal_range"].mean()),
        }
    return out


def markdown(summary: dict[str, Any]) -> str:
    lines = [
        (
            "| habit | windows | S_RCS: demonstrated − proposals [95 %] | above all N | chunk norm | proposals' norm "
            "| chunk roughness | proposals' roughness | proposals' S_RCS range |"
        ),
        "|---|---|---|---|---|---|---|---|---|",
    ]
    for habit, r in summary.items():
        lo, hi = r["ci95"]
        lines.append(
            f"| {habit} | {r['windows']} | {r['S_RCS demonstrated minus proposals']:+.4f} [{lo:+.4f}, {hi:+.4f}] "
            f"| {r['demonstrated above every proposal']:.2f} | {r['demonstrated chunk norm']:.2f} "
            f"| {r['proposal norm']:.2f} | {r['demonstrated chunk roughness']:.3f} | {r['proposal roughness']:.3f} "
            f"| {r[RANGE]:.3f} |"
        )
    return "\n".join(lines)


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--run", required=True, help="the benchmark run (its vam/ checkpoint and shards/train)")
    p.add_argument(
        "--vam",
        default=None,
        help="other VAMs (run, checkpoints/ or step dirs, comma-separated) trained on the run's shards; "
        "default <run>/vam. With several, the JSON holds one report per VAM under `by_vam`",
    )
    p.add_argument("--windows", type=int, default=40, help="training windows per habit")
    p.add_argument("--N", type=int, default=4, help="VAM proposals per window")
    p.add_argument("--K", type=int, default=4, help="RCS flow times")
    p.add_argument("--seed", type=int, default=0, help="the loader's shuffle and the noises")
    p.add_argument("--json", default=None, help="write the summary (and every window's numbers) here")
    args = p.parse_args(argv)
    os.environ.setdefault("JAX_PLATFORMS", "cpu")
    vams = [None] if args.vam is None else [Path(v) for v in args.vam.split(",") if v]
    reports = []
    for vam in vams:
        raw = measure(Path(args.run), args.windows, args.N, args.K, args.seed, vam)
        summary = summarise(raw)
        reports.append({**{k: v for k, v in raw.items() if k != "rows"}, "habits": summary})
        print(f"rcs_habits: {raw['vam']}")
        print(markdown(summary))
    if args.json:
        out = reports[0] if len(reports) == 1 else {"by_vam": {r["vam"]: r for r in reports}}
        Path(args.json).write_text(json.dumps(out, indent=1) + "\n")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
