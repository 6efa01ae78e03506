"""The paper's Table II as a benchmark: VAM / ACVS test-time computation, closed loop in Meta-World.

    python -m experiments.eval_metaworld --out runs/eval_metaworld                       # preset `full`
    python -m experiments.eval_metaworld --preset headroom --out runs/eval_metaworld_headroom
    python -m experiments.eval_metaworld --preset headroom --set episodes=30 --out ...  # any field
    python -m experiments.eval_metaworld --preset headroom --estimate                    # minutes per stage
    python -m experiments.eval_metaworld --out DIR [--stages a,b] [--force] [--list] [--quick]
    python -m experiments.eval_metaworld --out DIR --paste-readme    # the table -> experiments/README.md

Stages (`STAGES`; each runs the repository's real commands as subprocesses, on CPU with 2
host devices; `regimes` runs only when `--stages` names it):

    demos        tau0 sim-demos per task, side by side: `demos` demonstrations by `demonstrators`
                 (`mix`: six demonstrators in turn) + `perturbed` failures for training, and
                 `heldout` expert episodes of other layouts for γ calibration
    shards       python -m data_pipeline ingest + build (tiny VAE `vae-tiny:0`, `hash` text)
    train        tau0 train, side by side: experiments/vam_metaworld.py + experiments/acvs_metaworld.py
    pilot        plain VAM on every trained task on the development layouts; picks the
                 `pilot_pick` tasks whose success lies in `pilot_band` (`choose_tasks`);
                 with pilot_pick = 0 the table runs the config's tasks
    table        every variant on the pilot's tasks and the table's layouts, one fresh interpreter
                 per variant (`make_policy`, tau0_jax.sim.evaluate, `--oracle` when `oracle`);
                 the guidance scales of CFG / ACG from a sweep on the development layouts;
                 writes metaworld_table2.json (`table_json`: Wilson intervals, exact McNemar
                 against plain VAM with Holm's correction, oracle diagnostics; keys in
                 experiments/results/README.md) and, with `publish`, experiments/results/
    diagnostics  per decision S_RCS of the chosen vs the rejected proposals, ACVS value spread
                 across candidates vs across contexts, success rate binned by best S_RCS
    regimes      (opt-in) VAM trained again with `REGIME_ARMS`' noise-regime mixes, each
                 evaluated as the `vam` row on the table's layouts, with per-regime losses
    report       benchmark.json + BENCHMARK.md; the table is `render_table(metaworld_table2.json)`

Resumable: a finished stage writes `<out>/.bench/<stage>.json` (its seconds and what it
made) as soon as it finishes, and is skipped on a rerun; an interrupted `train` resumes from
its last checkpoint (tau0 train's own resume) and an interrupted `table` keeps the variants
it finished. `--force` redoes the stages that run, and a redone stage redoes every later
one. A run directory belongs to one config: another preset or other `--set` values need
`--force` or another `--out`.

Config (`BenchConfig`, one frozen dataclass; presets in `PRESETS`; `--set key=value` as
`tau0 train` takes it, tau0_jax.configs.apply_overrides):
- `full`: today's table: reach-v3 + drawer-open-v3, 25 expert demonstrations + 12 perturbed
  rollouts + 4 held-out episodes per task, VAM 8,000 / ACVS 3,000 steps, 20 episodes per task
  and variant, no pilot, no oracle (≈ 80 min, the stage times in experiments/README.md).
- `headroom`: the TTC rows on tasks where plain VAM neither always fails nor always succeeds:
  demonstrations by the six demonstrators on the five `VISIBLE_CANDIDATES` (goal marker 0.08 m),
  the pilot picks 3
  tasks in [0.2, 0.8], the key rows (plain, RCS, RCS + ACVS + LAR, oracle choice) get 45
  episodes per task (135 per row), CFG / ACG / random / expert 6 per task; every row runs
  under the oracle. Sized to finish in about 100 min on 2 cores: `estimate_minutes`.
- `quick` (`--quick`): the machinery check (every stage, minutes).

Variants (Table II rows; `VARIANTS`): random, expert (Meta-World's scripted policy,
privileged), vam (one sample, no TTC), vam-cfg (state CFG) and vam-acg (ACG), their scale
from a sweep when the config lists several, vam-rcs (best of N by S_RCS), vam-rcs-acvs-lar
(RCS, then below γ ACVS rollouts of the N candidates and the LAR re-query; γ = the
`gamma_quantile` quantile of the best S_RCS of held-out windows), vam-oracle (the best of
the same N proposals by true outcome: the ceiling of any selection rule; needs the oracle),
vam-acvs-select (ACVS at every decision, the proposal of highest J runs; with the ACVS of
`select_acvs`, e.g. the counterfactual one of experiments/decision_bank.py; pending without).
`rows` restricts the table to some variants (a rerun of the final rows).
Every variant plans H = 16 actions (two latents) and executes `execute` = 8 (one latent,
0.4 s) before replanning.

Layouts (seeds; `BenchConfig.layouts`, checked disjoint): demonstrations 0.., perturbed
1000.., held-out 500.., development (pilot, sweeps) `dev_seed`.., table `table_seed`..; every
variant runs the same table layouts (the rows with fewer episodes the first of them), so
each row is paired with plain VAM layout by layout.
"""

from __future__ import annotations

import argparse
import dataclasses
import functools
import itertools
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
from tau0_jax.base.stats import holm, mcnemar_exact, paired_difference_interval, wilson_interval
from tau0_jax.commands.options import add_set_option
from tau0_jax.configs import ConfigError, EvalConfig, GuidanceConfig, TTCConfig, apply_overrides
from tau0_jax.configs.cli import set_args
from tau0_jax.demo import stage_runner
from tau0_jax.demo.stage_runner import Context, Stage

RECORD_DIR = ".bench"  # the completion records: <out>/.bench/<stage>.json, the config in sizes.json
STAGE_NAMES = ("demos", "shards", "train", "pilot", "table", "diagnostics", "regimes", "report")
OPT_IN = ("regimes",)  # stages that run only when --stages names them
HELDOUT_SEED = 500  # held-out expert layouts (γ calibration)
PERTURBED_SEED = 1000  # tau0 sim-demos' perturbed layouts: seed + 1000 + j (tau0_jax.sim.demos)
DEMO_MAX_STEPS = 150  # the demonstrations' episode cap, whatever the evaluation's
BASELINE = "vam"  # the row every other is paired with (McNemar)
PILOT_CANDIDATES = (
    "button-press-topdown-v3",
    "door-open-v3",
    "window-open-v3",
    "push-v3",
    "pick-place-v3",
    "drawer-open-v3",
    "reach-v3",
)
# The candidates whose goal marker or target object covers a whole 16x16-px latent cell of a
# view (the wrist camera) with a 0.08 m marker, measured by `tau0 sim-demos --set check=visibility`
# (3 layouts: drawer-open 3/3, door-open's door 3/3, push 2/3, pick-place 1/3, reach 1/3;
# button-press-topdown and window-open 0/3 in either view): docs/inference.md.
VISIBLE_CANDIDATES = ("door-open-v3", "push-v3", "pick-place-v3", "drawer-open-v3", "reach-v3")
VISIBLE_MARKER_SIZE = 0.08
TABLE_FILE = "metaworld_table2.json"  # in <out>, and in experiments/results/ with `publish`
RESULTS_DIR = experiments.FOLDER / "results"
README_HEADING = "## Simulation benchmark (paper Table II)"
COMMAND = "python -m experiments.eval_metaworld"
README_INTRO = """`experiments/eval_metaworld.py`: Meta-World demonstrations (`tau0 sim-demos`) -> shards
(`python -m data_pipeline ingest|build`, tiny VAE) -> `tau0 train` of experiments/vam_metaworld.py
and experiments/acvs_metaworld.py -> a pilot of plain VAM that picks the tasks (presets with
`pilot_pick`) -> closed loop per variant (`make_policy`, `tau0_jax.sim.evaluate`, under the
per-decision oracle when `oracle`) -> `metaworld_table2.json` (its keys:
experiments/results/README.md) -> diagnostics -> `<out>/BENCHMARK.md`.

Presets: `full`, today's table (≈ 80 min on 2 cores), and `headroom`: three tasks a pilot
finds in plain VAM's middle band, 135 episodes per key row, every row under the oracle
(≈ 100 min; `--estimate` prints the minutes per stage). `--set key=value` changes any field of
`BenchConfig`. Every stage is resumable (a rerun skips the finished ones); `--stages a,b` runs
some (`regimes`, the training-regime comparison, only when named); `--quick` is the
minutes-long machinery check; `--paste-readme` rewrites this section from the run in `--out`.

```
python -m experiments.eval_metaworld --preset headroom --estimate
python -m experiments.eval_metaworld --preset headroom --out runs/eval_metaworld_headroom
python -m experiments.eval_metaworld --out runs/eval_metaworld_headroom --paste-readme
```
"""


# ----------------------------------------------------------------------------------------
# The variants (Table II rows)
# ----------------------------------------------------------------------------------------


