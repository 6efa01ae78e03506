"""experiments/eval_metaworld.py without the simulator or training: the config's presets and
overrides, the stage runner's records and resume rules, the pilot's choice of tasks, the
paired tests of the table's JSON, the table rendered from that JSON, the diagnostics of
recorded decisions and the paste into a README (the benchmark itself is run by hand:
`python -m experiments.eval_metaworld`)."""

from __future__ import annotations

import itertools
import json

import pytest

from experiments import eval_metaworld as em

KEY_ROWS = ("vam", "vam-rcs", "vam-rcs-acvs-lar", "vam-oracle", "vam-acvs-select")


# ----------------------------------------------------------------------------------------
# The config
# ----------------------------------------------------------------------------------------


def test_headroom_preset_sizes():
    h = em.HEADROOM
    assert tuple(v.name for v in em.VARIANTS if v.key) == KEY_ROWS
    assert h.table_size() == 3 and h.episodes == 45 and h.table_size() * h.episodes == 135  # per key row
    assert all(h.episodes_of(v) == 45 for v in em.VARIANTS if v.key)
    assert all(h.episodes_of(v) < 45 for v in em.VARIANTS if not v.key)  # CFG / ACG / random / expert
    assert h.tasks == em.VISIBLE_CANDIDATES and h.pilot_band == (0.2, 0.8)
    assert h.demonstrators == "mix" and h.oracle and not em.pending_reason(em.VARIANT["vam-oracle"], h)
    assert em.pending_reason(em.VARIANT["vam-oracle"], em.FULL)  # no oracle in today's table
    assert em.FULL.tasks == ("reach-v3", "drawer-open-v3") and em.FULL.episodes == 20 and not em.FULL.pilot_pick
    # ACVS select runs with the ACVS it is given; `rows` restricts a rerun to some variants
    select = em.VARIANT["vam-acvs-select"]
    assert "select_acvs" in em.pending_reason(select, h)
    final = em.config_from("headroom", ["select_acvs=/runs/cf", "rows=vam,vam-acvs-select"])
    assert not em.pending_reason(select, final) and not em.pending_reason(em.VARIANT["vam"], final)
    assert "not in this run's rows" in em.pending_reason(em.VARIANT["vam-rcs"], final)
    with pytest.raises(SystemExit, match="rows: unknown variants"):
        em.config_from("headroom", ["rows=vam,vam-ttc"])


@pytest.mark.parametrize("cfg", list(em.PRESETS.values()), ids=list(em.PRESETS))
def test_layout_ranges_are_disjoint(cfg):
    spans = sorted((first, first + n) for first, n in cfg.layouts().values() if n > 0)
    assert all(a1 <= b0 for (_, a1), (b0, _) in itertools.pairwise(spans))
    table, dev = cfg.layouts()["table"], cfg.layouts()["development"]
    assert set(range(table[0], table[0] + table[1])).isdisjoint(range(dev[0], dev[0] + dev[1]))


def test_overrides_and_the_command_that_gives_them():
    cfg = em.config_from("headroom", ["episodes=30", "oracle=false", "tasks=reach-v3,push-v3", "pilot_pick=1"])
    assert cfg.episodes == 30 and not cfg.oracle and cfg.tasks == ("reach-v3", "push-v3") and cfg.pilot_pick == 1
    assert em.overridden(cfg) == {"tasks": ["reach-v3", "push-v3"], "pilot_pick": 1, "episodes": 30, "oracle": False}
    command = em.command_of(cfg, "runs/x")
    assert command == (
        "python -m experiments.eval_metaworld --preset headroom --set tasks=reach-v3,push-v3 --set pilot_pick=1"
        " --set episodes=30 --set oracle=false --out runs/x"
    )
    sets = [a.removeprefix("set ") for a in command.split(" --") if a.startswith("set ")]
    assert em.config_from("headroom", sets) == cfg  # the command gives the config back
    with pytest.raises(SystemExit, match=r"layout seeds overlap: table .* development"):
        em.config_from("headroom", ["dev_seed=10040"])
    with pytest.raises(SystemExit, match="secondary_episodes"):
        em.config_from("full", ["secondary_episodes=30"])
    with pytest.raises(SystemExit, match="no field 'episode'"):
        em.config_from("full", ["episode=3"])


