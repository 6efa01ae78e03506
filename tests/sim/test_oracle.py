"""The per-decision oracle (`tau0 eval --oracle`): trying every candidate leaves the episode as
it was; a trial's outcome is what executing the chunk does; the diagnostics of hand-built
decisions (ties included); `tau0 eval --oracle` with `vam` and `vam-oracle` on a tiny VAM
trained "on" Meta-World shards writes the diagnostics and the McNemar column."""

from __future__ import annotations

import json
import math
import os
import sys

import numpy as np
import pytest

pytest.importorskip("metaworld", reason="the `sim` extra (metaworld, mujoco) is not installed")

sys.path.insert(0, os.path.dirname(os.path.abspath(__file__)))

from sim_helpers import metaworld_vam_run

from tau0_jax.base.stats import paired_difference_interval
from tau0_jax.commands import cli
from tau0_jax.policy.api import ActionChunk
from tau0_jax.sim import evaluate as ev
from tau0_jax.sim import metaworld_env as mw
from tau0_jax.sim.oracle import DecisionOutcomes, Oracle, Outcome, dense_ranks, diagnostics
from tau0_jax.sim.policies import OracleChoice, RandomPolicy, ScriptedExpert
from tau0_jax.sim.rollout import run_episode

CAN_RENDER, RENDER_NOTE = mw.rendering_available()
needs_render = pytest.mark.skipif(not CAN_RENDER, reason=f"MuJoCo cannot render here: {RENDER_NOTE}")


class Proposer:
    """A looking stand-in for a VAM policy: N random chunks, the one moving furthest in +x
    chosen (record as VAMPolicy's: candidate_actions, scores, best, branch); every second
    decision a "LAR" chunk of its own is returned instead (lar_actions, J)."""

    needs_images, horizon = True, 8

    def __init__(self, n: int = 3):
        self.n = n

    def reset(self, instruction: str) -> None:
        self.rng, self.decisions, self.seen = np.random.default_rng(0), 0, []

    def infer(self, obs):
        self.seen.append((obs.state.copy(), {v: im.copy() for v, im in obs.images.items()}))
        cands = mw.env_to_robot_action(self.rng.uniform(-1, 1, (self.n, self.horizon, 4)))
        scores = cands[:, :, 0].sum(1).astype(np.float64)
        record = {"candidate_actions": cands, "scores": scores, "best": int(np.argmax(scores)), "branch": "rcs"}
        chunk = cands[record["best"]]
        if self.decisions % 2 == 1:
            chunk = mw.env_to_robot_action(self.rng.uniform(-1, 1, (self.horizon, 4)))
            record.update(branch="lar", lar_actions=chunk, J=self.rng.uniform(size=self.n))
        self.decisions += 1
        return ActionChunk(chunk, record)


@needs_render
def test_the_oracle_leaves_the_episode_as_it_was():
    """With and without the oracle: the same actions, states, rewards, success, frames and
    observations; each decision's executed chunk has the outcome the episode then shows."""
    runs = {}
    with mw.MetaWorldSim("reach-v3", max_steps=24) as sim:
        for name, oracle in (("plain", None), ("oracle", Oracle()), ("choose", Oracle(choose=True))):
            policy = Proposer()
            rec = run_episode(sim, policy, 3, execute=8, video_views=("head",), oracle=oracle)
            assert sim.last is not None
            runs[name] = (rec, policy, sim.last.obs.copy())
    (plain, p_plain, obs_plain), (seen, p_seen, obs_seen) = runs["plain"], runs["oracle"]
    for field in ("states", "actions", "env_actions", "rewards"):
        np.testing.assert_array_equal(getattr(seen, field), getattr(plain, field), err_msg=field)
    assert seen.success_step == plain.success_step and seen.frame_steps == plain.frame_steps
    np.testing.assert_array_equal(np.stack(seen.frames["head"]), np.stack(plain.frames["head"]))
    np.testing.assert_array_equal(obs_seen, obs_plain)
    for (s1, im1), (s2, im2) in zip(p_seen.seen, p_plain.seen, strict=True):
        np.testing.assert_array_equal(s1, s2)
        assert all(np.array_equal(im1[v], im2[v]) for v in im1)

    assert [d["t"] for d in seen.decisions] == [0, 8, 16] and "oracle" not in plain.decisions[0]
    for i, d in enumerate(seen.decisions):
        o: DecisionOutcomes = d["oracle"]
        lar = i % 2 == 1
        assert o.labels == ["proposal 0", "proposal 1", "proposal 2"] + (["lar"] if lar else [])
        assert o.chosen == o.executed == (3 if lar else d["record"]["best"]) and o.rcs_pick == d["record"]["best"]
        assert o.lar == (3 if lar else None) and (o.J is not None) == lar and o.proposal_actions.shape == (3, 8, 4)
        ran = seen.rewards[d["t"] : d["t"] + 8]  # what the episode then did is the trial's outcome
        assert o.outcomes[o.chosen].max_reward == ran.max() and o.outcomes[o.chosen].steps == len(ran)

    chosen, _, _ = runs["choose"]  # vam-oracle: executes the best proposal by outcome
    for d in chosen.decisions:
        o = d["oracle"]
        assert o.executed == o.best and o.best < 3
        np.testing.assert_array_equal(chosen.actions[d["t"] : d["t"] + 8], d["record"]["candidate_actions"][o.best])
        assert o.outcomes[o.best].max_reward == chosen.rewards[d["t"] : d["t"] + 8].max()