@dataclasses.dataclass(frozen=True)
class Variant:
    name: str
    row: str  # the Table II row; "{n}" stands for the number of candidates N
    key: bool = False  # a key row: `episodes` per task (the others `secondary_episodes`)
    compared: bool = False  # in the Holm family of the McNemar tests against plain VAM
    guidance: str = ""  # "cfg" / "acg": its scale is chosen by a sweep on the development layouts


VARIANTS = (
    Variant("random", "random actions"),
    Variant("expert", "scripted expert (privileged state)"),
    Variant("vam", "VAM, no TTC (1 sample)", key=True),
    Variant("vam-cfg", "VAM + CFG (state, 1 sample)", compared=True, guidance="cfg"),
    Variant("vam-acg", "VAM + ACG (1 sample)", compared=True, guidance="acg"),
    Variant("vam-rcs", "VAM + RCS (best of N = {n})", key=True, compared=True),
    Variant("vam-rcs-acvs-lar", "VAM + RCS + ACVS + LAR", key=True, compared=True),
    Variant("vam-oracle", "VAM + oracle choice of N = {n} (privileged ceiling)", key=True, compared=True),
    Variant("vam-acvs-select", "VAM + ACVS select (argmax J of N = {n})", key=True, compared=True),
)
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


# ----------------------------------------------------------------------------------------
# The config: sizes and knobs, presets, command-line overrides
# ----------------------------------------------------------------------------------------


@dataclasses.dataclass(frozen=True)
class BenchConfig:
    name: str  # the preset it came from
    tasks: tuple[str, ...]  # demonstrated and trained on; the table's unless the pilot picks
    # demonstrations (tau0 sim-demos)
    demonstrators: str  # sim-demos demonstrators: "expert" or "mix" (the six of tau0_jax.sim.demonstrators in turn)
    demos: int  # demonstrations per task (layout seeds 0..)
    perturbed: int  # perturbed-expert rollouts per task (seeds 1000..): the failures
    heldout: int  # held-out expert episodes per task (seeds 500..): γ calibration
    goal_marker_size: float | None  # goal_marker_size [m] of demonstrations and evaluation (None: Meta-World's)
    # training (tau0 train)
    vam_steps: int
    acvs_steps: int
    global_batch: int
    checkpoint_every: int
    # the pilot: plain VAM on every trained task, development layouts
    pilot_pick: int  # how many tasks it picks for the table (0: no pilot, the table runs `tasks`)
    pilot_episodes: int  # per task
    pilot_band: tuple[float, float]  # the success rates it picks from (inclusive)
    # the table
    episodes: int  # per task and key row (VARIANTS' key=True)
    secondary_episodes: int  # per task for the other rows: the first of the same layouts
    table_seed: int  # the table's layouts: table_seed + i
    dev_seed: int  # the development layouts (pilot, guidance sweeps): dev_seed + i
    max_steps: int  # episode cap (control steps)
    horizon: int  # H of the baseline policies (the VAM's chunk is its model's: experiments/vam_metaworld.py)
    execute: int  # actions executed per decision
    candidates: int  # N of the RCS and oracle rows
    gamma_quantile: float  # γ = this quantile of held-out best S_RCS
    oracle: bool  # every row under the per-decision oracle (tau0 eval --set oracle=true); vam-oracle needs it
    eval_workers: int  # variants evaluated side by side (1: latencies not skewed by a neighbour)
    sweep_episodes: int  # per task and scale of the guidance sweeps (development layouts)
    cfg_scales: tuple[float, ...]  # CFG w tried (one: fixed, no sweep)
    acg_scales: tuple[float, ...]  # ACG λ tried (one: fixed, no sweep)
    # the opt-in regimes stage
    regime_steps: int  # training steps of each regime arm (both arms side by side)
    publish: bool  # the table stage also writes experiments/results/metaworld_table2.json
    # the ACVS-select row and the rows run (defaults: runs recorded without them still load)
    select_acvs: str = ""  # the ACVS run of vam-acvs-select (a path; "" leaves the row pending)
    rows: tuple[str, ...] = ()  # the variants the table runs (() = every runnable one)
    # the VAM's experiment file in experiments/ (vam_metaworld_wide.py: twice the widths)
    vam_experiment: str = "vam_metaworld.py"

    def __post_init__(self):
        if not self.tasks:
            raise ConfigError("tasks: name at least one Meta-World task")
        if not 0 <= self.pilot_pick <= len(self.tasks):
            raise ConfigError(f"pilot_pick={self.pilot_pick}: between 0 (no pilot) and the {len(self.tasks)} tasks")
        lo, hi = self.pilot_band
        if not 0.0 <= lo <= hi <= 1.0:
            raise ConfigError(f"pilot_band={self.pilot_band}: 0 <= low <= high <= 1")
        if self.pilot_pick and self.pilot_episodes < 1:
            raise ConfigError("pilot_episodes: at least 1 when the pilot picks tasks")
        if not 1 <= self.secondary_episodes <= self.episodes:
            raise ConfigError(
                f"secondary_episodes={self.secondary_episodes}: between 1 and episodes={self.episodes} (the "
                "secondary rows run the first of the key rows' layouts, so that every episode is paired)"
            )
        if not 1 <= self.execute <= self.horizon:
            raise ConfigError(f"execute={self.execute}: between 1 and horizon={self.horizon}")
        unknown = [r for r in self.rows if r not in VARIANT]
        if unknown:
            raise ConfigError(f"rows: unknown variants {unknown}; known: {', '.join(VARIANT)}")
        if not (experiments.FOLDER / self.vam_experiment).is_file():
            raise ConfigError(f"vam_experiment: no experiments/{self.vam_experiment}")
        if not self.cfg_scales or not self.acg_scales:
            raise ConfigError("cfg_scales / acg_scales: at least one scale each")
        ranges = sorted((first, first + n, name) for name, (first, n) in self.layouts().items() if n > 0)
        for (a0, a1, a), (b0, b1, b) in itertools.pairwise(ranges):
            if b0 < a1:
                raise ConfigError(f"layout seeds overlap: {a} [{a0}, {a1}) and {b} [{b0}, {b1})")

    def layouts(self) -> dict[str, tuple[int, int]]:
        """Every set of layouts the run uses: name -> (first seed, how many)."""
        return {
            "demonstrations": (0, self.demos),
            "heldout": (HELDOUT_SEED, self.heldout),
            "perturbed": (PERTURBED_SEED, self.perturbed),
            "development": (self.dev_seed, max(self.pilot_episodes if self.pilot_pick else 0, self.sweep_episodes)),
            "table": (self.table_seed, self.episodes),
        }

    def episodes_of(self, v: Variant) -> int:
        return self.episodes if v.key else self.secondary_episodes

    def table_size(self) -> int:
        """How many tasks the table runs: the pilot's pick, or every task."""
        return self.pilot_pick or len(self.tasks)


FULL = BenchConfig(
    name="full",
    tasks=("reach-v3", "drawer-open-v3"),
    demonstrators="expert",
    demos=25,
    perturbed=12,
    heldout=4,
    goal_marker_size=None,
    vam_steps=8000,
    acvs_steps=3000,
    global_batch=16,
    checkpoint_every=250,
    pilot_pick=0,
    pilot_episodes=0,
    pilot_band=(0.2, 0.8),
    episodes=20,
    secondary_episodes=20,
    table_seed=10_000,  # tau0_jax.sim.evaluate.EVAL_SEED
    dev_seed=20_000,
    max_steps=150,
    horizon=16,
    execute=8,
    candidates=4,
    gamma_quantile=0.5,
    oracle=False,
    eval_workers=1,
    sweep_episodes=4,
    cfg_scales=(1.5, 3.0),  # CFG w tried (1 = plain)
    acg_scales=(1.0, 3.0),  # ACG λ tried (0 = plain; the ACG authors use 3)
    regime_steps=4000,
    publish=True,
)
HEADROOM = dataclasses.replace(
    FULL,
    name="headroom",
    tasks=VISIBLE_CANDIDATES,
    goal_marker_size=VISIBLE_MARKER_SIZE,
    demonstrators="mix",
    demos=18,  # 3 by each of the six demonstrators
    perturbed=6,
    heldout=2,
    vam_steps=6000,  # 3/4 of `full`'s, both models: the time goes to the 135-episode rows
    acvs_steps=2250,
    pilot_pick=3,
    pilot_episodes=5,
    episodes=45,  # 3 tasks x 45 = 135 per key row
    secondary_episodes=6,
    oracle=True,
    cfg_scales=(1.5,),  # `full`'s sweeps chose these (flat: experiments/README.md); fixed, no sweep
    acg_scales=(1.0,),
    eval_workers=2,  # both cores: the rows' latencies are measured beside a neighbour (say so)
)
QUICK = dataclasses.replace(
    HEADROOM,
    name="quick",
    tasks=("reach-v3", "drawer-open-v3"),
    demos=3,
    perturbed=2,
    heldout=1,
    vam_steps=20,
    acvs_steps=20,
    checkpoint_every=10,
    pilot_pick=1,
    pilot_episodes=1,
    episodes=2,
    secondary_episodes=1,
    max_steps=40,
    eval_workers=2,
    sweep_episodes=1,
    cfg_scales=(1.5, 3.0),  # two points: the sweep's machinery runs too
    regime_steps=20,
    publish=False,
)
PRESETS = {c.name: c for c in (FULL, HEADROOM, QUICK)}


