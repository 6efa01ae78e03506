"""The decision bank: closed-loop decisions with their simulator oracle, re-scored offline.

    python -m experiments.decision_bank --run runs/eval_metaworld_headroom --out runs/bank
    python -m experiments.decision_bank --run ... --out runs/bank --set episodes=4   # any BankConfig field

Test-time computation pays only when the scores rank a decision's candidates by outcome.
Measuring every scorer setting in closed loop would cost a benchmark run each; instead:

1. **collect** (stage `collect`): the RCS policy (N proposals, the benchmark's trained VAM and
   ACVS of `--run`) acts on *development* layouts (`dev_seed + layout_offset + i`, disjoint
   from the table's layouts and the pilot's) of the tasks the benchmark's pilot chose, under
   the per-decision oracle (tau0_jax.sim.oracle): every decision keeps its model inputs (the
   context latents, text, state and masks), its noises, the N proposals and their true
   outcomes (`Outcome.value` = max reward over the executed steps + 10 · success).
   -> `<out>/bank.npz`, `<out>/collect.json`.
2. **score** (stage `score`): on the bank, every estimator of `estimators()` (K flow times,
   weighting "velocity" = the paper's or "x0" = u²-weighted, `tau0_jax.inference.rcs`) is
   drawn `draws` times with independent times and noises; ACVS J (rollout value) once.
   -> `<out>/bank_scores.npz`.
3. **report**: per estimator, on the held-out half of the decisions (odd episodes; the even
   half is where γ is calibrated): redraw agreement (two draws pick the same candidate),
   ICC of the candidates' scores across draws, within-decision Spearman against the true
   outcome and top-1 agreement with ties split (`tau0_jax.base.stats`, over decisions whose
   outcomes are not all equal), mean regret of the pick and the share of large regrets
   (`oracle.LARGE_REGRET`); the gate's AUROC for "the RCS pick's regret is large" for the
   best-score and margin gates (`tau0_jax.inference.ttc.gate_value`) and the LAR rate their
   calibrated γ gives on the held-out half; the scoring cost per decision.
   -> `<out>/bank_report.json`, `<out>/BANK.md`.

The counterfactual ACVS (`branches=true`, the default): the collect stage also branches every
decision of the calibration episodes (tau0_jax.sim.counterfactual: each proposal and the
scripted expert run a whole horizon from the saved state, rendered, written as robot logs
under `<out>/counterfactual/`); stage `shards` ingests and builds them with the benchmark's
encoders (labels relative to the decision's progress when `cf_label_gain` > 0,
`relative_labels`), stage `train` trains experiments/acvs_metaworld_counterfactual.py on them
(`<out>/acvs_counterfactual`), stage `score-cf` scores its J on every decision
(`<out>/bank_cf.npz`), and the report adds its row. `--stages a,b` runs only those.

Stages are resumable: a rerun skips a stage whose output exists (`--force` redoes them).
Another ACVS on the same bank: copy bank.npz and collect.json into a new `--out` and run with
`--set acvs=PATH` (its `score` stage re-scores; the collect stage is skipped).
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

import experiments
from tau0_jax.configs import ConfigError, apply_overrides, register, to_dict
from tau0_jax.configs.cli import set_args
from tau0_jax.demo import stage_runner


@register
class BankConfig:
    """What the bank is made of and how it is scored (every field a `--set key=value`)."""

    episodes: int = 8  # per task (development layouts)
    layout_offset: int = 100  # layouts dev_seed + layout_offset + i: past the pilot's
    num_candidates: int = 4  # N
    draws: int = 3  # independent RCS draws per estimator (redraw agreement, ICC)
    rcs_times: tuple[int, ...] = (4, 16, 32)  # K tried
    weightings: tuple[str, ...] = ("velocity", "x0")
    gamma_quantiles: tuple[float, ...] = (0.25, 0.5)  # LAR rates the gate is calibrated for
    seed: int = 0  # the policy's noise seed (collect) and the score draws' (score)
    acvs: str = "acvs"  # the ACVS run whose J is scored: a directory under --run, or a path
    # the counterfactual ACVS (stages branches / train): trained on branches of the calibration episodes
    branches: bool = True  # collect: branch every calibration decision (tau0_jax.sim.counterfactual)
    branch_expert: bool = True  # also branch the scripted expert's chunk (a chunk that makes progress)
    cf_steps: int = 1500  # its training steps (experiments/acvs_metaworld_counterfactual.py)
    cf_batch: int = 16  # its global batch
    # its reward targets: 0 = the branches' own labels (absolute progress); g > 0 = progress
    # relative to the decision's, 0.5 + g * (p_t - p_decision) clipped to [0, 1] (`relative_labels`)
    cf_label_gain: float = 0.0
    cf_draws: int = 1  # its J drawn this many times per decision (rollout seeds seed, seed + 1, …)
    # LAR variants (collect; experiments/bank_lar.py reports them): at every decision, ACVS rolls
    # out the proposals with each of `lar_rollout_steps`, and for each the LAR query at each u_z
    # of `lar_future_times` conditions on the best rollout; the oracle judges every such chunk
    lar_future_times: tuple[float, ...] = ()  # () = no LAR variants; 0.0 is the paper's clean future
    lar_rollout_steps: tuple[int, ...] = (10,)

    def __post_init__(self):
        if self.episodes < 2:
            raise ConfigError("episodes: at least 2 per task (even episodes calibrate, odd ones are held out)")
        if self.draws < 2:
            raise ConfigError("draws: at least 2 (redraw agreement compares two draws)")
        if self.cf_draws < 1:
            raise ConfigError(f"cf_draws: {self.cf_draws} < 1")
        if self.cf_label_gain < 0:
            raise ConfigError(f"cf_label_gain: {self.cf_label_gain} < 0 (0 keeps the absolute labels)")
        if any(not 0.0 <= u < 1.0 for u in self.lar_future_times):
            raise ConfigError(f"lar_future_times: each u_z in [0, 1), got {self.lar_future_times}")
        if not self.lar_rollout_steps or any(k < 1 for k in self.lar_rollout_steps):
            raise ConfigError(f"lar_rollout_steps: at least one count, each >= 1, got {self.lar_rollout_steps}")


BANKED_INPUTS = ("context_latents", "text", "state", "state_mask", "view_mask", "action_mask")


def lar_label(steps: int, future_time: float) -> str:
    """The oracle label of a LAR variant's chunk: its rollout steps and the u_z of its future."""
    return f"lar steps={steps} u_z={future_time:g}"


