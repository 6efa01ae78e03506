"""The decision-bank tools on small hand-built banks: merging keeps each bank's held-out
episodes held out, the gate report finds a gate that predicts large regrets, the LAR report's
differences are the hand-computed ones, and faults name the file."""

import json

import numpy as np
import pytest

from experiments import (
    bank_gate,
    bank_lar,
    critic_curve,
    critic_select,
    paired_rows,
    rcs_contrast,
    rcs_habits,
    rcs_joint_proposals,
    rcs_phase,
    rcs_typicality,
    ttc_summary,
)
from experiments.decision_bank import FIELDS, save_arrays

TASKS = ["push-v3", "reach-v3"]


def write_bank(path, *, episodes=6, per_episode=5, n=4, seed=0, tasks=TASKS, lar=False):
    """A bank in collect's layout: FIELDS (and the LAR fields) for episodes x tasks decisions."""
    rng = np.random.default_rng(seed)
    d = episodes * per_episode * len(tasks)
    z = {
        "context_latents": rng.normal(size=(d, 2, 2, 4, 3)).astype(np.float32),
        "text": rng.normal(size=(d, 3, 4)).astype(np.float32),
        "state": rng.normal(size=(d, 37)).astype(np.float32),
        "state_mask": np.ones((d, 37), np.float32),
        "view_mask": np.ones((d, 2), np.float32),
        "action_mask": np.ones((d, 6, 37), np.float32),
        "action_noise": rng.normal(size=(d, n, 6, 37)).astype(np.float32),
        "future_noise": rng.normal(size=(d, 1, 2, 4, 3)).astype(np.float32),
        "rollout_seed": rng.integers(0, 1000, d),
        "candidates": rng.normal(size=(d, n, 6, 37)).astype(np.float32),
        "value": rng.uniform(size=(d, n)),
        "success": np.zeros((d, n), bool),
        "long_run": np.zeros((d, n), bool),
        "policy_scores": rng.normal(size=(d, n)),
        "task": np.repeat(np.arange(len(tasks)), episodes * per_episode),
        "episode": np.tile(np.repeat(np.arange(episodes), per_episode), len(tasks)),
        "t": np.tile(np.arange(per_episode) * 8, episodes * len(tasks)),
    }
    info = {"tasks": tasks, "layouts": [0, episodes - 1], "decisions": d, "run": "r", "successes": 0}
    if lar:
        z["lar_value"] = rng.uniform(size=(d, 2))
        z["lar_J"] = rng.normal(size=(d, 1, n))
        info |= {"lar_variants": ["lar steps=10 u_z=0", "lar steps=10 u_z=0.5"]}
        info["config"] = {"lar_rollout_steps": [10], "acvs": "a"}
    path.mkdir(parents=True, exist_ok=True)
    save_arrays(path / "bank.npz", z)
    (path / "collect.json").write_text(json.dumps(info))
    return z


def test_merged_banks_keep_every_bank_s_held_out_episodes_held_out(tmp_path):
    a = write_bank(tmp_path / "a", episodes=5)  # episodes 0..4: the next bank starts at an even number
    b = write_bank(tmp_path / "b", episodes=4, seed=1)
    critic_curve.merge([tmp_path / "a", tmp_path / "b"], tmp_path / "m")
    m = dict(np.load(tmp_path / "m" / "bank.npz"))
    assert len(m["t"]) == len(a["t"]) + len(b["t"]) and set(m) == {*FIELDS, "bank"}
    np.testing.assert_array_equal(m["episode"] % 2, np.concatenate([a["episode"], b["episode"]]) % 2)
    first, second = m["bank"] == 0, m["bank"] == 1
    assert m["episode"][second].min() > m["episode"][first].max()  # no episode number is shared
    np.testing.assert_array_equal(m["value"][second], b["value"])
    info = json.loads((tmp_path / "m" / "collect.json").read_text())
    assert info["decisions"] == [len(a["t"]), len(b["t"])] and info["tasks"] == TASKS

    write_bank(tmp_path / "c", tasks=["push-v3", "drawer-open-v3"])
    with pytest.raises(SystemExit, match=r"c/collect.json has tasks"):
        critic_curve.merge([tmp_path / "a", tmp_path / "c"], tmp_path / "m2")
    z = dict(np.load(tmp_path / "b" / "bank.npz"))
    del z["policy_scores"]
    save_arrays(tmp_path / "b" / "bank.npz", z)
    with pytest.raises(SystemExit, match=r"b/bank.npz lacks \['policy_scores'\]"):
        critic_curve.merge([tmp_path / "a", tmp_path / "b"], tmp_path / "m3")


