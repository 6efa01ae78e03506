"""VAMPolicy with an ACVS run: γ calibrated on held-out windows, the ACVS + LAR branch below γ,
an ACVS memory longer than VAM's context (the policy keeps the longer one); with a ranking
critic: the critic's pick."""

from __future__ import annotations

import dataclasses

import numpy as np
import pytest
from policy_helpers import observations

from tau0_jax.configs import CriticConfig, TTCConfig
from tau0_jax.inference import ttc as ttc_lib
from tau0_jax.inference.critic import CriticError, fit_critic
from tau0_jax.policy import RobotInterface, VAMPolicy, observe
from tau0_jax.policy.vam_policy import PolicyError

ROBOT = RobotInterface("synthetic")
TTC_CRITIC = TTCConfig(num_candidates=2, rcs_times=2, num_steps=2)


@pytest.mark.slow
def test_ttc_policy_calibrates_gamma_and_takes_the_lar_branch(vam_run, acvs_run, shard_dir, episode):
    ttc = TTCConfig.paper(num_candidates=2, rcs_times=2, num_steps=2, acvs_num_steps=2)
    policy = VAMPolicy.from_checkpoint(vam_run, acvs=acvs_run, ttc=ttc, seed=0)
    assert policy.n_keep == 3 and policy.vam_n_context == 2  # ACVS memory 2 + current
    gamma, best = policy.calibrate_gamma([shard_dir], quantile=0.5, num_windows=6, seed=0)
    assert best.shape == (6,) and np.isfinite(best).all()
    assert policy.ttc.gamma == gamma == pytest.approx(float(np.quantile(best, 0.5)))
    _, best_again = policy.calibrate_gamma([shard_dir], quantile=0.5, num_windows=6, seed=0)
    np.testing.assert_array_equal(best_again, best)  # a fixed seed per window: a deterministic procedure
    assert policy.gamma_calibration is not None and policy.gamma_calibration["windows"] == 6

    policy.ttc = dataclasses.replace(policy.ttc, gamma=float("inf"))  # every decision takes ACVS + LAR
    policy.reset(episode.instruction)
    chunks, compiled = [], []
    for j, obs in enumerate(observations(episode, range(25), ROBOT)):
        if j % 12 == 0:
            n = policy.compiled_programs()
            chunks.append(policy.infer(obs))
            compiled.append(policy.compiled_programs() - n)
        else:
            observe(policy, obs)
    assert compiled[0] >= 2 and compiled[1:] == [0, 0]  # the ACVS rollouts and the LAR query, counted once
    for c in chunks:
        r = c.record
        assert r["branch"] == "lar" and r["J"].shape == (2,) and r["rewards"].shape == (2, 12)
        assert r["chosen_rollout"] == int(np.argmax(r["J"]))
        assert r["timings"]["acvs"] > 0 and r["timings"]["lar"] > 0
        assert c.actions.shape == (12, 3) and np.isfinite(c.actions).all()
        # LAR re-samples the chunk: it is none of the proposals; recorded in robot units beside them
        assert not any(np.allclose(r["unified_actions"], cand) for cand in r["candidates"])
        np.testing.assert_array_equal(r["lar_actions"], c.actions)
        assert r["candidate_actions"].shape == (2, 12, 3) and r["best"] == int(np.argmax(r["scores"]))
    assert chunks[0].record["context_latents"] == [0, 0, 0]  # the first latent fills ACVS's memory too
    assert chunks[1].record["context_latents"] == [0, 1, 2]
    assert chunks[2].record["context_latents"] == [2, 3, 4]

    # rectify "select": below γ the argmax-J proposal itself runs (no LAR query)
    policy.ttc = dataclasses.replace(policy.ttc, gamma=float("inf"), rectify="select")
    policy.reset(episode.instruction)
    c = policy.infer(next(observations(episode, range(1), ROBOT)))
    r = c.record
    assert r["branch"] == "acvs-select" and "lar" not in r["timings"] and "lar_actions" not in r
    np.testing.assert_array_equal(r["candidate_actions"][int(np.argmax(r["J"]))], c.actions)
    # the margin gate is calibrated the same way, on its own values
    policy.ttc = dataclasses.replace(policy.ttc, gate="margin", rectify="lar")
    gamma_m, margins = policy.calibrate_gamma([shard_dir], quantile=0.5, num_windows=6, seed=0)
    assert gamma_m == pytest.approx(float(np.quantile(margins, 0.5))) and (margins >= 0).all()
    assert policy.gamma_calibration is not None and policy.gamma_calibration["gate"] == "margin"
    # ... and the agreement gate on minus the proposals' disagreement, which the record carries
    policy.ttc = dataclasses.replace(policy.ttc, gate="agreement")
    gamma_a, agreements = policy.calibrate_gamma([shard_dir], quantile=0.5, num_windows=6, seed=0)
    assert gamma_a == pytest.approx(float(np.quantile(agreements, 0.5))) and (agreements < 0).all()
    policy.reset(episode.instruction)
    r = policy.infer(next(observations(episode, range(1), ROBOT))).record
    mask = np.broadcast_to(ROBOT.mask, r["candidates"].shape[1:])
    assert r["gate_value"] == pytest.approx(-ttc_lib.proposal_disagreement(r["candidates"], mask))

    policy.ttc = dataclasses.replace(policy.ttc, gamma=float("-inf"))  # never below γ: RCS selection only
    policy.reset(episode.instruction)
    c = policy.infer(next(observations(episode, range(1), ROBOT)))
    assert c.record["branch"] == "rcs" and "acvs" not in c.record["timings"]


