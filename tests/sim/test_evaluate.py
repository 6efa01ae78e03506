"""Closed-loop evaluation: the receding-horizon loop, the report files, the baselines'
ordering on reach (expert > random), no rendering for policies that never look; the
privileged rows replanning every step at the defaults; warm latency apart from compilation;
γ and the LAR rate."""

import dataclasses
import json
import time

import numpy as np
import pytest
from PIL import Image

pytest.importorskip("metaworld", reason="the `sim` extra (metaworld, mujoco) is not installed")

from experiments.eval_metaworld import FULL
from tau0_jax.commands import cli
from tau0_jax.configs import EvalConfig, GuidanceConfig, TTCConfig, apply_overrides
from tau0_jax.policy.api import ActionChunk
from tau0_jax.sim import evaluate as ev
from tau0_jax.sim import metaworld_env as mw
from tau0_jax.sim.policies import PerturbedExpert, RandomPolicy, ScriptedExpert, make_policy, policy_seed, variant_ttc
from tau0_jax.sim.rollout import run_episode

CAN_RENDER, RENDER_NOTE = mw.rendering_available()


def test_wilson_interval_known_values():
    np.testing.assert_allclose(ev.wilson_interval(0, 10), (0.0, 0.27753), atol=1e-4)
    np.testing.assert_allclose(ev.wilson_interval(5, 10), (0.23659, 0.76341), atol=1e-4)
    np.testing.assert_allclose(ev.wilson_interval(10, 10), (0.72247, 1.0), atol=1e-4)
    assert ev.wilson_interval(0, 0) == (0.0, 1.0)


class Spy:
    """Holds still; records what each decision was shown."""

    def __init__(self, needs_images, horizon=8):
        self.needs_images, self.horizon, self.seen = needs_images, horizon, []

    def reset(self, instruction):
        self.instruction = instruction

    def infer(self, obs):
        self.seen.append((obs.timestamp, {v: im.shape for v, im in obs.images.items()}, obs.state.copy()))
        return ActionChunk(np.tile([0.0, 0.0, 0.0, 0.5], (self.horizon, 1)).astype(np.float32), {})


def test_receding_horizon_and_no_images_for_blind_policies(monkeypatch):
    with mw.MetaWorldSim("reach-v3", max_steps=20) as sim:

        def no_render(*a, **k):
            raise AssertionError("a policy that never looks was rendered for")

        monkeypatch.setattr(sim, "render_camera", no_render)
        spy = Spy(needs_images=False)
        rec = run_episode(sim, spy, 5, execute=3)
        assert rec.steps == 20 and not rec.success and rec.states.shape == (21, 4)
        assert [round(t * 20) for t, _, _ in spy.seen] == list(range(0, 20, 3))  # replans every 3 steps
        assert all(images == {} for _, images, _ in spy.seen) and spy.instruction == sim.instruction
        np.testing.assert_allclose(spy.seen[1][2], rec.states[3])  # the state after 3 executed actions


@pytest.mark.skipif(not CAN_RENDER, reason=f"MuJoCo cannot render here: {RENDER_NOTE}")
def test_a_looking_policy_gets_every_view():
    with mw.MetaWorldSim("reach-v3", max_steps=6) as sim:
        spy = Spy(needs_images=True)
        run_episode(sim, spy, 5, execute=2, video_views=("head",))
        assert len(spy.seen) == 3
        assert all(images == {"head": (64, 64, 3), "left_wrist": (64, 64, 3)} for _, images, _ in spy.seen)


@pytest.mark.skipif(not CAN_RENDER, reason=f"MuJoCo cannot render here: {RENDER_NOTE}")
def test_a_streaming_policy_is_shown_every_video_frame_between_decisions():
    """execute=4 at a frame every 2 steps: decisions at t = 0, 4, 8 and the frames of t = 2, 6
    reach the policy through observe (a streaming VAM must encode every video frame)."""

    class Streaming(Spy):
        def __init__(self):
            super().__init__(needs_images=True)
            self.observed = []

        def observe(self, obs):
            self.observed.append((round(obs.timestamp * 20), sorted(obs.images)))

    with mw.MetaWorldSim("reach-v3", max_steps=10, render_every=2) as sim:
        spy = Streaming()
        run_episode(sim, spy, 5, execute=4)
        assert [round(t * 20) for t, _, _ in spy.seen] == [0, 4, 8]
        assert spy.observed == [(2, ["head", "left_wrist"]), (6, ["head", "left_wrist"])]