def lar_labels(bank: BankConfig) -> list[str]:
    """Every LAR variant's label, in the order of the bank's `lar_value` columns."""
    return [lar_label(k, u) for k in bank.lar_rollout_steps for u in bank.lar_future_times]


# ----------------------------------------------------------------------------------------
# collect
# ----------------------------------------------------------------------------------------


def bench_settings(run: Path) -> tuple[dict, list[str]]:
    """The benchmark run's config (its sizes.json) and the tasks its pilot chose."""
    sizes = run / ".bench" / "sizes.json"
    choice = run / "pilot" / "choice.json"
    for f in (sizes, choice):
        if not f.exists():
            raise SystemExit(f"decision_bank: {f} is missing: run the benchmark's stages through `pilot` first")
    cfg = json.loads(sizes.read_text())
    return cfg, list(json.loads(choice.read_text())["chosen"])


def banking_policy(run: Path, bench: dict, bank: BankConfig, acvs: Path | None = None):
    """The RCS policy with ACVS attached (for J; `acvs`, else `bank.acvs` under `run`),
    stashing each decision's inputs and noises."""
    from tau0_jax.configs import TTCConfig  # loaded after main() set the CPU environment
    from tau0_jax.policy.vam_policy import VAMPolicy  # loaded after main() set the CPU environment

    class BankingPolicy(VAMPolicy):
        """A VAMPolicy whose records also carry the model inputs and noises of the decision."""

        def _propose_and_score(self, inp, noises, timings):
            self.banked = (inp, noises)
            return super()._propose_and_score(inp, noises, timings)

        def infer(self, obs):
            chunk = super().infer(obs)
            chunk.record["bank"] = self.banked
            if bank.lar_future_times:
                chunk.record["extra_actions"], chunk.record["lar_J"] = self.lar_variants(chunk.record)
            return chunk

        def lar_variants(self, record) -> tuple[dict[str, np.ndarray], np.ndarray]:
            """The LAR chunks of BankConfig.lar_* (robot units, by `lar_label`) and J [S, N]."""
            inp, noises = self.banked
            chunks, values = {}, []
            for steps in bank.lar_rollout_steps:
                futures, _, j_values = self.backend.rollouts(inp, record["candidates"], noises.seed, num_steps=steps)
                values.append(j_values)
                best = futures[int(np.argmax(j_values))]
                for u in bank.lar_future_times:
                    lar = self.backend.rectify(inp, best, noises.seed + 1, future_time=u)
                    chunks[lar_label(steps, u)] = self._to_robot(lar)[1]
            return chunks, np.stack(values)

    ttc = TTCConfig(num_candidates=bank.num_candidates)
    acvs = run / bank.acvs if acvs is None else acvs
    return BankingPolicy.from_checkpoint(str(run / "vam"), acvs=str(acvs), ttc=ttc, seed=bank.seed)


