"""A learned critic that picks among the VAM's proposals, closed loop on the table's layouts.

`experiments/bank_probe.py` found that a decision's candidates can be ranked by true outcome
from what the policy sees when the scorer is trained with a *ranking* loss on the decision
bank (within-decision Spearman ≈ 0.25 on held-out decisions), while the same inputs trained
with a regression loss, the kind of target the ACVS reward head has, do not rank (≈ 0.04).
This script takes the probe closed loop:

1. **fit**: the pairwise probe (bank_probe.fit) on the bank's calibration decisions (its even
   episodes, development layouts), an ensemble of `--seeds` fits; the input set (`state+action`
   or `+context`) is chosen by the members' mean early-stopping Spearman, never by the held-out
   decisions or the table. -> `<out>/critic/` (`Critic.save`), `<out>/fit.json` (held-out
   statistics).
2. **table**: the RCS policy (N = 4, as the other test-time rows) with the critic attached
   (`VAMPolicy.from_checkpoint(critic=)`: it executes the proposal the critic ranks first),
   on the benchmark's table layouts (push, drawer-open and reach, 100 each) with the
   benchmark's settings and the oracle on
   (every proposal also tried from a snapshot, for the per-decision diagnostics); the tasks
   run in `--workers` processes. -> `<out>/table/<task>/results.json`, `decisions.json`.
3. **report**: paired with the benchmark's `vam` (plain; or the files `--plain` names) and
   `vam-acvs-select` rows (when it ran) on the same layouts and policy seed: success, Wilson
   intervals, the exact McNemar test, the paired difference's interval; closed-loop
   Spearman / top-1 of the critic's and RCS's scores against the oracle's outcomes.
   -> `<out>/report.json`, printed as Markdown.

    python -m experiments.critic_select --bench runs/eval_metaworld_headroom --bank runs/bank_cf_rel \\
        --out runs/critic_select --stages fit,table,report
"""

from __future__ import annotations

import argparse
import json
import os
import subprocess
import sys
import time
from pathlib import Path
from typing import Any

import numpy as np

from experiments import bank_probe, paired_rows
from tau0_jax.base.stats import mcnemar_exact, spearman, top1_agreement, wilson_interval

CANDIDATES = 4
POLICY_SEED = 0  # the proposals' noise seed, as the benchmark's test-time rows (recorded in results.json)


def fit_stage(bank: Path, out: Path, seeds: int, args) -> dict[str, Any]:
    """Fit the critic (tau0_jax.inference.critic) on the bank's calibration decisions with each
    input set, keep the one with the higher early-stopping Spearman -> `<out>/critic/`."""
    from experiments.decision_bank import rank_summary  # loaded after main() set the CPU environment
    from tau0_jax.configs import CriticConfig  # loaded after main() set the CPU environment
    from tau0_jax.inference.critic import fit_critic  # loaded after main() set the CPU environment
    from tau0_jax.sim.metaworld_env import instruction_of  # loaded after main() set the CPU environment

    z = dict(np.load(bank / "bank.npz"))
    v = z["value"].astype(np.float32)
    train, val, held = bank_probe.splits(z)
    tasks = json.loads((bank / "collect.json").read_text())["tasks"]
    arrays = {k: z[k] for k in ("state", "task", "candidates", "context_latents", "state_mask", "action_mask")}
    chosen: dict[str, Any] = {}
    for inputs in ("state+action", "+context"):
        cfg = CriticConfig(
            inputs=inputs, hidden=args.hidden, steps=args.steps, lr=args.lr, weight_decay=args.weight_decay, seeds=seeds
        )
        critic = fit_critic(
            cfg, **arrays, value=v, instructions=tuple(instruction_of(t) for t in tasks), train=train, val=val
        )
        x = critic.features(z["state"], z["task"], z["candidates"], z["context_latents"])
        row = {
            "inputs": inputs,
            # the members' mean early-stopping Spearman (what chose the table run's inputs)
            "early_stopping_spearman": float(np.mean(critic.fit_info["early_stopping_spearman"])),
            "held_out": rank_summary(critic.ensemble_scores(x[held]), v[held]),
            "critic": critic,
        }
        print(
            f"fit: {inputs}: early-stopping Spearman {row['early_stopping_spearman']:.3f}, held out {row['held_out']}"
        )
        if not chosen or row["early_stopping_spearman"] > chosen["early_stopping_spearman"]:
            chosen = row
    chosen["critic"].fit_info["held_out"] = chosen["held_out"]
    chosen["critic"].save(out / "critic")
    info = {k: chosen[k] for k in ("inputs", "early_stopping_spearman", "held_out")}
    info |= {"seeds": seeds, "tasks": tasks, "train": len(train), "early_stopping": len(val), "held": len(held)}
    (out / "fit.json").write_text(json.dumps(info, indent=1))
    return info


