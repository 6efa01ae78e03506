"""VAMPolicy with an ACVS run: γ calibrated on held-out windows, the ACVS + LAR branch below γ,
an ACVS memory longer than VAM's context (the policy keeps the longer one)."""

from __future__ import annotations

import dataclasses

import numpy as np
import pytest
from policy_helpers import observations

from tau0_jax.configs import TTCConfig
from tau0_jax.policy import RobotInterface, VAMPolicy, observe

ROBOT = RobotInterface("synthetic")


@pytest.mark.slow
def test_ttc_policy_calibrates_gamma_and_takes_the_lar_branch(vam_run, acvs_run, shard_dir, episode):
    ttc = TTCConfig(num_candidates=2, rcs_times=2, num_steps=2, acvs_num_steps=2)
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
    for i, c in enumerate(chunks):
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

    policy.ttc = dataclasses.replace(policy.ttc, gamma=float("-inf"))  # never below γ: RCS selection only
    policy.reset(episode.instruction)
    c = policy.infer(next(observations(episode, range(1), ROBOT)))
    assert c.record["branch"] == "rcs" and "acvs" not in c.record["timings"]