def collect(run: Path, out: Path, bank: BankConfig) -> dict[str, Any]:
    """Stage 1 (module docstring): `<out>/bank.npz` and `<out>/collect.json`."""
    from tau0_jax.sim.counterfactual import Brancher, proposal_chunks, write_branches  # after the CPU environment
    from tau0_jax.sim.metaworld_env import MetaWorldSim  # loaded after main() set the CPU environment
    from tau0_jax.sim.oracle import Oracle  # loaded after main() set the CPU environment
    from tau0_jax.sim.policies import ScriptedExpert  # loaded after main() set the CPU environment
    from tau0_jax.sim.rollout import run_episode  # loaded after main() set the CPU environment

    bench, tasks = bench_settings(run)
    policy = banking_policy(run, bench, bank)
    first = int(bench["dev_seed"]) + bank.layout_offset
    rows: dict[str, list] = {k: [] for k in FIELDS + (LAR_FIELDS if bank.lar_future_times else ())}
    episodes, branch_rows = [], []
    t0 = time.perf_counter()
    for ti, task in enumerate(tasks):
        with MetaWorldSim(task, max_steps=int(bench["max_steps"]), goal_marker_size=bench["goal_marker_size"]) as sim:
            for i in range(bank.episodes):
                oracle = Oracle()
                branched = bank.branches and i % 2 == 0  # the calibration half only: odd episodes stay held out
                if branched:
                    expert = ScriptedExpert(horizon=1) if bank.branch_expert else None
                    oracle = Brancher(
                        proposal_chunks(expert), steps=policy.action_horizon, prefix=PREFIX_STEPS, then=oracle
                    )
                rec = run_episode(
                    sim,
                    policy,
                    first + i,
                    execute=int(bench["execute"]),
                    oracle=oracle,
                    video_views=tuple(sim.cameras) if branched else (),
                )
                if isinstance(oracle, Brancher):
                    branch_rows += write_branches(
                        out / "counterfactual" / task, rec, oracle.branches, sim, PREFIX_STEPS, {"episode": i}
                    )
                for d in rec.decisions:
                    inp, noises = d["record"]["bank"]
                    o = d["oracle"]
                    n = o.num_proposals
                    rows["context_latents"].append(inp.context_latents)
                    rows["text"].append(inp.text)
                    rows["state"].append(inp.state)
                    rows["state_mask"].append(inp.state_mask)
                    rows["view_mask"].append(inp.view_mask)
                    rows["action_mask"].append(inp.action_mask)
                    rows["action_noise"].append(noises.action)
                    rows["future_noise"].append(noises.future)
                    rows["rollout_seed"].append(noises.seed)
                    rows["candidates"].append(d["record"]["candidates"])
                    rows["value"].append([x.value for x in o.proposals])
                    rows["success"].append([x.success for x in o.proposals])
                    rows["long_run"].append([x.long_run for x in o.proposals])
                    rows["policy_scores"].append(d["record"]["scores"])
                    rows["task"].append(ti)
                    rows["episode"].append(i)
                    rows["t"].append(d["t"])
                    if bank.lar_future_times:  # each variant's outcome value [E] and J [S, N]
                        rows["lar_value"].append([o.outcomes[o.labels.index(k)].value for k in lar_labels(bank)])
                        rows["lar_J"].append(d["record"]["lar_J"])
                    assert n == bank.num_candidates
                episodes.append(
                    {"task": task, "seed": first + i, "success": rec.success, "decisions": len(rec.decisions)}
                )
                print(
                    f"collect: {task} layout {first + i}: {'success' if rec.success else 'failure'}, "
                    f"{len(rec.decisions)} decisions ({time.perf_counter() - t0:.0f} s)",
                    flush=True,
                )
    arrays = {k: np.asarray(v) for k, v in rows.items()}
    save_arrays(out / "bank.npz", arrays)
    info = {
        "run": str(run),
        "tasks": tasks,
        "layouts": [first, first + bank.episodes - 1],
        "episodes": episodes,
        "decisions": len(arrays["t"]),
        "successes": sum(e["success"] for e in episodes),
        "branches": _branch_summary(branch_rows),
        "lar_variants": lar_labels(bank) if bank.lar_future_times else [],
        "seconds": round(time.perf_counter() - t0, 1),
        "config": to_dict(bank),
    }
    (out / "collect.json").write_text(json.dumps(info, indent=1))
    if branch_rows:
        (out / "counterfactual" / "branches.json").write_text(json.dumps(branch_rows, indent=0))
    return info


def _branch_summary(rows: list[dict[str, Any]]) -> dict[str, Any]:
    """How many branches of each kind were written, how many succeeded, their mean max progress."""
    kinds: dict[str, dict[str, Any]] = {}
    for r in rows:
        k = kinds.setdefault(r["branch"].split(" ")[0], {"branches": 0, "successes": 0, "max_progress": 0.0})
        k["branches"] += 1
        k["successes"] += int(r["success"])
        k["max_progress"] += r["max_progress"]
    for k in kinds.values():
        k["max_progress"] = round(k["max_progress"] / k["branches"], 4)
    return {"branches": len(rows), "by_kind": kinds}


FIELDS = (
    "context_latents",
    "text",
    "state",
    "state_mask",
    "view_mask",
    "action_mask",
    "action_noise",
    "future_noise",
    "rollout_seed",
    "candidates",
    "value",
    "success",
    "long_run",
    "policy_scores",
    "task",
    "episode",
    "t",
)


LAR_FIELDS = ("lar_value", "lar_J")  # with BankConfig.lar_future_times: [D, E] and [D, S, N]


def save_arrays(path: Path, arrays: dict[str, np.ndarray]) -> None:
    tmp = path.with_name(path.name + ".tmp.npz")
    with open(tmp, "wb") as f:
        np.savez(f, allow_pickle=False, **arrays)
    os.replace(tmp, path)


# ----------------------------------------------------------------------------------------
# the counterfactual ACVS: shards of the branches, then training
# ----------------------------------------------------------------------------------------

CF_RUN = "acvs_counterfactual"  # <out>/acvs_counterfactual: the counterfactual ACVS's run directory


def _sh(argv: list[str], log: Path) -> None:
    """Run argv with its output into `log` (and the last lines on failure)."""
    print("$ " + " ".join(argv), flush=True)
    log.parent.mkdir(parents=True, exist_ok=True)
    with open(log, "w") as f:
        code = subprocess.run(argv, stdout=f, stderr=subprocess.STDOUT, check=False).returncode
    if code:
        tail = "".join(log.read_text().splitlines(keepends=True)[-20:])
        raise SystemExit(f"decision_bank: {argv[0]} … exited {code}; the end of {log}:\n{tail}")


PREFIX_STEPS = 16  # a branch log's parent steps before the decision (collect's Brancher prefix)