def test_the_gate_report_finds_the_gate_that_flags_large_regrets(tmp_path):
    z = write_bank(tmp_path / "g", episodes=20)
    rng = np.random.default_rng(3)
    d = len(z["t"])
    spread = rng.uniform(0.01, 1.0, d)  # how far apart the decision's proposals are
    z["candidates"] = (z["candidates"] * spread[:, None, None, None]).astype(np.float32)
    # a large regret of the RCS pick happens only where the proposals disagree
    z["value"] = np.zeros((d, 4))
    pick = np.argmax(z["policy_scores"], 1)
    large = spread > 0.8
    z["value"][large, (pick[large] + 1) % 4] = 1.0
    save_arrays(tmp_path / "g" / "bank.npz", z)
    rep = bank_gate.report(tmp_path / "g", None)
    gates = rep["gates"]
    assert rep["chosen_by_calibration"] == "proposal agreement"
    assert gates["proposal agreement"]["auroc"] > 0.95 and gates["proposal agreement, reversed"]["auroc"] < 0.05
    lo, hi = gates["proposal agreement"]["auroc_ci95"]
    assert lo <= gates["proposal agreement"]["auroc"] <= hi
    assert rep["large_regrets_held_out"] == int(large[z["episode"] % 2 == 1].sum())
    q = gates["proposal agreement"]["q=0.25"]  # γ at the calibration quarter sends ~25 % to ACVS
    assert 0.1 < q["lar_rate"] < 0.4 and q["caught"] == 1.0


def test_the_lar_report_pairs_every_chunk_with_the_rcs_pick(tmp_path):
    z = write_bank(tmp_path / "l", lar=True)
    rep = bank_lar.report(tmp_path / "l", None)
    d = np.arange(len(z["t"]))
    rcs = z["value"][d, np.argmax(z["policy_scores"], 1)]
    lar = rep["rows"]["lar steps=10 u_z=0.5"]
    assert lar["minus_rcs"] == pytest.approx(np.mean(z["lar_value"][:, 1] - rcs))
    assert lar["minus_best"] == pytest.approx(np.mean(z["lar_value"][:, 1] - z["value"].max(1)))
    lo, hi = lar["minus_rcs_ci95"]
    assert lo < lar["minus_rcs"] < hi
    select = rep["rows"]["ACVS select, 10 rollout steps"]
    assert select["minus_plain"] == pytest.approx(
        np.mean(z["value"][d, np.argmax(z["lar_J"][:, 0], 1)] - z["value"][:, 0])
    )
    assert rep["rows"]["oracle (best proposal)"]["at_least_best"] == 1.0
    write_bank(tmp_path / "plain")
    with pytest.raises(SystemExit, match=r"plain/bank.npz has no lar_value"):
        bank_lar.report(tmp_path / "plain", None)


def test_rcs_typicality_ranks_within_decisions():
    a = np.array([[1.0, 2.0, 3.0], [3.0, 2.0, 1.0], [1.0, 1.0, 1.0]])
    b = np.array([[1.0, 2.0, 3.0], [1.0, 2.0, 3.0], [1.0, 2.0, 3.0]])
    # the constant third row is left out; the others rank +1 and -1
    assert rcs_typicality.within(a, b) == {"spearman": 0.0, "decisions": 2}
    assert rcs_typicality.within(a[:1], b[:1])["spearman"] == pytest.approx(1.0)