def test_a_ranking_critic_picks_among_the_proposals(vam_run, acvs_run, episode, tmp_path):
    """VAMPolicy with `critic=`: the proposal the critic ranks first is executed (branch
    "critic"); the critic needs N >= 2 and no ACVS run; a clone keeps it."""
    dims = np.nonzero(ROBOT.mask > 0)[0]
    rng = np.random.default_rng(0)
    d = 24
    state = np.zeros((d, 37), np.float32)
    state[:, dims] = rng.normal(size=(d, len(dims)))
    candidates = np.zeros((d, 2, 12, 37), np.float32)
    candidates[..., dims] = rng.normal(size=(d, 2, 12, len(dims)))
    mask = np.zeros((d, 37), np.float32)
    mask[:, dims] = 1
    critic = fit_critic(
        CriticConfig(steps=20, eval_every=10, seeds=1),
        state=state,
        task=np.zeros(d, np.int64),
        candidates=candidates,
        context_latents=np.zeros((d, 1)),
        state_mask=mask,
        action_mask=np.broadcast_to(mask[:, None], (d, 12, 37)),
        value=candidates[..., dims[0]].mean(-1),  # the outcome: the first action dim's mean
        instructions=(episode.instruction,),
        train=np.arange(16),
        val=np.arange(16, d),
    )
    critic.save(tmp_path / "critic")
    policy = VAMPolicy.from_checkpoint(vam_run, ttc=TTC_CRITIC, seed=0, critic=tmp_path / "critic")
    for p in (policy, policy.clone()):
        p.reset(episode.instruction)
        c = p.infer(next(observations(episode, range(1), ROBOT)))
        r = c.record
        assert r["branch"] == "critic" and r["critic_scores"].shape == (2,) and r["timings"]["critic"] >= 0
        assert r["critic_best"] == int(np.argmax(r["critic_scores"]))
        np.testing.assert_array_equal(c.actions, r["candidate_actions"][r["critic_best"]])
        assert r["scores"].shape == (2,)  # S_RCS is still recorded beside it
    with pytest.raises(PolicyError, match="a ranking critic picks among the proposals: it needs num_candidates >= 2"):
        VAMPolicy.from_checkpoint(vam_run, ttc=TTCConfig(num_candidates=1), critic=tmp_path / "critic")
    with pytest.raises(PolicyError, match="and no ACVS run"):
        VAMPolicy.from_checkpoint(vam_run, acvs=acvs_run, ttc=TTC_CRITIC, critic=tmp_path / "critic")