def relative_labels(segments: list[dict[str, Any]], gain: float, decision: int = PREFIX_STEPS) -> list[dict[str, Any]]:
    """A branch's one-step progress segments relative to the decision: p'_t = 0.5 + gain ·
    (p_t − p_{decision−1}), clipped to [0, 1] (p_{decision−1}: the progress of the parent's
    last step). Within a decision the candidates' mean labels differ by about 2 % of what
    separates decisions (experiments/README.md, "Counterfactual ACVS"); the relative target
    leaves the reward head the part that depends on the action."""
    if len(segments) <= decision or any(s.get("name") != "progress" for s in segments):
        raise ValueError(f"relative_labels: expected one-step progress segments past step {decision}")
    base = float(segments[decision - 1]["progress"])
    return [s | {"progress": float(np.clip(0.5 + gain * (s["progress"] - base), 0.0, 1.0))} for s in segments]


def relabelled_logs(out: Path, gain: float) -> Path:
    """`<out>/counterfactual_relative/<task>/`: each branch log's MCAP (linked) with its labels
    sidecar rewritten by `relative_labels`, and the topic map; returns the folder."""
    src, dst = out / "counterfactual", out / "counterfactual_relative"
    for task in sorted(d for d in src.iterdir() if d.is_dir()):
        (dst / task.name).mkdir(parents=True, exist_ok=True)
        for f in task.iterdir():
            target = dst / task.name / f.name
            if target.exists() or target.is_symlink():
                target.unlink()
            if f.name.endswith(".labels.json"):
                try:
                    labels = json.loads(f.read_text())
                    labels["segments"] = relative_labels(labels["segments"], gain)
                except (ValueError, KeyError, TypeError) as e:  # JSONDecodeError is a ValueError
                    raise SystemExit(
                        f"decision_bank: {f}: not a branch labels file ({type(e).__name__}: {e})"
                    ) from None
                target.write_text(json.dumps(labels, indent=1))
            else:
                target.symlink_to(f.resolve())
    return dst


def cf_shards(run: Path, out: Path, bank: BankConfig) -> dict[str, Any]:
    """Stage `shards`: the branch logs (relabelled when `cf_label_gain` > 0) through
    `python -m data_pipeline ingest` and `build`, with the benchmark's encoders (so the
    latents are the ones VAM and the policy see)."""
    logs = relabelled_logs(out, bank.cf_label_gain) if bank.cf_label_gain > 0 else out / "counterfactual"
    raws = sorted(str(d) for d in logs.iterdir() if d.is_dir())
    if not raws:
        raise SystemExit(f"decision_bank: no branch logs under {logs} (collect with branches=true)")
    py = [sys.executable, "-m", "data_pipeline"]
    _sh(
        py + ["ingest", *raws, "--out", str(out / "cf_episodes"), *set_args("workers=2", "progress=false")],
        out / "logs" / "ingest.log",
    )
    _sh(
        py + ["build", str(out / "cf_episodes"), "--out", str(out / "cf_shards")]
        + set_args("encoder=vae-tiny:0", "text_encoder=hash", f"compile_cache={run / '_xla_cache'}", "progress=false"),
        out / "logs" / "build.log",
    )  # fmt: skip
    return json.loads((out / "cf_shards" / "index.json").read_text()).get("build", {})


def cf_train(run: Path, out: Path, bank: BankConfig) -> dict[str, Any]:
    """Stage `train`: experiments/acvs_metaworld_counterfactual.py on the branch shards, the video
    branch initialised from the benchmark's VAM, VAM's normalisation statistics."""
    sets = {
        "data.shard_dirs": str(out / "cf_shards"),
        "data.stats_path": str(run / "shards" / "train" / "stats.json"),
        "train.init_video_from": str(run / "vam"),
        "train.run_dir": str(out / CF_RUN),
        "train.steps": bank.cf_steps,
        "train.global_batch": bank.cf_batch,
        "train.progress_bar": "false",
    }
    argv = [sys.executable, "-m", "tau0_jax.commands.cli", "train", "--config"]
    argv += [str(experiments.path("acvs_metaworld_counterfactual.py"))]
    argv += [a for k, v in sets.items() for a in ("--set", f"{k}={v}")]
    _sh(argv, out / "logs" / "train.log")
    metrics = [json.loads(x) for x in (out / CF_RUN / "metrics.jsonl").read_text().splitlines()]
    return {"steps": bank.cf_steps, "last": metrics[-1] if metrics else None}


# ----------------------------------------------------------------------------------------
# score
# ----------------------------------------------------------------------------------------


def estimators(bank: BankConfig) -> list[tuple[int, str]]:
    """(K, weighting) pairs scored on the bank."""
    return [(k, w) for k in bank.rcs_times for w in bank.weightings]


def banked_inputs(z: dict[str, np.ndarray], i: int):
    """Decision i's model inputs (a `Context`, NumPy) from a bank's arrays."""
    from tau0_jax.policy.backends import decision_context  # loaded after main() set the CPU environment

    return decision_context(**{k: z[k][i] for k in BANKED_INPUTS})


def reproposed(backend, z: dict[str, np.ndarray], i: int):
    """(inputs, the backend's handle (cache, ctx)) of decision i, re-proposed from its banked
    inputs and noises; refused if the proposals are not the banked candidates."""
    inp = banked_inputs(z, i)
    candidates, handle = backend.propose(inp, z["action_noise"][i], z["future_noise"][i])
    if np.abs(candidates - z["candidates"][i]).max() > 1e-4 * max(1.0, np.abs(candidates).max()):
        raise RuntimeError(f"decision {i}: re-proposing from the banked inputs and noises gave other candidates")
    return inp, handle