def test_perturbed_expert_chunks_are_consistent_with_replanning():
    """The expert's chunk look-ahead does not advance the perturbation state for actions that
    were not executed: executing 1 of 8 gives exactly the per-step perturbed expert."""
    with mw.MetaWorldSim("pick-place-v3", max_steps=60) as sim:
        a = run_episode(sim, PerturbedExpert(horizon=1, kind="early_release"), 2, execute=1)
        b = run_episode(sim, PerturbedExpert(horizon=8, kind="early_release"), 2, execute=1)
        np.testing.assert_array_equal(a.actions, b.actions)
        released = a.env_actions[:, 3] == -1.0
        assert released[-1] and not released.all()  # the gripper was forced open part-way


def test_make_policy_factory():
    cfg = EvalConfig(horizon=5, seed=3)
    assert isinstance(make_policy("expert", cfg), ScriptedExpert) and make_policy("expert", cfg).horizon == 5
    assert isinstance(make_policy("random", cfg), RandomPolicy)
    with pytest.raises(ValueError, match=r"needs vam_checkpoint \(--set vam_checkpoint="):
        make_policy("vam", cfg)
    cfg = dataclasses.replace(cfg, vam_checkpoint="/ckpt")
    with pytest.raises(ValueError, match="needs acvs_checkpoint"):  # named before any checkpoint is read
        make_policy("vam-rcs-acvs-lar", cfg)
    with pytest.raises(ValueError, match="needs acvs_checkpoint"):
        make_policy("vam-acvs-select", cfg)
    with pytest.raises(ValueError, match="unknown variant 'vam-ttc'"):
        make_policy("vam-ttc", cfg)
    with pytest.raises(ValueError, match="unknown variant 'expret'"):
        make_policy("expret", cfg)
    # the policies' noise seed: the first layout seed unless policy_seed is set
    assert policy_seed(EvalConfig(seed=3)) == 3 and policy_seed(EvalConfig(seed=3, policy_seed=0)) == 0
    for s, want in ((None, 3), (0, 0)):
        random = make_policy("random", EvalConfig(seed=3, policy_seed=s))
        assert isinstance(random, RandomPolicy) and random.rng.uniform() == RandomPolicy(seed=want).rng.uniform()


def test_variant_ttc_settings():
    cfg = EvalConfig(ttc=TTCConfig(num_candidates=3))
    select = variant_ttc("vam-acvs-select", cfg)
    assert (select.num_candidates, select.rectify, select.gamma) == (3, "select", float("inf"))
    # what the user sets wins over what the variant implies
    cfg = apply_overrides(cfg, ["ttc.gamma=0.25", "ttc.rcs_times=8"])
    select = variant_ttc("vam-acvs-select", cfg)
    assert (select.rectify, select.gamma, select.rcs_times) == ("select", 0.25, 8)
    lar = variant_ttc("vam-rcs-acvs-lar", cfg)
    assert (lar.rectify, lar.gamma) == ("lar", 0.25)
    assert variant_ttc("vam-rcs", cfg).gamma == float("-inf")  # no ACVS: no gate, whatever was set
    assert variant_ttc("vam-critic-select", cfg).gamma == 0.25  # γ gates the critic
    assert variant_ttc("vam-critic-select", EvalConfig()).gamma == float("-inf")  # the critic at every decision
    assert variant_ttc("vam", cfg).num_candidates == 1
    # vam-cfg / vam-acg imply their kind: at its default scale, or at the scale given with that kind
    assert variant_ttc("vam-cfg", cfg).guidance == GuidanceConfig.cfg(1.5, "state")
    acg = apply_overrides(cfg, ["ttc.guidance.kind=acg", "ttc.guidance.scale=3", "ttc.guidance.layers=1,2"])
    assert variant_ttc("vam-acg", acg).guidance == GuidanceConfig.acg(3.0, (1, 2))
    assert variant_ttc("vam-rcs", acg).guidance == acg.ttc.guidance  # the other rows: the guidance given
    assert variant_ttc("vam-cfg", acg).guidance == GuidanceConfig.cfg(1.5, "state")


