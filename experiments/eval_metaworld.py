"""The paper's Table II as a benchmark: VAM / ACVS test-time computation, closed loop in Meta-World.

    python -m experiments.eval_metaworld --out runs/eval_metaworld [--stages a,b] [--quick] [--force] [--list]
    python -m experiments.eval_metaworld --out runs/eval_metaworld --paste-readme   # table -> experiments/README.md

Stages (`STAGES`; each runs the repository's real commands as subprocesses, on CPU with 2
host devices):

    demos        tau0 sim-demos (one per task, side by side): expert demonstrations + perturbed
                 failures (source `failure`, labelled) for training; a few expert episodes of
                 other layouts (seed 500+) held out for γ calibration
    shards       python -m data_pipeline ingest + build (tiny VAE `vae-tiny:0`, `hash` text),
                 as `make demo` does; the build record says which encoders
    train        tau0 train, side by side: experiments/vam_metaworld.py + experiments/acvs_metaworld.py
    eval         one fresh interpreter per variant (`--step eval --variant NAME`): the variant from
                 tau0_jax.sim.policies.make_policy (as `tau0 eval` builds it), tau0_jax.sim.evaluate
                 on the same layouts (seed 10000 + i) for every variant; every decision's record kept
    diagnostics  per decision RCS of the chosen vs the rejected proposals, ACVS value spread
                 across candidates vs across contexts, success rate binned by best RCS
    regimes      the training-regime comparison (issue #17): VAM trained again, side by side, with
                 `REGIME_ARMS`' noise-regime mixes (VAMConfig.regime_probs), each evaluated as the
                 `vam` variant on the table's layouts; per-regime action losses beside the success
    report       benchmark.json + BENCHMARK.md (Table II, latencies, LAR rate, diagnostics, stage times)

Resumable: a finished stage writes `<out>/.bench/<stage>.json` (its seconds, what it made)
and is skipped on a rerun; an interrupted `train` resumes from its last checkpoint (tau0
train's own resume) and an interrupted `eval` keeps the variants it finished. `--force`
redoes the stages that run, and a redone stage redoes every later one.

Sizes (`FULL`): reach-v3 + drawer-open-v3, 25 expert demonstrations + 12 perturbed rollouts +
4 held-out episodes per task; VAM 8,000 (small widths) / ACVS 3,000 steps at batch 16 (≈ 40 min side by side);
20 episodes per task and variant of at most 150 steps, variants one at a time (≈ 25 min):
≈ 80 min in all on 2 shared cores (experiments/README.md has the per-stage table). `--quick`:
3 + 2 + 1 episodes per task, 20 training steps, 2 episodes of ≤ 40 steps per variant (the
machinery check, ≈ 15 min).

Variants (Table II rows; `VARIANTS`): random, expert (Meta-World's scripted policy, privileged),
vam (one sample, no TTC), vam-cfg (state CFG, w from a sweep) and vam-acg (ACG, λ from a
sweep; each sweep point runs `sweep_episodes` per task on layouts SWEEP_SEED + i, not the
table's), vam-rcs (best of N = 4 by S_RCS), vam-rcs-acvs-lar (RCS, then below γ ACVS
rollouts of the 4 candidates and the LAR re-query; γ = the median best S_RCS of held-out
windows, `VAMPolicy.calibrate_gamma`). Every variant plans H = 16 actions (two latents) and
executes 8 (one latent, 0.4 s) before replanning.
"""

from __future__ import annotations

import argparse
import dataclasses
import functools
import json
import math
import os
import re
import shutil
import subprocess
import sys
import time
from collections.abc import Callable
from concurrent.futures import ThreadPoolExecutor
from pathlib import Path
from typing import Any

import experiments
from experiments import vam_metaworld
from tau0_jax.demo import stage_runner
from tau0_jax.demo.stage_runner import Context, Stage

RECORD_DIR = ".bench"  # the completion records: <out>/.bench/<stage>.json
STAGE_NAMES = ("demos", "shards", "train", "eval", "diagnostics", "regimes", "report")
EVAL_SEED = 10_000  # tau0_jax.sim.evaluate.EVAL_SEED: layouts disjoint from the demonstrations'
HELDOUT_SEED = 500  # held-out expert layouts (train: 0.., perturbed: 1000..)
README_HEADING = "## Simulation benchmark (paper Table II)"
COMMAND = "python -m experiments.eval_metaworld --out runs/eval_metaworld"
README_INTRO = f"""`experiments/eval_metaworld.py`: Meta-World demonstrations (`tau0 sim-demos`) -> shards
(`python -m data_pipeline ingest|build`, tiny VAE) -> `tau0 train` of experiments/vam_metaworld.py
and experiments/acvs_metaworld.py -> closed loop per variant (`make_policy`, `tau0_jax.sim.evaluate`)
-> diagnostics -> `<out>/BENCHMARK.md` and `benchmark.json`. Every stage is resumable (a rerun
skips the finished ones); `--stages a,b` runs some, `--quick` is the minutes-long machinery check;
`{COMMAND} --paste-readme` rewrites this section from the run in `--out`.
"""


@dataclasses.dataclass(frozen=True)
class Variant:
    name: str
    row: str  # the Table II row
    pending: str = ""  # why it cannot run (then it is reported, not run)
    guidance: str = ""  # "cfg" / "acg": its scale is chosen by a sweep on separate seeds (`sweep_scales`)


VARIANTS = (
    Variant("random", "random actions"),
    Variant("expert", "scripted expert (privileged state)"),
    Variant("vam", "VAM, no TTC (1 sample)"),
    Variant("vam-cfg", "VAM + CFG (state, 1 sample)", guidance="cfg"),
    Variant("vam-acg", "VAM + ACG (1 sample)", guidance="acg"),
    Variant("vam-rcs", "VAM + RCS (best of N = 4)"),
    Variant("vam-rcs-acvs-lar", "VAM + RCS + ACVS + LAR"),
)
SWEEP_SEED = 20_000  # the guidance-scale sweep's layouts: disjoint from the evaluation's (EVAL_SEED)
VARIANT = {v.name: v for v in VARIANTS}