def test_wall_time_estimate():
    """The cost model reproduces the `full` run it was calibrated on (82.4 min of stage time,
    experiments/README.md) and puts the `headroom` preset within its 150 minutes."""
    assert em.estimate_minutes(em.FULL)["total"] == pytest.approx(82.4, rel=0.05)
    headroom = em.estimate_minutes(em.HEADROOM)
    assert headroom["total"] <= 150 and headroom["table"] > headroom["train"]
    without = em.estimate_minutes(em.dataclasses.replace(em.HEADROOM, oracle=False))
    assert without["table"] < headroom["table"] - 20  # the oracle's trials: a third of the table


# ----------------------------------------------------------------------------------------
# The stage runner
# ----------------------------------------------------------------------------------------


def _stages(calls: list[str]):
    def make(name: str, output: str):
        def run(b: em.Bench) -> None:
            calls.append(name)
            p = b.path(output)
            n = int(p.read_text()) + 1 if p.exists() else 1  # a resuming stage continues what is there
            p.write_text(str(n))
            b.info["n"] = n

        return run

    return (
        em.Stage("demos", "first", ("a.txt",), make("demos", "a.txt")),
        em.Stage("train", "second, resumes", ("b.txt",), make("train", "b.txt"), resumes=True),
        em.Stage("report", "third", ("c.txt",), make("report", "c.txt")),
    )


def test_stages_are_recorded_skipped_and_redone(tmp_path, capsys):
    calls: list[str] = []
    stages = _stages(calls)
    records = em.run_stages(tmp_path, em.QUICK, stages=stages)
    assert calls == ["demos", "train", "report"] and set(records) == {"demos", "train", "report"}
    assert all(r["seconds"] >= 0 and r["sizes"] == "quick" for r in records.values())
    assert em.load_config(tmp_path) == em.QUICK  # what the evaluation children read

    calls.clear()
    em.run_stages(tmp_path, em.QUICK, stages=stages)  # everything done: nothing runs
    assert calls == []

    # an interrupted resuming stage (no record, partial output) continues; later stages redo
    em.record_path(tmp_path, "train").unlink()
    calls.clear()
    records = em.run_stages(tmp_path, em.QUICK, stages=stages)
    assert calls == ["train", "report"] and records["train"]["n"] == 2 and records["report"]["n"] == 1

    # a redone earlier stage cleans the later ones (their inputs changed), resuming or not
    calls.clear()
    records = em.run_stages(tmp_path, em.QUICK, stages=stages, only=("demos", "train"), force=True)
    assert calls == ["demos", "train"] and records["train"]["n"] == 1

    with pytest.raises(SystemExit, match="holds a 'quick' run"):
        em.run_stages(tmp_path, em.FULL, stages=stages)
    with pytest.raises(SystemExit, match="other values of episodes"):
        em.run_stages(tmp_path, em.dataclasses.replace(em.QUICK, episodes=3), stages=stages)


def test_regimes_is_opt_in():
    default = [s.name for s in em.stages_for(())]
    assert "regimes" not in default and default[-1] == "report" and "pilot" in default
    assert [s.name for s in em.stages_for(("regimes", "report"))] == list(em.STAGE_NAMES)


# ----------------------------------------------------------------------------------------
# The pilot
# ----------------------------------------------------------------------------------------