def test_rcs_contrast_scores_are_differences_of_the_conditions():
    rng = np.random.default_rng(0)
    errors = {c: rng.uniform(size=(5, 4, 3)) for c in rcs_contrast.CONDITIONS}
    times = rng.uniform(size=(5, 3))
    s = rcs_contrast.scores(errors, times, "velocity")
    np.testing.assert_allclose(s["S_RCS (the paper's)"], -errors["full"].mean(-1))
    np.testing.assert_allclose(s["contrast: state"], errors["no_state"].mean(-1) - errors["full"].mean(-1))
    np.testing.assert_allclose(s["contrast: both"], errors["neither"].mean(-1) - errors["full"].mean(-1))
    x0 = rcs_contrast.scores(errors, times, "x0")["contrast: text"]
    w = times[:, None, :] ** 2
    np.testing.assert_allclose(x0, ((errors["no_text"] - errors["full"]) * w).mean(-1))


def test_rcs_contrast_picks_report_the_regret_and_overrules_of_each_rule():
    # decision 0: proposal 0 scores lowest, the filter runs the best (2); decision 1: it keeps 0
    scores = np.array([[-3.0, -2.0, -1.0], [-2.0, -3.0, -1.0]])
    value = np.array([[0.0, 1.0, 0.5], [0.2, 0.0, 1.0]])
    rules = rcs_contrast.pick_summary(scores, value, np.array([0, 1]))
    assert rules["best"] == {"regret": 0.5 * (0.5 + 0.0), "overrules_proposal_0": 1.0, "per_task": {"0": 0.5, "1": 0.0}}
    assert rules["filter"] == {
        "regret": 0.5 * (0.5 + 0.8),
        "overrules_proposal_0": 0.5,
        "per_task": {"0": 0.5, "1": 0.8},
    }
    # from K = 16 errors: all times, and the four K = 4 grids of one time per quarter
    rng = np.random.default_rng(1)
    errors, times = rng.uniform(size=(6, 3, 16)), rng.uniform(size=(6, 16))
    c, m = rng.normal(size=(6, 3, 2, 2)), np.ones((6, 2, 2))
    value, task = rng.uniform(size=(6, 3)), np.zeros(6, int)
    rows = rcs_contrast.picks(errors, times, c, m, value, task)
    grids = ["K=16"] + [f"K=4, times {j}::4" for j in range(4)]
    assert set(rows) == {f"{scale}, {grid}" for scale in ("absolute", "relative") for grid in grids}
    # the paper's velocity score with times 1, 5, 9, 13 is minus their mean error
    assert rows["absolute, K=4, times 1::4"] == rcs_contrast.pick_summary(-errors[..., 1::4].mean(-1), value, task)


def test_rcs_contrast_spread_is_within_and_across_decisions():
    scores = np.array([[0.0, 1.0, 3.0], [10.0, 10.0, 10.0]])
    s = rcs_contrast.spread(scores)
    assert s["within_decision_range"] == pytest.approx(1.5)  # (3 + 0) / 2
    assert s["within_decision_std"] == pytest.approx(np.std([0.0, 1.0, 3.0], ddof=1) / 2)
    assert s["across_decisions_std"] == pytest.approx(np.std([4 / 3, 10.0]))