@dataclasses.dataclass(frozen=True)
class RegimeArm:
    """One VAM training mix of the regime comparison (regime_probs: independent, u_z=1, u_z=0, tied)."""

    name: str
    row: str
    regime_probs: tuple[float, ...]


# Deployment runs the action branch against a pure-noise future (u_z = 1: proposals, RCS), both
# branches on one schedule (tied: rollouts) and against a clean future (u_z = 0: LAR). The arms:
# VAMConfig's default mix, and one that gives u_z = 1 half the samples (and the tied regime a
# tenth). The table's own VAM (experiments/vam_metaworld.py) is a third point.
REGIME_ARMS = (
    RegimeArm("independent-0.8", "independent 0.8 / u_z=1 0.1 / clean 0.1 (VAMConfig default)", (0.8, 0.1, 0.1)),
    RegimeArm("action-only-0.5", "independent 0.3 / u_z=1 0.5 / clean 0.1 / tied 0.1", (0.3, 0.5, 0.1, 0.1)),
)
REGIME_ARM = {a.name: a for a in REGIME_ARMS}
LOSS_TAIL = 0.25  # the per-regime losses reported: over the last quarter of the logged steps


@dataclasses.dataclass(frozen=True)
class Sizes:
    name: str
    tasks: tuple[str, ...]
    demos: int  # expert demonstrations per task (layout seeds 0..)
    perturbed: int  # perturbed-expert rollouts per task (seeds 1000..): the failures
    heldout: int  # held-out expert episodes per task (seeds 500..): γ calibration
    vam_steps: int
    acvs_steps: int
    global_batch: int
    checkpoint_every: int
    episodes: int  # per task and variant
    max_steps: int  # episode cap (control steps)
    horizon: int  # H of every variant (the VAM chunk: experiments/vam_metaworld.py)
    execute: int  # actions executed per decision
    candidates: int  # N of the RCS variants
    gamma_quantile: float  # γ = this quantile of held-out best S_RCS
    eval_workers: int  # variants evaluated side by side
    sweep_episodes: int = 4  # per task and scale of the guidance sweep (layouts SWEEP_SEED + i)
    cfg_scales: tuple[float, ...] = (1.5, 3.0)  # CFG w tried (1 = plain)
    acg_scales: tuple[float, ...] = (1.0, 3.0)  # ACG λ tried (0 = plain; the ACG authors use 3)
    regime_steps: int = 4000  # training steps of each regime arm (both arms side by side: half the table's)


FULL = Sizes(
    "full",
    ("reach-v3", "drawer-open-v3"),
    demos=25,
    perturbed=12,
    heldout=4,
    vam_steps=8000,
    acvs_steps=3000,
    global_batch=16,
    checkpoint_every=250,
    episodes=20,
    max_steps=150,
    horizon=16,
    execute=8,
    candidates=4,
    gamma_quantile=0.5,
    eval_workers=1,  # one variant at a time: latencies not skewed by a neighbour
)
QUICK = dataclasses.replace(
    FULL,
    name="quick",
    demos=3,
    perturbed=2,
    heldout=1,
    vam_steps=20,
    acvs_steps=20,
    checkpoint_every=10,
    episodes=2,
    max_steps=40,
    eval_workers=2,
    sweep_episodes=1,
    cfg_scales=(2.0,),
    acg_scales=(1.0,),
    regime_steps=20,
)
SIZES = {s.name: s for s in (FULL, QUICK)}


# ----------------------------------------------------------------------------------------
# The runner: subprocesses, records
# ----------------------------------------------------------------------------------------


record_path = functools.partial(stage_runner.record_path, record_dir=RECORD_DIR)  # (out, name) -> Path
read_records = functools.partial(stage_runner.read_records, names=STAGE_NAMES, record_dir=RECORD_DIR)  # (out)


class Bench(Context):
    """The run directory, the sizes and the subprocess runner every stage uses."""

    def step(self, name: str, *extra: str) -> list[str]:
        base = [sys.executable, "-m", "experiments.eval_metaworld", "--step", name, "--out", str(self.out)]
        return [*base, "--sizes", self.sizes.name, *extra]

    def sh(self, argv: list[str], *, tag: str = "") -> list[str]:
        """Run argv, its output live (prefixed by `tag`) and into logs/<stage>[-tag].log; its lines."""
        shown = " ".join(a.replace(str(Path.cwd()) + os.sep, "") for a in argv).replace(sys.executable, "python")
        print(f"  {tag}$ {shown}", flush=True)
        log_path = self.path("logs", f"{self.stage}{'-' + tag if tag else ''}.log")
        lines = []
        with open(log_path, "a") as log:
            log.write(f"$ {shown}\n")
            proc = subprocess.Popen(argv, env=self.env, stdout=subprocess.PIPE, stderr=subprocess.STDOUT, text=True)
            assert proc.stdout is not None
            for line in proc.stdout:
                line = line.rstrip("\n")
                lines.append(line)
                log.write(line + "\n")
                print(f"  {tag}| {line.split(chr(13))[-1]}", flush=True)
            rc = proc.wait()
        if rc != 0:
            raise SystemExit(f"eval_metaworld: command failed ({rc}): {shown}\n  (output: {log_path})")
        return lines


def _timed(fn: Callable[..., Any], *args: Any) -> dict:
    t0 = time.perf_counter()
    out = fn(*args)
    return {**(out or {}), "seconds": round(time.perf_counter() - t0, 1)}


# ----------------------------------------------------------------------------------------
# Stages 1-3: demonstrations, shards, training
# ----------------------------------------------------------------------------------------