def test_evaluate_smoke_expert_beats_random(tmp_path):
    out = tmp_path / "eval"
    res = ev.evaluate(
        {"expert": ScriptedExpert(horizon=4), "random": RandomPolicy(horizon=4, seed=0)},
        ["reach-v3", "push-v3"],
        episodes=2,
        execute=1,
        max_steps=60,
        out=out,
        progress=False,
        policy_seed=0,
    )
    assert res["settings"]["policy_seed"] == 0
    reach = {v: res["variants"][v]["tasks"]["reach-v3"] for v in ("expert", "random")}
    assert reach["expert"]["successes"] > reach["random"]["successes"]
    assert reach["expert"]["mean_time_to_success_s"] < 3.0
    # the same layouts for every variant
    for task in ("reach-v3", "push-v3"):
        seeds = {v: [e["seed"] for e in res["variants"][v]["tasks"][task]["episodes_detail"]] for v in res["variants"]}
        assert seeds["expert"] == seeds["random"] == [ev.EVAL_SEED, ev.EVAL_SEED + 1]
    lat = res["variants"]["expert"]["latency"]
    decisions = sum(e["decisions"] for t in ("reach-v3", "push-v3") for e in seeds_detail(res, "expert", t))
    assert lat["n"] == decisions > 0 and lat["mean_s"] > 0 and lat["p95_s"] > 0
    on_disk = json.loads((out / "results.json").read_text())
    assert on_disk["variants"]["expert"]["overall"]["episodes"] == 4
    md = (out / "results.md").read_text()
    assert "| expert | reach-v3 |" in md and "95 % CI" in md and "latency p95" in md
    assert (out / "success.png").stat().st_size > 1000
    if CAN_RENDER:
        sheet = np.asarray(Image.open(out / "sheet-expert.png"))
        assert sheet.shape == (2 * 64 + 2, 8 * 64 + 7 * 2, 3)  # a row per task, 8 frames
        assert (out / "sheet-random.png").exists()
    else:
        assert "skipped" in res["settings"]["sheets"]


def seeds_detail(res, variant, task):
    return res["variants"][variant]["tasks"][task]["episodes_detail"]


def test_report_of_all_and_no_successes(tmp_path):
    """Rates of exactly 0 and 1 (Wilson ends at 0 and 1: no negative error bars)."""

    def rate(k, n):
        ci = list(ev.wilson_interval(k, n))
        return {"episodes": n, "successes": k, "success_rate": k / n, "ci95": ci, "mean_time_to_success_s": None}

    lat = {"n": 3, "mean_s": 0.001, "p95_s": 0.002}
    row = {"needs_images": False, "horizon": 16, "latency": lat, "ttc": None}
    row |= {"compile": {"decisions": 0, "programs": 0, "seconds": 0.0}}
    results = {
        "settings": {"tasks": ["reach-v3"], "episodes": 30, "seeds": [0, 29], "execute": 4, "max_steps": 150}
        | {"control_hz": 20.0, "cameras": {"head": "corner"}, "image_size": 64, "sheets": "skipped"},
        "variants": {
            "expert": row
            | {"execute": 1, "replans_every_step": True, "overall": rate(30, 30), "tasks": {"reach-v3": rate(30, 30)}},
            "random": row
            | {"execute": 4, "replans_every_step": False, "overall": rate(0, 30), "tasks": {"reach-v3": rate(0, 30)}},
        },
        "seconds": 1.0,
    }
    assert results["variants"]["expert"]["overall"]["ci95"][1] == 1.0
    ev.write_report(results, tmp_path)
    assert (tmp_path / "success.png").stat().st_size > 1000
    assert "| expert | reach-v3 | 30/30 (100 %) | [89 %, 100 %] |" in (tmp_path / "results.md").read_text()


