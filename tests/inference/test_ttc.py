"""TTC (Alg. 1 / 2): the branch is taken exactly when max RCS < γ, and the LAR query is
conditioned on the chosen ACVS rollout."""

import dataclasses
import math

import jax
import jax.numpy as jnp
import numpy as np
import pytest
from inference_helpers import make_context

from tau0_jax.configs import ACVSConfig, ConfigError, EvalConfig, TTCConfig, apply_overrides
from tau0_jax.inference import rcs, ttc
from tau0_jax.inference import vam as vam_inference
from tau0_jax.models.acvs import ACVS
from tau0_jax.models.vam import VAM


@pytest.fixture(scope="module")
def models(tiny_vam, tiny_acvs):
    (vam_cfg, vam_params), (acvs_cfg, acvs_params) = tiny_vam, tiny_acvs
    context = make_context(vam_cfg, jax.random.key(2), batch=1)
    return VAM(vam_cfg, vam_params), ACVS(acvs_cfg, acvs_params), context


TTC = ttc.TTCConfig.paper(num_candidates=3, rcs_times=2, num_steps=2, acvs_num_steps=2)


def test_rcs_branch_returns_the_best_candidate(models):
    vam, _acvs, context = models
    vam_cfg = vam.cfg
    rng = jax.random.key(7)
    action, rec = ttc.select_action(vam, context, rng, ttc=TTC)  # γ = −inf, no ACVS needed
    assert rec.branch == "rcs" and rec.J is None and rec.chosen_rollout is None
    assert rec.scores.shape == (3,) and rec.best == int(np.argmax(rec.scores))
    np.testing.assert_array_equal(action, rec.candidates[rec.best])
    assert action.shape == (vam_cfg.action.horizon, vam_cfg.action.action_dim)
    assert {"propose", "rcs", "total"} <= set(rec.timings)
    # the record's scores are RCS of the proposals against the cache they were sampled from
    r_propose, r_rcs, _, _ = jax.random.split(rng, 4)
    cands, cache = ttc.propose(vam, context, r_propose, num_candidates=3, num_steps=2)
    np.testing.assert_array_equal(np.asarray(cands[0]), rec.candidates)
    want = rcs.rcs_scores(vam, context, cands, K=2, rng=r_rcs, cache=cache)
    np.testing.assert_allclose(rec.scores, np.asarray(want[0]), atol=1e-6)
    # masked action dims of the proposals stay exactly 0
    assert np.all(rec.candidates[..., -1] == 0.0)


def test_lar_branch_exactly_below_gamma_and_conditioned_on_the_rollout(models):
    vam, acvs, context = models
    vam_cfg = vam.cfg
    rng = jax.random.key(8)
    _, first = ttc.select_action(vam, context, rng, ttc=TTC)
    best = float(first.scores[first.best])
    at = dataclasses.replace(TTC, gamma=best)  # best ≥ γ: no ACVS
    _, rec = ttc.select_action(vam, context, rng, ttc=at, acvs=acvs)
    assert rec.branch == "rcs"
    above = dataclasses.replace(TTC, gamma=math.nextafter(best, math.inf))  # best < γ: ACVS + LAR
    with pytest.raises(ValueError, match=r"needs an ACVS \(acvs=\)"):
        ttc.select_action(vam, context, rng, ttc=above)
    action, rec = ttc.select_action(vam, context, rng, ttc=above, acvs=acvs)
    assert rec.branch == "lar"
    # the LAR branch fills the rollout fields
    assert rec.J is not None and rec.rewards is not None and rec.rollouts is not None
    assert rec.chosen_rollout is not None
    np.testing.assert_array_equal(rec.scores, first.scores)
    assert rec.J.shape == (3,) and rec.rewards.shape == (3, vam_cfg.action.horizon)
    np.testing.assert_allclose(rec.J, rec.rewards.max(axis=1))
    assert rec.chosen_rollout == int(np.argmax(rec.J))
    assert {"propose", "rcs", "acvs", "lar", "total"} <= set(rec.timings)
    assert rec.rollouts.shape == (3, vam_cfg.future_frames) + tuple(context.context_latents.shape[2:])
    # the LAR action is the future-conditioned VAM query on rollout j*
    r_lar = jax.random.split(rng, 4)[3]
    j = rec.chosen_rollout
    again = ttc.rectify(vam, context, rec.rollouts[j][None], r_lar, num_steps=2)
    np.testing.assert_allclose(action, np.asarray(again[0]), atol=1e-6)
    # ... and depends on that rollout: another candidate's rollout or a changed one changes it
    other = ttc.rectify(vam, context, rec.rollouts[(j + 1) % 3][None], r_lar, num_steps=2)
    changed = ttc.rectify(vam, context, rec.rollouts[j][None] + 1.0, r_lar, num_steps=2)
    for alt in (other, changed):
        assert np.abs(np.asarray(alt[0]) - action).max() > 1e-4
    # the clean query is the future-conditioned sampler's (jit's fusion changes the last bits); a
    # noised future (u_z > 0) is another query, and the closer u_z is to 1 the less the future matters
    noise = jax.random.normal(r_lar, (1, 1, vam_cfg.action.horizon, vam_cfg.action.action_dim))
    clean = vam_inference.sample_actions_future_conditioned(vam, context, noise, rec.rollouts[j][None], num_steps=2)
    np.testing.assert_allclose(np.asarray(again[0]), np.asarray(clean[0, 0]), atol=1e-5)
    at_zero = ttc.rectify(vam, context, rec.rollouts[j][None], r_lar, num_steps=2, future_time=0.0)
    np.testing.assert_array_equal(np.asarray(at_zero), np.asarray(again))
    gap = {}
    for u in (0.5, 0.95):
        a = ttc.rectify(vam, context, rec.rollouts[j][None], r_lar, num_steps=2, future_time=u)
        b = ttc.rectify(vam, context, rec.rollouts[j][None] + 1.0, r_lar, num_steps=2, future_time=u)
        assert np.abs(np.asarray(a) - np.asarray(again)).max() > 1e-4
        gap[u] = float(np.abs(np.asarray(a) - np.asarray(b)).max())
    assert gap[0.95] < gap[0.5]
    with pytest.raises(ConfigError, match="lar_future_time"):
        dataclasses.replace(TTC, lar_future_time=1.0)
    # rollout values agree with the ACVS rollout of the proposals
    _, _, values = ttc.rollout_values(
        acvs, context, rec.candidates[None], jax.random.split(rng, 4)[2], vam_cfg=vam_cfg, num_steps=2
    )
    np.testing.assert_allclose(np.asarray(values[0]), rec.J, atol=1e-6)
    # rectify "select": the same rollouts, and candidate j* itself is returned (no LAR query)
    select = dataclasses.replace(above, rectify="select")
    picked, srec = ttc.select_action(vam, context, rng, ttc=select, acvs=acvs)
    assert srec.branch == "acvs-select" and "lar" not in srec.timings
    np.testing.assert_array_equal(srec.J, rec.J)
    np.testing.assert_array_equal(picked, srec.candidates[srec.chosen_rollout])
    # the margin gate compares best − mean(others) with γ
    margin = ttc.gate_value(first.scores, "margin")
    m_at = dataclasses.replace(TTC, gate="margin", gamma=margin)
    _, mrec = ttc.select_action(vam, context, rng, ttc=m_at)
    assert mrec.branch == "rcs" and mrec.gate_value == margin