def stage_demos(b: Bench) -> None:
    s = b.sizes

    def one(task: str) -> dict:
        got = {}
        for split, n, perturbed, seed in (("train", s.demos, s.perturbed, 0), ("heldout", s.heldout, 0, HELDOUT_SEED)):
            lines = b.sh(
                b.tau0()
                + ["sim-demos", "--tasks", task, "--episodes", str(n), "--perturbed", str(perturbed)]
                + [
                    "--seed",
                    str(seed),
                    "--max-steps",
                    "150",
                    "--out",
                    str(b.path("raw", split, task)),
                    "--no-progress",
                ],
                tag=f"{task}-{split}",
            )
            got[split] = json.loads(next(ln for ln in reversed(lines) if ln.startswith("{")))
        return got

    with ThreadPoolExecutor(len(s.tasks)) as pool:
        b.info["tasks"] = dict(zip(s.tasks, pool.map(lambda t: _timed(one, t), s.tasks)))


def stage_shards(b: Bench) -> None:
    for split in ("train", "heldout"):
        raws = [str(b.path("raw", split, t)) for t in b.sizes.tasks]
        b.sh(
            [sys.executable, "-m", "data_pipeline", "ingest", *raws, "--out", str(b.path("episodes", split))]
            + ["--workers", "2", "--no-progress"]
        )
        b.sh(
            [sys.executable, "-m", "data_pipeline", "build", str(b.path("episodes", split))]
            + ["--out", str(b.path("shards", split)), "--encoder", "vae-tiny:0", "--text-encoder", "hash"]
            + ["--compile-cache", str(b.path("_xla_cache")), "--no-progress"]
        )
        lines = b.sh([sys.executable, "-m", "data_pipeline", "inspect", str(b.path("shards", split)), "--json"])
        info = json.loads("\n".join(lines[lines.index("{") :]) if "{" in lines else lines[-1])
        index = json.loads(b.path("shards", split, "index.json").read_text())
        b.info[split] = {"build": index.get("build"), "inspect": _small(info)}


def _small(info: dict) -> dict:
    """The scalar / short entries of an inspect summary (no per-episode lists)."""
    return {k: v for k, v in info.items() if not isinstance(v, list) or len(v) <= 8}


_SUMMARY = re.compile(r"^summary: (.*)$")


def train_run(b: Bench, experiment: str, run: str, steps: int, *sets: str) -> dict:
    """`tau0 train` until `steps` (a rerun after an interruption resumes from the last checkpoint);
    `sets`: more `--set key=value` overrides."""
    lines = b.sh(
        b.tau0()
        + ["train", "--config", str(experiments.path(experiment))]
        + ["--set", f"data.shard_dirs={b.path('shards', 'train')}", "--set", f"train.run_dir={b.path(run)}"]
        + ["--set", f"train.steps={steps}", "--set", f"train.global_batch={b.sizes.global_batch}"]
        + ["--set", f"train.checkpoint_every={b.sizes.checkpoint_every}", "--set", "train.log_every=10"]
        + ["--set", "train.progress_bar=false"]
        + [a for kv in sets for a in ("--set", kv)],
        tag=run.replace("/", "-"),
    )
    summary = next((json.loads(m.group(1)) for ln in reversed(lines) if (m := _SUMMARY.match(ln))), {})
    if summary.get("step") != steps:
        raise SystemExit(f"eval_metaworld: {run} ended at step {summary.get('step')}, not {steps}")
    resumed = [ln for ln in lines if ln.startswith("resumed from")]
    metrics = [json.loads(x) for x in b.path(run, "metrics.jsonl").read_text().splitlines()]
    loss = [m.get("loss") for m in metrics if "loss" in m]
    return {
        "experiment": experiment,
        "steps": steps,
        "resumed_from": resumed[0] if resumed else None,
        "first_loss": loss[0] if loss else None,
        "final_metrics": summary.get("metrics", {}),
    }


def stage_train(b: Bench) -> None:
    """VAM and ACVS side by side (two processes on the two cores)."""
    s = b.sizes
    with ThreadPoolExecutor(2) as pool:
        vam = pool.submit(_timed, train_run, b, "vam_metaworld.py", "vam", s.vam_steps)
        acvs = pool.submit(_timed, train_run, b, "acvs_metaworld.py", "acvs", s.acvs_steps)
        b.info["vam"], b.info["acvs"] = vam.result(), acvs.result()


# ----------------------------------------------------------------------------------------
# Stage 4: closed-loop evaluation, one interpreter per variant
# ----------------------------------------------------------------------------------------


def stage_eval(b: Bench) -> None:
    runnable = [v for v in VARIANTS if not v.pending]
    todo = [v for v in runnable if not b.path("eval", v.name, "results.json").exists()]
    b.info["reused"] = [v.name for v in runnable if v not in todo]

    def one(v: Variant) -> dict:
        scale = [] if not v.guidance else ["--scale", repr(sweep(b, v))]
        b.sh(b.step("eval", "--variant", v.name, *scale), tag=v.name)
        return json.loads(b.path("eval", v.name, "status.json").read_text())

    with ThreadPoolExecutor(max(1, b.sizes.eval_workers)) as pool:
        b.info["variants"] = dict(zip([v.name for v in todo], pool.map(lambda v: _timed(one, v), todo)))
    b.info["pending"] = {v.name: v.pending for v in VARIANTS if v.pending}


def sweep_scales(sizes: Sizes, kind: str) -> tuple[float, ...]:
    return sizes.cfg_scales if kind == "cfg" else sizes.acg_scales


