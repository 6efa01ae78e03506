"""experiments/eval_metaworld.py without the simulator or training: the stage runner's
records and resume rules, the diagnostics of recorded decisions, the table and its paste
into a README (the benchmark itself is run by hand: `python -m experiments.eval_metaworld`)."""

from __future__ import annotations

import json

import pytest

from experiments import eval_metaworld as em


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


def _bench_dir(tmp_path):
    """An out dir as the eval stage leaves it, for one scored variant (2 tasks x 3 episodes)."""
    tasks, episodes = ("reach-v3", "drawer-open-v3"), 3
    sizes = dict(json.loads(json.dumps(em.QUICK.__dict__)), tasks=list(tasks), episodes=episodes)
    (tmp_path / ".bench").mkdir(parents=True)
    (tmp_path / ".bench" / "sizes.json").write_text(json.dumps(sizes))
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
            detail[task].append({"success": level >= 3, "latency_s": [0.2, 0.3]})
    rate = {"episodes": 3, "successes": 1, "success_rate": 1 / 3, "ci95": [0.06, 0.79]}
    results = {
        "seconds": 1.0,
        "variants": {
            "vam-rcs-acvs-lar": {
                "overall": {**rate, "episodes": 6, "successes": 3, "success_rate": 0.5},
                "latency": {"n": 12, "mean_s": 0.25, "p95_s": 0.4},
                "tasks": {t: {**rate, "episodes_detail": detail[t]} for t in tasks},
            }
        },
    }
    d = tmp_path / "eval" / "vam-rcs-acvs-lar"
    d.mkdir(parents=True)
    (d / "decisions.json").write_text(json.dumps(decisions))
    (d / "results.json").write_text(json.dumps(results))
    (d / "status.json").write_text(json.dumps({"built_by": "test", "acvs": True}))
    return decisions, results


def test_diagnostics_of_recorded_decisions(tmp_path):
    decisions, results = _bench_dir(tmp_path)
    dg = em.diagnostics_of(decisions, results)
    assert dg["decisions"] == 12 and dg["lar_decisions"] == 6 and dg["lar_rate"] == 0.5
    assert dg["rcs"]["chosen_mean"] > dg["rcs"]["rejected_mean"]
    assert dg["rcs"]["rejected_mean"] == pytest.approx(0.2 / 3)
    assert dg["acvs_value"]["decisions"] == 6 and dg["acvs_value"]["spread_across_contexts"] > 0
    bins = dg["success_by_best_rcs"]
    assert [b["episodes"] for b in bins] == [2, 2, 2] and [b["successes"] for b in bins] == [0, 1, 2]
    assert bins[0]["best_rcs_to"] < bins[2]["best_rcs_from"]


def _sweep_point(out, kind, scale, successes, episodes=2):
    d = out / "eval" / "sweep" / f"{kind}-{scale:g}"
    d.mkdir(parents=True)
    name = {"cfg": "vam-cfg", "acg": "vam-acg"}[kind]
    overall = {"successes": successes, "episodes": episodes, "success_rate": successes / episodes}
    (d / "results.json").write_text(json.dumps({"variants": {name: {"overall": overall}}}))


def test_guidance_sweep_picks_the_best_scale_ties_to_the_smaller(tmp_path):
    sizes = em.dataclasses.replace(em.QUICK, cfg_scales=(1.5, 3.0, 5.0), acg_scales=(1.0, 3.0))
    b = em.Bench(tmp_path, sizes)
    for scale, k in ((1.5, 1), (3.0, 2), (5.0, 2)):
        _sweep_point(tmp_path, "cfg", scale, k)
    assert em.sweep(b, em.VARIANT["vam-cfg"]) == 3.0  # 2/2 at 3 and 5: the smaller
    rec = json.loads((tmp_path / "eval" / "sweep" / "cfg.json").read_text())
    assert rec["chosen"] == 3.0 and rec["seed"] == em.SWEEP_SEED and rec["points"]["1.5"]["successes"] == 1


def test_report_and_readme_paste(tmp_path):
    _bench_dir(tmp_path)
    b = em.Bench(tmp_path, em.dataclasses.replace(em.QUICK, acg_scales=(1.0, 3.0)))
    _sweep_point(tmp_path, "acg", 1.0, 0)
    _sweep_point(tmp_path, "acg", 3.0, 2)
    em.sweep(b, em.VARIANT["vam-acg"])
    em.stage_diagnostics(b)
    em.stage_report(b)
    table = (tmp_path / "BENCHMARK.md").read_text()
    assert "| VAM + RCS + ACVS + LAR | 1/3 (33 %)" in table and "6/12 (50 %)" in table
    assert "| VAM + CFG (state, 1 sample) | — | — | not evaluated" in table
    assert "Guidance sweep, ACG λ, on layouts 20000.. (not the table's): 1: 0/2, 3: 2/2; chosen 3." in table
    assert "| random actions | — | — | not evaluated" in table
    readme = tmp_path / "README.md"
    readme.write_text("# Experiments\n\ntext\n")
    em.paste_into_readme(tmp_path, readme)  # appended
    readme.write_text(readme.read_text() + "\n## Later\n\nkept\n")
    em.paste_into_readme(tmp_path, readme)  # replaces the first, up to the next section
    text = readme.read_text()
    assert text.count(em.README_HEADING) == 1 and text.index(em.README_HEADING) < text.index("## Later")
    assert "python -m experiments.eval_metaworld --out runs/eval_metaworld --quick" in text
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
    d = tmp_path / "eval" / "regimes" / arm.name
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
    table = em.markdown_table(em.collect(tmp_path))
    assert "| VAM training mix | steps | reach-v3 | drawer-open-v3 | all |" in table
    row = f"| {arm.row} | 20 | 2/3 [20 %, 94 %] | 2/3 [20 %, 94 %] | 4/6 [20 %, 94 %] | — / 0.200 / — / — |"
    assert row in table