def test_select_action_rejects_batches_and_mismatched_acvs(models):
    vam, _acvs, context = models
    vam_cfg = vam.cfg
    two = make_context(vam_cfg, jax.random.key(3), batch=2)
    with pytest.raises(ValueError, match="one context"):
        ttc.select_action(vam, two, jax.random.key(0), ttc=TTC)
    with pytest.raises(ValueError, match="action_dim"):
        ttc.acvs_context(vam_cfg, ACVSConfig.tiny(), context)


def test_calibrate_gamma():
    rng = np.random.default_rng(0)
    scores = rng.normal(size=(1000, 4))
    for q in (0.1, 0.5, 0.9):
        gamma = ttc.calibrate_gamma(scores, q)
        frac_lar = np.mean(scores.max(axis=1) < gamma)
        assert abs(frac_lar - q) < 0.01
    assert ttc.calibrate_gamma(scores.max(axis=1), 0.3) == ttc.calibrate_gamma(scores, 0.3)
    with pytest.raises(ValueError, match="quantile"):
        ttc.calibrate_gamma(scores, 1.5)
    with pytest.raises(ValueError, match="non-finite"):
        ttc.calibrate_gamma(np.array([0.0, np.nan]), 0.5)


def test_the_filter_pick_keeps_proposal_0_unless_rcs_ranks_it_last():
    s = np.array([-0.5, -0.4, -0.9, -0.1])
    assert ttc.rcs_pick(s, "best") == 3
    assert ttc.rcs_pick(s, "filter") == 0  # proposal 0 is not the lowest: it runs
    last = np.array([-1.0, -0.4, -0.9, -0.1])
    assert ttc.rcs_pick(last, "filter") == ttc.rcs_pick(last, "best") == 3
    # ties: proposal 0 tied for the lowest counts as the lowest; the best is the lowest index among ties
    assert ttc.rcs_pick(np.array([-1.0, -1.0, -0.2, -0.2]), "filter") == 2
    assert ttc.rcs_pick(np.zeros(4), "filter") == 0
    with pytest.raises(ValueError, match="RCS pick 'worst' is not one of best, filter"):
        ttc.rcs_pick(s, "worst")
    with pytest.raises(ValueError, match=r"one decision's \[N\], got shape \(2, 2\)"):
        ttc.rcs_pick(np.zeros((2, 2)), "filter")


def test_select_action_runs_the_filter_pick(models):
    vam, _acvs, context = models
    rng = jax.random.key(7)
    _, paper = ttc.select_action(vam, context, rng, ttc=TTC)
    action, rec = ttc.select_action(vam, context, rng, ttc=dataclasses.replace(TTC, rcs_pick="filter"))
    np.testing.assert_array_equal(rec.scores, paper.scores)  # the pick rule only picks
    assert rec.best == ttc.rcs_pick(rec.scores, "filter")
    np.testing.assert_array_equal(action, rec.candidates[rec.best])
    with pytest.raises(ConfigError, match=r"ttc.rcs_pick: 'worst' is not one of \['best', 'filter'\]"):
        apply_overrides(EvalConfig(), ["ttc.rcs_pick=worst"])