def sweep(b: Bench, v: Variant) -> float:
    """The guidance scale of variant `v`: each candidate scale runs `sweep_episodes` per task on
    layouts SWEEP_SEED + i (not the table's); the highest success rate wins, ties to the
    earlier (smaller) scale. Resumable: eval/sweep/<kind>-<scale>/results.json per point,
    eval/sweep/<kind>.json the choice."""
    points = {}
    for scale in sweep_scales(b.sizes, v.guidance):
        d = b.path("eval", "sweep", f"{v.guidance}-{scale:g}")
        if not (d / "results.json").exists():
            b.sh(b.step("eval", "--variant", v.name, "--scale", repr(scale), "--sweep"), tag=f"sweep-{v.guidance}")
        o = json.loads((d / "results.json").read_text())["variants"][v.name]["overall"]
        points[scale] = {"success_rate": o["success_rate"], "successes": o["successes"], "episodes": o["episodes"]}
    chosen = max(points, key=lambda x: (points[x]["success_rate"], -x))
    record = {"kind": v.guidance, "seed": SWEEP_SEED, "points": {f"{k:g}": p for k, p in points.items()}}
    record["chosen"] = chosen
    b.path("eval", "sweep", f"{v.guidance}.json").write_text(json.dumps(record, indent=1))
    return chosen


class Recorded:
    """A policy whose decision records are kept (the scalars diagnostics need), per episode."""

    def __init__(self, policy: Any):
        self.policy = policy
        self.episodes: list[list[dict]] = []

    def __getattr__(self, name: str) -> Any:  # needs_images, horizon, attach, observe: the policy's own
        if name == "policy":
            raise AttributeError(name)
        return getattr(self.policy, name)

    def reset(self, instruction: str) -> None:
        self.episodes.append([])
        self.policy.reset(instruction)

    def infer(self, obs: Any) -> Any:
        chunk = self.policy.infer(obs)
        self.episodes[-1].append(decision_scalars(chunk.record))
        return chunk


def decision_scalars(record: dict) -> dict:
    """What diagnostics read of one decision record (tau0_jax.policy.vam_policy.VAMPolicy.infer)."""

    def floats(x: Any) -> list[float] | None:
        return None if x is None else [float(v) for v in list(x)]

    out: dict[str, Any] = {"branch": record.get("branch")}
    for key in ("best", "latent", "held_frames"):
        if record.get(key) is not None:
            out[key] = int(record[key])
    for key in ("gamma", "lag_s"):
        if record.get(key) is not None:
            out[key] = float(record[key])
    if record.get("scores") is not None:
        out["scores"] = floats(record["scores"])
    if record.get("J") is not None:
        out["J"] = floats(record["J"])
    return out


def _policy_args(out: Path, sizes: Sizes, scale: float | None = None, vam: str = "vam") -> argparse.Namespace:
    """What `make_policy(name, args)` reads (tau0 eval's flags, plus the ACVS/TTC settings);
    `vam`: the VAM run under `out`."""
    return argparse.Namespace(
        horizon=sizes.horizon,
        seed=0,
        vam_checkpoint=str(out / vam),
        acvs_checkpoint=str(out / "acvs"),
        num_candidates=sizes.candidates,
        gamma_quantile=sizes.gamma_quantile,
        heldout_shards=[str(out / "shards" / "heldout")],
        guidance_scale=scale,
        cfg_condition="state",
    )


def build_variant(name: str, out: Path, sizes: Sizes, scale: float | None = None, vam: str = "vam") -> tuple[Any, dict]:
    """The policy of variant `name` (`make_policy`, as `tau0 eval` builds it) and what it runs with."""
    # imported in the eval step only: JAX and MuJoCo load after main() set the CPU environment
    from tau0_jax.inference import guidance as guidance_lib
    from tau0_jax.sim.policies import make_policy

    policy = make_policy(name, _policy_args(out, sizes, scale, vam))
    ttc = getattr(policy, "ttc", None)  # a VAMPolicy's TTC settings (γ calibrated on held-out windows)
    info: dict[str, Any] = {"built_by": "tau0_jax.sim.policies.make_policy"}
    if ttc is not None:
        info.update(num_candidates=ttc.num_candidates, rcs_times=ttc.rcs_times, gamma=float(ttc.gamma))
        info["acvs"] = bool(getattr(policy, "has_acvs", False))
        info["guidance"] = guidance_lib.describe(ttc.guidance)
    return policy, info


def step_eval(
    out: Path, sizes: Sizes, name: str, scale: float | None = None, is_sweep: bool = False, arm: str | None = None
) -> None:
    """One variant on every task (fresh interpreter): eval/<name>/ results.json (tau0_jax.sim.evaluate),
    decisions.json (per episode, per decision: branch, S_RCS of every candidate, ACVS values), status.json.
    With `is_sweep`: one point of the guidance sweep, eval/sweep/<kind>-<scale>/ on the sweep's layouts.
    With `arm`: the VAM of that regime arm (regimes/<arm>), into eval/regimes/<arm>/."""
    # imported in the eval step only: JAX and MuJoCo load after main() set the CPU environment
    from tau0_jax.sim import evaluate

    vam = "vam"
    if is_sweep:
        d = out / "eval" / "sweep" / f"{VARIANT[name].guidance}-{scale:g}"
    elif arm is not None:  # one of REGIME_ARM (the --arm flag's choices)
        d, vam = out / "eval" / "regimes" / arm, f"regimes/{arm}"
    else:
        d = out / "eval" / name
    if d.exists():
        shutil.rmtree(d)
    d.mkdir(parents=True)
    t0 = time.perf_counter()
    policy, info = build_variant(name, out, sizes, scale, vam)
    info["vam"] = vam
    info["build_s"] = round(time.perf_counter() - t0, 1)
    rec = Recorded(policy)
    t1 = time.perf_counter()
    episodes = sizes.sweep_episodes if is_sweep else sizes.episodes
    results = evaluate.evaluate(
        {name: rec},
        list(sizes.tasks),
        episodes=episodes,
        seed=SWEEP_SEED if is_sweep else EVAL_SEED,
        execute=sizes.execute,
        max_steps=sizes.max_steps,
        out=d / "report",
        progress=False,
    )
    info["eval_s"] = round(time.perf_counter() - t1, 1)
    per_task = [rec.episodes[i * episodes : (i + 1) * episodes] for i in range(len(sizes.tasks))]
    (d / "decisions.json").write_text(json.dumps(dict(zip(sizes.tasks, per_task))))
    (d / "status.json").write_text(json.dumps(info, indent=1))
    shutil.copy(d / "report" / "results.json", d / "results.json")  # last: marks the variant done
    v = results["variants"][name]
    print(f"eval: {name}: {v['overall']['successes']}/{v['overall']['episodes']}, {info}", flush=True)