def test_rcs_habits_reads_the_habit_and_summarises_within_context():
    assert rcs_habits.habit_of("metaworld-door-open-hesitant-s00012-a1b2c3") == "hesitant"
    assert rcs_habits.habit_of("metaworld-drawer-open-perturbed-s00003-ffff") == "perturbed"
    assert rcs_habits.habit_of("some-other-log") is None
    rows = [
        {
            "minus_proposals": d,
            "above_every_proposal": float(d > 0.5),
            "norm": 2.0,
            "proposal_norm": 3.0,
            "roughness": 0.3,
            "proposal_roughness": 0.1,
            "proposal_range": 0.05,
        }
        for d in (0.2, 0.4, 0.9)
    ]
    s = rcs_habits.summarise({"rows": {"slow": rows, "expert": []}})
    assert list(s) == ["slow"]  # a habit without windows is left out, not reported as 0
    r = s["slow"]
    assert r["windows"] == 3 and r["S_RCS demonstrated minus proposals"] == pytest.approx(0.5)
    assert r["demonstrated above every proposal"] == pytest.approx(1 / 3)
    assert 0.2 <= r["ci95"][0] <= 0.5 <= r["ci95"][1] <= 0.9
    assert r["demonstrated chunk roughness"] == pytest.approx(0.3) and r["proposal roughness"] == pytest.approx(0.1)
    assert "| slow | 3 |" in rcs_habits.markdown(s)


def test_rcs_habits_roughness_is_zero_for_a_straight_motion_and_skips_masked_dims():
    mask = np.zeros((6, 4), np.float32)
    mask[:, :2] = 1.0
    straight = np.zeros((6, 4), np.float32)
    straight[:, 0] = np.arange(6) * 0.5  # constant velocity: no second difference
    straight[:, 3] = np.array([0, 5, 0, 5, 0, 5])  # a masked dim's jitter is not the robot's
    assert rcs_habits.roughness(straight, mask) == pytest.approx(0.0)
    shaky = straight.copy()
    shaky[:, 1] = np.array([0, 1, 0, 1, 0, 1])  # second differences ±2 on one of two dims
    assert rcs_habits.roughness(shaky, mask) == pytest.approx(np.sqrt(0.5 * 4.0))