def test_pilot_picks_the_middle_band():
    rates = {"a": 0.0, "b": 0.5, "c": 0.8, "d": 0.3, "e": 0.7, "f": 1.0, "g": 0.2}
    got = em.choose_tasks(rates, (0.2, 0.8), 3)
    assert got["in_band"] == ["b", "c", "d", "e", "g"]  # the band's ends count
    assert got["chosen"] == ["b", "d", "e"] and got["filled"] == []  # nearest 0.5; 0.3 and 0.7 tie: both
    assert em.choose_tasks(rates, (0.2, 0.8), 2)["chosen"] == ["b", "d"]  # the tie goes to the earlier task
    few = em.choose_tasks({"a": 0.0, "b": 0.4, "c": 1.0, "d": 0.1, "e": 0.9}, (0.2, 0.8), 3)
    assert few["in_band"] == ["b"] and few["filled"] == ["d", "e"] and few["chosen"] == ["b", "d", "e"]


def test_pilot_stage_records_its_choice_and_the_table_uses_it(tmp_path):
    cfg = em.dataclasses.replace(em.HEADROOM, tasks=("door-open-v3", "push-v3", "reach-v3"), pilot_pick=1)
    b = em.Bench(tmp_path, cfg)
    rate = {"door-open-v3": 5, "push-v3": 2, "reach-v3": 0}
    tasks = {t: {"successes": k, "episodes": 5, "success_rate": k / 5} for t, k in rate.items()}
    (tmp_path / "pilot" / "vam").mkdir(parents=True)
    (tmp_path / "pilot" / "vam" / "results.json").write_text(json.dumps({"variants": {"vam": {"tasks": tasks}}}))
    em.stage_pilot(b)
    choice = json.loads((tmp_path / "pilot" / "choice.json").read_text())
    assert choice["chosen"] == ["push-v3"] and choice["tried"] == list(cfg.tasks) and b.info["chosen"] == ["push-v3"]
    assert choice["seeds"] == [cfg.dev_seed, cfg.dev_seed + 4] and choice["rates"]["door-open-v3"]["successes"] == 5
    pilot = em.eval_plan(tmp_path, cfg, "vam", "pilot", None, None)
    table = em.eval_plan(tmp_path, cfg, "vam-rcs", "table", None, None)
    cfg_row = em.eval_plan(tmp_path, cfg, "vam-cfg", "table", None, None)
    assert pilot.tasks == list(cfg.tasks) and pilot.seed == cfg.dev_seed and not pilot.oracle
    assert table.tasks == ["push-v3"] and table.seed == cfg.table_seed and table.episodes == 45 and table.oracle
    assert cfg_row.episodes == cfg.secondary_episodes and cfg_row.seed == cfg.table_seed


# ----------------------------------------------------------------------------------------
# The table's JSON and its rendering
# ----------------------------------------------------------------------------------------


def _results(name: str, successes: dict[str, list[bool]], seed: int = 10_000, **extra) -> dict:
    """A results.json of one variant as tau0_jax.sim.evaluate writes it (the keys read here)."""

    def rate(flags: list[bool]) -> dict:
        k, n = sum(flags), len(flags)
        return {"successes": k, "episodes": n, "success_rate": k / n, "ci95": [0.1, 0.9]}

    tasks = {
        t: {
            **rate(flags),
            "episodes_detail": [
                {"seed": seed + i, "success": ok, "latency_s": [0.2, 0.3]} for i, ok in enumerate(flags)
            ],
        }
        for t, flags in successes.items()
    }
    overall = rate([x for flags in successes.values() for x in flags])
    variant = {"overall": overall, "tasks": tasks, "latency": {"n": 4, "mean_s": 0.25, "p95_s": 0.3}, **extra}
    return {"seconds": 1.0, "variants": {name: variant}}


def _write(out, name: str, results: dict, status: dict | None = None) -> None:
    d = out / "table" / name
    d.mkdir(parents=True)
    (d / "results.json").write_text(json.dumps(results))
    (d / "status.json").write_text(json.dumps(status or {"built_by": "test"}))