def config_from(preset: str, overrides: list[str] | tuple[str, ...] = ()) -> BenchConfig:
    """A preset with `key=value` overrides (`--set`), parsed by the fields' types."""
    if preset not in PRESETS:
        raise SystemExit(f"eval_metaworld: unknown preset {preset!r}; presets: {', '.join(PRESETS)}")
    try:
        cfg = apply_overrides(PRESETS[preset], overrides)
    except ConfigError as e:
        raise SystemExit(f"eval_metaworld: {e}") from None
    if cfg.name != preset:
        raise SystemExit("eval_metaworld: `name` is the preset's: choose another with --preset")
    return cfg


def config_record(cfg: BenchConfig) -> dict:
    """The config as JSON holds it (tuples as lists): what <out>/.bench/sizes.json stores."""
    return json.loads(json.dumps(dataclasses.asdict(cfg)))


def load_config(out: Path) -> BenchConfig:
    """The config a run in `out` was started with (the evaluation children read it here)."""
    f = out / RECORD_DIR / "sizes.json"
    if not f.exists():
        raise SystemExit(f"eval_metaworld: {f} is missing: start the run with --out {out} first")
    fields: dict[str, Any] = {k: tuple(v) if isinstance(v, list) else v for k, v in json.loads(f.read_text()).items()}
    try:
        return BenchConfig(**fields)
    except TypeError as e:
        raise SystemExit(
            f"eval_metaworld: {f} is not a config of this version ({e}): --force or another --out"
        ) from None


def overridden(cfg: BenchConfig) -> dict[str, Any]:
    """The fields that differ from the preset the config is named after."""
    base = config_record(PRESETS[cfg.name]) if cfg.name in PRESETS else {}
    return {k: v for k, v in config_record(cfg).items() if base.get(k) != v}


def command_of(cfg: BenchConfig, out: str = "") -> str:
    """The command line that runs `cfg`."""

    def value(v: Any) -> str:
        return ",".join(str(x) for x in v) if isinstance(v, list) else str(v).lower() if isinstance(v, bool) else str(v)

    parts = [COMMAND] + ([f"--preset {cfg.name}"] if cfg.name != "full" else [])
    parts += [f"--set {k}={value(v)}" for k, v in overridden(cfg).items()]
    return " ".join(parts + ([f"--out {out}"] if out else []))


def pending_reason(v: Variant, cfg: BenchConfig) -> str:
    """Why variant `v` does not run under `cfg` ("" when it runs)."""
    if v.name == "vam-oracle" and not cfg.oracle:
        return "needs the oracle (--set oracle=true)"
    if v.name == "vam-acvs-select" and not cfg.select_acvs:
        return "needs an ACVS run (--set select_acvs=PATH, e.g. experiments/decision_bank.py's counterfactual ACVS)"
    if cfg.rows and v.name not in cfg.rows:
        return f"not in this run's rows ({', '.join(cfg.rows)})"
    return ""


def sweep_scales(cfg: BenchConfig, kind: str) -> tuple[float, ...]:
    return cfg.cfg_scales if kind == "cfg" else cfg.acg_scales


# ----------------------------------------------------------------------------------------
# How long a run takes (`--estimate`)
# ----------------------------------------------------------------------------------------

# Costs on the 2 shared CPU cores, from the last `full` run's stage wall times (experiments/
# README.md, "Stage wall times": demos 3.5, shards 3.9, train 46.5, eval 28.5 min) unless said
# otherwise. That run had 2 tasks x (25 + 12 + 4) episodes, VAM 8,000 / ACVS 3,000 steps,
# and 7 rows x 40 episodes + 4 sweep points x 8 episodes in 11 interpreters.
CORES = 2
DEMO_EPISODE_CORE_S = 5.1  # 3.5 min x 2 cores / 82 episodes (one sim-demos process per task)
DEMO_MIX_FACTOR = 1.25  # the six demonstrators' steps to success against the expert's (docs/inference.md table)
SHARD_EPISODE_S = 2.85  # 3.9 min / 82 episodes (ingest + build on both cores)
TRAIN_FULL_S = 46.5 * 60  # VAM 8,000 and ACVS 3,000 steps at batch 16, side by side
TRAIN_FULL_STEPS = (8000, 3000)
INTERPRETER_S = 25.0  # one evaluation child: imports, checkpoints, γ calibration, compiles (docs/inference.md)
BLIND_EPISODE_S = 0.5  # random / expert: physics only (docs/inference.md reference run: 60 in 25 s)
# a looking episode: (28.5 min - 11 x INTERPRETER_S - 80 x BLIND_EPISODE_S) / 232 episodes
LOOKING_EPISODE_S = 6.0
DECISIONS_PER_EPISODE = 16  # the LAR row's 717 decisions in 40 episodes at 30 % success; fewer at 50 %
# The oracle's trials run physics and the scripted expert without rendering: 0.3-0.8 ms of CPU
# per step measured on this machine (door-open, push, window-open; process time) -> 1 ms shared.
ORACLE_STEP_S = 0.001
# A trial runs `execute` steps, then the expert to a success or the cap: its mean steps to
# success from a reset are 44-89 on the candidate tasks (docs/inference.md); from mid-episode it
# needs part of that, from a wrecked scene it runs to the cap.
ORACLE_LONG_RUN_STEPS = 50
REGIMES_FULL_S = 80.8 * 60  # the regimes stage at regime_steps 4,000 (2 arms + 2 x 40 episodes)


def oracle_trials(v: Variant, cfg: BenchConfig) -> int:
    """Candidate chunks the oracle tries per decision of variant `v`."""
    if v.name in ("random", "expert"):
        return 0  # no candidates: the oracle passes their chunks through
    if v.name in ("vam-rcs", "vam-oracle"):
        return cfg.candidates
    if v.name == "vam-rcs-acvs-lar":
        return cfg.candidates + 1  # and the LAR chunk (the last run took LAR at 95 % of its decisions)
    return 1  # one sample: the plain, CFG and ACG rows


def episode_seconds(v: Variant, cfg: BenchConfig, oracle: bool) -> float:
    """One episode of variant `v`, with the oracle's trials when `oracle`."""
    length = cfg.max_steps / 150  # the recorded episodes ran at most 150 steps
    if v.name in ("random", "expert"):
        return BLIND_EPISODE_S * length
    seconds = LOOKING_EPISODE_S * length
    if oracle:
        decisions = DECISIONS_PER_EPISODE * length * 8 / cfg.execute
        steps = cfg.execute + min(ORACLE_LONG_RUN_STEPS, cfg.max_steps)
        seconds += oracle_trials(v, cfg) * decisions * steps * ORACLE_STEP_S
    return seconds


def estimate_minutes(cfg: BenchConfig) -> dict[str, float]:
    """Minutes per stage of a run of `cfg` and their total (the default stages; `regimes`
    apart), scaled from the recorded costs above: demonstrations and shards per episode
    (the mixed demonstrators' episodes `DEMO_MIX_FACTOR` longer), training per step, the
    evaluations per episode of each row (a looking episode `LOOKING_EPISODE_S`; under the
    oracle each decision adds its candidates' trials: (execute + ORACLE_LONG_RUN_STEPS)
    steps of `ORACLE_STEP_S` each) plus one interpreter per row and sweep point.

    `full` comes out at 83 min against the 82.4 min its run took (the costs are its own).
    `headroom`: demos 6.5, shards 7.2 (5 tasks x 26 episodes), train 34.9 (3/4 of `full`'s
    steps), pilot 2.9 (5 x 5 episodes), table 45.5 (the four key rows: 540 episodes of 6.0 s
    and the oracle's trials, 14 candidates per decision across the four rows x 16 decisions
    x 58 steps x 1 ms x 135 layouts, over 2 workers), diagnostics + report 1.0 -> 98 min. The
    costs on a shared machine vary by ±30 %; the oracle's are the least certain (how far the
    expert has to go after a trial chunk)."""
    tasks = len(cfg.tasks)
    per_task = cfg.demos * (1.0 if cfg.demonstrators == "expert" else DEMO_MIX_FACTOR) + cfg.perturbed + cfg.heldout
    seconds = {
        "demos": tasks * per_task * DEMO_EPISODE_CORE_S / min(CORES, tasks),
        "shards": tasks * per_task * SHARD_EPISODE_S,
        "train": TRAIN_FULL_S
        * max(cfg.vam_steps / TRAIN_FULL_STEPS[0], cfg.acvs_steps / TRAIN_FULL_STEPS[1])
        * cfg.global_batch
        / 16,
        "pilot": 0.0,
        "table": 0.0,
        "diagnostics + report": 60.0,
    }
    if cfg.pilot_pick:
        seconds["pilot"] = tasks * cfg.pilot_episodes * episode_seconds(VARIANT["vam"], cfg, False) + INTERPRETER_S
    table = 0.0
    for v in VARIANTS:
        if pending_reason(v, cfg):
            continue
        table += cfg.table_size() * cfg.episodes_of(v) * episode_seconds(v, cfg, cfg.oracle) + INTERPRETER_S
        points = len(sweep_scales(cfg, v.guidance)) if v.guidance else 0
        if points > 1:  # one scale is fixed, not swept
            sweep_s = cfg.table_size() * cfg.sweep_episodes * episode_seconds(v, cfg, False)
            table += points * (sweep_s + INTERPRETER_S)
    seconds["table"] = table / cfg.eval_workers
    minutes = {k: round(s / 60, 1) for k, s in seconds.items()}
    minutes["total"] = round(sum(seconds.values()) / 60, 1)
    minutes["regimes (opt-in)"] = round(REGIMES_FULL_S * cfg.regime_steps / 4000 / 60, 1)
    return minutes


