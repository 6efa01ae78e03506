"""The ranking critic's learning curve: does its held-out ranking grow with the decisions it
trains on?

On one bank (363 training decisions) the pairwise critic ranks held-out decisions at a
within-decision Spearman of 0.24–0.28 (experiments/README.md, "Which part loses the
ranking"); the issue's goal is 0.3 and a top-1 agreement of 0.5. This measures whether more
decisions close that gap:

1. **merge**: several decision banks (`python -m experiments.decision_bank --stages collect`
   on disjoint development layouts) into one, `<out>/bank.npz` + `collect.json`. Episode
   numbers are offset by an even number per bank, so each bank's odd (held-out) episodes stay
   odd: the held-out decisions are every bank's odd episodes, the training ones its even ones.
2. **curve**: `critic.fit_critic` on a growing share of the training episodes (the same early-
   stopping fifth each time), for each input set, scored on all held-out decisions and on
   the first bank's alone (the numbers the earlier report gave). -> `<out>/curve.json`, and a
   Markdown table printed.

    python -m experiments.critic_curve --banks runs/bank_cf_rel,runs/bank_big --out runs/critic_curve

The merged bank is what `experiments.critic_select --bank` fits its closed-loop critic on.
"""

from __future__ import annotations

import argparse
import json
import os
import time
from pathlib import Path
from typing import Any

import numpy as np

from experiments import bank_probe

FRACTIONS = (0.25, 0.5, 1.0)
INPUTS = ("state+action", "+context")


def merge(banks: list[Path], out: Path) -> dict[str, Any]:
    """Stage 1 (module docstring): `<out>/bank.npz` and `<out>/collect.json`."""
    from experiments.decision_bank import FIELDS, save_arrays  # loaded after main() set the CPU environment

    parts, infos, offset = [], [], 0
    for b in banks:
        info = json.loads((b / "collect.json").read_text())
        if infos and info["tasks"] != infos[0]["tasks"]:
            raise SystemExit(f"critic_curve: {b / 'collect.json'} has tasks {info['tasks']}, not {infos[0]['tasks']}")
        z = dict(np.load(b / "bank.npz"))
        missing = [k for k in FIELDS if k not in z]
        if missing:
            raise SystemExit(f"critic_curve: {b / 'bank.npz'} lacks {missing}")
        z = {k: z[k] for k in FIELDS}
        z["episode"] = z["episode"] + offset
        z["bank"] = np.full(len(z["t"]), len(parts))
        offset = int(z["episode"].max()) + 1
        offset += offset % 2  # even: each bank's parity (held-out = odd) is kept
        parts.append(z)
        infos.append(info)
    merged = {k: np.concatenate([p[k] for p in parts]) for k in parts[0]}
    out.mkdir(parents=True, exist_ok=True)
    save_arrays(out / "bank.npz", merged)
    info = {
        "tasks": infos[0]["tasks"],
        "banks": [str(b) for b in banks],
        "layouts": [i["layouts"] for i in infos],
        "decisions": [int(i["decisions"]) for i in infos],
        "run": infos[0]["run"],
    }
    (out / "collect.json").write_text(json.dumps(info, indent=1))
    return info


def curve(out: Path, seeds: int) -> dict[str, Any]:
    """Stage 2 (module docstring): `<out>/curve.json`."""
    from experiments.decision_bank import rank_summary  # loaded after main() set the CPU environment
    from tau0_jax.configs import CriticConfig  # loaded after main() set the CPU environment
    from tau0_jax.inference.critic import fit_critic  # loaded after main() set the CPU environment
    from tau0_jax.sim.metaworld_env import instruction_of  # loaded after main() set the CPU environment

    z = dict(np.load(out / "bank.npz"))
    tasks = json.loads((out / "collect.json").read_text())["tasks"]
    v = z["value"].astype(np.float32)
    train, val, held = bank_probe.splits(z)
    first_held = held[z["bank"][held] == 0]
    key = z["episode"] * 100 + z["task"]
    episodes = np.random.default_rng(1).permutation(np.unique(key[train]))
    arrays = {k: z[k] for k in ("state", "task", "candidates", "context_latents", "state_mask", "action_mask")}
    rows = []
    for inputs in INPUTS:
        for f in FRACTIONS:
            keep = np.isin(key[train], episodes[: max(1, round(f * len(episodes)))])
            t0 = time.perf_counter()
            cfg = CriticConfig(inputs=inputs, seeds=seeds)
            critic = fit_critic(
                cfg,
                **arrays,
                value=v,
                instructions=tuple(instruction_of(t) for t in tasks),
                train=train[keep],
                val=val,
            )
            s = critic.ensemble_scores(critic.features(z["state"], z["task"], z["candidates"], z["context_latents"]))
            row = {
                "inputs": inputs,
                "fraction": f,
                "train_decisions": int(keep.sum()),
                "early_stopping_spearman": float(np.mean(critic.fit_info["early_stopping_spearman"])),
                "held_out": rank_summary(s[held], v[held]),
                "held_out_first_bank": rank_summary(s[first_held], v[first_held]),
                "seconds": round(time.perf_counter() - t0, 1),
            }
            print(json.dumps(row), flush=True)
            rows.append(row)
    rep = {
        "banks": json.loads((out / "collect.json").read_text()),
        "train_decisions": len(train),
        "early_stopping_decisions": len(val),
        "held_out_decisions": len(held),
        "held_out_first_bank": len(first_held),
        "seeds": seeds,
        "rows": rows,
    }
    (out / "curve.json").write_text(json.dumps(rep, indent=1))
    return rep


def markdown(rep: dict[str, Any]) -> str:
    lines = [
        "| inputs | training decisions | held-out Spearman | top-1 (chance) | regret | first bank's Spearman / top-1 |",
        "|---|---|---|---|---|---|",
    ]
    for r in rep["rows"]:
        h, f = r["held_out"], r["held_out_first_bank"]
        lines.append(
            f"| {r['inputs']} | {r['train_decisions']} | {h['spearman']:.3f} | {h['top1']:.2f} "
            f"({h['top1_chance']:.2f}) | {h['regret']:.3f} | {f['spearman']:.3f} / {f['top1']:.2f} |"
        )
    return "\n".join(lines)


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument(
        "--banks",
        default="",
        help="merge: a comma list of decision bank directories, the first one's held-out decisions reported apart",
    )
    p.add_argument("--out", required=True, help="the merged bank and curve.json")
    p.add_argument("--stages", default="merge,curve", help="a comma list of merge, curve")
    p.add_argument("--seeds", type=int, default=3, help="ensemble members per fit")
    args = p.parse_args(argv)
    os.environ.setdefault("JAX_PLATFORMS", "cpu")
    out = Path(args.out)
    stages = [s.strip() for s in args.stages.split(",") if s.strip()]
    for s in stages:
        if s not in ("merge", "curve"):
            raise SystemExit(f"critic_curve: unknown stage {s!r} (merge, curve)")
    if "merge" in stages:
        if not args.banks:
            raise SystemExit("critic_curve: merge needs --banks")
        merge([Path(b) for b in args.banks.split(",")], out)
    if "curve" in stages:
        print(markdown(curve(out, args.seeds)))
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