def test_table_json_pairs_every_row_with_plain_vam(tmp_path):
    cfg = em.dataclasses.replace(em.FULL, episodes=4, secondary_episodes=2)
    tasks = list(cfg.tasks)
    _write(tmp_path, "vam", _results("vam", {tasks[0]: [False] * 4, tasks[1]: [True, True, False, False]}))
    _write(tmp_path, "vam-rcs", _results("vam-rcs", {tasks[0]: [True] * 4, tasks[1]: [True, False, True, True]}))
    _write(tmp_path, "vam-cfg", _results("vam-cfg", {tasks[0]: [True, False], tasks[1]: [True, True]}))
    _write(tmp_path, "random", _results("random", {tasks[0]: [False, False], tasks[1]: [False, False]}))
    table = em.table_json(tmp_path, cfg)
    rows = table["variants"]
    rcs = rows["vam-rcs"]["overall"]["mcnemar"]
    # reach: 4 only-RCS; drawer: 2 only-RCS, 1 only-VAM -> 6:1 of 8 pairs
    assert (rcs["n"], rcs["b10"], rcs["b01"]) == (8, 6, 1) and rcs["discordance"] == pytest.approx(7 / 8)
    assert rcs["p_value"] == pytest.approx(2 * (1 + 7) / 2**7)
    assert rows["vam-rcs"]["tasks"][tasks[0]]["mcnemar"]["b10"] == 4
    cfg_test = rows["vam-cfg"]["overall"]["mcnemar"]  # secondary: paired on the first 2 layouts of each task
    assert (cfg_test["n"], cfg_test["b10"], cfg_test["b01"]) == (4, 1, 0)
    assert table["holm_family"] == ["vam-cfg", "vam-rcs"]  # random is a reference, not a hypothesis
    p = sorted([rcs["p_value"], cfg_test["p_value"]])
    assert rcs["p_holm"] == pytest.approx(min(1.0, 2 * p[0])) and cfg_test["p_holm"] == pytest.approx(1.0)
    assert rows["random"]["overall"]["mcnemar"]["p_holm"] is None and "mcnemar" not in rows["vam"]["overall"]
    assert rows["vam-oracle"]["pending"].startswith("needs the oracle") and "not evaluated" in rows["expert"]["pending"]
    assert table["sizes"]["episodes_per_row"] == {"key": 8, "secondary": 4} and table["preset"] == "full"
    assert table["seeds"]["table"] == [10_000, 10_003] and table["seeds"]["secondary_rows"] == [10_000, 10_001]
    assert table["overrides"] == {"episodes": 4, "secondary_episodes": 2} and "--set episodes=4" in table["command"]
    assert set(table["git"]) == {"commit", "dirty"} and table["config"]["episodes"] == 4


def _oracle_diag(**over) -> dict:
    d = {
        "decisions": 40,
        "proposals": 4,
        "distinct": {"decisions": 30, "share": 0.75},
        "rcs": {"spearman": 0.12, "top1": 0.4, "top1_chance": 0.3},
        "acvs": None,
        "regret": {"mean": 0.8, "large": 9, "large_share": 0.225},
        "gate": {"auroc": 0.61, "lar_rate": 0.0},
        "lar": None,
        "long_run": {"chosen": 0.5, "best": 0.7},
        "diversity": {"within_rms": 0.12, "across_rms": 0.4},
    }
    return d | over