def table_task(bench: Path, out: Path, task: str) -> None:
    """One task of the table (a child process)."""
    from tau0_jax.configs import TTCConfig  # loaded after main() set the CPU environment
    from tau0_jax.policy.vam_policy import VAMPolicy  # loaded after main() set the CPU environment
    from tau0_jax.sim import evaluate  # loaded after main() set the CPU environment

    cfg = json.loads((bench / ".bench" / "sizes.json").read_text())
    # the RCS policy's N = 4 proposals with seed 0, as the benchmark builds its test-time rows;
    # the critic picks (VAMPolicy with critic=)
    from tau0_jax.inference.critic import Critic  # loaded after main() set the CPU environment

    # a critic of ACVS's imagined futures names the ACVS run it was fitted on
    critic = Critic.load(out / "critic")
    acvs = critic.fit_info["acvs"] if critic.needs_rollouts else None
    policy = VAMPolicy.from_checkpoint(
        str(bench / "vam"), acvs=acvs, ttc=TTCConfig(num_candidates=CANDIDATES), seed=POLICY_SEED, critic=out / "critic"
    )
    d = out / "table" / task
    d.mkdir(parents=True, exist_ok=True)
    decisions: list[list[dict]] = []

    class Recorder:
        def __getattr__(self, name):
            return getattr(policy, name)

        def reset(self, instruction):
            decisions.append([])
            policy.reset(instruction)

        def infer(self, obs):
            chunk = policy.infer(obs)
            r = chunk.record
            decisions[-1].append(
                {"critic": [float(x) for x in r["critic_scores"]], "rcs": [float(x) for x in r["scores"]]}
                | {"critic_best": r["critic_best"], "rcs_best": r["best"]}
            )
            return chunk

    t0 = time.perf_counter()
    evaluate.evaluate(
        {"vam-critic-select": Recorder()},
        [task],
        episodes=int(cfg["episodes"]),
        seed=int(cfg["table_seed"]),
        policy_seed=POLICY_SEED,
        execute=int(cfg["execute"]),
        max_steps=int(cfg["max_steps"]),
        out=d / "report",
        progress=False,
        oracle=bool(cfg["oracle"]),
        goal_marker_size=cfg["goal_marker_size"],
    )
    (d / "decisions.json").write_text(json.dumps(decisions))
    (d / "results.json").write_text((d / "report" / "results.json").read_text())
    print(f"table: {task} done in {time.perf_counter() - t0:.0f} s", flush=True)


def table_stage(bench: Path, out: Path, workers: int) -> None:
    tasks = json.loads((out / "fit.json").read_text())["tasks"]
    todo = [t for t in tasks if not (out / "table" / t / "results.json").exists()]
    procs: list[tuple[str, subprocess.Popen]] = []
    (out / "logs").mkdir(exist_ok=True)
    while todo or procs:
        while todo and len(procs) < workers:
            task = todo.pop(0)
            log = open(out / "logs" / f"table-{task}.log", "w")  # noqa: SIM115 closed with the process
            argv = [sys.executable, "-m", "experiments.critic_select", "--bench", str(bench), "--out", str(out)]
            procs.append((task, subprocess.Popen([*argv, "--task", task], stdout=log, stderr=subprocess.STDOUT)))
            print(f"table: {task} started", flush=True)
        for task, p in list(procs):
            if p.poll() is not None:
                procs.remove((task, p))
                if p.returncode:
                    raise SystemExit(f"table: {task} failed ({p.returncode}); see {out}/logs/table-{task}.log")
        time.sleep(5)


