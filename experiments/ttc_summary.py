"""The test-time computation table on the frozen layouts, gathered from the committed results.

Every closed-loop row below ran once on the headroom benchmark's table layouts (10000–10099
of push-v3, drawer-open-v3 and reach-v3: 300 episodes, paired by layout with plain VAM). This
reads their committed JSON under experiments/results/, adjusts the rows' exact McNemar
p-values against plain VAM by Holm over every test-time row compared, states the paper's
ordering (plain < RCS < RCS + rectification) as it falls, and gathers the per-decision
diagnostics of each step, offline (held-out bank decisions) and closed loop. It computes
nothing new from the simulator.

A row replicated at a second policy noise seed (`replicated`: plain VAM and that row on the
same layouts with `tau0 eval --set policy_seed=`) is judged on both seeds pooled, 600 pairs:
that was fixed before the second seed ran (experiments/README.md, "RCS alone: a relative
score"). The relative RCS row and the paper's RCS row are replicated.

    python -m experiments.ttc_summary --json experiments/results/ttc_summary.json
"""

from __future__ import annotations

import argparse
import json
from pathlib import Path
from typing import Any

from tau0_jax.base.stats import holm

RESULTS = Path(__file__).resolve().parent / "results"


def _load(name: str) -> dict[str, Any] | None:
    path = RESULTS / name
    return json.loads(path.read_text()) if path.exists() else None


def _row(label: str, successes: int, episodes: int, per_task: dict, difference: dict, mcnemar: dict) -> dict[str, Any]:
    """One test-time row: `difference` {difference, ci95}, `mcnemar` {b10, b01, p_value}."""
    return {
        "row": label,
        "successes": successes,
        "episodes": episodes,
        "per_task": per_task,
        "difference": difference["difference"],
        "difference_ci95": difference["ci95"],
        **{k: mcnemar[k] for k in ("b10", "b01", "p_value")},
    }


def _report_row(report: dict[str, Any], name: str, label: str) -> dict[str, Any]:
    """Row `name` of a critic_select report (its per-task successes and paired statistics)."""
    r = report["rows"][name]
    return _row(label, r["successes"], r["episodes"], r["per_task"], r["difference_vs_vam"], r["mcnemar_vs_vam"])


def _paired_row(report: dict[str, Any], name: str, label: str) -> dict[str, Any]:
    """Row `name` of an experiments/paired_rows.py report, marked as RCS alone (a caller with a
    rectification row overrides the mark)."""
    r = report["rows"][name]
    o = r["overall"]
    per_task = {t: v["successes"] for t, v in r["tasks"].items()}
    row = _row(
        label, o["successes"], o["episodes"], per_task, {"difference": o["difference"], "ci95": o["difference_ci95"]}, o
    )
    return row | {"rcs_alone": True}