def _table_dict() -> dict:
    """A metaworld_table2.json by hand: plain VAM, RCS and the oracle row on two tasks."""

    def cell(k: int, n: int, lo: float, hi: float, test: dict | None = None) -> dict:
        c = {"successes": k, "episodes": n, "success_rate": k / n, "ci95": [lo, hi]}
        return c | ({"mcnemar": test} if test else {})

    def test(p: float, holm: float | None, b10: int, b01: int) -> dict:
        return {"n": 90, "b10": b10, "b01": b01, "p_value": p, "p_holm": holm, "discordance": (b10 + b01) / 90}

    lat = {"median_s": 0.2, "p95_s": 0.3, "warm_mean_s": 0.21}
    return {
        "preset": "headroom",
        "overrides": {"episodes": 45},
        "command": "python -m experiments.eval_metaworld --preset headroom --out runs/h",
        "git": {"commit": "0123456789abcdef", "dirty": False},
        "tasks": ["door-open-v3", "push-v3"],
        "trained_tasks": list(em.PILOT_CANDIDATES),
        "pilot": {
            "ran": True,
            "episodes": 5,
            "seeds": [20000, 20004],
            "band": [0.2, 0.8],
            "rates": {"door-open-v3": {"successes": 2, "episodes": 5}, "push-v3": {"successes": 3, "episodes": 5}},
            "chosen": ["door-open-v3", "push-v3"],
            "filled": [],
        },
        "sizes": {
            "episodes_per_task": {"key": 45, "secondary": 6},
            "episodes_per_row": {"key": 90, "secondary": 12},
            "max_steps": 150,
            "execute": 8,
            "horizon": 16,
            "oracle": True,
            "demonstrators": "mix",
            "demos": 18,
            "perturbed": 6,
            "vam_steps": 6000,
            "acvs_steps": 2250,
        },
        "seeds": {"table": [10000, 10044]},
        "holm_family": ["vam-rcs", "vam-oracle"],
        "guidance_sweeps": {"cfg": {"kind": "cfg", "seed": 20000, "points": {}, "chosen": 1.5}},
        "variants": {
            "vam": {
                "row": "VAM, no TTC (1 sample)",
                "key": True,
                "tasks": {"door-open-v3": cell(20, 45, 0.31, 0.59), "push-v3": cell(9, 45, 0.11, 0.34)},
                "overall": cell(29, 90, 0.23, 0.42),
                "latency": lat,
                "ttc": None,
                "oracle": _oracle_diag(rcs=None, gate=None),
            },
            "vam-rcs": {
                "row": "VAM + RCS (best of N = 4)",
                "key": True,
                "tasks": {
                    "door-open-v3": cell(25, 45, 0.41, 0.69, test(0.18, 0.36, 8, 3)),
                    "push-v3": cell(9, 45, 0.11, 0.34, test(1.0, 1.0, 2, 2)),
                },
                "overall": cell(34, 90, 0.28, 0.48, test(0.263, 0.263, 10, 5)),
                "latency": lat,
                "ttc": {"gamma": None, "decisions": 600, "lar_decisions": 0, "lar_rate": 0.0},
                "oracle": _oracle_diag(),
            },
            "vam-oracle": {
                "row": "VAM + oracle choice of N = 4 (privileged ceiling)",
                "key": True,
                "tasks": {
                    "door-open-v3": cell(40, 45, 0.77, 0.95, test(1e-5, 2e-5, 20, 0)),
                    "push-v3": cell(30, 45, 0.52, 0.79, test(2e-5, 2e-5, 21, 0)),
                },
                "overall": cell(70, 90, 0.68, 0.85, test(1e-9, 2e-9, 41, 0)),
                "latency": lat,
                "ttc": {"gamma": -1.2, "decisions": 500, "lar_decisions": 100, "lar_rate": 0.2},
                "oracle": _oracle_diag(regret={"mean": 0.0, "large": 0, "large_share": 0.0}),
            },
            "vam-cfg": {"row": "VAM + CFG (state, 1 sample)", "key": False, "pending": "not evaluated"},
        },
    }