def test_rcs_joint_proposals_summarises_by_task_with_episode_intervals():
    d, n = 12, 4
    rng = np.random.default_rng(0)
    s_action = rng.normal(size=(d, n))
    arrays = {
        "S_action": s_action,
        "S_joint": s_action - 0.5,  # every joint proposal 0.5 lower: the lowest of the 8 is always joint
        "moved": np.full((d, n), 0.1),
        "between": np.full((d, n * (n - 1) // 2), 1.0),
        "task": np.repeat([0, 1], d // 2),
        "episode": np.tile(np.repeat([0, 1, 2], 2), 2),
        "seconds_per_decision": np.float64(0.25),
    }
    s = rcs_joint_proposals.summarise(arrays, ["push-v3", "reach-v3"])
    assert s["all"]["decisions"] == d and set(s["per_task"]) == {"push-v3", "reach-v3"}
    assert s["all"]["joint minus action-only S_RCS"]["mean"] == pytest.approx(-0.5)
    assert s["all"]["lowest of the 8 is joint (chance 0.5)"]["mean"] == pytest.approx(1.0)
    assert s["per_task"]["reach-v3"]["RMS joint vs action-only, same noise"]["mean"] == pytest.approx(0.1)
    assert s["all"]["S_RCS range, joint"]["mean"] == pytest.approx(s["all"]["S_RCS range, action-only"]["mean"])
    table = rcs_joint_proposals.markdown(s)
    assert "| decisions | 12 | 6 | 6 |" in table and "-0.5000 [-0.5000, -0.5000]" in table


def test_the_ttc_summary_reads_the_committed_rows_and_holm_adjusts_them():
    s = ttc_summary.summary()
    ps = [r["p_value"] for r in s["rows"]]
    assert len(s["rows"]) >= 4 and s["plain"]["episodes"] == 300
    for r in s["rows"]:
        assert r["episodes"] == 300 and r["p_value"] <= r["p_holm"] <= min(1.0, len(ps) * r["p_value"]) + 1e-12
    smallest = min(ps)
    assert min(r["p_holm"] for r in s["rows"]) == pytest.approx(len(ps) * smallest)
    rcs_alone = [r["successes"] for r in s["rows"] if r.get("rcs_alone")]
    assert s["rows"][0]["rcs_alone"] and s["rows"][0]["row"].startswith("VAM + RCS (the paper's")
    pooled = {r["row"]: r for r in s["replicated"]}  # judged on two policy seeds once the second is committed
    at_plain = max(rcs_alone) >= s["plain"]["successes"]
    for r in pooled.values():
        assert r["episodes"] == 600 and set(r["policy_seeds"]) == {"0", "10000"}
    judged = [pooled[label] for n in ttc_summary.RCS_ALONE_JUDGED if (label := ttc_summary.REPLICATED[n]) in pooled]
    if judged:
        at_plain = any(r["successes"] >= r["plain"]["successes"] for r in judged)
    assert s["goals"]["RCS alone at or above plain"] == at_plain
    paper = pooled.get(ttc_summary.REPLICATED["metaworld_rcs_600.json"], s["rows"][0] | {"plain": s["plain"]})
    assert s["goals"]["the paper's RCS at or above plain"] == (paper["successes"] >= paper["plain"]["successes"])


def _eval_results(path, name, successes, policy_seed=None):
    """A tau0 eval results file of row `name` on reach-v3 layouts 100.. (no policy seed: an
    older file, whose policies' seed was the first layout seed)."""
    detail = [{"seed": 100 + i, "success": s} for i, s in enumerate(successes)]
    variants = {name: {"tasks": {"reach-v3": {"episodes_detail": detail}}}}
    settings = {"seeds": [100, 100 + len(successes) - 1]}
    if policy_seed is not None:
        settings["policy_seed"] = policy_seed
    path.write_text(json.dumps({"settings": settings, "variants": variants}))
    return path


def test_paired_rows_labels_two_runs_of_one_variant(tmp_path, capsys):
    results = _eval_results

    base = results(tmp_path / "base.json", "vam-acvs-select", [True, False, False, True])
    a = results(tmp_path / "a.json", "vam-rcs-acvs-lar", [True, True, True, True])
    b = results(tmp_path / "b.json", "vam-rcs-acvs-lar", [False, False, False, False])
    out = tmp_path / "paired.json"
    paired_rows.main(
        ["--baseline", f"vam-acvs-select={base}", "--row", f"lar:vam-rcs-acvs-lar={a}"]
        + ["--row", f"lar u_z 0.3:vam-rcs-acvs-lar={b}", "--out", str(out)]
    )
    paired = json.loads(out.read_text())
    rows = paired["rows"]
    assert rows["lar"]["overall"]["successes"] == 4 and rows["lar"]["overall"]["b10"] == 2
    # Holm over the two rows: each p is 0.5 (2:0 or 0:2), both adjust to min(1, 2 x 0.5)
    assert rows["lar"]["overall"]["p_value"] == pytest.approx(0.5)
    assert paired["holm"] == {"lar": pytest.approx(1.0), "lar u_z 0.3": pytest.approx(1.0)}
    assert rows["lar u_z 0.3"]["overall"]["successes"] == 0 and rows["lar u_z 0.3"]["overall"]["b01"] == 2
    with pytest.raises(SystemExit, match="has no row 'vam'"):
        paired_rows.main(["--baseline", f"vam={base}", "--row", f"x:vam-rcs-acvs-lar={a}"])


def test_paired_rows_pairs_replicates_by_policy_seed(tmp_path, capsys):
    """Two policy seeds on the same layouts pool into one paired row, each pair within its own
    seed; an older file's policy seed is its first layout seed; a repeated pair is refused."""
    base = [
        _eval_results(tmp_path / "b100.json", "vam", [True, False, False]),  # policy seed 100
        _eval_results(tmp_path / "b0.json", "vam", [False, False, False], policy_seed=0),
    ]
    row = [
        _eval_results(tmp_path / "r100.json", "vam-rcs", [True, True, False], policy_seed=100),
        _eval_results(tmp_path / "r0.json", "vam-rcs", [True, False, False], policy_seed=0),
    ]
    out = tmp_path / "paired.json"
    paired_rows.main(
        [
            "--baseline",
            "vam=" + ",".join(map(str, base)),
            "--row",
            "vam-rcs=" + ",".join(map(str, row)),
            "--out",
            str(out),
        ]
    )
    r = json.loads(out.read_text())["rows"]["vam-rcs"]
    assert r["overall"]["episodes"] == 6 and r["overall"]["successes"] == 3 and r["overall"]["baseline_successes"] == 1
    assert (r["overall"]["b10"], r["overall"]["b01"]) == (2, 0)
    assert r["policy_seeds"]["100"]["b10"] == 1 and r["policy_seeds"]["0"]["b10"] == 1
    # only the seed both share pairs
    paired_rows.main(["--baseline", f"vam={base[1]}", "--row", "vam-rcs=" + ",".join(map(str, row)), "--out", str(out)])
    assert json.loads(out.read_text())["rows"]["vam-rcs"]["overall"]["episodes"] == 3
    with pytest.raises(SystemExit, match=r"repeats vam on \('reach-v3', 100, 100\)"):
        paired_rows.main(["--baseline", f"vam={base[0]},{base[0]}", "--row", f"vam-rcs={row[0]}"])


def test_rcs_phase_means_by_decision_index(tmp_path, capsys):
    """Per decision index over the episodes still running: the executed chunk's value and long
    run, and the regrets of the pick and of proposal 0; a file without oracle records is refused."""

    def decision(values, chosen, long_run):
        outcomes = [{"value": v, "long_run": lr} for v, lr in zip(values, long_run, strict=True)]
        return {"outcomes": outcomes, "chosen": chosen}

    episodes = [
        {"success": True, "oracle": [decision([1.0, 3.0], 1, [True, False]), decision([2.0, 2.5], 0, [True, True])]},
        {"success": False, "oracle": [decision([2.0, 1.0], 0, [False, True])]},
    ]
    results = {"variants": {"vam-rcs": {"tasks": {"reach-v3": {"episodes_detail": episodes}}}}}
    (tmp_path / "r.json").write_text(json.dumps(results))
    out = tmp_path / "phase.json"
    rcs_phase.main(["--task", "reach-v3", "--row", f"rcs={tmp_path / 'r.json'}", "--json", str(out)])
    r = json.loads(out.read_text())["rows"]["rcs"]
    assert r["successes"] == 1 and r["episodes"] == [2, 1]
    assert r["value"] == [2.5, 2.0] and r["long_run"] == [0.0, 1.0]
    assert r["pick_regret"] == [0.0, 0.5] and r["proposal0_regret"] == [1.0, 0.5]
    # windows (default 0-2,3-8,9-): value of proposal 0 − value of the pick, over the decisions there
    assert r["windows"]["0-2"]["decisions"] == 3 and r["windows"]["0-2"]["difference"] == pytest.approx(-2.0 / 3)
    assert r["windows"]["3-8"] == {"decisions": 0, "difference": None, "ci95": None}
    with pytest.raises(SystemExit, match="window '3' is not LO-HI"):
        rcs_phase.main(["--task", "reach-v3", "--row", f"rcs={tmp_path / 'r.json'}", "--windows", "3"])
    del episodes[1]["oracle"]
    (tmp_path / "r.json").write_text(json.dumps(results))
    with pytest.raises(SystemExit, match=r"r\.json has no oracle records"):
        rcs_phase.main(["--task", "reach-v3", "--row", f"rcs={tmp_path / 'r.json'}"])
    # a truncated results file is refused by name, in both readers; the rerun after the fix reads it
    text = (tmp_path / "r.json").read_text()
    (tmp_path / "r.json").write_text(text[: len(text) // 2])
    with pytest.raises(SystemExit, match=r"cannot read the results file .*r\.json"):
        rcs_phase.main(["--task", "reach-v3", "--row", f"rcs={tmp_path / 'r.json'}"])
    with pytest.raises(SystemExit, match=r"cannot read the results file .*r\.json"):
        paired_rows.main(["--baseline", f"vam-rcs={tmp_path / 'r.json'}", "--row", f"vam-rcs={tmp_path / 'r.json'}"])
    (tmp_path / "r.json").write_text(text)
    with pytest.raises(SystemExit, match="no oracle records"):  # readable again: the next fault is named
        rcs_phase.main(["--task", "reach-v3", "--row", f"rcs={tmp_path / 'r.json'}"])


def test_critic_select_report_pairs_with_given_plain_files_by_policy_seed(tmp_path, capsys):
    """The report pairs the critic row with plain-row files named by --plain, by (task, layout,
    policy seed): a plain file of another policy seed shares nothing and is refused."""
    out = tmp_path / "critic"
    (out / "table" / "reach-v3").mkdir(parents=True)
    (out / "fit.json").write_text(json.dumps({"tasks": ["reach-v3"]}))
    success = [True, True, False, True]
    # each decision: the critic's scores rank the proposals as their oracle values, RCS's reversed
    oracle = [{"num_proposals": 3, "outcomes": [{"value": v} for v in (0.0, 1.0, 2.0)]}]
    decisions = [[{"critic": [0.0, 1.0, 2.0], "rcs": [2.0, 1.0, 0.0]}] for _ in success]
    detail = [{"seed": 100 + i, "success": s, "oracle": oracle} for i, s in enumerate(success)]
    results = {
        "settings": {"seeds": [100, 103], "policy_seed": 0},
        "variants": {"vam-critic-select": {"tasks": {"reach-v3": {"episodes_detail": detail}}}},
    }
    (out / "table" / "reach-v3" / "results.json").write_text(json.dumps(results))
    (out / "table" / "reach-v3" / "decisions.json").write_text(json.dumps(decisions))
    plain = _eval_results(tmp_path / "plain.json", "vam", [False, True, False, False], policy_seed=0)
    critic_select.main(["--bench", str(tmp_path), "--out", str(out), "--stages", "report", "--plain", str(plain)])
    rep = json.loads((out / "report.json").read_text())
    row = rep["rows"]["vam-critic-select"]
    assert (row["successes"], rep["rows"]["vam"]["successes"], row["episodes"]) == (3, 1, 4)
    assert row["mcnemar_vs_vam"]["b10"] == 2 and row["mcnemar_vs_vam"]["b01"] == 0
    diag = rep["closed_loop_diagnostics"]
    assert diag["critic"]["spearman"] == pytest.approx(1.0) and diag["rcs"]["spearman"] == pytest.approx(-1.0)
    assert diag["critic"]["top1"] == pytest.approx(1.0) and diag["critic"]["decisions"] == 4
    other_seed = _eval_results(tmp_path / "plain_s1.json", "vam", [False] * 4, policy_seed=1)
    with pytest.raises(SystemExit, match="share no"):
        critic_select.main(
            ["--bench", str(tmp_path), "--out", str(out), "--stages", "report", "--plain", str(other_seed)]
        )
    # a critic results file that records no seeds is refused, naming it; fixed, the rerun goes through
    del results["settings"]
    (out / "table" / "reach-v3" / "results.json").write_text(json.dumps(results))
    report = ["--bench", str(tmp_path), "--out", str(out), "--stages", "report", "--plain", str(plain)]
    with pytest.raises(SystemExit, match=r"reach-v3/results\.json has neither settings\.policy_seed"):
        critic_select.main(report)
    results["settings"] = {"seeds": [0, 3]}  # recorded before policy seeds: the first layout seed, 0
    (out / "table" / "reach-v3" / "results.json").write_text(json.dumps(results))
    critic_select.main(report)
    assert json.loads((out / "report.json").read_text())["rows"]["vam-critic-select"]["successes"] == 3