# ----------------------------------------------------------------------------------------
# The runner: subprocesses, records
# ----------------------------------------------------------------------------------------


record_path = functools.partial(stage_runner.record_path, record_dir=RECORD_DIR)  # (out, name) -> Path
read_records = functools.partial(stage_runner.read_records, names=STAGE_NAMES, record_dir=RECORD_DIR)  # (out)


class Bench(Context):
    """The run directory, the config and the subprocess runner every stage uses."""

    @property
    def cfg(self) -> BenchConfig:
        return self.sizes

    def step(self, name: str, *extra: str) -> list[str]:
        """A child of this program (`--step`); it reads the config from <out>/.bench/sizes.json."""
        return [sys.executable, "-m", "experiments.eval_metaworld", "--step", name, "--out", str(self.out), *extra]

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
    cfg = b.cfg
    marker = [] if cfg.goal_marker_size is None else set_args(f"goal_marker_size={cfg.goal_marker_size!r}")

    def one(task: str) -> dict:
        got = {}
        splits = (
            ("train", cfg.demos, cfg.perturbed, 0, cfg.demonstrators),
            ("heldout", cfg.heldout, 0, HELDOUT_SEED, "expert"),  # γ is calibrated on expert windows
        )
        for split, n, perturbed, seed, who in splits:
            lines = b.sh(
                b.tau0()
                + ["sim-demos", "--out", str(b.path("raw", split, task)), *marker]
                + set_args(f"tasks={task}", f"episodes={n}", f"perturbed={perturbed}", f"seed={seed}")
                + set_args(f"demonstrators={who}", f"max_steps={DEMO_MAX_STEPS}", "progress=false"),
                tag=f"{task}-{split}",
            )
            got[split] = json.loads(next(ln for ln in reversed(lines) if ln.startswith("{")))
        return got

    with ThreadPoolExecutor(len(cfg.tasks)) as pool:
        b.info["tasks"] = dict(zip(cfg.tasks, pool.map(lambda t: _timed(one, t), cfg.tasks), strict=True))


def stage_shards(b: Bench) -> None:
    for split in ("train", "heldout"):
        raws = [str(b.path("raw", split, t)) for t in b.cfg.tasks]
        b.sh(
            [sys.executable, "-m", "data_pipeline", "ingest", *raws, "--out", str(b.path("episodes", split))]
            + set_args("workers=2", "progress=false")
        )
        b.sh(
            [sys.executable, "-m", "data_pipeline", "build", str(b.path("episodes", split))]
            + ["--out", str(b.path("shards", split))]
            + set_args("encoder=vae-tiny:0", "text_encoder=hash", f"compile_cache={b.path('_xla_cache')}")
            + set_args("progress=false")
        )
        inspect = [sys.executable, "-m", "data_pipeline", "inspect", str(b.path("shards", split))]
        lines = b.sh(inspect + set_args("json=true"))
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
        + ["--set", f"train.steps={steps}", "--set", f"train.global_batch={b.cfg.global_batch}"]
        + ["--set", f"train.checkpoint_every={b.cfg.checkpoint_every}", "--set", "train.log_every=10"]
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
    cfg = b.cfg
    with ThreadPoolExecutor(2) as pool:
        vam = pool.submit(_timed, train_run, b, cfg.vam_experiment, "vam", cfg.vam_steps)
        acvs = pool.submit(_timed, train_run, b, "acvs_metaworld.py", "acvs", cfg.acvs_steps)
        b.info["vam"], b.info["acvs"] = vam.result(), acvs.result()


# ----------------------------------------------------------------------------------------
# Stage 4: the pilot picks the table's tasks
# ----------------------------------------------------------------------------------------


def choose_tasks(rates: dict[str, float], band: tuple[float, float], pick: int) -> dict[str, list[str]]:
    """The pilot's choice from plain VAM's success rate per task (in the order tried).

    In the band (inclusive): the `pick` nearest the band's centre, ties to the earlier task.
    When fewer than `pick` lie in it, the out-of-band tasks nearest the band fill up (`filled`,
    so that the table keeps its size and says which tasks are outside). `chosen` keeps the
    order tried."""
    lo, hi = band
    order = list(rates)

    def distance(t: str, to: float) -> float:  # rounded: 0.3 and 0.7 lie equally far from 0.5
        return round(abs(rates[t] - to), 9)

    in_band = [t for t in order if lo <= rates[t] <= hi]
    picked = sorted(in_band, key=lambda t: (distance(t, (lo + hi) / 2), order.index(t)))[:pick]
    outside = [t for t in order if t not in in_band]
    nearest = sorted(outside, key=lambda t: (min(distance(t, lo), distance(t, hi)), order.index(t)))
    filled = nearest[: pick - len(picked)]
    return {"chosen": [t for t in order if t in picked or t in filled], "in_band": in_band, "filled": filled}


def stage_pilot(b: Bench) -> None:
    """Plain VAM on every trained task, `pilot_episodes` each on the development layouts; the
    tasks `choose_tasks` picks go to pilot/choice.json (and this stage's record)."""
    cfg = b.cfg
    choice: dict[str, Any]
    if not cfg.pilot_pick:
        choice = {"ran": False, "chosen": list(cfg.tasks), "why": "pilot_pick = 0: the table runs the config's tasks"}
    else:
        if not b.path("pilot", "vam", "results.json").exists():
            b.sh(b.step("eval", "--variant", "vam", "--where", "pilot"), tag="vam")
        result = json.loads(b.path("pilot", "vam", "results.json").read_text())["variants"]["vam"]["tasks"]
        rates = {t: {k: result[t][k] for k in ("successes", "episodes", "success_rate")} for t in cfg.tasks}
        choice = {
            "ran": True,
            "tried": list(cfg.tasks),
            "episodes": cfg.pilot_episodes,
            "seeds": [cfg.dev_seed, cfg.dev_seed + cfg.pilot_episodes - 1],
            "band": list(cfg.pilot_band),
            "rates": rates,
            **choose_tasks({t: r["success_rate"] for t, r in rates.items()}, cfg.pilot_band, cfg.pilot_pick),
        }
    b.path("pilot").mkdir(exist_ok=True)
    b.path("pilot", "choice.json").write_text(json.dumps(choice, indent=1))
    b.info.update(choice)


def table_tasks(out: Path, cfg: BenchConfig) -> list[str]:
    """The table's tasks: the pilot's choice (pilot/choice.json), or the config's without a pilot."""
    f = out / "pilot" / "choice.json"
    if f.exists():
        return list(json.loads(f.read_text())["chosen"])
    if not cfg.pilot_pick:
        return list(cfg.tasks)
    raise SystemExit(f"eval_metaworld: the pilot picks the table's tasks and {f} is missing: run the pilot stage")


# ----------------------------------------------------------------------------------------
# Stage 5: the table, one interpreter per variant
# ----------------------------------------------------------------------------------------


def stage_table(b: Bench) -> None:
    """Every variant that runs under the config, one child at a time (`eval_workers`), on the
    table's tasks and layouts (`eval_plan`); a rerun keeps the variants already evaluated.
    Then metaworld_table2.json (`table_json`), here and, with `publish`, in experiments/results/."""
    cfg = b.cfg
    runnable = [v for v in VARIANTS if not pending_reason(v, cfg)]
    todo = [v for v in runnable if not b.path("table", v.name, "results.json").exists()]
    b.info["tasks"] = table_tasks(b.out, cfg)
    b.info["reused"] = [v.name for v in runnable if v not in todo]

    def one(v: Variant) -> dict:
        scale = [] if not v.guidance else ["--scale", repr(sweep(b, v))]
        b.sh(b.step("eval", "--variant", v.name, "--where", "table", *scale), tag=v.name)
        return json.loads(b.path("table", v.name, "status.json").read_text())

    with ThreadPoolExecutor(max(1, cfg.eval_workers)) as pool:
        b.info["variants"] = dict(zip([v.name for v in todo], pool.map(lambda v: _timed(one, v), todo), strict=True))
    b.info["pending"] = {v.name: pending_reason(v, cfg) for v in VARIANTS if pending_reason(v, cfg)}
    table = table_json(b.out, cfg)
    text = json.dumps(table, indent=1)
    b.path(TABLE_FILE).write_text(text)
    if cfg.publish:
        RESULTS_DIR.mkdir(exist_ok=True)
        (RESULTS_DIR / TABLE_FILE).write_text(text)
        b.info["published"] = str(RESULTS_DIR / TABLE_FILE)
    b.info["mcnemar_overall"] = {
        n: {k: r["overall"]["mcnemar"][k] for k in ("p_value", "p_holm", "b10", "b01")}
        for n, r in table["variants"].items()
        if "mcnemar" in r.get("overall", {})
    }