def score(run: Path, out: Path, bank: BankConfig) -> dict[str, Any]:
    """Stage 2 (module docstring): per decision, per K and draw, the per-time velocity errors
    [D, draws, N, K] and times [D, draws, K] (both weightings are computed from them), and
    ACVS J [D, N]. -> `<out>/bank_scores.npz`."""
    import jax  # loaded after main() set the CPU environment

    from tau0_jax.inference import rcs  # loaded after main() set the CPU environment
    from tau0_jax.models import sharding  # loaded after main() set the CPU environment

    bench, _ = bench_settings(run)
    policy = banking_policy(run, bench, bank)
    backend = policy.backend
    z = dict(np.load(out / "bank.npz"))
    d_count = len(z["t"])
    errors_fn = jax.jit(rcs.time_errors_from_cache)
    h, a = policy.action_horizon, policy.action_dim
    result: dict[str, np.ndarray] = {}
    seconds: dict[str, float] = {}
    J = np.zeros(z["value"].shape)
    errs = {k: np.zeros((d_count, bank.draws, bank.num_candidates, k)) for k in bank.rcs_times}
    times = {k: np.zeros((d_count, bank.draws, k)) for k in bank.rcs_times}
    t_start = time.perf_counter()
    for i in range(d_count):
        inp, (cache, ctx) = reproposed(backend, z, i)
        rng = np.random.default_rng([bank.seed, i])
        for k in bank.rcs_times:
            for r in range(bank.draws):
                q = (np.arange(k) + rng.uniform(size=k)) / k  # the stratified grid
                u = np.asarray(rcs.time_quantile(q.astype(np.float32), policy.time_cfg), np.float32)
                eps = rng.standard_normal((k, h, a)).astype(np.float32)
                t0 = time.perf_counter()
                with sharding.use_mesh(backend.mesh):
                    e = errors_fn(backend.vam, cache, ctx, z["candidates"][i][None], u, eps)
                errs[k][i, r] = np.asarray(e)[0]
                if i > 0:  # decision 0 compiles the programs: timed apart from the warm ones
                    seconds[f"K={k}"] = seconds.get(f"K={k}", 0.0) + time.perf_counter() - t0
                times[k][i, r] = u
        t0 = time.perf_counter()
        _, _, J[i] = backend.rollouts(inp, z["candidates"][i], int(z["rollout_seed"][i]))
        if i > 0:
            seconds["acvs"] = seconds.get("acvs", 0.0) + time.perf_counter() - t0
        if i % 50 == 0:
            print(f"score: decision {i + 1}/{d_count} ({time.perf_counter() - t_start:.0f} s)", flush=True)
    for k in bank.rcs_times:
        result[f"errors_K{k}"] = errs[k]
        result[f"times_K{k}"] = times[k]
    result["J"] = J
    save_arrays(out / "bank_scores.npz", result)
    cost = {key: round(1000 * s / max(d_count - 1, 1), 2) for key, s in seconds.items()}  # ms per warm decision
    (out / "score.json").write_text(json.dumps({"ms_per_decision": cost, "decisions": d_count}, indent=1))
    return {"ms_per_decision": cost}


def score_cf(run: Path, out: Path, bank: BankConfig) -> dict[str, Any]:
    """Stage `score-cf`: J of the counterfactual ACVS on every decision, with the decision's
    own rollout seed (as `score` scores the benchmark's ACVS), and `cf_draws` − 1 more draws
    with the next seeds. -> `<out>/bank_cf.npz` (`J` [D, N]: the first draw; `J_draws`
    [D, draws, N])."""
    bench, _ = bench_settings(run)
    backend = banking_policy(run, bench, bank, acvs=out / CF_RUN).backend
    z = dict(np.load(out / "bank.npz"))
    d_count, n = z["value"].shape
    J = np.zeros((d_count, bank.cf_draws, n))
    t_start = time.perf_counter()
    for i in range(d_count):
        inp = banked_inputs(z, i)
        for r in range(bank.cf_draws):
            _, _, J[i, r] = backend.rollouts(inp, z["candidates"][i], int(z["rollout_seed"][i]) + r)
        if i % 100 == 0:
            print(f"score-cf: decision {i + 1}/{d_count} ({time.perf_counter() - t_start:.0f} s)", flush=True)
    save_arrays(out / "bank_cf.npz", {"J": J[:, 0], "J_draws": J})
    return {"seconds": round(time.perf_counter() - t_start, 1)}


# ----------------------------------------------------------------------------------------
# report
# ----------------------------------------------------------------------------------------


def weighted_scores(errors: np.ndarray, times: np.ndarray, weighting: str) -> np.ndarray:
    """S_RCS [..., N] from per-time errors [..., N, K] and times [..., K] (tau0_jax.inference.rcs)."""
    from tau0_jax.inference import rcs  # loaded after main() set the CPU environment

    w = rcs.time_weights(times, weighting)[..., None, :]
    return -(errors * w).mean(-1)