class WithExtras(Proposer):
    """A Proposer whose records also ask the oracle to judge two chunks it never executes."""

    def infer(self, obs):
        chunk = super().infer(obs)
        cands = chunk.record["candidate_actions"]
        other = mw.env_to_robot_action(np.full((self.horizon, 4), 0.5))
        chunk.record["extra_actions"] = {"same as proposal 1": cands[1], "constant": other}
        return chunk


@needs_render
def test_the_oracle_judges_extra_chunks_without_executing_them():
    runs = {}
    with mw.MetaWorldSim("reach-v3", max_steps=24) as sim:
        for name, policy in (("plain", Proposer()), ("extras", WithExtras())):
            runs[name] = run_episode(sim, policy, 3, execute=8, oracle=Oracle())
        plain, extras = runs["plain"], runs["extras"]
        np.testing.assert_array_equal(extras.actions, plain.actions)  # the extras never ran
        for d, p in zip(extras.decisions, plain.decisions, strict=True):
            o: DecisionOutcomes = d["oracle"]
            i, j = o.labels.index("same as proposal 1"), o.labels.index("constant")
            assert o.labels[: o.num_proposals] == p["oracle"].labels[: o.num_proposals] and o.lar == p["oracle"].lar
            assert o.outcomes[i] == o.outcomes[1]  # the same chunk from the same state: the same outcome
            assert o.outcomes[j].steps == 8 and o.chosen == p["oracle"].chosen
        sim.reset(3)
        cands = mw.env_to_robot_action(np.zeros((3, 8, 4)))
        record = {"candidate_actions": cands, "scores": np.zeros(3), "best": 0, "branch": "rcs"}
        with pytest.raises(ValueError, match="'proposal 0' clashes"):
            Oracle()(sim, {"record": record | {"extra_actions": {"proposal 0": cands[1]}}, "t": 0}, cands[0], 8)


def test_mcnemar_against_the_vam_row_and_the_oracle_row_needs_the_oracle(tmp_path):
    """Any row named `vam` is the McNemar baseline (here a blind stand-in): the expert succeeds
    on both layouts it fails on, b10 = 2, p = 2 · P[X ≤ 0] = 0.5 with X ~ Bin(2, 1/2)."""
    rows = {"vam": RandomPolicy(horizon=4), "expert": ScriptedExpert(horizon=4)}
    res = ev.evaluate(
        rows, ["reach-v3"], episodes=2, execute=1, max_steps=60, out=tmp_path, sheets=False, progress=False
    )
    test = res["variants"]["expert"]["mcnemar_vs_vam"]
    assert test["against"] == "vam" and res["variants"]["vam"]["mcnemar_vs_vam"] is None
    lo, hi = paired_difference_interval(2, 0, 2)
    assert test["overall"] == {
        "n": 2,
        "b10": 2,
        "b01": 0,
        "p_value": 0.5,
        "discordance": 1.0,
        "difference": 1.0,
        "difference_ci95": (lo, hi),
    }
    assert test["tasks"]["reach-v3"] == test["overall"] and res["variants"]["expert"]["oracle"] is None
    md = (tmp_path / "results.md").read_text()
    assert "| expert | reach-v3 | 2/2 (100 %) | [34 %, 100 %] | 0.5 (2:0) |" in md and "| vam | **all** |" in md
    with pytest.raises(ValueError, match=r"variants \['vam-oracle'\] execute the oracle's choice.*--oracle"):
        ev.evaluate({"vam-oracle": OracleChoice(Proposer())}, ["reach-v3"], episodes=1, progress=False)