def sweep(b: Bench, v: Variant) -> float:
    """The guidance scale of variant `v`. One scale in the config: that one, nothing run.
    Several: each runs `sweep_episodes` per table task on the development layouts; the highest
    success rate wins, ties to the earlier (smaller) scale. Resumable: table/sweep/<kind>-<scale>/
    results.json per point; table/sweep/<kind>.json the choice."""
    scales = sweep_scales(b.cfg, v.guidance)
    record: dict[str, Any] = {"kind": v.guidance, "seed": b.cfg.dev_seed, "points": {}}
    if len(scales) == 1:
        record["chosen"] = scales[0]
    else:
        points = {}
        for scale in scales:
            d = b.path("table", "sweep", f"{v.guidance}-{scale:g}")
            if not (d / "results.json").exists():
                b.sh(
                    b.step("eval", "--variant", v.name, "--where", "sweep", "--scale", repr(scale)),
                    tag=f"sweep-{v.guidance}",
                )
            o = json.loads((d / "results.json").read_text())["variants"][v.name]["overall"]
            points[scale] = {"success_rate": o["success_rate"], "successes": o["successes"], "episodes": o["episodes"]}
        record["points"] = {f"{k:g}": p for k, p in points.items()}
        record["chosen"] = max(points, key=lambda x: (points[x]["success_rate"], -x))
    b.path("table", "sweep").mkdir(parents=True, exist_ok=True)
    b.path("table", "sweep", f"{v.guidance}.json").write_text(json.dumps(record, indent=1))
    return record["chosen"]


@dataclasses.dataclass(frozen=True)
class EvalPlan:
    """What one evaluation child runs: where it writes, on which tasks and layouts."""

    directory: Path
    tasks: list[str]
    episodes: int  # per task
    seed: int  # the first layout
    oracle: bool
    vam: str  # the VAM run under <out>


def eval_plan(out: Path, cfg: BenchConfig, name: str, where: str, scale: float | None, arm: str | None) -> EvalPlan:
    """`where`: "pilot" (plain VAM, every trained task, development layouts), "sweep" (one
    guidance scale, development layouts), "table" (the table's layouts, under the oracle when
    the config says so) or "regime" (the VAM of regime arm `arm` as the vam row, table layouts)."""
    if where == "pilot":
        return EvalPlan(out / "pilot" / "vam", list(cfg.tasks), cfg.pilot_episodes, cfg.dev_seed, False, "vam")
    tasks = table_tasks(out, cfg)
    if where == "sweep":
        d = out / "table" / "sweep" / f"{VARIANT[name].guidance}-{scale:g}"
        return EvalPlan(d, tasks, cfg.sweep_episodes, cfg.dev_seed, False, "vam")
    if where == "regime":
        assert arm is not None
        return EvalPlan(out / "regimes" / "eval" / arm, tasks, cfg.episodes, cfg.table_seed, False, f"regimes/{arm}")
    if pending_reason(VARIANT[name], cfg):
        raise SystemExit(f"eval_metaworld: {name} {pending_reason(VARIANT[name], cfg)}")
    return EvalPlan(out / "table" / name, tasks, cfg.episodes_of(VARIANT[name]), cfg.table_seed, cfg.oracle, "vam")


class Recorded:
    """A policy whose decision records are kept (the scalars diagnostics need), per episode."""

    def __init__(self, policy: Any):
        self.policy = policy
        self.episodes: list[list[dict]] = []

    def __getattr__(self, name: str) -> Any:  # needs_images, horizon, attach, observe, ...: the policy's own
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


def _policy_config(
    name: str, out: Path, cfg: BenchConfig, scale: float | None = None, vam: str = "vam", acvs: str = "acvs"
) -> EvalConfig:
    """What `make_policy(name, config)` builds variant `name` from (tau0 eval's config, plus the
    ACVS/TTC settings); `scale`: the guidance scale of vam-cfg / vam-acg; `vam`, `acvs`: the
    runs under `out` (or absolute paths)."""
    guidance = GuidanceConfig()
    if scale is not None and name == "vam-cfg":
        guidance = GuidanceConfig.cfg(scale, "state")
    elif scale is not None and name == "vam-acg":
        guidance = GuidanceConfig.acg(scale)
    return EvalConfig(
        horizon=cfg.horizon,
        seed=0,
        vam_checkpoint=str(out / vam),
        acvs_checkpoint=str(out / acvs),
        heldout_shards=(str(out / "shards" / "heldout"),),
        gamma_quantile=cfg.gamma_quantile,
        ttc=TTCConfig(num_candidates=cfg.candidates, guidance=guidance),
    )


def build_variant(
    name: str, out: Path, cfg: BenchConfig, scale: float | None = None, vam: str = "vam"
) -> tuple[Any, dict]:
    """The policy of variant `name` (`make_policy`, as `tau0 eval` builds it) and what it runs with."""
    # imported in the evaluation child only: JAX and MuJoCo load after main() set the CPU environment
    from tau0_jax.inference import guidance as guidance_lib
    from tau0_jax.sim.policies import make_policy

    acvs = cfg.select_acvs if name == "vam-acvs-select" else "acvs"
    policy = make_policy(name, _policy_config(name, out, cfg, scale, vam, acvs))
    ttc = getattr(policy, "ttc", None)  # a VAMPolicy's TTC settings (γ calibrated on held-out windows)
    info: dict[str, Any] = {"built_by": "tau0_jax.sim.policies.make_policy"}
    if ttc is not None:
        info.update(num_candidates=ttc.num_candidates, rcs_times=ttc.rcs_times, gamma=float(ttc.gamma))
        info["acvs"] = bool(getattr(policy, "has_acvs", False))
        info["rectify"], info["gate"] = ttc.rectify, ttc.gate
        info["guidance"] = guidance_lib.describe(ttc.guidance)
    if scale is not None:
        info["guidance_scale"] = scale
    return policy, info


def step_eval(
    out: Path, cfg: BenchConfig, name: str, where: str, scale: float | None = None, arm: str | None = None
) -> None:
    """One variant on its plan's tasks (`eval_plan`), fresh interpreter: <dir>/results.json
    (tau0_jax.sim.evaluate), decisions.json (per episode, per decision: branch, S_RCS of every
    candidate, ACVS values), status.json (how the policy was built)."""
    plan = eval_plan(out, cfg, name, where, scale, arm)
    d = plan.directory
    if d.exists():
        shutil.rmtree(d)
    d.mkdir(parents=True)
    t0 = time.perf_counter()
    policy, info = build_variant(name, out, cfg, scale, plan.vam)
    info.update(vam=plan.vam, where=where, oracle=plan.oracle, build_s=round(time.perf_counter() - t0, 1))
    rec = Recorded(policy)
    t1 = time.perf_counter()
    # imported in the evaluation child only: JAX and MuJoCo load after main() set the CPU environment
    from tau0_jax.sim import evaluate

    results = evaluate.evaluate(
        {name: rec},
        plan.tasks,
        episodes=plan.episodes,
        seed=plan.seed,
        execute=cfg.execute,
        max_steps=cfg.max_steps,
        out=d / "report",
        progress=False,
        oracle=plan.oracle,
        goal_marker_size=cfg.goal_marker_size,
    )
    info["eval_s"] = round(time.perf_counter() - t1, 1)
    per_task = [rec.episodes[i * plan.episodes : (i + 1) * plan.episodes] for i in range(len(plan.tasks))]
    (d / "decisions.json").write_text(json.dumps(dict(zip(plan.tasks, per_task, strict=True))))
    (d / "status.json").write_text(json.dumps(info, indent=1))
    shutil.copy(d / "report" / "results.json", d / "results.json")  # last: marks the variant done
    v = results["variants"][name]
    print(f"eval: {name}: {v['overall']['successes']}/{v['overall']['episodes']}, {info}", flush=True)


# ----------------------------------------------------------------------------------------
# The table's JSON (metaworld_table2.json; keys in experiments/results/README.md)
# ----------------------------------------------------------------------------------------


def _finite(x: Any) -> Any:
    """NaN / inf -> None (JSON has neither)."""
    return None if isinstance(x, float) and not math.isfinite(x) else x