def icc(scores: np.ndarray) -> float:
    """ICC(1) of the candidates' scores across draws, pooled over decisions: scores
    [D, R, N] (decision, draw, candidate), each decision's mean removed first (the context's
    level is not what ranks candidates). (MSB − MSW) / (MSB + (R − 1)·MSW), MSB the
    between-candidate and MSW the within-candidate (between-draw) mean square."""
    d, r, n = scores.shape
    s = scores - scores.mean(axis=(1, 2), keepdims=True)
    cand = s.mean(axis=1)  # [D, N]
    msb = r * np.sum(cand**2) / (d * (n - 1))
    msw = np.sum((s - cand[:, None]) ** 2) / (d * n * (r - 1))
    return float((msb - msw) / (msb + (r - 1) * msw))


def rank_summary(scores: np.ndarray, value: np.ndarray) -> dict[str, Any]:
    """Within-decision rank agreement of `scores` [D, N] with the true `value` [D, N]: mean
    Spearman and top-1 agreement (ties split) over decisions whose values are not all equal,
    and the regret of argmax(scores) over every decision."""
    from tau0_jax.base.stats import top1_agreement  # loaded after main() set the CPU environment
    from tau0_jax.inference.critic import mean_spearman  # loaded after main() set the CPU environment
    from tau0_jax.sim.oracle import LARGE_REGRET  # loaded after main() set the CPU environment

    distinct = np.ptp(value, axis=1) > 0
    top = [top1_agreement(s, v) for s, v in zip(scores[distinct], value[distinct], strict=True)]
    pick = np.argmax(scores, axis=1)
    regret = value.max(axis=1) - value[np.arange(len(value)), pick]
    return {
        "distinct": int(distinct.sum()),
        "spearman": mean_spearman(scores, value) if distinct.any() else None,  # a constant score counts 0
        "top1": float(np.mean([t.agreement for t in top])) if top else None,
        "top1_chance": float(np.mean([t.chance for t in top])) if top else None,
        "regret": float(regret.mean()),
        "large_regret_share": float(np.mean(regret >= LARGE_REGRET)),
    }


def gate_summary(scores: np.ndarray, value: np.ndarray, calibrate: np.ndarray, quantiles) -> dict[str, Any]:
    """Per gate (best, margin): the AUROC of "low gate value" for "the pick's regret is large"
    on the held-out decisions, and the LAR rate the γ calibrated on `calibrate` [C, N] gives
    at each quantile."""
    from tau0_jax.base.stats import auroc  # loaded after main() set the CPU environment
    from tau0_jax.inference.ttc import calibrate_gamma, gate_value  # loaded after main() set the CPU environment
    from tau0_jax.sim.oracle import LARGE_REGRET  # loaded after main() set the CPU environment

    pick = np.argmax(scores, axis=1)
    large = (value.max(axis=1) - value[np.arange(len(value)), pick]) >= LARGE_REGRET
    out: dict[str, Any] = {"large_regret_share": float(large.mean())}
    for gate in ("best", "margin"):
        g = np.array([gate_value(s, gate) for s in scores])
        rates = {}
        for q in quantiles:
            gamma = calibrate_gamma(calibrate, q, gate)
            rates[str(q)] = {
                "gamma": gamma,
                "lar_rate": float(np.mean(g < gamma)),
                "large_caught": _caught(g, gamma, large),
            }
        out[gate] = {"auroc": _nan_none(auroc(-g, large)), "calibrated": rates}
    return out


def _caught(g: np.ndarray, gamma: float, large: np.ndarray) -> float | None:
    """The share of large-regret decisions that fall below γ (would get ACVS)."""
    return float(np.mean(g[large] < gamma)) if large.any() else None


def _nan_none(x: float) -> float | None:
    return None if x is None or np.isnan(x) else float(x)


def report(out: Path, bank: BankConfig) -> dict[str, Any]:
    """Stage 3 (module docstring): `<out>/bank_report.json` and `<out>/BANK.md`."""
    z = dict(np.load(out / "bank.npz"))
    sc = dict(np.load(out / "bank_scores.npz"))
    collected = json.loads((out / "collect.json").read_text())
    cost = json.loads((out / "score.json").read_text())["ms_per_decision"]
    value = z["value"]
    held = z["episode"] % 2 == 1
    cal = ~held
    rows = []
    for k, w in estimators(bank):
        s = weighted_scores(sc[f"errors_K{k}"], sc[f"times_K{k}"], w)  # [D, R, N]
        agree = np.mean([np.argmax(s[:, a], 1) == np.argmax(s[:, b], 1) for a in range(bank.draws) for b in range(a)])
        agree_held = np.mean(
            [np.argmax(s[held, a], 1) == np.argmax(s[held, b], 1) for a in range(bank.draws) for b in range(a)]
        )
        rows.append(
            {
                "K": k,
                "weighting": w,
                "redraw_agreement": float(agree_held),
                "redraw_agreement_all": float(agree),
                "icc": icc(s[held]),
                "ms_per_decision": cost.get(f"K={k}", 0.0) / bank.draws,
                **rank_summary(s[held, 0], value[held]),
                "gate": gate_summary(s[held, 0], value[held], s[cal, 0], bank.gamma_quantiles),
            }
        )
    n = value.shape[1]
    cf_rows, cf_diag = {}, None
    if (out / "bank_cf.npz").exists():
        cf = dict(np.load(out / "bank_cf.npz"))
        j_cf, draws = cf["J"], cf.get("J_draws")
        cf_rows[f"acvs J ({CF_RUN}: counterfactual branches)"] = rank_summary(j_cf[held], value[held])
        cf_diag = counterfactual_diagnostics(out, z, collected, j_cf, sc["J"])
        if draws is not None and draws.shape[1] >= 2:
            r = draws.shape[1]
            cf_rows[f"acvs J ({CF_RUN}), mean of {r} draws"] = rank_summary(draws[held].mean(axis=1), value[held])
            cf_diag["J_draws"] = {
                "draws": r,
                "redraw_agreement": float(np.mean(np.argmax(draws[held, 0], 1) == np.argmax(draws[held, 1], 1))),
                "icc": icc(draws[held]),
            }
    baselines = {
        "plain (proposal 0)": rank_summary(np.eye(n)[np.zeros(int(held.sum()), int)], value[held]),
        f"acvs J ({bank.acvs})": rank_summary(sc["J"][held], value[held]),
        **cf_rows,
        "policy's RCS (K=4, velocity, its own draw)": rank_summary(z["policy_scores"][held], value[held]),
        "oracle (the best proposal)": rank_summary(value[held], value[held]),
    }
    oracle_value = value[held].max(axis=1)
    rep = {
        "collect": collected,
        "held_out_decisions": int(held.sum()),
        "calibration_decisions": int(cal.sum()),
        "distinct_share_held": float(np.mean(np.ptp(value[held], axis=1) > 0)),
        "mean_value_spread_held": float(np.mean(np.ptp(value[held], axis=1))),
        "oracle_mean_value_held": float(oracle_value.mean()),
        "estimators": rows,
        "baselines": baselines,
        "acvs_ms_per_decision": cost.get("acvs"),
        "counterfactual": cf_diag,
        "config": to_dict(bank),
    }
    (out / "bank_report.json").write_text(json.dumps(rep, indent=1))
    (out / "BANK.md").write_text(markdown(rep))
    return rep