def test_render_table_from_the_json():
    text = em.render_table(_table_dict())
    header = (
        "| variant | door-open-v3 success [95 % CI] | push-v3 success [95 % CI] | all | McNemar p vs VAM (b10:b01) |"
        " Holm p | latency median / p95 / warm mean [ms] | LAR |"
    )
    assert header in text
    assert "| VAM, no TTC (1 sample) | 20/45 (44 %) [31 %, 59 %] | 9/45 (20 %) [11 %, 34 %] | 29/90 (32 %)" in text
    assert "| 29/90 (32 %) [23 %, 42 %] | — | — | 200.0 / 300.0 / 210.0 | — |" in text  # the baseline: no test
    assert (
        "| 34/90 (38 %) [28 %, 48 %] | 0.263 (10:5; Δ +5.6 pt [-3.0, +13.9]) | 0.263 | 200.0 / 300.0 / 210.0 | — |"
    ) in text
    assert (
        "| 70/90 (78 %) [68 %, 85 %] | 1e-09 (41:0; Δ +45.6 pt [+34.2, +54.9]) | 2e-09 |" in text
        and "| 100/500 (20 %) |" in text
    )
    assert "| VAM + CFG (state, 1 sample) | — | — | not evaluated | — | — | — | — |" in text
    # the paired tests per task, Holm-adjusted, with the discordance
    assert (
        "| VAM + RCS (best of N = 4) | 0.18 (8:3; Δ +5.6 pt [-1.9, +12.7]), Holm 0.36 | 1 (2:2; Δ +0.0 pt [-4.8,"
        " +4.8]), Holm 1 | 0.263 (10:5; Δ +5.6 pt [-3.0, +13.9]), Holm 0.263 | 17 % |" in text
    )
    # one oracle-diagnostics row per variant that ran under the oracle
    assert "| variant | decisions | outcomes differ | ρ(S_RCS) | top-1 S_RCS | ρ(J) | top-1 J | regret mean |" in text
    assert (
        "| VAM + RCS (best of N = 4) | 40 | 30 (75 %) | 0.12 | 0.40 (0.30) | — | — | 0.80 | 9 (22 %) | 0.61 / — |"
        in text
    )
    assert "| VAM, no TTC (1 sample) | 40 | 30 (75 %) | — | — | — | — | 0.80 | 9 (22 %) | — | — | — |" in text
    assert text.count("| 50 % / 70 % | 0.120 / 0.400 |") == 3
    assert "Preset `headroom` with episodes = 45; commit 0123456789." in text
    assert "over the compared rows (VAM + RCS (best of N = 4), VAM + oracle choice of N = 4" in text
    assert "picked door-open-v3, push-v3 (success in [20 %, 80 %])" in text and "door-open-v3 2/5, push-v3 3/5" in text
    assert "CFG w (state) = 1.5 (fixed by the config, no sweep)." in text


# ----------------------------------------------------------------------------------------
# Diagnostics, sweeps, the report
# ----------------------------------------------------------------------------------------


def _bench_dir(tmp_path):
    """An out dir as the table stage leaves it, for one scored variant (2 tasks x 3 episodes)."""
    tasks, episodes = ("reach-v3", "drawer-open-v3"), 3
    cfg = em.dataclasses.replace(em.QUICK, tasks=tasks, pilot_pick=0, episodes=episodes)
    (tmp_path / ".bench").mkdir(parents=True)
    (tmp_path / ".bench" / "sizes.json").write_text(json.dumps(em.config_record(cfg)))
    decisions, detail = {}, {}
    for ti, task in enumerate(tasks):
        decisions[task], detail[task] = [], []
        for e in range(episodes):
            level = ti * episodes + e  # episode mean best S_RCS grows with the index
            ep = [
                {"branch": "lar" if k == 0 else "rcs", "best": 1, "scores": [0.1, 0.2 + level, 0.0, 0.1]}
                | ({"J": [0.5, 0.7, 0.6, 0.4 + level]} if k == 0 else {})
                for k in range(2)
            ]
            decisions[task].append(ep)
            detail[task].append({"seed": 10_000 + e, "success": level >= 3, "latency_s": [0.2, 0.3]})
    rate = {"episodes": 3, "successes": 1, "success_rate": 1 / 3, "ci95": [0.06, 0.79]}
    results = {
        "seconds": 1.0,
        "variants": {
            "vam-rcs-acvs-lar": {
                "overall": {**rate, "episodes": 6, "successes": 3, "success_rate": 0.5},
                "latency": {"n": 12, "mean_s": 0.25, "p95_s": 0.4},
                "ttc": {"gamma": -1.0, "gamma_source": "calibrated", "decisions": 12, "lar_decisions": 6}
                | {"lar_rate": 0.5},
                "tasks": {t: {**rate, "episodes_detail": detail[t]} for t in tasks},
            }
        },
    }
    _write(tmp_path, "vam-rcs-acvs-lar", results, {"built_by": "test", "acvs": True})
    (tmp_path / "table" / "vam-rcs-acvs-lar" / "decisions.json").write_text(json.dumps(decisions))
    return cfg, decisions, results


