"""Does ACVS's imagination help rank a decision's candidates, once the head reading it is
trained to rank?

ACVS's J regresses progress on its imagined future and ranks a decision's proposals at a
within-decision Spearman of 0.12 (experiments/README.md, "Counterfactual ACVS"); the ranking
critic, trained with a pairwise loss on what the policy sees (state, task, chunk, context),
ranks them at 0.44 on the merged bank. This asks whether the action's effect survives ACVS's
imagination: the same pairwise MLP (`critic.pairwise_fit`) on

- `+context`: the critic's own features (the baseline);
- `+context+imagined`: those and the candidate's imagined future (ACVS's rollout latents,
  and their difference from the decision's mean rollout);
- `imagined`: the state, the task and the imagined future only, no chunk: a ranking value
  head on ACVS's rollout, the role J plays in the paper;
- `J`: ACVS's own J, for reference.

1. **rollouts**: ACVS (`--acvs`, e.g. the counterfactual one) rolls out every decision's
   proposals with the decision's own rollout seed -> `<out>/rollouts.npz` (futures float16
   [D, N, H_v, h, V·w, z], J [D, N]).
2. **probe**: the fits on the bank's training decisions (its even episodes; a fifth of them
   for early stopping, `bank_probe.splits`), 3 seeds each, scored on its held-out (odd)
   decisions -> `<out>/imagined_probe.json`, a Markdown table printed.
3. **fit** (`--critic-out DIR`): the `imagined` input set as a critic directory (`fit`), for
   `experiments.critic_select --out DIR --stages table,report`.

    python -m experiments.imagined_probe --run runs/eval_metaworld_headroom --bank runs/critic_curve \\
        --acvs runs/bank_cf_rel/acvs_counterfactual --out runs/imagined_probe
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
from tau0_jax.demo import stage_runner

SETS = ("+context", "+context+imagined", "imagined")


def rollouts(run: Path, bank: Path, acvs: Path, out: Path) -> None:
    """Stage 1 (module docstring)."""
    from experiments.decision_bank import (  # after CPU env
        BankConfig,
        banked_inputs,
        banking_policy,
        bench_settings,
        save_arrays,
    )

    bench, _ = bench_settings(run)
    backend = banking_policy(run, bench, BankConfig(), acvs=acvs).backend
    z = dict(np.load(bank / "bank.npz"))
    futures, values = [], []
    t0 = time.perf_counter()
    for i in range(len(z["value"])):
        inp = banked_inputs(z, i)
        f, _, j = backend.rollouts(inp, z["candidates"][i], int(z["rollout_seed"][i]))
        futures.append(f.astype(np.float16))
        values.append(j)
        if i % 200 == 0:
            print(f"rollouts: decision {i + 1}/{len(z['value'])} ({time.perf_counter() - t0:.0f} s)", flush=True)
    out.mkdir(parents=True, exist_ok=True)
    save_arrays(out / "rollouts.npz", {"futures": np.stack(futures), "J": np.stack(values)})


def feature_sets(z: dict[str, np.ndarray], futures: np.ndarray, tasks: int) -> dict[str, np.ndarray]:
    """Per-candidate features [D, N, F] of each input set of the module docstring."""
    from tau0_jax.inference.critic import features, imagined_features  # after the CPU environment

    state_dims = np.nonzero(z["state_mask"].max(0) > 0)[0]
    action_dims = np.nonzero(z["action_mask"].max((0, 1)) > 0)[0]
    base = features(
        z["state"],
        z["task"],
        z["candidates"],
        z["context_latents"],
        state_dims=state_dims,
        action_dims=action_dims,
        num_tasks=tasks,
    )
    imagined = imagined_features(z["state"], z["task"], futures, state_dims=state_dims, num_tasks=tasks)
    shared = len(state_dims) + tasks  # the state and task columns, already in `base`
    return {
        "+context": base,
        "+context+imagined": np.concatenate([base, imagined[..., shared:]], 2),
        "imagined": imagined,
    }


def probe(bank: Path, out: Path, seeds: int) -> dict[str, Any]:
    """Stage 2 (module docstring)."""
    from experiments.decision_bank import rank_summary  # loaded after main() set the CPU environment
    from tau0_jax.configs import CriticConfig  # loaded after main() set the CPU environment
    from tau0_jax.inference.critic import member_scores, pairwise_fit  # loaded after main() set the CPU environment

    z = dict(np.load(bank / "bank.npz"))
    r = dict(np.load(out / "rollouts.npz"))
    tasks = len(json.loads((bank / "collect.json").read_text())["tasks"])
    v = z["value"].astype(np.float32)
    train, val, held = bank_probe.splits(z)
    rows: dict[str, Any] = {"J": rank_summary(r["J"][held], v[held])}
    for name, x in feature_sets(z, r["futures"], tasks).items():
        t0 = time.perf_counter()
        cfg = CriticConfig(seeds=seeds)
        scores = []
        for seed in range(seeds):
            member, _, _ = pairwise_fit(cfg, x, v, train, val, seed)
            s = member_scores(member, x[held])
            scores.append((s - s.mean(-1, keepdims=True)) / (s.std(-1, keepdims=True) + 1e-9))
        rows[name] = rank_summary(np.mean(scores, 0), v[held]) | {
            "features": int(x.shape[-1]),
            "seconds": round(time.perf_counter() - t0, 1),
        }
        print(f"probe: {name}: {rows[name]}", flush=True)
    rep = {
        "bank": str(bank),
        "train": len(train),
        "early_stopping": len(val),
        "held_out": len(held),
        "seeds": seeds,
        "rows": rows,
    }
    (out / "imagined_probe.json").write_text(json.dumps(rep, indent=1))
    return rep


def fit(bank: Path, out: Path, acvs: Path, critic_out: Path, seeds: int) -> dict[str, Any]:
    """Stage 3: the `imagined` critic as a component (`CriticConfig(inputs="imagined")`, fitted
    on the training decisions, early-stopped on their fifth) -> `<critic_out>/critic` (its fit
    info names the ACVS run whose rollouts it ranks) and `<critic_out>/fit.json`, the layout
    `experiments.critic_select --stages table,report` runs closed loop."""
    from experiments.decision_bank import rank_summary  # loaded after main() set the CPU environment
    from tau0_jax.configs import CriticConfig  # loaded after main() set the CPU environment
    from tau0_jax.inference.critic import fit_critic  # loaded after main() set the CPU environment
    from tau0_jax.sim.metaworld_env import instruction_of  # loaded after main() set the CPU environment

    z = dict(np.load(bank / "bank.npz"))
    futures = np.load(out / "rollouts.npz")["futures"]
    tasks = json.loads((bank / "collect.json").read_text())["tasks"]
    v = z["value"].astype(np.float32)
    train, val, held = bank_probe.splits(z)
    keys = ("state", "task", "candidates", "context_latents", "state_mask", "action_mask")
    critic = fit_critic(
        CriticConfig(inputs="imagined", seeds=seeds),
        **{k: z[k] for k in keys},
        value=v,
        instructions=tuple(instruction_of(t) for t in tasks),
        train=train,
        val=val,
        rollouts=futures,
    )
    x = critic.features(z["state"], z["task"], z["candidates"], z["context_latents"], futures)
    held_out = rank_summary(critic.ensemble_scores(x[held]), v[held])
    critic.fit_info |= {"acvs": str(acvs.resolve()), "held_out": held_out}
    critic.save(critic_out / "critic")
    info = {
        "inputs": "imagined",
        "early_stopping_spearman": float(np.mean(critic.fit_info["early_stopping_spearman"])),
        "held_out": held_out,
        "acvs": str(acvs.resolve()),
        "seeds": seeds,
        "tasks": tasks,
        "train": len(train),
        "early_stopping": len(val),
        "held": len(held),
    }
    (critic_out / "fit.json").write_text(json.dumps(info, indent=1))
    print(f"fit: {info}", flush=True)
    return info


def markdown(rep: dict[str, Any]) -> str:
    lines = ["| scorer | held-out Spearman | top-1 (chance) | regret |", "|---|---|---|---|"]
    for name, r in rep["rows"].items():
        lines.append(f"| {name} | {r['spearman']:.3f} | {r['top1']:.2f} ({r['top1_chance']:.2f}) | {r['regret']:.3f} |")
    return "\n".join(lines)


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--run", required=True, help="the benchmark run (its VAM and settings)")
    p.add_argument("--bank", required=True, help="a decision bank (bank.npz, collect.json)")
    p.add_argument("--acvs", required=True, help="the ACVS run whose imagination is probed")
    p.add_argument("--out", required=True)
    p.add_argument("--stages", default="rollouts,probe", help="a comma list of rollouts, probe, fit")
    p.add_argument("--critic-out", default=None, help="fit: where the imagined-future critic and fit.json go")
    p.add_argument("--seeds", type=int, default=3)
    args = p.parse_args(argv)
    os.environ.update(stage_runner.cpu_environment())  # before anything imports JAX
    out, bank = Path(args.out), Path(args.bank)
    stages = [s.strip() for s in args.stages.split(",") if s.strip()]
    if "rollouts" in stages and not (out / "rollouts.npz").exists():
        rollouts(Path(args.run), bank, Path(args.acvs), out)
    if "probe" in stages:
        print(markdown(probe(bank, out, args.seeds)))
    if "fit" in stages:
        if not args.critic_out:
            raise SystemExit("imagined_probe: fit needs --critic-out")
        Path(args.critic_out).mkdir(parents=True, exist_ok=True)
        fit(bank, out, Path(args.acvs), Path(args.critic_out), args.seeds)
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