def _decision(task, outcomes, scores, *, chosen, rcs_pick, actions, lar=None, J=None):
    n = len(actions)
    return DecisionOutcomes(
        task=task,
        seed=0,
        t=0,
        labels=[f"proposal {i}" for i in range(n)] + (["lar"] if lar else []),
        outcomes=[Outcome(s, r, 8, lr, 0) for s, r, lr in outcomes],
        num_proposals=n,
        chosen=chosen,
        executed=chosen,
        rcs_pick=rcs_pick,
        lar=lar,
        branch="lar" if lar else "rcs",
        scores=scores,
        J=J,
        proposal_actions=np.broadcast_to(np.asarray(actions, np.float32)[:, None, None], (n, 1, 4)).copy(),
    )


def test_diagnostics_of_hand_built_decisions():
    F, T = False, True
    A = _decision("reach-v3", [(F, 2.0, F), (T, 9.0, T), (F, 2.0, T)], [0.1, 0.3, 0.2], chosen=1, rcs_pick=1,
                  actions=[0, 1, 2])  # fmt: skip
    B = _decision("reach-v3", [(F, 1.0, T)] * 3, [0.5, 0.4, 0.0], chosen=0, rcs_pick=0, actions=[10, 10, 10])
    C = _decision("push-v3", [(F, 3.0, T), (F, 5.0, T), (F, 4.0, F), (F, 6.0, T)], [0.2, -0.1, 0.0], chosen=3,
                  rcs_pick=0, lar=3, J=[1.0, 2.0, 0.5], actions=[0, 0, 0])  # fmt: skip
    D = _decision("push-v3", [(F, 2.0, F), (F, 2.4, F), (T, 8.0, T)], [0.9, 0.1, 0.2], chosen=0, rcs_pick=0,
                  actions=[1, 1, 1])  # fmt: skip
    E = _decision("push-v3", [(F, 1.0, F), (F, 2.0, F), (F, 2.0, T)], [0.5, 0.5, 0.1], chosen=0, rcs_pick=0,
                  actions=[0, 0, 3])  # fmt: skip
    # the rule: success first, then the maximum reward; equal pairs tie; value = reward + 10 · success
    assert dense_ranks(A.outcomes).tolist() == [0, 1, 0] and dense_ranks(E.proposals).tolist() == [0, 1, 1]
    assert [A.best, B.best, C.best, D.best, E.best] == [1, 0, 1, 2, 1]  # ties: the lowest index
    assert [d.regret(d.chosen) for d in (A, B, C, D, E)] == [0.0, 0.0, -1.0, 16.0, 1.0]
    out = diagnostics([A, B, C, D, E])
    assert out is not None and out["decisions"] == 5 and out["proposals"] == 3
    assert out["distinct"] == {"decisions": 4, "share": 0.8}  # B's outcomes all tie
    rcs = out["rcs"]  # over A, C, D, E: ρ = √3/2, −1, −1/2, −1/2; top-1 1, 0, 0, 1/2 (E: tied scores)
    assert rcs["decisions"] == 4 and rcs["spearman_decisions"] == 4
    assert rcs["spearman"] == pytest.approx((math.sqrt(3) / 2 - 2) / 4)
    assert rcs["top1"] == pytest.approx(0.375) and rcs["top1_chance"] == pytest.approx((1 + 2 / 3) / 4)
    assert rcs["uniform"] == pytest.approx(1 / 3)
    assert out["acvs"] == pytest.approx(
        {"decisions": 1, "spearman": 0.5, "spearman_decisions": 1, "top1": 1.0, "top1_chance": 1 / 3, "uniform": 1 / 3}
    )
    assert out["regret"] == pytest.approx({"mean": 3.2, "max": 16.0, "large": 2, "large_share": 0.4, "threshold": 0.5})
    assert out["long_run"] == pytest.approx(
        {"chosen": 0.6, "best": 0.8, "any_proposal": 1.0, "chosen_fails_best_succeeds": 0.2}
    )
    assert out["lar"] == pytest.approx({"decisions": 1, "minus_best": 1.0, "minus_mean": 2.0, "at_least_best": 1.0})
    # the RCS pick's regret is large in C (2), D (16), E (1); −max S_RCS ranks them 2.5 of 6 pairs above A, B
    # margins (best − mean of the others): A 0.15, B 0.3, C 0.25, D 0.75, E 0.2 (E's tie: 0.5 − 0.3);
    # −margin ranks C above B and E above B: 2 of 6 pairs
    assert out["gate"] == pytest.approx(
        {"decisions": 5, "large": 3, "auroc": 2.5 / 6, "auroc_margin": 2 / 6, "lar_rate": 0.2}
    )
    # within: A 4/3, E 2, the others 0; across: reach A×B 111 ... (81 + 30) / (9 + 27) of the same task
    div = out["diversity"]
    assert div["within_rms"] == pytest.approx(2 / 3) and div["across_rms"] == pytest.approx(111 / 36)
    assert div["ratio"] == pytest.approx((2 / 3) / (111 / 36))
    as_json = json.loads(json.dumps(C.to_json()))
    assert as_json["outcomes"][3] == {
        "success": False,
        "max_reward": 6.0,
        "steps": 8,
        "long_run": True,
        "long_run_steps": 0,
        "value": 6.0,
    }
    assert as_json["best"] == 1 and as_json["lar"] == 3 and "proposal_actions" not in as_json
    assert diagnostics([]) is None