def test_privileged_rows_replan_every_step_at_the_default_execute(tmp_path, capsys):
    """The expert succeeds on every benchmark task and on door-open-v3 (0/10 when it executed
    4 of 8 actions per decision) at `tau0 eval`'s defaults, which are the benchmark's 8 of 16;
    the command prints what each row executes, and the table says the expert replans every step."""
    tasks = [*FULL.tasks, "door-open-v3"]
    out = tmp_path / "expert"
    argv = ["eval", "--tasks", ",".join(tasks), "--variants", "expert", "--episodes", "2", "--no-sheets"]
    assert cli.main(argv + ["--no-progress", "--out", str(out)]) == 0
    printed = capsys.readouterr().out
    assert (
        "eval: actions executed per decision / chunk length H: expert 1/16 (privileged: replans every step)" in printed
    )
    res = json.loads((out / "results.json").read_text())
    assert res["settings"]["execute"] == FULL.execute == 8 and res["settings"]["horizon"]["expert"] == FULL.horizon
    expert = res["variants"]["expert"]
    assert expert["execute"] == 1 and expert["replans_every_step"]
    assert {t: r["successes"] for t, r in expert["tasks"].items()} == dict.fromkeys(tasks, 2)
    md = (out / "results.md").read_text()
    assert "| expert | no | 1 / 16 (replans every step) |" in md and "Privileged rows (expert) replan every step" in md

    # a model-style row executes the default 8 of its 16
    assert (
        cli.main(
            ["eval", "--tasks", "reach-v3", "--variants", "random", "--episodes", "1", "--max-steps", "16"]
            + ["--no-sheets", "--no-progress", "--out", str(tmp_path / "random")]
        )
        == 0
    )
    assert "chunk length H: random 8/16\n" in capsys.readouterr().out


class CompilingTTC:
    """A blind stand-in for a TTC policy: its JIT cache grows on its first decision and on the
    first that takes the LAR branch (every third), which are slow; records γ and the branch."""

    needs_images, horizon, compile_s = False, 4, 0.2
    ttc = TTCConfig(rcs_pick="filter")

    def __init__(self):
        self.programs, self.decisions, self.took_lar = 0, 0, False
        self.gamma_calibration = {
            "gamma": -0.5,
            "method": "test",
            "quantile": 0.5,
            "shard_dirs": ["held/out"],
            "windows": 6,
            "seed": 0,
            "best_rcs": {"min": -1.0, "median": -0.5, "max": -0.1},
        }

    def compiled_programs(self):
        return self.programs

    def reset(self, instruction):
        pass

    def infer(self, obs):
        branch = "lar" if self.decisions % 3 == 2 else "rcs"
        if self.decisions == 0 or (branch == "lar" and not self.took_lar):
            self.programs += 2
            time.sleep(self.compile_s)
        self.took_lar |= branch == "lar"
        best = self.decisions % 2  # the proposal an "rcs" decision ran
        self.decisions += 1
        actions = np.tile([0.0, 0.0, 0.0, 0.5], (self.horizon, 1)).astype(np.float32)
        return ActionChunk(actions, {"branch": branch, "best": best, "gamma": -0.5, "timings": {"total": 0.001}})


class GatedCritic(CompilingTTC):
    """A CompilingTTC whose branch below γ is a gated critic ("critic"), γ given, not calibrated."""

    compile_s = 0.0

    def __init__(self, gamma):
        super().__init__()
        self.gamma_calibration, self.gamma = None, gamma

    def infer(self, obs):
        chunk = super().infer(obs)
        below = chunk.record["branch"] == "lar"
        chunk.record.update(branch="critic" if below or self.gamma == float("-inf") else "rcs", gamma=self.gamma)
        return chunk