def rows() -> tuple[dict[str, Any], list[dict[str, Any]]]:
    """(plain VAM's row, the test-time rows) from the committed reports."""
    small = _load("metaworld_critic_select.json")
    assert small is not None, "experiments/results/metaworld_critic_select.json is committed"
    rcs = _load("metaworld_rcs_300.json")
    assert rcs is not None, "experiments/results/metaworld_rcs_300.json is committed"
    out = [_paired_row(rcs, "vam-rcs", "VAM + RCS (the paper's; N = 4, K = 4)")]
    contrast = _load("metaworld_rcs_contrast_300.json")
    if contrast is not None:
        out.append(_paired_row(contrast, "vam-rcs", "VAM + contrastive RCS (state; N = 4, K = 4)"))
    for name, label in (
        ("metaworld_rcs_relative_300.json", "VAM + relative RCS (over the chunk's energy; N = 4, K = 4)"),
        ("metaworld_rcs_filter_300.json", "VAM + relative RCS as a filter (proposal 0 unless ranked last)"),
    ):
        report = _load(name)
        if report is not None:
            out.append(_paired_row(report, "vam-rcs", label))
    out.append(_report_row(small, "vam-acvs-select", "VAM + ACVS select (counterfactual ACVS, argmax J)"))
    critics = [(small, "VAM + critic select (363 bank decisions)")]
    for name, label in (
        ("metaworld_critic_select_big.json", "VAM + critic select (1,053 bank decisions)"),
        ("metaworld_critic_select_imagined.json", "VAM + ACVS rollouts ranked by the imagined-future critic"),
    ):
        report = _load(name)
        if report is not None:
            critics.append((report, label))
    for report, label in critics:
        row = _report_row(report, "vam-critic-select", label)
        row |= {"closed_loop": report["closed_loop_diagnostics"]["critic"], "bank_held_out": report["fit"]["held_out"]}
        out.append(row)
    replicate = _load("metaworld_critic_select_imagined_seed10000.json")
    if replicate is not None:
        label = "VAM + ACVS rollouts ranked by the imagined-future critic, second run (noise seed 10000)"
        out.append(_paired_row(replicate, "vam-critic-select", label) | {"rcs_alone": False})
    gated = _load("metaworld_gated_critic_300.json")
    if gated is not None:
        label = "VAM + RCS, the imagined-future critic below the agreement gate (γ: the bank's quarter)"
        row = _paired_row(gated, "vam-critic-select", label)
        out.append(row | {"rcs_alone": False})
    for row, p in zip(out, holm([x["p_value"] for x in out]), strict=True):
        row["p_holm"] = float(p)
    plain = small["rows"]["vam"]
    return {"successes": plain["successes"], "episodes": plain["episodes"], "per_task": plain["per_task"]}, out


REPLICATED = {  # paired_rows report -> its row's label
    "metaworld_rcs_relative_600.json": "VAM + relative RCS, policy seeds 10000 and 0 pooled",
    "metaworld_rcs_600.json": "VAM + RCS (the paper's), policy seeds 10000 and 0 pooled",
    "metaworld_rcs_filter_600.json": "VAM + relative RCS as a filter, policy seeds 10000 and 0 pooled",
}
# the RCS-alone rows whose judgement on both seeds pooled was fixed before their second seed
# ran (experiments/README.md): "RCS alone at or above plain" holds if one of them is
RCS_ALONE_JUDGED = ("metaworld_rcs_relative_600.json", "metaworld_rcs_filter_600.json")


def replicated(name: str) -> dict[str, Any] | None:
    """A row of REPLICATED and plain VAM pooled over two policy seeds (600 pairs), or None
    before the second seed is committed."""
    report = _load(name)
    if report is None:
        return None
    r = report["rows"]["vam-rcs"]
    o = r["overall"]
    row = _row(
        REPLICATED[name],
        o["successes"],
        o["episodes"],
        {t: v["successes"] for t, v in r["tasks"].items()},
        {"difference": o["difference"], "ci95": o["difference_ci95"]},
        o,
    )
    plain = {"successes": o["baseline_successes"], "episodes": o["episodes"]}
    return row | {"plain": plain, "policy_seeds": r["policy_seeds"]}


def summary() -> dict[str, Any]:
    plain, test_time = rows()
    rcs_rows = [r for r in test_time if r.get("rcs_alone")]
    best = max((r for r in test_time if not r.get("rcs_alone")), key=lambda x: x["successes"])
    paper, rcs = rcs_rows[0], max(rcs_rows, key=lambda x: x["successes"])
    ordering = [("plain VAM", plain["successes"]), (rcs["row"], rcs["successes"]), (best["row"], best["successes"])]
    pooled = {name: replicated(name) for name in REPLICATED}
    judged = [pooled[name] for name in RCS_ALONE_JUDGED if pooled[name] is not None]

    def at_plain(row: dict[str, Any], replicate: dict[str, Any] | None) -> bool:
        if replicate is None:
            return row["successes"] >= plain["successes"]
        return replicate["successes"] >= replicate["plain"]["successes"]

    goals = {
        "final row >= plain + 10 points, Holm p < 0.05": best["difference"] >= 0.10 and best["p_holm"] < 0.05,
        # on each pooled row judged so; before any is committed, on the best one-seed row
        "RCS alone at or above plain": any(at_plain(rcs, r) for r in judged or [None]),
        "the paper's RCS at or above plain": at_plain(paper, pooled["metaworld_rcs_600.json"]),
        "paper's ordering plain < RCS < RCS + rectification": plain["successes"] < rcs["successes"] < best["successes"],
    }
    return {
        "layouts": "headroom benchmark table, 10000-10099 per task",
        "tasks": ["push-v3", "drawer-open-v3", "reach-v3"],
        "plain": plain,
        "rows": test_time,
        "final_row": best["row"],
        "rcs_row": rcs["row"],
        "ordering": ordering,
        "replicated": [r for r in pooled.values() if r is not None],
        "goals": goals,
        "bank_diagnostics": bank_diagnostics(),
    }