@pytest.fixture(scope="module")
def metaworld_vam(tmp_path_factory):
    if not CAN_RENDER:
        pytest.skip(f"MuJoCo cannot render here: {RENDER_NOTE}")
    return metaworld_vam_run(tmp_path_factory.mktemp("oracle"))


@needs_render
def test_eval_oracle_writes_the_diagnostics_and_mcnemar(metaworld_vam, tmp_path, capsys):
    out = tmp_path / "eval"
    argv = ["eval", "--tasks", "reach-v3", "--variants", "vam,vam-oracle", "--episodes", "2", "--max-steps", "16"]
    argv += ["--oracle", "--num-candidates", "2", "--vam-checkpoint", metaworld_vam, "--no-sheets", "--no-progress"]
    assert cli.main(argv + ["--out", str(out)]) == 0
    printed = capsys.readouterr().out
    assert "eval: vam-oracle: McNemar against vam: p = " in printed and "eval: vam-oracle: oracle: " in printed
    res = json.loads((out / "results.json").read_text())
    assert res["settings"]["oracle"] is True
    vam, best = res["variants"]["vam"], res["variants"]["vam-oracle"]
    assert vam["mcnemar_vs_vam"] is None and best["mcnemar_vs_vam"]["overall"]["n"] == 2
    assert vam["oracle"]["decisions"] == 4 and vam["oracle"]["proposals"] == 1  # 2 episodes x 2 decisions
    assert vam["oracle"]["distinct"]["decisions"] == 0 and vam["oracle"]["rcs"] is None  # one proposal: all tie
    o = best["oracle"]
    assert o["decisions"] == 4 and o["proposals"] == 2 and o["gate"]["decisions"] == 4
    assert o["diversity"]["within_rms"] > 0 and o["diversity"]["across_rms"] > 0
    for v in (vam, best):
        for e in v["tasks"]["reach-v3"]["episodes_detail"]:
            assert [d["t"] for d in e["oracle"]] == [0, 8]
            for d in e["oracle"]:
                assert d["labels"][: d["num_proposals"]] == [f"proposal {i}" for i in range(d["num_proposals"])]
                assert d["executed"] == (d["best"] if v is best else d["chosen"])
                assert all({"success", "max_reward", "value", "long_run"} <= set(x) for x in d["outcomes"])
    # the first decision of each episode sees the same observation in both rows: vam-oracle's
    # proposal 0 is vam's plain sample (the noise order), to float32 and the physics it drives
    for a, b in zip(
        vam["tasks"]["reach-v3"]["episodes_detail"], best["tasks"]["reach-v3"]["episodes_detail"], strict=True
    ):
        assert b["oracle"][0]["outcomes"][0]["max_reward"] == pytest.approx(
            a["oracle"][0]["outcomes"][0]["max_reward"], abs=1e-3
        )
    md = (out / "results.md").read_text()
    assert "| 95 % CI (Wilson) | McNemar p vs vam (b10:b01) |" in md and "| vam | reach-v3 | " in md
    assert "| vam-oracle | 4 | 2 | " in md and "gate AUROC" in md and "McNemar: the exact two-sided test" in md