def test_a_critic_of_acvs_rollouts_ranks_what_acvs_imagines(vam_run, acvs_run, episode, tmp_path):
    """`CriticConfig(inputs="imagined")`: ACVS rolls out every proposal and the critic ranks the
    imagined futures; it needs the ACVS run, and a finite γ gates it as it gates ACVS."""
    plain = VAMPolicy.from_checkpoint(vam_run, acvs=acvs_run, ttc=TTC_CRITIC, seed=0)
    h, w, z = plain.spec.latent_shape
    future = (plain.spec.geometry.future_frames, h, len(plain.spec.views) * w, z)
    dims = np.nonzero(ROBOT.mask > 0)[0]
    rng = np.random.default_rng(1)
    d = 24
    rollouts = rng.normal(size=(d, 2, *future)).astype(np.float32)
    mask = np.zeros((d, 37), np.float32)
    mask[:, dims] = 1
    critic = fit_critic(
        CriticConfig(inputs="imagined", steps=20, eval_every=10, seeds=1),
        state=np.zeros((d, 37), np.float32),
        task=np.zeros(d, np.int64),
        candidates=np.zeros((d, 2, 12, 37), np.float32),
        context_latents=np.zeros((d, 1)),
        state_mask=mask,
        action_mask=np.broadcast_to(mask[:, None], (d, 12, 37)),
        value=rollouts.reshape(d, 2, -1).mean(-1),
        instructions=(episode.instruction,),
        train=np.arange(16),
        val=np.arange(16, d),
        rollouts=rollouts,
    )
    assert critic.needs_rollouts
    critic.save(tmp_path / "imagined")
    policy = VAMPolicy.from_checkpoint(vam_run, acvs=acvs_run, ttc=TTC_CRITIC, seed=0, critic=tmp_path / "imagined")
    policy.reset(episode.instruction)
    c = policy.infer(next(observations(episode, range(1), ROBOT)))
    r = c.record
    assert r["branch"] == "critic" and r["J"].shape == (2,) and r["timings"]["acvs"] > 0
    assert r["critic_best"] == int(np.argmax(r["critic_scores"]))
    np.testing.assert_array_equal(c.actions, r["candidate_actions"][r["critic_best"]])
    with pytest.raises(PolicyError, match=r"an ACVS run \(it ranks ACVS's rollouts\)"):
        VAMPolicy.from_checkpoint(vam_run, ttc=TTC_CRITIC, critic=tmp_path / "imagined")
    # a finite γ gates the critic as it gates ACVS: it (and its rollouts) runs only below γ
    obs = next(observations(episode, range(1), ROBOT))
    for gamma, branch in ((1e9, "critic"), (-1e9, "rcs")):
        gated = VAMPolicy.from_checkpoint(
            vam_run,
            acvs=acvs_run,
            ttc=dataclasses.replace(TTC_CRITIC, gate="agreement", gamma=gamma),
            seed=0,
            critic=tmp_path / "imagined",
        )
        gated.reset(episode.instruction)
        g = gated.infer(obs)
        assert g.record["branch"] == branch and g.record["gamma"] == gamma
        assert ("critic_scores" in g.record) == (branch == "critic") and ("acvs" in g.record["timings"]) == (
            branch == "critic"
        )
        np.testing.assert_array_equal(g.record["candidates"], r["candidates"])  # the gate only decides who picks
        best = r["critic_best"] if branch == "critic" else g.record["best"]
        np.testing.assert_array_equal(g.actions, g.record["candidate_actions"][best])
    with pytest.raises(CriticError, match="pass the candidates' rollouts"):
        critic.scores(episode.instruction, np.zeros(37), np.zeros(1), np.zeros((2, 12, 37)))