def paired_test(row: dict, base: dict, tasks: list[str]) -> dict:
    """The exact McNemar test of one variant's results against the baseline's on `tasks`,
    episodes paired by (task, layout seed): b10 = pairs only the row succeeded on, b01 = only
    the baseline (tau0_jax.base.stats.mcnemar_exact)."""

    def successes(r: dict) -> dict:
        return {(t, e["seed"]): bool(e["success"]) for t in tasks for e in r["tasks"][t]["episodes_detail"]}

    a, b = successes(row), successes(base)
    pairs = sorted(a.keys() & b.keys())
    test = mcnemar_exact([a[k] for k in pairs], [b[k] for k in pairs])
    return {k: _finite(v) for k, v in dataclasses.asdict(test).items()}


def holm_columns(rows: dict[str, dict], family: list[str], tasks: list[str]) -> None:
    """Holm's correction of the McNemar p-values of the `family` rows, per column (each task
    and overall), into each test's `p_holm`; the other rows' tests get None."""
    ran = {n: r for n, r in rows.items() if "overall" in r}
    for column in [*tasks, None]:  # None: overall
        cells = {n: r["overall"] if column is None else r["tasks"][column] for n, r in ran.items()}
        tests = {n: c["mcnemar"] for n, c in cells.items() if "mcnemar" in c}
        named = [n for n in family if n in tests]
        adjusted = holm([tests[n]["p_value"] for n in named]) if named else []
        for n, test in tests.items():
            test["p_holm"] = float(adjusted[named.index(n)]) if n in named else None


def _rate(r: dict) -> dict:
    return {k: r[k] for k in ("successes", "episodes", "success_rate", "ci95")}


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


def git_state(root: Path = experiments.FOLDER.parent) -> dict:
    """The commit the run used and whether tracked files differed from it."""

    def git(*args: str) -> str:
        return subprocess.run(["git", *args], cwd=root, capture_output=True, text=True, check=True).stdout.strip()

    try:
        return {"commit": git("rev-parse", "HEAD"), "dirty": bool(git("status", "--porcelain", "--untracked-files=no"))}
    except (OSError, subprocess.CalledProcessError):
        return {"commit": None, "dirty": None}


def _shown(out: Path) -> str:
    """`out` relative to the working directory when it lies under it."""
    try:
        return str(out.relative_to(Path.cwd()))
    except ValueError:
        return str(out)


def table_json(out: Path, cfg: BenchConfig) -> dict:
    """The table from the evaluations in <out>/table/: per variant and task the successes,
    episodes and Wilson interval, the exact McNemar test against plain VAM (Holm-corrected over
    the compared rows, per column) and its discordance, latency, γ / LAR rate and the oracle
    diagnostics; with the sizes, layouts, config, preset and commit of the run."""
    tasks = table_tasks(out, cfg)
    results, built = {}, {}
    for v in VARIANTS:
        d = out / "table" / v.name
        if not pending_reason(v, cfg) and (d / "results.json").exists():
            results[v.name] = json.loads((d / "results.json").read_text())["variants"][v.name]
            built[v.name] = json.loads((d / "status.json").read_text()) if (d / "status.json").exists() else {}
    base = results.get(BASELINE)
    rows: dict[str, dict] = {}
    for v in VARIANTS:
        row: dict[str, Any] = {
            "row": v.row.format(n=cfg.candidates),
            "key": v.key,
            "compared": v.compared,
            "episodes_per_task": cfg.episodes_of(v),
        }
        rows[v.name] = row
        if v.name not in results:
            row["pending"] = pending_reason(v, cfg) or "not evaluated (the table stage has not run it)"
            continue
        r = results[v.name]
        row["tasks"] = {t: _rate(r["tasks"][t]) for t in tasks}
        row["overall"] = _rate(r["overall"])
        if base is not None and v.name != BASELINE:
            for t in tasks:
                row["tasks"][t]["mcnemar"] = paired_test(r, base, [t])
            row["overall"]["mcnemar"] = paired_test(r, base, tasks)
        row["latency"] = {**r["latency"], **warm_latency(r, tasks)}
        ttc = r.get("ttc")
        ttc_keys = ("gamma", "gamma_source", "decisions", "lar_decisions", "lar_rate")
        row["ttc"] = None if not ttc else {k: ttc[k] for k in ttc_keys}
        row["oracle"] = r.get("oracle")
        row["built"] = built[v.name]
    family = [v.name for v in VARIANTS if v.compared and "mcnemar" in rows[v.name].get("overall", {})]
    holm_columns(rows, family, tasks)
    sweeps = {}
    for kind in ("cfg", "acg"):
        f = out / "table" / "sweep" / f"{kind}.json"
        if f.exists():
            sweeps[kind] = json.loads(f.read_text())
    choice = out / "pilot" / "choice.json"
    n = len(tasks)
    return {
        "schema": 1,
        "preset": cfg.name,
        "overrides": overridden(cfg),
        "command": command_of(cfg, _shown(out)),
        "git": git_state(),
        "written": time.strftime("%Y-%m-%dT%H:%M:%SZ", time.gmtime()),
        "tasks": tasks,
        "trained_tasks": list(cfg.tasks),
        "pilot": json.loads(choice.read_text()) if choice.exists() else None,
        "sizes": {
            "episodes_per_task": {"key": cfg.episodes, "secondary": cfg.secondary_episodes},
            "episodes_per_row": {"key": cfg.episodes * n, "secondary": cfg.secondary_episodes * n},
            "max_steps": cfg.max_steps,
            "execute": cfg.execute,
            "horizon": cfg.horizon,
            "candidates": cfg.candidates,
            "oracle": cfg.oracle,
            "demonstrators": cfg.demonstrators,
            "demos": cfg.demos,
            "perturbed": cfg.perturbed,
            "goal_marker_size": cfg.goal_marker_size,
            "vam_steps": cfg.vam_steps,
            "acvs_steps": cfg.acvs_steps,
        },
        "seeds": {
            **{name: [first, first + k - 1] for name, (first, k) in cfg.layouts().items() if k > 0},
            "secondary_rows": [cfg.table_seed, cfg.table_seed + cfg.secondary_episodes - 1],
        },
        "baseline": BASELINE,
        "holm_family": family,
        "guidance_sweeps": sweeps,
        "variants": rows,
        "config": config_record(cfg),
    }