def report_stage(bench: Path, out: Path, plain: str | None = None) -> dict[str, Any]:
    """Stage 3 (module docstring). `plain`: the plain row's results files, comma-separated
    (default: the benchmark's table/vam/results.json); the benchmark's vam-acvs-select row
    joins when it ran. Rows pair by (task, layout seed, policy seed), as experiments/paired_rows.py."""
    tasks = json.loads((out / "fit.json").read_text())["tasks"]
    rows: dict[str, dict] = {}
    acvs_select = bench / "table" / "vam-acvs-select" / "results.json"
    for name, files in (
        ("vam", plain or str(bench / "table" / "vam" / "results.json")),
        ("vam-acvs-select", str(acvs_select) if acvs_select.exists() else None),
    ):
        if files is not None:
            rows[name] = paired_rows.load_row(f"{name}={files}")[1]
    critic_row: dict = {}
    rho = {"critic": [], "rcs": []}
    top = {"critic": [], "rcs": []}
    for t in tasks:
        file = str(out / "table" / t / "results.json")
        results = paired_rows.read_results(file)
        r = results["variants"]["vam-critic-select"]
        policy_seed = paired_rows.policy_seed_of(file, results)
        decisions = json.loads((out / "table" / t / "decisions.json").read_text())
        for e, decs in zip(r["tasks"][t]["episodes_detail"], decisions, strict=True):
            critic_row[(t, int(e["seed"]), policy_seed)] = bool(e["success"])
            for o, d in zip(e.get("oracle") or [], decs, strict=False):
                value = np.array([x["value"] for x in o["outcomes"][: o["num_proposals"]]], float)
                if np.ptp(value) == 0:
                    continue
                for key in ("critic", "rcs"):
                    s = np.asarray(d[key], float)
                    x = spearman(s, value)
                    rho[key].append(0.0 if np.isnan(x) else x)
                    top[key].append(top1_agreement(s, value).agreement)
    rows["vam-critic-select"] = critic_row
    keys = sorted(set.intersection(*(set(r) for r in rows.values())))
    if not keys:
        raise SystemExit(f"critic_select: the rows {sorted(rows)} share no (task, layout seed, policy seed)")
    out_rows: dict[str, Any] = {}
    for name, r in rows.items():
        k = sum(r[x] for x in keys)
        lo, hi = wilson_interval(k, len(keys))
        out_rows[name] = {"successes": k, "episodes": len(keys), "rate": k / len(keys), "ci95": [lo, hi]}
        out_rows[name]["per_task"] = {t: sum(r[x] for x in keys if x[0] == t) for t in tasks}
        if name != "vam":
            a, b = [r[x] for x in keys], [rows["vam"][x] for x in keys]
            test = mcnemar_exact(a, b)
            out_rows[name]["mcnemar_vs_vam"] = {"b10": test.b10, "b01": test.b01, "p_value": test.p_value}
            out_rows[name]["difference_vs_vam"] = {"difference": test.difference, "ci95": test.difference_ci95}
            for t in tasks:
                kt = [x for x in keys if x[0] == t]
                tt = mcnemar_exact([r[x] for x in kt], [rows["vam"][x] for x in kt])
                out_rows[name].setdefault("per_task_mcnemar", {})[t] = {
                    "b10": tt.b10,
                    "b01": tt.b01,
                    "p_value": tt.p_value,
                }
    rep = {
        "bench": str(bench),
        "fit": json.loads((out / "fit.json").read_text()),
        "tasks": tasks,
        "rows": out_rows,
        "closed_loop_diagnostics": {
            k: {"decisions": len(rho[k]), "spearman": float(np.mean(rho[k])), "top1": float(np.mean(top[k]))}
            for k in rho
        },
    }
    (out / "report.json").write_text(json.dumps(rep, indent=1, default=float))
    print(json.dumps(rep, indent=1, default=float))
    return rep


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--bench", required=True, help="the headroom benchmark's run directory (vam, table/, .bench/)")
    p.add_argument("--bank", default=None, help="the decision bank (bank.npz, collect.json): for fit")
    p.add_argument("--out", required=True)
    p.add_argument("--stages", default="fit,table,report")
    p.add_argument("--seeds", type=int, default=3, help="probes in the critic's ensemble")
    p.add_argument(
        "--plain", default=None, help="report: the plain row's results files, comma-separated (default: the bench's)"
    )
    p.add_argument("--workers", type=int, default=2, help="table: tasks run at once")
    p.add_argument("--task", default=None, help=argparse.SUPPRESS)  # a table child
    p.add_argument("--hidden", type=int, default=32)
    p.add_argument("--steps", type=int, default=1500)
    p.add_argument("--lr", type=float, default=3e-3)
    p.add_argument("--weight-decay", type=float, default=1e-3)
    args = p.parse_args(argv)
    os.environ.setdefault("JAX_PLATFORMS", "cpu")
    os.environ.setdefault("MUJOCO_GL", "egl")
    bench, out = Path(args.bench), Path(args.out)
    out.mkdir(parents=True, exist_ok=True)
    if args.task:
        table_task(bench, out, args.task)
        return 0
    for stage in [s.strip() for s in args.stages.split(",") if s.strip()]:
        if stage == "fit":
            if not args.bank:
                raise SystemExit("critic_select: fit needs --bank")
            fit_stage(Path(args.bank), out, args.seeds, args)
        elif stage == "table":
            table_stage(bench, out, args.workers)
        elif stage == "report":
            report_stage(bench, out, args.plain)
        else:
            raise SystemExit(f"critic_select: unknown stage {stage!r} (fit, table, report)")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