def bank_diagnostics() -> dict[str, Any]:
    """Per-decision rank statistics on held-out bank decisions, per step."""
    out: dict[str, Any] = {}
    bank = _load("decision_bank_counterfactual.json")
    if bank is not None:
        base = bank["baselines"]
        out["S_RCS (policy's, K = 4)"] = base["policy's RCS (K=4, velocity, its own draw)"]
        out["ACVS J (counterfactual ACVS)"] = base["acvs J (acvs_counterfactual: counterfactual branches)"]
    contrast = _load("rcs_contrast.json")
    if contrast is not None:
        for name in (
            "S_RCS (the paper's), velocity",
            "contrast: state, velocity",
            "S_RCS (the paper's), velocity, relative",
        ):
            out[f"{name} (K = {contrast['K']}, merged bank)"] = contrast["rows"][name]["held_out"]
    curve = _load("critic_curve.json")
    if curve is not None:
        full = [r for r in curve["rows"] if r["inputs"] == "+context" and r["fraction"] == 1.0]
        out["critic (+context, 1,053 decisions)"] = full[0]["held_out"] if full else None
    probe = _load("imagined_probe.json")
    if probe is not None:
        out["imagined-future critic (ACVS rollouts)"] = probe["rows"]["imagined"]
    gate = _load("bank_gate.json")
    if gate is not None:
        out["gate AUROC (held out)"] = {k: v["auroc"] for k, v in gate["gates"].items()}
    return out


def markdown(s: dict[str, Any]) -> str:
    p = s["plain"]
    lines = [
        "| row | push | drawer-open | reach | all | Δ vs plain [95 %] | McNemar p (b10:b01) | Holm p |",
        "|---|---|---|---|---|---|---|---|",
    ]
    t = p["per_task"]
    lines.append(
        f"| plain VAM | {t['push-v3']} | {t['drawer-open-v3']} | {t['reach-v3']} | {p['successes']}/{p['episodes']} "
        "| – | – | – |"
    )
    for r in s["rows"]:
        lo, hi = r["difference_ci95"]
        t = r["per_task"]
        lines.append(
            f"| {r['row']} | {t['push-v3']} | {t['drawer-open-v3']} | {t['reach-v3']} | "
            f"{r['successes']}/{r['episodes']} | {100 * r['difference']:+.1f} pt [{100 * lo:+.1f}, {100 * hi:+.1f}] | "
            f"{r['p_value']:.2g} ({r['b10']}:{r['b01']}) | {r['p_holm']:.2g} |"
        )
    if s["replicated"]:
        lines.append("")
    for r in s["replicated"]:
        lo, hi = r["difference_ci95"]
        lines += [
            (
                f"Two policy seeds pooled: {r['row']} {r['successes']}/{r['episodes']} against plain VAM "
                f"{r['plain']['successes']}/{r['plain']['episodes']}, {100 * r['difference']:+.1f} pt "
                f"[{100 * lo:+.1f}, {100 * hi:+.1f}], McNemar p = {r['p_value']:.2g} ({r['b10']}:{r['b01']})"
            ),
        ]
    lines.append("")
    lines += [f"- {k}: {'met' if v else 'not met'}" for k, v in s["goals"].items()]
    return "\n".join(lines)


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--json", default=None, help="write the summary here")
    args = p.parse_args(argv)
    s = summary()
    if args.json:
        Path(args.json).write_text(json.dumps(s, indent=1))
    print(markdown(s))
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