def _spread(x: np.ndarray) -> dict[str, float]:
    """The mean within-decision standard deviation of x [D, N] and that of its decision means."""
    return {"within": float(np.mean(np.std(x, axis=1))), "across": float(np.std(x.mean(axis=1)))}


def counterfactual_diagnostics(
    out: Path, z: dict[str, np.ndarray], collected: dict[str, Any], j_cf: np.ndarray, j_tiny: np.ndarray
) -> dict[str, Any]:
    """Where the counterfactual ACVS loses the ranking, measured on the calibration decisions
    (whose branches it trained on): its J against the outcome there, the spread of J and of
    the outcome within and across decisions, and the ceiling its targets set, i.e. the
    within-decision Spearman against the outcome of each proposal's own branch labels (their
    mean over the branch's steps: what J estimates; their maximum over the executed steps:
    the oracle's own measure, a consistency check that should be 1) and of J against them."""
    from tau0_jax.base.stats import spearman  # loaded after main() set the CPU environment
    from tau0_jax.sim.counterfactual import branch_id  # loaded after main() set the CPU environment

    value, cal = z["value"], z["episode"] % 2 == 0
    tasks, first = collected["tasks"], int(collected["layouts"][0])
    labels, idx = [], []
    for i in np.flatnonzero(cal):
        task, seed, t = tasks[int(z["task"][i])], first + int(z["episode"][i]), int(z["t"][i])
        files = [
            out / "counterfactual" / task / f"{branch_id(task, seed, t, f'proposal {k}')}.labels.json"
            for k in range(value.shape[1])
        ]
        if all(f.exists() for f in files):
            labels.append([[seg["progress"] for seg in json.loads(f.read_text())["segments"]] for f in files])
            idx.append(i)
    execute = int(bench_settings(Path(collected["run"]))[0]["execute"])  # the steps the oracle's value covers

    def mean_rho(a: np.ndarray, b: np.ndarray) -> float | None:
        keep = (np.ptp(a, axis=1) > 0) & (np.ptp(b, axis=1) > 0)
        return float(np.mean([spearman(x, y) for x, y in zip(a[keep], b[keep], strict=True)])) if keep.any() else None

    ceiling = None
    if idx:
        branch = np.asarray(labels)[:, :, PREFIX_STEPS:]  # [B, N, steps]: each proposal's branch labels
        mean_label, v = branch.mean(axis=2), value[idx]
        ceiling = {
            "branch_mean_label_vs_value": mean_rho(mean_label, v),
            "branch_max_executed_label_vs_value": mean_rho(branch[:, :, :execute].max(axis=2), v),
            "J_vs_branch_mean_label": mean_rho(j_cf[idx], mean_label),
            "branch_mean_label_spread": _spread(mean_label),
        }
    return {
        "calibration_decisions_with_branches": len(idx),
        "J_on_calibration": rank_summary(j_cf[cal], value[cal]),
        "spread": {"J_counterfactual": _spread(j_cf), "J_tiny": _spread(j_tiny), "value": _spread(value)},
        "label_ceiling": ceiling,
    }


def _f(x, digits: int = 2) -> str:
    return "–" if x is None else f"{x:.{digits}f}"