def test_gate_values_and_their_calibration():
    s = np.array([-1.0, -0.4, -0.7, -0.9])
    assert ttc.gate_value(s, "best") == -0.4
    assert ttc.gate_value(s, "margin") == pytest.approx(-0.4 - (-1.0 - 0.7 - 0.9) / 3)
    # the margin ignores the context's level: shift every score and it stays
    assert ttc.gate_value(s + 5.0, "margin") == pytest.approx(ttc.gate_value(s, "margin"))
    scores = np.stack([s, s + 5.0, s * 2])
    margins = [ttc.gate_value(r, "margin") for r in scores]
    assert ttc.calibrate_gamma(scores, 0.5, "margin") == pytest.approx(np.median(margins))
    with pytest.raises(ValueError, match="every candidate"):
        ttc.calibrate_gamma(scores.max(axis=1), 0.5, "margin")
    with pytest.raises(ValueError, match="gate 'worst'"):
        ttc.gate_value(s, "worst")
    with pytest.raises(ValueError, match="2 candidates"):
        ttc.gate_value(s[:1], "margin")


def test_the_agreement_gate_reads_how_far_apart_the_proposals_are():
    rng = np.random.default_rng(0)
    one = rng.normal(size=(5, 3))
    same = np.stack([one] * 4)  # four equal proposals agree perfectly
    assert ttc.proposal_disagreement(same) == 0.0
    two = np.stack([np.zeros((5, 3)), np.ones((5, 3))])  # RMS distance 1 between the two
    assert ttc.proposal_disagreement(two) == pytest.approx(1.0)
    mask = np.zeros((5, 3))
    mask[:, 0] = 1
    apart = two.copy()
    apart[1, :, 1:] = 100.0  # dims the embodiment lacks do not count
    assert ttc.proposal_disagreement(apart, mask) == pytest.approx(1.0)
    scores = rng.normal(size=2)
    assert ttc.gate_value(scores, "agreement", two) == pytest.approx(-1.0)  # the scores are not read
    batch = np.stack([two, 3 * two, same[:2]])  # [C=3, N=2, H, A]: disagreement 1, 3, 0
    assert ttc.proposal_disagreement(batch) == pytest.approx([1.0, 3.0, 0.0])
    assert ttc.calibrate_gamma(rng.normal(size=(3, 2)), 0.5, "agreement", batch) == pytest.approx(-1.0)
    with pytest.raises(ValueError, match="needs the decision's 2 candidates"):
        ttc.gate_value(scores, "agreement")
    with pytest.raises(ValueError, match=r"needs candidates \[C, N, H_a, A\]"):
        ttc.calibrate_gamma(rng.normal(size=(3, 2)), 0.5, "agreement", batch[:2])
    with pytest.raises(ConfigError, match="num_candidates >= 2"):
        TTCConfig(num_candidates=1, gate="agreement")


def test_vam_takes_the_last_frames_of_a_longer_acvs_memory(models):
    """The paper's pairing: VAM conditions on the current observation, ACVS on its memory too;
    one decision context holds ACVS's frames and VAM takes the last of them."""
    vam, acvs, context = models
    vam_cfg = vam.cfg
    long_acvs = ACVS(dataclasses.replace(acvs.cfg, memory_frames=vam_cfg.n_context), acvs.params)  # 1 frame > VAM
    older = context.context_latents[:, :1] + 0.5
    longer = context._replace(context_latents=jnp.concatenate([older, context.context_latents], axis=1))
    rng = jax.random.key(8)
    _, plain = ttc.select_action(vam, context, rng, ttc=TTC)
    _, rec = ttc.select_action(vam, longer, rng, ttc=TTC)
    np.testing.assert_array_equal(rec.candidates, plain.candidates)  # VAM never saw the older frame
    np.testing.assert_array_equal(rec.scores, plain.scores)
    lar = dataclasses.replace(TTC, gamma=math.inf)
    _, rec = ttc.select_action(vam, longer, rng, ttc=lar, acvs=long_acvs)
    assert rec.branch == "lar" and rec.J is not None and rec.J.shape == (3,)
    assert rec.rollouts is not None
    # ACVS did read the older frame: its rollouts change with it
    changed = longer._replace(context_latents=longer.context_latents.at[:, 0].add(1.0))
    _, other = ttc.select_action(vam, changed, rng, ttc=lar, acvs=long_acvs)
    assert other.rollouts is not None
    assert np.abs(other.rollouts - rec.rollouts).max() > 1e-5
    with pytest.raises(ValueError, match="ACVS needs 3 context frames"):
        ttc.select_action(vam, context, rng, ttc=lar, acvs=long_acvs)
    with pytest.raises(ValueError, match="VAM needs 2 context frames"):
        ttc.vam_context(vam_cfg, context._replace(context_latents=context.context_latents[:, 1:]))