# ----------------------------------------------------------------------------------------
# Stage 6: diagnostics of the recorded decisions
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
        gaps = [c - sum(o) / len(o) for c, o in zip(chosen, others, strict=True)]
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
        for ep, row in zip(per_ep, detail, strict=True):
            best = [max(d["scores"]) for d in ep if d.get("scores")]
            if best:
                eps.append((sum(best) / len(best), bool(row["success"])))
    if len(eps) >= bins:
        eps.sort()
        table = []
        for k in range(bins):
            part = eps[k * len(eps) // bins : (k + 1) * len(eps) // bins]
            ok = sum(s for _, s in part)
            lo, hi = wilson_interval(ok, len(part))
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
        d = b.path("table", v.name)
        if pending_reason(v, b.cfg) or not (d / "results.json").exists():
            continue
        diag[v.name] = diagnostics_of(
            json.loads((d / "decisions.json").read_text()), json.loads((d / "results.json").read_text())
        )
    b.path("diagnostics.json").write_text(json.dumps(diag, indent=1))
    b.info["variants"] = sorted(diag)


# ----------------------------------------------------------------------------------------
# Stage 7 (opt-in): the training-regime comparison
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
    cfg = b.cfg

    def train(arm: RegimeArm) -> dict:
        probs = ",".join(f"{p:g}" for p in arm.regime_probs)
        return train_run(b, "vam_metaworld.py", f"regimes/{arm.name}", cfg.regime_steps, f"model.regime_probs={probs}")

    with ThreadPoolExecutor(2) as pool:
        trained = dict(
            zip([a.name for a in REGIME_ARMS], pool.map(lambda a: _timed(train, a), REGIME_ARMS), strict=True)
        )
    b.info["train"] = {k: {x: v[x] for x in ("steps", "resumed_from", "seconds")} for k, v in trained.items()}
    for arm in REGIME_ARMS:  # one at a time, as the table's variants (latencies not skewed)
        if not b.path("regimes", "eval", arm.name, "results.json").exists():
            b.sh(b.step("eval", "--variant", "vam", "--where", "regime", "--arm", arm.name), tag=arm.name)


def regime_rows(out: Path, tasks: list[str]) -> list[dict]:
    """The comparison's rows: the table's own VAM, then each arm (those trained and evaluated)."""
    table_probs = vam_metaworld.config().model.regime_probs  # type: ignore[union-attr]
    runs = [("vam", "table/vam", "experiments/vam_metaworld.py (the table's VAM)", table_probs)]
    runs += [(f"regimes/{a.name}", f"regimes/eval/{a.name}", a.row, a.regime_probs) for a in REGIME_ARMS]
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
# Stage 8: the report (JSON + Markdown) and pasting it into experiments/README.md
# ----------------------------------------------------------------------------------------


def _pct(x: float | None) -> str:
    return "—" if x is None else f"{100 * x:.0f} %"


def _num(x: float | None, scale: float = 1.0, digits: int = 1) -> str:
    return "—" if x is None else f"{x * scale:.{digits}f}"


def _p(x: float | None) -> str:
    return "—" if x is None else f"{x:.3g}"


def _success(r: dict) -> str:
    lo, hi = r["ci95"]
    return f"{r['successes']}/{r['episodes']} ({_pct(r['success_rate'])}) [{_pct(lo)}, {_pct(hi)}]"


def _mcnemar(r: dict) -> str:
    t = r.get("mcnemar")
    if t is None:
        return "—"
    lo, hi = paired_difference_interval(t["b10"], t["b01"], t["n"])
    diff = (t["b10"] - t["b01"]) / t["n"] if t["n"] else math.nan
    return f"{_p(t['p_value'])} ({t['b10']}:{t['b01']}; Δ {100 * diff:+.1f} pt [{100 * lo:+.1f}, {100 * hi:+.1f}])"


def _oracle_cells(o: dict) -> list[str]:
    def rank(r: dict | None) -> list[str]:
        if r is None:
            return ["—", "—"]
        return [_num(r["spearman"], digits=2), f"{_num(r['top1'], digits=2)} ({_num(r['top1_chance'], digits=2)})"]

    reg, lar, gate, lr, div = o["regret"], o["lar"], o["gate"], o["long_run"], o["diversity"]
    return [
        str(o["decisions"]),
        f"{o['distinct']['decisions']} ({_pct(o['distinct']['share'])})",
        *rank(o["rcs"]),
        *rank(o["acvs"]),
        _num(reg["mean"], digits=2),
        f"{reg['large']} ({_pct(reg['large_share'])})",
        "—" if gate is None else f"{_num(gate['auroc'], digits=2)} / {_num(gate.get('auroc_margin'), digits=2)}",
        "—" if gate is None else _pct(gate["lar_rate"]),
        "—" if lar is None else f"{_num(lar['minus_best'], digits=2)} / {_num(lar['minus_mean'], digits=2)}",
        f"{_pct(lr['chosen'])} / {_pct(lr['best'])}",
        f"{_num(div['within_rms'], digits=3)} / {_num(div['across_rms'], digits=3)}",
    ]


def render_table(table: dict) -> str:
    """Table II from metaworld_table2.json (`table_json`): success per task with 95 % Wilson
    intervals, the McNemar test against plain VAM with Holm's correction, latency and LAR
    rate; the paired tests per task; the oracle diagnostics per variant; the pilot and the
    guidance scales. BENCHMARK.md and the README section both show this."""
    s, tasks, seeds, rows = table["sizes"], table["tasks"], table["seeds"], table["variants"]
    key, sec = s["episodes_per_task"]["key"], s["episodes_per_task"]["secondary"]
    git = table["git"]
    commit = "unknown commit" if not git.get("commit") else f"commit {git['commit'][:10]}"
    commit += " (with uncommitted changes)" if git.get("dirty") else ""
    overrides = ", ".join(f"{k} = {v}" for k, v in table["overrides"].items())
    key_rows = ", ".join(r["row"] for r in rows.values() if r["key"])
    lines = [
        (
            f"Meta-World {', '.join(tasks)}; {key} episodes per task ({s['episodes_per_row']['key']} per row) for the"
            f" key rows ({key_rows}), {sec} per task for the others, on the same layouts (seeds"
            f" {seeds['table'][0]}..{seeds['table'][1]}; the other rows the first {sec} of them); H = {s['horizon']},"
            f" {s['execute']} actions executed per decision, at most {s['max_steps']} steps (20 Hz); two 64×64 cameras"
            + (f"; goal marker {s['goal_marker_size']:g} m" if s.get("goal_marker_size") else "")
            + ("; every row under the per-decision oracle" if s["oracle"] else "")
            + f". Training on {len(table['trained_tasks'])} tasks: {s['demos']} demonstrations"
            f" (`{s['demonstrators']}`) + {s['perturbed']} perturbed rollouts per task; VAM {s['vam_steps']} / ACVS"
            f" {s['acvs_steps']} steps. Preset `{table['preset']}`"
            + (f" with {overrides}" if overrides else "")
            + f"; {commit}."
        ),
        "",
        "| variant | "
        + " | ".join(f"{t} success [95 % CI]" for t in tasks)
        + " | all | McNemar p vs VAM (b10:b01) | Holm p | latency median / p95 / warm mean [ms] | LAR |",
        "|---|" + "---|" * len(tasks) + "---|---|---|---|---|",
    ]
    for r in rows.values():
        if "pending" in r:
            lines.append(f"| {r['row']} | " + " | ".join("—" for _ in tasks) + f" | {r['pending']} | — | — | — | — |")
            continue
        lat, ttc, o = r["latency"], r["ttc"], r["overall"]
        lar = (
            "—"
            if not ttc or ttc["gamma"] is None
            else f"{ttc['lar_decisions']}/{ttc['decisions']} ({_pct(ttc['lar_rate'])})"
        )
        holm_p = _p(o["mcnemar"]["p_holm"]) if "mcnemar" in o else "—"
        lines.append(
            f"| {r['row']} | "
            + " | ".join(_success(r["tasks"][t]) for t in tasks)
            + f" | {_success(o)} | {_mcnemar(o)} | {holm_p} | {_num(lat['median_s'], 1e3)} / {_num(lat['p95_s'], 1e3)}"
            f" / {_num(lat['warm_mean_s'], 1e3)} | {lar} |"
        )
    lines += [
        "",
        (
            "McNemar: the exact two-sided test of each row against plain VAM on the layouts both ran (b10 = episodes"
            " only the row succeeded on, b01 = only plain VAM; Δ = the paired difference of success rates with its"
            " 95 % interval, Agresti–Min adjusted Wald); Holm: the p-values adjusted over the compared rows"
            f" ({', '.join(rows[n]['row'] for n in table['holm_family']) or 'none'}), per column. Latency: wall time"
            " of `policy.infer` per decision; the warm mean leaves out each variant's first episode (JAX compiles)."
            " LAR: decisions that took the ACVS + LAR branch (best S_RCS < γ)."
        ),
    ]
    tested = [r for r in rows.values() if "mcnemar" in r.get("overall", {})]
    if tested and len(tasks) > 1:
        lines += [
            "",
            (
                "Paired against plain VAM per task: p (b10:b01), Holm-adjusted p; discordance = the share of the"
                " pairs that differ."
            ),
            "",
            "| variant | " + " | ".join(tasks) + " | all | discordance |",
            "|---|" + "---|" * len(tasks) + "---|---|",
        ]
        for r in tested:
            cells = [r["tasks"][t] for t in tasks] + [r["overall"]]
            text = [f"{_mcnemar(c)}, Holm {_p(c['mcnemar']['p_holm'])}" for c in cells]
            lines.append(f"| {r['row']} | " + " | ".join(text) + f" | {_pct(r['overall']['mcnemar']['discordance'])} |")
    judged = [r for r in rows.values() if r.get("oracle")]
    if judged:
        lines += [
            "",
            (
                'Oracle (every candidate of every decision tried from an exact snapshot; docs/inference.md, "The'
                ' per-decision oracle"). ρ and top-1: S_RCS / ACVS J against the true outcome within a decision,'
                " over the decisions whose proposals' outcomes differ (chance in brackets); regret: value of the best"
                " proposal minus the chosen chunk's, large ≥ 0.5; gate AUROC: −max S_RCS (best) and −(max S_RCS minus"
                " the others' mean) (margin) against a large regret of the RCS pick; long-run: the chunk succeeded or"
                " the scripted expert finishes after it; diversity: RMS"
                " between a decision's proposals / between decisions."
            ),
            "",
            (
                "| variant | decisions | outcomes differ | ρ(S_RCS) | top-1 S_RCS | ρ(J) | top-1 J | regret mean |"
                " large regret | gate AUROC best / margin | LAR rate | LAR − best / − mean | long-run chosen / best |"
                " diversity within / across |"
            ),
            "|---|" + "---|" * 13,
        ]
        lines += [f"| {r['row']} | " + " | ".join(_oracle_cells(r["oracle"])) + " |" for r in judged]
    pilot = table.get("pilot")
    if pilot and pilot.get("ran"):
        rates = ", ".join(f"{t} {x['successes']}/{x['episodes']}" for t, x in pilot["rates"].items())
        lo, hi = pilot["band"]
        filled = f"; outside the band, nearest it: {', '.join(pilot['filled'])}" if pilot["filled"] else ""
        lines += [
            "",
            (
                f"Tasks from the pilot: plain VAM, {pilot['episodes']} episodes per task on layouts"
                f" {pilot['seeds'][0]}..{pilot['seeds'][1]} (not the table's): {rates}; picked"
                f" {', '.join(pilot['chosen'])} (success in [{_pct(lo)}, {_pct(hi)}]{filled})."
            ),
        ]
    for kind, sw in table.get("guidance_sweeps", {}).items():
        name = {"cfg": "CFG w (state)", "acg": "ACG λ"}[kind]
        if not sw["points"]:
            lines += ["", f"{name} = {sw['chosen']:g} (fixed by the config, no sweep)."]
            continue
        points = ", ".join(f"{k}: {p['successes']}/{p['episodes']}" for k, p in sw["points"].items())
        lines += [
            "",
            f"Guidance sweep, {name}, on layouts {sw['seed']}.. (not the table's): {points}; chosen {sw['chosen']:g}.",
        ]
    return "\n".join(lines)


def markdown_report(bench: dict) -> str:
    """BENCHMARK.md's body: `render_table` of the table's JSON, then the RCS / ACVS
    diagnostics, the regime comparison when it ran and the stage wall times."""
    table = bench["table"]
    tasks, rows = table["tasks"], table["variants"]
    lines = [render_table(table)]
    scored = {n: dg for n, dg in bench.get("diagnostics", {}).items() if dg.get("rcs")}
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
        for name, dg in scored.items():
            rc, jv = dg["rcs"], dg.get("acvs_value", {})
            bins = ", ".join(
                f"{b['successes']}/{b['episodes']} ({b['best_rcs_from']:.3g}..{b['best_rcs_to']:.3g})"
                for b in dg.get("success_by_best_rcs", [])
            )
            lines.append(
                f"| {rows[name]['row']} | {_num(rc['chosen_mean'], digits=4)} | {_num(rc['rejected_mean'], digits=4)} |"
                f" {_num(rc['gap_mean'], digits=4)} | {_num(jv.get('spread_across_candidates'), digits=4)} |"
                f" {_num(jv.get('spread_across_contexts'), digits=4)} | {bins or '—'} |"
            )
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
    if bench["stages"]:
        times = ", ".join(f"{n} {r['seconds'] / 60:.1f} min" for n, r in bench["stages"].items())
        lines += ["", f"Stage wall times (2 shared CPU cores): {times}."]
    return "\n".join(lines)


def collect(out: Path) -> dict:
    """Everything the report shows (benchmark.json): the table's JSON (as the table stage wrote
    it, else built from what is there), the diagnostics, the regime rows, the stage records."""
    cfg = load_config(out)
    f = out / TABLE_FILE
    table = json.loads(f.read_text()) if f.exists() else table_json(out, cfg)
    diag = json.loads((out / "diagnostics.json").read_text()) if (out / "diagnostics.json").exists() else {}
    records = read_records(out)
    return {
        "table": table,
        "diagnostics": diag,
        "regimes": regime_rows(out, table["tasks"]),
        "stages": {n: {"seconds": r["seconds"], "finished": r["finished"]} for n, r in records.items()},
        "records": records,
    }


def stage_report(b: Bench) -> None:
    # the report code (matplotlib) loads only when the report stage runs
    from tau0_jax.demo.report import labelled_episode, plot_reward_curves

    bench = collect(b.out)
    ep = labelled_episode(b.path("shards", "train")) if b.path("shards", "train").exists() else None
    if ep is not None:  # the labels the ACVS reward head trained on (LoaderConfig.rewards at load time)
        bench["reward_curve"] = str(plot_reward_curves(ep, b.path("reward_curves.png")).relative_to(b.out))
    b.path("benchmark.json").write_text(json.dumps(bench, indent=1))
    body = markdown_report(bench)
    b.path("BENCHMARK.md").write_text(
        f"# Simulation benchmark (paper Table II)\n\n```\n{bench['table']['command']}\n```\n\n{body}\n"
    )
    print(body, flush=True)


def paste_into_readme(out: Path, readme: Path | None = None) -> Path:
    """Put the run's report into experiments/README.md under README_HEADING (replacing an
    earlier paste: the section runs to the next `## ` heading), with the command that made it."""
    readme = readme or experiments.FOLDER / "README.md"
    bench = json.loads((out / "benchmark.json").read_text())
    bench = {k: v for k, v in bench.items() if k != "reward_curve"}  # a run-directory image: BENCHMARK.md only
    section = (
        f"{README_HEADING}\n\n{README_INTRO}\nThe table below came from\n\n```\n{bench['table']['command']}\n```\n\n"
        f"{markdown_report(bench)}\n"
    )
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
    Stage("demos", "tau0 sim-demos: demonstrations + perturbed + held-out", ("raw",), stage_demos),
    Stage("shards", "data_pipeline ingest + build (vae-tiny, hash)", ("episodes", "shards"), stage_shards),
    Stage("train", "tau0 train: VAM + ACVS side by side", ("vam", "acvs"), stage_train, resumes=True),
    Stage("pilot", "plain VAM on the development layouts: the table's tasks", ("pilot",), stage_pilot),
    Stage(
        "table", "every variant closed loop (tau0_jax.sim.evaluate)", ("table", TABLE_FILE), stage_table, resumes=True
    ),
    Stage("diagnostics", "RCS / ACVS diagnostics", ("diagnostics.json",), stage_diagnostics),
    Stage("regimes", "(opt-in) VAM regime-mix arms: train + evaluate", ("regimes",), stage_regimes, resumes=True),
    Stage("report", "benchmark.json + BENCHMARK.md", ("benchmark.json", "BENCHMARK.md"), stage_report),
)
assert tuple(s.name for s in STAGES) == STAGE_NAMES