def test_diagnostics_of_recorded_decisions(tmp_path):
    _, decisions, results = _bench_dir(tmp_path)
    dg = em.diagnostics_of(decisions, results)
    assert dg["decisions"] == 12 and dg["lar_decisions"] == 6 and dg["lar_rate"] == 0.5
    assert dg["rcs"]["chosen_mean"] > dg["rcs"]["rejected_mean"]
    assert dg["rcs"]["rejected_mean"] == pytest.approx(0.2 / 3)
    assert dg["acvs_value"]["decisions"] == 6 and dg["acvs_value"]["spread_across_contexts"] > 0
    bins = dg["success_by_best_rcs"]
    assert [b["episodes"] for b in bins] == [2, 2, 2] and [b["successes"] for b in bins] == [0, 1, 2]
    assert bins[0]["best_rcs_to"] < bins[2]["best_rcs_from"]


def _sweep_point(out, kind, scale, successes, episodes=2):
    d = out / "table" / "sweep" / f"{kind}-{scale:g}"
    d.mkdir(parents=True)
    name = {"cfg": "vam-cfg", "acg": "vam-acg"}[kind]
    overall = {"successes": successes, "episodes": episodes, "success_rate": successes / episodes}
    (d / "results.json").write_text(json.dumps({"variants": {name: {"overall": overall}}}))


def test_guidance_sweep_picks_the_best_scale_ties_to_the_smaller(tmp_path):
    cfg = em.dataclasses.replace(em.QUICK, cfg_scales=(1.5, 3.0, 5.0), acg_scales=(1.0,))
    b = em.Bench(tmp_path, cfg)
    for scale, k in ((1.5, 1), (3.0, 2), (5.0, 2)):
        _sweep_point(tmp_path, "cfg", scale, k)
    assert em.sweep(b, em.VARIANT["vam-cfg"]) == 3.0  # 2/2 at 3 and 5: the smaller
    rec = json.loads((tmp_path / "table" / "sweep" / "cfg.json").read_text())
    assert rec["chosen"] == 3.0 and rec["seed"] == cfg.dev_seed and rec["points"]["1.5"]["successes"] == 1
    assert em.sweep(b, em.VARIANT["vam-acg"]) == 1.0  # one scale: fixed, nothing run
    assert json.loads((tmp_path / "table" / "sweep" / "acg.json").read_text())["points"] == {}