def markdown(rep: dict[str, Any]) -> str:
    """The bank's tables for people (experiments/README.md, "Decision bank")."""
    c = rep["collect"]
    q = [str(x) for x in rep["config"]["gamma_quantiles"]]
    lines = [
        (
            f"Bank: {c['decisions']} decisions of the RCS policy (N = {rep['config']['num_candidates']}) on "
            f"{', '.join(c['tasks'])}, development layouts {c['layouts'][0]}–{c['layouts'][1]} "
            f"({c['successes']}/{len(c['episodes'])} episodes succeeded); held out (odd episodes): "
            f"{rep['held_out_decisions']} decisions, of which {rep['distinct_share_held']:.0%} have candidates with "
            f"unequal outcomes (mean spread {rep['mean_value_spread_held']:.3f} value units). "
            "Rank statistics over those; regret over all held-out decisions."
        ),
        "",
        "| estimator | redraw agreement | ICC | Spearman vs outcome | top-1 (chance) | regret | large-regret share | "
        "gate AUROC best / margin | LAR rate at γ q=" + "/".join(q) + " (margin) | ms / decision |",
        "|---|---|---|---|---|---|---|---|---|---|",
    ]
    for r in rep["estimators"]:
        g = r["gate"]
        rates = "/".join(_f(g["margin"]["calibrated"][x]["lar_rate"]) for x in q)
        lines.append(
            f"| K={r['K']} {r['weighting']} | {_f(r['redraw_agreement'])} | {_f(r['icc'])} | {_f(r['spearman'])} | "
            f"{_f(r['top1'])} ({_f(r['top1_chance'])}) | {_f(r['regret'], 3)} | {_f(r['large_regret_share'])} | "
            f"{_f(g['best']['auroc'])} / {_f(g['margin']['auroc'])} | {rates} | {_f(r['ms_per_decision'], 1)} |"
        )
    for name, b in rep["baselines"].items():
        lines.append(
            f"| {name} | – | – | {_f(b['spearman'])} | {_f(b['top1'])} ({_f(b['top1_chance'])}) | "
            f"{_f(b['regret'], 3)} | {_f(b['large_regret_share'])} | – | – | – |"
        )
    cf = rep.get("counterfactual")
    if cf:
        c, sp, ceil = cf["J_on_calibration"], cf["spread"], cf["label_ceiling"] or {}
        lines += [
            "",
            (
                f"Counterfactual ACVS, on the {cf['calibration_decisions_with_branches']} calibration decisions whose "
                f"branches it trained on: J Spearman {_f(c['spearman'])}, top-1 {_f(c['top1'])}; J against its own "
                f"targets (each proposal's mean branch label) {_f(ceil.get('J_vs_branch_mean_label'))}. The targets' "
                f"ceiling: mean branch label vs outcome {_f(ceil.get('branch_mean_label_vs_value'))}, max label "
                f"over the executed steps vs outcome {_f(ceil.get('branch_max_executed_label_vs_value'))} (1 = the "
                f"branches replay what the oracle ran). Spread within / across decisions: outcome "
                f"{_f(sp['value']['within'], 3)} / "
                f"{_f(sp['value']['across'], 3)}, counterfactual J {_f(sp['J_counterfactual']['within'], 4)} / "
                f"{_f(sp['J_counterfactual']['across'], 4)}, tiny J {_f(sp['J_tiny']['within'], 4)} / "
                f"{_f(sp['J_tiny']['across'], 4)}."
            ),
        ]
        if "J_draws" in cf:
            jd = cf["J_draws"]
            lines.append(
                f"Its J over {jd['draws']} rollout draws: redraw agreement {_f(jd['redraw_agreement'])}, "
                f"ICC {_f(jd['icc'])}."
            )
    return "\n".join(lines) + "\n"


# ----------------------------------------------------------------------------------------


STAGES = {
    "collect": ("bank.npz", collect),
    "score": ("bank_scores.npz", score),
    "shards": ("cf_shards/index.json", cf_shards),
    "train": (f"{CF_RUN}/metrics.jsonl", cf_train),
    "score-cf": ("bank_cf.npz", score_cf),
}
BRANCH_STAGES = ("shards", "train", "score-cf")  # run only when the bank has branches


def main(argv: list[str] | None = None) -> int:
    os.environ.update(stage_runner.cpu_environment())  # before anything imports JAX
    p = argparse.ArgumentParser(
        description=(__doc__ or "").split("\n\n")[0], formatter_class=argparse.RawTextHelpFormatter
    )
    p.add_argument("--run", required=True, help="a benchmark run directory (experiments.eval_metaworld --out)")
    p.add_argument("--out", required=True, help="where the bank and its report go")
    p.add_argument(
        "--set", dest="overrides", action="append", default=[], metavar="KEY=VALUE", help="a BankConfig field"
    )
    p.add_argument("--force", action="store_true", help="redo every stage that runs")
    p.add_argument(
        "--stages", default="", help=f"a comma list of the stages to run (of {', '.join(STAGES)}; default all)"
    )
    args = p.parse_args(argv)
    try:
        bank = apply_overrides(BankConfig(), args.overrides)
    except ConfigError as e:
        raise SystemExit(f"decision_bank: {e}") from None
    run, out = Path(args.run), Path(args.out)
    out.mkdir(parents=True, exist_ok=True)
    print("decision_bank: " + json.dumps(to_dict(bank)), flush=True)
    for name, (product, fn) in STAGES.items():
        if name in BRANCH_STAGES and not bank.branches:
            continue
        if args.stages and name not in args.stages.split(","):
            continue
        if (out / product).exists() and not args.force:
            print(f"decision_bank: {name}: {out / product} exists, skipped", flush=True)
            continue
        print(f"decision_bank: {name} …", flush=True)
        fn(run, out, bank)
    if not (out / "bank_scores.npz").exists():
        print(f"decision_bank: no report: {out / 'bank_scores.npz'} is missing (stage score)", flush=True)
        return 0
    report(out, bank)
    print((out / "BANK.md").read_text(), flush=True)
    return 0


if __name__ == "__main__":
    sys.exit(main())