# ----------------------------------------------------------------------------------------
# Stage 5: diagnostics
# ----------------------------------------------------------------------------------------


def _mean(xs: list[float]) -> float | None:
    return float(sum(xs) / len(xs)) if xs else None


def _std(xs: list[float]) -> float | None:
    if len(xs) < 2:
        return None
    m = sum(xs) / len(xs)
    return math.sqrt(sum((x - m) ** 2 for x in xs) / (len(xs) - 1))


def diagnostics_of(decisions: dict[str, list[list[dict]]], results: dict, bins: int = 3) -> dict:
    """One variant's diagnostics from its decisions.json and results.json (module docstring)."""
    # loads MuJoCo / Meta-World: only where diagnostics are computed, not for --list or the runner
    from tau0_jax.sim.evaluate import wilson_interval

    flat = [d for eps in decisions.values() for ep in eps for d in ep]
    out: dict[str, Any] = {"decisions": len(flat)}
    branches: dict[str, int] = {}
    for d in flat:
        branches[str(d.get("branch"))] = branches.get(str(d.get("branch")), 0) + 1
    out["branches"] = branches
    out["lar_decisions"] = branches.get("lar", 0)
    out["lar_rate"] = branches.get("lar", 0) / len(flat) if flat else None
    held = [d["held_frames"] for d in flat if "held_frames" in d]
    out["held_frames_mean"] = _mean([float(h) for h in held])
    scored = [d for d in flat if d.get("scores") and len(d["scores"]) > 1]
    if scored:
        chosen = [d["scores"][d.get("best", 0)] for d in scored]
        others = [[s for j, s in enumerate(d["scores"]) if j != d.get("best", 0)] for d in scored]
        rejected = [s for o in others for s in o]
        gaps = [c - sum(o) / len(o) for c, o in zip(chosen, others)]
        out["rcs"] = {
            "decisions": len(scored),
            "chosen_mean": _mean(chosen),
            "rejected_mean": _mean(rejected),
            "gap_mean": _mean(gaps),
            "spread_within_decision": _mean([_std(d["scores"]) or 0.0 for d in scored]),
            "spread_across_decisions": _std([_mean(d["scores"]) or 0.0 for d in scored]),
        }
    valued = [d for d in flat if d.get("J") and len(d["J"]) > 1]
    if valued:
        out["acvs_value"] = {
            "decisions": len(valued),
            "spread_across_candidates": _mean([_std(d["J"]) or 0.0 for d in valued]),
            "spread_across_contexts": _std([_mean(d["J"]) or 0.0 for d in valued]),
            "mean": _mean([x for d in valued for x in d["J"]]),
        }
    # success rate binned by the episode's mean best S_RCS (tertiles over this variant's episodes)
    variant = next(iter(results["variants"].values()))
    eps = []
    for task, per_ep in decisions.items():
        detail = variant["tasks"][task]["episodes_detail"]
        for ep, row in zip(per_ep, detail):
            best = [max(d["scores"]) for d in ep if d.get("scores")]
            if best:
                eps.append((sum(best) / len(best), bool(row["success"])))
    if len(eps) >= bins:
        eps.sort()
        edges, table = [], []
        for k in range(bins):
            part = eps[k * len(eps) // bins : (k + 1) * len(eps) // bins]
            ok = sum(s for _, s in part)
            lo, hi = wilson_interval(ok, len(part))
            edges.append(part[0][0])
            table.append(
                {
                    "best_rcs_from": part[0][0],
                    "best_rcs_to": part[-1][0],
                    "episodes": len(part),
                    "successes": ok,
                    "ci95": [lo, hi],
                }
            )
        out["success_by_best_rcs"] = table
    return out


def stage_diagnostics(b: Bench) -> None:
    diag = {}
    for v in VARIANTS:
        d = b.path("eval", v.name)
        if v.pending or not (d / "results.json").exists():
            continue
        diag[v.name] = diagnostics_of(
            json.loads((d / "decisions.json").read_text()), json.loads((d / "results.json").read_text())
        )
    b.path("diagnostics.json").write_text(json.dumps(diag, indent=1))
    b.info["variants"] = sorted(diag)


# ----------------------------------------------------------------------------------------
# Stage 6: the training-regime comparison
# ----------------------------------------------------------------------------------------


def regime_losses(metrics_path: Path, tail: float = LOSS_TAIL) -> dict:
    """Per-regime action loss (`action_loss/<regime>`, weighted by its `/weight`) over the last
    `tail` fraction of the logged steps, and the regime fractions, from a run's metrics.jsonl
    (each logged step is one batch of 16: a quarter of the run keeps the rarer regimes' means
    from resting on a few dozen samples)."""
    rows = [json.loads(x) for x in metrics_path.read_text().splitlines()]
    rows = [r for r in rows if "loss" in r]
    rows = rows[-max(1, round(len(rows) * tail)) :]
    out: dict[str, Any] = {"steps": [rows[0]["step"], rows[-1]["step"]] if rows else None}
    for regime in ("independent", "action_only", "clean_future", "tied"):
        w = sum(r.get(f"action_loss/{regime}/weight", 0.0) for r in rows)
        num = sum(r.get(f"action_loss/{regime}", 0.0) * r.get(f"action_loss/{regime}/weight", 0.0) for r in rows)
        out[regime] = num / w if w else None
        out[f"fraction/{regime}"] = _mean([r.get(f"regime/{regime}", 0.0) for r in rows])
    return out


def stage_regimes(b: Bench) -> None:
    """Train `REGIME_ARMS` side by side (vam_metaworld.py, only regime_probs changed; same seed, data,
    steps), then evaluate each as the `vam` variant (one sample, no TTC) on the table's layouts."""
    s = b.sizes

    def train(arm: RegimeArm) -> dict:
        probs = ",".join(f"{p:g}" for p in arm.regime_probs)
        return train_run(b, "vam_metaworld.py", f"regimes/{arm.name}", s.regime_steps, f"model.regime_probs={probs}")

    with ThreadPoolExecutor(2) as pool:
        trained = dict(zip([a.name for a in REGIME_ARMS], pool.map(lambda a: _timed(train, a), REGIME_ARMS)))
    b.info["train"] = {k: {x: v[x] for x in ("steps", "resumed_from", "seconds")} for k, v in trained.items()}
    for arm in REGIME_ARMS:  # one at a time, as the table's variants (latencies not skewed)
        if not b.path("eval", "regimes", arm.name, "results.json").exists():
            b.sh(b.step("eval", "--variant", "vam", "--arm", arm.name), tag=arm.name)


def regime_rows(out: Path, tasks: list[str]) -> list[dict]:
    """The comparison's rows: the table's own VAM, then each arm (those trained and evaluated)."""
    table_probs = vam_metaworld.config().model.regime_probs  # type: ignore[union-attr]
    runs = [("vam", "eval/vam", "experiments/vam_metaworld.py (the table's VAM)", table_probs)]
    runs += [(f"regimes/{a.name}", f"eval/regimes/{a.name}", a.row, a.regime_probs) for a in REGIME_ARMS]
    rows = []
    for run, ev, row, probs in runs:
        metrics, results = out / run / "metrics.jsonl", out / ev / "results.json"
        if not (metrics.exists() and results.exists()):
            continue
        r = json.loads(results.read_text())["variants"]["vam"]
        rows.append(
            {
                "run": run,
                "row": row,
                "regime_probs": list(probs),
                "tasks": {t: {k: x for k, x in r["tasks"][t].items() if k != "episodes_detail"} for t in tasks},
                "overall": r["overall"],
                "losses": regime_losses(metrics),
                "steps": json.loads(metrics.read_text().splitlines()[-1]).get("step"),
            }
        )
    return rows


# ----------------------------------------------------------------------------------------
# Stage 7: the report (JSON + Markdown) and pasting it into experiments/README.md
# ----------------------------------------------------------------------------------------


def _pct(x: float | None) -> str:
    return "—" if x is None else f"{100 * x:.0f} %"


def _num(x: float | None, scale: float = 1.0, digits: int = 1) -> str:
    return "—" if x is None else f"{x * scale:.{digits}f}"


def warm_latency(variant: dict, tasks: list[str]) -> dict:
    """Median and max decision latency, and the mean without the first episode (where JAX
    compiles: its first decisions take seconds), from a variant's episodes."""
    eps = [e for t in tasks for e in variant["tasks"][t]["episodes_detail"]]
    every = sorted(x for e in eps for x in e["latency_s"])
    warm = [x for e in eps[1:] for x in e["latency_s"]]
    return {
        "median_s": every[len(every) // 2] if every else None,
        "max_s": every[-1] if every else None,
        "warm_mean_s": _mean(warm),
    }


def collect(out: Path) -> dict:
    """Everything the report shows, from the stage records and eval/*/ (benchmark.json)."""
    records = read_records(out)
    sizes = json.loads((out / ".bench" / "sizes.json").read_text())
    diag = json.loads((out / "diagnostics.json").read_text()) if (out / "diagnostics.json").exists() else {}
    rows = {}
    for v in VARIANTS:
        d = out / "eval" / v.name
        row: dict[str, Any] = {"row": v.row}
        if v.pending:
            row["pending"] = v.pending
        elif not (d / "results.json").exists():
            row["pending"] = "not evaluated (eval stage not run or failed)"
        else:
            res = json.loads((d / "results.json").read_text())
            r = res["variants"][v.name]
            row.update(
                tasks={t: {k: x for k, x in r["tasks"][t].items() if k != "episodes_detail"} for t in sizes["tasks"]},
                overall=r["overall"],
                latency={**r["latency"], **warm_latency(r, sizes["tasks"])},
                timings=r.get("timings", {}),
                status=json.loads((d / "status.json").read_text()),
                diagnostics=diag.get(v.name, {}),
                eval_seconds=res["seconds"],
            )
        rows[v.name] = row
    sweeps = {}
    for kind in ("cfg", "acg"):
        f = out / "eval" / "sweep" / f"{kind}.json"
        if f.exists():
            sweeps[kind] = json.loads(f.read_text())
    return {
        "sizes": sizes,
        "eval_seeds": [EVAL_SEED, EVAL_SEED + sizes["episodes"] - 1],
        "variants": rows,
        "guidance_sweeps": sweeps,
        "regimes": regime_rows(out, sizes["tasks"]),
        "stages": {n: {"seconds": r["seconds"], "finished": r["finished"]} for n, r in records.items()},
        "records": records,
    }


def markdown_table(bench: dict) -> str:
    """Table II (success per task with 95 % Wilson intervals, latency, LAR rate) and the diagnostics."""
    s = bench["sizes"]
    tasks = s["tasks"]
    lines = [
        (
            f"Meta-World {', '.join(tasks)}; {s['episodes']} episodes per task and variant on the same layouts"
            f" (seeds {bench['eval_seeds'][0]}..{bench['eval_seeds'][1]}); H = {s['horizon']}, {s['execute']} actions"
            f" executed per decision, at most {s['max_steps']} steps (20 Hz); two 64×64 cameras. Training:"
            f" {s['demos']} expert demonstrations + {s['perturbed']} perturbed rollouts per task; VAM"
            f" {s['vam_steps']} / ACVS {s['acvs_steps']} steps (sizes `{s['name']}`). Latency: wall time of"
            " `policy.infer` per decision; the warm mean leaves out each variant's first episode (JAX compiles)."
            " LAR: decisions that took the ACVS + LAR branch (best S_RCS < γ)."
        ),
        "",
        "| variant | "
        + " | ".join(f"{t} success [95 % CI]" for t in tasks)
        + " | all | latency median / p95 / warm mean [ms] | LAR |",
        "|---|" + "---|" * len(tasks) + "---|---|---|",
    ]
    for row in bench["variants"].values():
        if "pending" in row:
            lines.append(f"| {row['row']} | " + " | ".join("—" for _ in tasks) + f" | {row['pending']} | — | — |")
            continue

        def cell(r: dict) -> str:
            lo, hi = r["ci95"]
            return f"{r['successes']}/{r['episodes']} ({_pct(r['success_rate'])}) [{_pct(lo)}, {_pct(hi)}]"

        lat, dg = row["latency"], row["diagnostics"]
        lar = "—"
        if row["status"].get("acvs"):
            lar = f"{dg.get('lar_decisions', 0)}/{dg.get('decisions', 0)} ({_pct(dg.get('lar_rate'))})"
        lines.append(
            f"| {row['row']} | "
            + " | ".join(cell(row["tasks"][t]) for t in tasks)
            + f" | {cell(row['overall'])} | {_num(lat['median_s'], 1e3)} / {_num(lat['p95_s'], 1e3)} /"
            f" {_num(lat['warm_mean_s'], 1e3)} | {lar} |"
        )
    scored = {n: r for n, r in bench["variants"].items() if r.get("diagnostics", {}).get("rcs")}
    if scored:
        lines += [
            "",
            (
                "Diagnostics (per decision): S_RCS of the chosen vs the rejected proposals; ACVS value J spread"
                " across the candidates of a decision vs across decisions (contexts); success by the episode's"
                " mean best S_RCS (tertiles)."
            ),
            "",
            (
                "| variant | S_RCS chosen | S_RCS rejected | gap | J spread: candidates | J spread: contexts |"
                " success by best S_RCS (low → high) |"
            ),
            "|---|---|---|---|---|---|---|",
        ]
        for r in scored.values():
            rc, jv = r["diagnostics"]["rcs"], r["diagnostics"].get("acvs_value", {})
            bins = ", ".join(
                f"{b['successes']}/{b['episodes']} ({b['best_rcs_from']:.3g}..{b['best_rcs_to']:.3g})"
                for b in r["diagnostics"].get("success_by_best_rcs", [])
            )
            lines.append(
                f"| {r['row']} | {_num(rc['chosen_mean'], digits=4)} | {_num(rc['rejected_mean'], digits=4)} |"
                f" {_num(rc['gap_mean'], digits=4)} | {_num(jv.get('spread_across_candidates'), digits=4)} |"
                f" {_num(jv.get('spread_across_contexts'), digits=4)} | {bins or '—'} |"
            )
    for kind, sw in bench.get("guidance_sweeps", {}).items():
        name = {"cfg": "CFG w (state)", "acg": "ACG λ"}[kind]
        points = ", ".join(f"{k}: {p['successes']}/{p['episodes']}" for k, p in sw["points"].items())
        lines += [
            "",
            f"Guidance sweep, {name}, on layouts {sw['seed']}.. (not the table's): {points}; chosen {sw['chosen']:g}.",
        ]
    if bench.get("regimes"):
        lines += [
            "",
            (
                "Training regime mix (VAM trained with only `regime_probs` changed, evaluated as the `vam` row on"
                f" the same layouts). Action loss per regime: over the last {LOSS_TAIL:.0%} of the logged steps."
            ),
            "",
            "| VAM training mix | steps | "
            + " | ".join(tasks)
            + " | all | action loss: independent / u_z=1 / clean / tied |",
            "|---|---|" + "---|" * len(tasks) + "---|---|",
        ]
        for r in bench["regimes"]:
            cells = " | ".join(
                f"{x['successes']}/{x['episodes']} [{_pct(x['ci95'][0])}, {_pct(x['ci95'][1])}]"
                for x in (*(r["tasks"][t] for t in tasks), r["overall"])
            )
            ls = r["losses"]
            loss = " / ".join(_num(ls.get(k), digits=3) for k in ("independent", "action_only", "clean_future", "tied"))
            lines.append(f"| {r['row']} | {r['steps']} | {cells} | {loss} |")
    if bench.get("reward_curve"):
        lines += ["", f"Reward labels of one training episode under two label shapes: ![]({bench['reward_curve']})"]
    times = ", ".join(f"{n} {r['seconds'] / 60:.1f} min" for n, r in bench["stages"].items())
    lines += ["", f"Stage wall times (2 shared CPU cores): {times}."]
    return "\n".join(lines)


def stage_report(b: Bench) -> None:
    # the report code (matplotlib) loads only when the report stage runs
    from tau0_jax.demo.report import labelled_episode, plot_reward_curves

    bench = collect(b.out)
    ep = labelled_episode(b.path("shards", "train")) if b.path("shards", "train").exists() else None
    if ep is not None:  # the labels the ACVS reward head trained on (LoaderConfig.rewards at load time)
        bench["reward_curve"] = str(plot_reward_curves(ep, b.path("reward_curves.png")).relative_to(b.out))
    b.path("benchmark.json").write_text(json.dumps(bench, indent=1))
    b.path("BENCHMARK.md").write_text(
        f"# Simulation benchmark (paper Table II)\n\n```\n{COMMAND}{' --quick' if b.sizes.name == 'quick' else ''}\n"
        f"```\n\n{markdown_table(bench)}\n"
    )
    print(markdown_table(bench), flush=True)


def paste_into_readme(out: Path, readme: Path | None = None) -> Path:
    """Put BENCHMARK.md's table into experiments/README.md under README_HEADING (replacing an
    earlier paste: the section runs to the next `## ` heading), with the command that made it."""
    readme = readme or experiments.FOLDER / "README.md"
    sizes = json.loads((out / ".bench" / "sizes.json").read_text())
    bench = json.loads((out / "benchmark.json").read_text())
    cmd = COMMAND + (" --quick" if sizes["name"] == "quick" else "")
    bench = {k: v for k, v in bench.items() if k != "reward_curve"}  # a run-directory image: BENCHMARK.md only
    section = f"{README_HEADING}\n\n{README_INTRO}\n```\n{cmd}\n```\n\n{markdown_table(bench)}\n"
    text = readme.read_text()
    if README_HEADING in text:
        head, _, rest = text.partition(README_HEADING)
        nxt = rest.find("\n## ")
        text = head + section + ("\n" + rest[nxt + 1 :] if nxt >= 0 else "")
    else:
        text = text.rstrip("\n") + "\n\n" + section
    readme.write_text(text)
    return readme


# ----------------------------------------------------------------------------------------
# The stage table and its runner
# ----------------------------------------------------------------------------------------


STAGES = (
    Stage("demos", "tau0 sim-demos: expert + perturbed + held-out", ("raw",), stage_demos),
    Stage("shards", "data_pipeline ingest + build (vae-tiny, hash)", ("episodes", "shards"), stage_shards),
    Stage("train", "tau0 train: VAM + ACVS side by side", ("vam", "acvs"), stage_train, resumes=True),
    Stage("eval", "closed loop per variant (tau0_jax.sim.evaluate)", ("eval",), stage_eval, resumes=True),
    Stage("diagnostics", "RCS / ACVS diagnostics", ("diagnostics.json",), stage_diagnostics),
    Stage("regimes", "VAM regime-mix arms: train + evaluate", ("regimes", "eval/regimes"), stage_regimes, resumes=True),
    Stage("report", "benchmark.json + BENCHMARK.md", ("benchmark.json", "BENCHMARK.md"), stage_report),
)
assert tuple(s.name for s in STAGES) == STAGE_NAMES


def is_done(out: Path, stage: Stage) -> bool:
    return stage_runner.is_done(out, stage, RECORD_DIR)


def run_stages(
    out: Path, sizes: Sizes, *, only: tuple[str, ...] = (), force: bool = False, stages: tuple[Stage, ...] = STAGES
) -> dict[str, dict]:
    """Run the stages not done yet (module docstring); returns the records of every stage done."""
    return stage_runner.run_stages(
        out,
        sizes,
        stages,
        Bench,
        record_dir=RECORD_DIR,
        label="bench",
        program="eval_metaworld",
        name_width=11,
        force=force,
        only=only,
        seconds_digits=1,
    )


def build_parser() -> argparse.ArgumentParser:
    p = argparse.ArgumentParser(
        prog="python -m experiments.eval_metaworld",
        description=__doc__,
        formatter_class=argparse.RawDescriptionHelpFormatter,
    )
    p.add_argument("--out", default="runs/eval_metaworld", help="run directory")
    p.add_argument("--stages", default="", help=f"comma-separated stages to run (of {', '.join(STAGE_NAMES)})")
    p.add_argument("--quick", action="store_true", help="the machinery check: tiny sizes, minutes")
    p.add_argument("--force", action="store_true", help="redo the stages that run (and every later one)")
    p.add_argument("--list", action="store_true", help="list the stages, whether each is done and its time")
    p.add_argument("--paste-readme", action="store_true", help="paste BENCHMARK.md's table into experiments/README.md")
    p.add_argument("--step", choices=("eval",), help=argparse.SUPPRESS)
    p.add_argument("--variant", help=argparse.SUPPRESS)
    p.add_argument("--scale", type=float, default=None, help=argparse.SUPPRESS)
    p.add_argument("--sweep", action="store_true", help=argparse.SUPPRESS)
    p.add_argument("--arm", choices=sorted(REGIME_ARM), help=argparse.SUPPRESS)
    p.add_argument("--sizes", choices=sorted(SIZES), help=argparse.SUPPRESS)
    return p


def main(argv: list[str] | None = None) -> int:
    args, out, sizes = stage_runner.parse_command_line(build_parser(), argv, SIZES, QUICK, FULL)
    if args.step == "eval":
        step_eval(out, sizes, args.variant, args.scale, args.sweep, args.arm)
        return 0
    if args.paste_readme:
        print(f"eval_metaworld: pasted the table into {paste_into_readme(out)}")
        return 0
    if args.list:
        records = read_records(out)
        for s in STAGES:
            done = f"done {records[s.name]['seconds']:.0f} s" if is_done(out, s) else "-"
            print(f"{s.name:<12} {done:<12} {s.what}")
        return 0
    only = stage_runner.parse_only(args.stages, STAGE_NAMES, "eval_metaworld")
    t0 = time.perf_counter()
    records = run_stages(out, sizes, only=only, force=args.force)
    total = sum(r["seconds"] for r in records.values())
    print(f"[bench] {time.perf_counter() - t0:.0f} s this run, {total:.0f} s of stage time in all; {out}/BENCHMARK.md")
    return 0


if __name__ == "__main__":
    sys.exit(main())