def is_done(out: Path, stage: Stage) -> bool:
    return stage_runner.is_done(out, stage, RECORD_DIR)


def stages_for(only: tuple[str, ...]) -> tuple[Stage, ...]:
    """The stages a run walks: the default ones, and the opt-in ones `only` names."""
    return tuple(s for s in STAGES if s.name not in OPT_IN or s.name in only)


def run_stages(
    out: Path,
    cfg: BenchConfig,
    *,
    only: tuple[str, ...] = (),
    force: bool = False,
    stages: tuple[Stage, ...] | None = None,
) -> dict[str, dict]:
    """Run the stages not done yet (module docstring); returns the records of every stage done."""
    stored = out / RECORD_DIR / "sizes.json"
    if stored.exists() and not force:
        old = json.loads(stored.read_text())
        changed = sorted(k for k, v in config_record(cfg).items() if old.get(k) != v)
        if old.get("name") == cfg.name and changed:
            raise SystemExit(
                f"eval_metaworld: {out} holds a {cfg.name!r} run with other values of {', '.join(changed)}: "
                "--force or another --out"
            )
    return stage_runner.run_stages(
        out,
        cfg,
        stages_for(only) if stages is None else stages,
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
    which = p.add_mutually_exclusive_group()
    which.add_argument("--preset", choices=sorted(PRESETS), help="the config's preset (default full)")
    which.add_argument("--quick", action="store_true", help="the machinery check: --preset quick")
    add_set_option(p, "BenchConfig field, repeatable (e.g. --set episodes=30 --set oracle=false)")
    p.add_argument("--stages", default="", help=f"comma-separated stages to run (of {', '.join(STAGE_NAMES)})")
    p.add_argument("--force", action="store_true", help="redo the stages that run (and every later one)")
    p.add_argument("--list", action="store_true", help="list the stages, whether each is done and its time")
    p.add_argument("--estimate", action="store_true", help="print the estimated minutes per stage of the config")
    p.add_argument("--paste-readme", action="store_true", help="paste the run's report into experiments/README.md")
    p.add_argument("--step", choices=("eval",), help=argparse.SUPPRESS)
    p.add_argument("--variant", help=argparse.SUPPRESS)
    p.add_argument("--where", choices=("pilot", "sweep", "table", "regime"), default="table", help=argparse.SUPPRESS)
    p.add_argument("--scale", type=float, default=None, help=argparse.SUPPRESS)
    p.add_argument("--arm", choices=sorted(REGIME_ARM), help=argparse.SUPPRESS)
    return p


def main(argv: list[str] | None = None) -> int:
    os.environ.update(stage_runner.cpu_environment())  # before anything imports JAX
    args = build_parser().parse_args(argv)
    out = Path(args.out).absolute()
    if args.step == "eval":  # a child of the pilot / table / regimes stage: the run's own config
        step_eval(out, load_config(out), args.variant, args.where, args.scale, args.arm)
        return 0
    if args.paste_readme:
        print(f"eval_metaworld: pasted the report into {paste_into_readme(out)}")
        return 0
    cfg = config_from(args.preset or ("quick" if args.quick else "full"), args.overrides)
    if args.estimate:
        print(f"eval_metaworld: estimated minutes of `{command_of(cfg)}` on 2 cores:")
        for stage, minutes in estimate_minutes(cfg).items():
            print(f"  {stage:<22} {minutes:6.1f}")
        return 0
    if args.list:
        records = read_records(out)
        for s in STAGES:
            done = f"done {records[s.name]['seconds']:.0f} s" if is_done(out, s) else "-"
            print(f"{s.name:<12} {done:<12} {s.what}")
        return 0
    only = stage_runner.parse_only(args.stages, STAGE_NAMES, "eval_metaworld")
    t0 = time.perf_counter()
    records = run_stages(out, cfg, only=only, force=args.force)
    total = sum(r["seconds"] for r in records.values())
    print(f"[bench] {time.perf_counter() - t0:.0f} s this run, {total:.0f} s of stage time in all; {out}/BENCHMARK.md")
    return 0


if __name__ == "__main__":
    sys.exit(main())