def test_report_and_readme_paste(tmp_path):
    cfg, _, _ = _bench_dir(tmp_path)
    b = em.Bench(tmp_path, em.dataclasses.replace(cfg, acg_scales=(1.0, 3.0)))
    _sweep_point(tmp_path, "acg", 1.0, 0)
    _sweep_point(tmp_path, "acg", 3.0, 2)
    em.sweep(b, em.VARIANT["vam-acg"])
    em.stage_diagnostics(b)
    em.stage_report(b)
    bench = json.loads((tmp_path / "benchmark.json").read_text())
    text = (tmp_path / "BENCHMARK.md").read_text()
    assert em.render_table(bench["table"]) in text  # the table is rendered from the JSON
    assert "| VAM + RCS + ACVS + LAR | 1/3 (33 %) [6 %, 79 %]" in text and "6/12 (50 %)" in text
    assert "| VAM + CFG (state, 1 sample) | — | — | not evaluated" in text
    assert "Guidance sweep, ACG λ, on layouts 20000.. (not the table's): 1: 0/2, 3: 2/2; chosen 3." in text
    assert "| random actions | — | — | not evaluated" in text
    assert "| VAM + RCS + ACVS + LAR | 2.7000 | 0.0667 |" in text  # the diagnostics of its decisions
    readme = tmp_path / "README.md"
    readme.write_text("# Experiments\n\ntext\n")
    em.paste_into_readme(tmp_path, readme)  # appended
    readme.write_text(readme.read_text() + "\n## Later\n\nkept\n")
    em.paste_into_readme(tmp_path, readme)  # replaces the first, up to the next section
    text = readme.read_text()
    assert text.count(em.README_HEADING) == 1 and text.index(em.README_HEADING) < text.index("## Later")
    assert "python -m experiments.eval_metaworld --preset quick --set pilot_pick=0 --set episodes=3" in text
    assert text.endswith("## Later\n\nkept\n")


def test_regime_arms_report_losses_per_regime_and_success(tmp_path):
    """The regimes stage's rows: one per arm trained and evaluated (the table's VAM first when
    it is there), per-regime action losses weighted by their sample counts."""
    _bench_dir(tmp_path)
    arm = em.REGIME_ARMS[1]
    run = tmp_path / "regimes" / arm.name
    run.mkdir(parents=True)
    rows = [
        {"step": 10, "loss": 1.0, "action_loss/action_only": 0.4, "action_loss/action_only/weight": 3.0}
        | {"action_loss/independent": 2.0, "action_loss/independent/weight": 1.0, "regime/action_only": 0.75},
        {"step": 20, "loss": 0.5, "action_loss/action_only": 0.2, "action_loss/action_only/weight": 1.0}
        | {"action_loss/independent": 1.0, "action_loss/independent/weight": 0.0, "regime/action_only": 0.25},
    ]
    (run / "metrics.jsonl").write_text("\n".join(json.dumps(r) for r in rows))
    rate = {"episodes": 3, "successes": 2, "success_rate": 2 / 3, "ci95": [0.2, 0.94]}
    tasks = ("reach-v3", "drawer-open-v3")
    res = {
        "variants": {"vam": {"overall": {**rate, "episodes": 6, "successes": 4}, "tasks": dict.fromkeys(tasks, rate)}}
    }
    d = tmp_path / "regimes" / "eval" / arm.name
    d.mkdir(parents=True)
    (d / "results.json").write_text(json.dumps(res))
    out = em.regime_rows(tmp_path, list(tasks))
    assert [r["run"] for r in out] == [f"regimes/{arm.name}"]  # the table's VAM was not evaluated here
    losses = out[0]["losses"]
    assert losses["action_only"] == pytest.approx(0.2)  # the last quarter of 2 logged steps: the last
    full = em.regime_losses(run / "metrics.jsonl", tail=1.0)
    assert full["action_only"] == pytest.approx((0.4 * 3 + 0.2 * 1) / 4)  # weighted by the sample counts
    assert full["independent"] == pytest.approx(2.0) and full["tied"] is None
    assert full["fraction/action_only"] == pytest.approx(0.5) and out[0]["steps"] == 20
    table = em.markdown_report(em.collect(tmp_path))
    assert "| VAM training mix | steps | reach-v3 | drawer-open-v3 | all |" in table
    row = f"| {arm.row} | 20 | 2/3 [20 %, 94 %] | 2/3 [20 %, 94 %] | 4/6 [20 %, 94 %] | — / 0.200 / — / — |"
    assert row in table