def two_reach_episodes(policy, out, **kw):
    """`evaluate` of one TTC stand-in on 2 short reach-v3 episodes (6 decisions each)."""
    return ev.evaluate(
        {"ttc": policy}, ["reach-v3"], episodes=2, execute=2, max_steps=12, out=out, sheets=False, progress=False, **kw
    )


@pytest.mark.parametrize(
    ("gamma", "branches", "rate", "source"),
    [
        (0.25, {"critic": 4, "rcs": 8}, 4 / 12, "given (not calibrated here)"),
        (float("-inf"), {"critic": 12}, 0.0, "−inf: the ACVS + LAR branch is never taken"),
    ],
)
def test_a_gated_critic_counts_as_the_branch_below_gamma(tmp_path, gamma, branches, rate, source):
    ttc = two_reach_episodes(GatedCritic(gamma), tmp_path)["variants"]["ttc"]["ttc"]
    assert ttc["branches"] == branches and ttc["lar_rate"] == pytest.approx(rate) and ttc["gamma_source"] == source


def test_warm_latency_compile_gamma_and_lar_rate(tmp_path):
    lines = []
    res = two_reach_episodes(CompilingTTC(), tmp_path, log=lines.append)
    v = res["variants"]["ttc"]
    assert [e["compiled"] for e in v["tasks"]["reach-v3"]["episodes_detail"]] == [[2, 0, 2, 0, 0, 0], [0] * 6]
    # the two decisions that compiled are left out of the latency summary and reported apart
    assert v["latency"]["n"] == 10 and v["latency"]["p95_s"] < CompilingTTC.compile_s
    assert v["compile"]["decisions"] == 2 and v["compile"]["programs"] == 4
    assert v["compile"]["seconds"] >= 2 * CompilingTTC.compile_s and v["timings"]["total"]["n"] == 10
    ttc = v["ttc"]
    assert ttc["branches"] == {"lar": 4, "rcs": 8} and ttc["lar_rate"] == pytest.approx(4 / 12)
    assert ttc["gamma"] == -0.5 and ttc["gamma_source"] == "calibrated" and ttc["gamma_calibration"]["windows"] == 6
    # the row says which TTC it ran, and which proposal each "rcs" decision executed (decisions 0, 1, 3, 4, …)
    assert ttc["settings"]["rcs_pick"] == "filter" and ttc["settings"]["num_candidates"] == 4
    assert ttc["rcs_picks"] == {"0": 4, "1": 4} and ttc["rcs_picks_proposal_0"] == 0.5
    assert json.loads((tmp_path / "results.json").read_text())["variants"]["ttc"]["ttc"] == ttc

    # the log: "compiling …" before the first decision, then each compiling decision and its time
    assert lines[1] == "eval: ttc: first decision (reach-v3): compiling its programs not compiled yet …"
    assert lines[2].startswith("eval: ttc: compiled 2 program(s) in ") and lines[2].endswith(
        "s (reach-v3 episode 0, decision 0, branch rcs)"
    )
    assert lines[3].endswith("(reach-v3 episode 0, decision 2, branch lar)") and len(lines) == 4

    md = (tmp_path / "results.md").read_text()
    assert (
        "| ttc | no | 2 / 4 | 10 |" in md and "| 2 decision(s), " in md and "| -0.5 (calibrated) | 4/12 (33 %) |" in md
    )
    assert "γ of ttc = -0.5: the 0.5 quantile of the best S_RCS of 6 held-out windows of held/out (seed 0" in md
    summary = ev.summary(res)
    assert summary[0].startswith("eval: ttc: 0/2 succeeded") and "(10 decisions); compile " in summary[0]
    assert summary[0].endswith(" s (2 decision(s))")
    assert summary[1] == (
        "eval: ttc: γ = -0.5, calibrated: the 0.5 quantile of the best S_RCS of 6 held-out windows; "
        "LAR branch on 4/12 (33 %) of the decisions"
    )
