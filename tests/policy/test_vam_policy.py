"""VAMPolicy end to end on the 2-device mesh: a tiny random VAM run on synthetic shards,
observations replayed from a synthetic episode, chunks out; the PyTorch export policy gives
the same chunks from the same observations and noise; refusals name what is wrong."""

from __future__ import annotations

import dataclasses
import json

import jax
import numpy as np
import pytest
from numerics import assert_fp32_close
from policy_helpers import observations

from tau0_jax.configs import GuidanceConfig, TTCConfig
from tau0_jax.inference.guidance import GuidanceError
from tau0_jax.policy import (
    ActionChunk,
    Observation,
    PolicyError,
    RobotInterface,
    UnknownCameraError,
    UnknownEmbodimentError,
    VAMPolicy,
    export_policy,
    observe,
)

H_A = 12  # vam_tiny_demo: 2 future latents x 6 control steps
TTC = TTCConfig(num_candidates=2, rcs_times=2, num_steps=4)  # 2 proposals, RCS picks one
ROBOT = RobotInterface("synthetic")


def run_episode(policy, episode, decisions: int = 3, every: int = H_A) -> list[ActionChunk]:
    """reset, then observe every control step and decide every `every` steps (executing the chunk)."""
    policy.reset(episode.instruction)
    chunks = []
    for j, obs in enumerate(observations(episode, range(every * decisions), ROBOT)):
        if j % every == 0:
            chunks.append(policy.infer(obs))
        else:
            observe(policy, obs)
    return chunks


@pytest.fixture(scope="module")
def jax_policy(vam_run):
    return VAMPolicy.from_checkpoint(vam_run, ttc=TTC, seed=3)


@pytest.fixture(scope="module")
def jax_chunks(jax_policy, episode):
    return run_episode(jax_policy, episode)


@pytest.fixture(scope="module")
def export_dir(vam_run, tmp_path_factory):
    return export_policy(vam_run, tmp_path_factory.mktemp("policy_export") / "vam")


def test_infer_on_the_mesh(jax_policy, jax_chunks, episode):
    p = jax_policy
    assert p.spec.views == ("head", "left_wrist") and p.spec.image_size == (64, 64)
    assert p.spec.encoder == "pixel-pool:8" and p.spec.text_encoder == "hash"
    leaf = jax.tree.leaves(p.backend.vam.params)[0]
    assert p.backend.mesh.devices.size == 2 and len(leaf.sharding.device_set) == 2
    for i, c in enumerate(jax_chunks):
        r = c.record
        assert c.actions.shape == (H_A, ROBOT.dim) and c.actions.dtype == np.float32 and np.isfinite(c.actions).all()
        assert r["branch"] == "rcs" and r["scores"].shape == (2,) and r["best"] == int(np.argmax(r["scores"]))
        assert r["candidates"].shape == (2, H_A, 37) and r["backend"] == "jax"
        # decisions every 12 control steps = every 2 latents; the chunk starts at the current latent
        assert r["latent"] == 2 * i and r["chunk_start_s"] == pytest.approx(0.4 * i) and r["lag_s"] == pytest.approx(0)
        assert r["held_frames"] == 0 and r["action_kind"] == "delta" and r["text_source"] == "shards"
        for stage in ("observe", "encode", "context", "sample", "rcs", "total"):
            assert r["timings"][stage] >= 0
        # un-normalised with the checkpoint's statistics, zero off the embodiment's dims
        shift, scale = p.action_norm
        cand = r["candidates"][r["best"]]
        np.testing.assert_allclose(r["unified_actions"][:, ROBOT.mask > 0], (cand * scale + shift)[:, ROBOT.mask > 0])
        np.testing.assert_array_equal(c.actions, ROBOT.unpack_actions(r["unified_actions"]))
        # every proposal in robot units, the chosen one exactly what is returned; no LAR chunk
        assert r["candidate_actions"].shape == (2, H_A, ROBOT.dim) and "lar_actions" not in r
        np.testing.assert_array_equal(r["candidate_actions"][r["best"]], c.actions)
    r0 = jax_chunks[0].record
    assert r0["context_latents"] == [0, 0] and r0["episode_start_padding"]  # n_context 2: latent 0 twice
    assert jax_chunks[1].record["context_latents"] == [1, 2] and not jax_chunks[1].record["episode_start_padding"]
    assert not np.allclose(jax_chunks[0].actions, jax_chunks[1].actions)


def _twin(policy: VAMPolicy, ttc: TTCConfig = TTC) -> VAMPolicy:
    """A second policy on `policy`'s backend and encoder (the same compiled programs), seed 3."""
    return VAMPolicy(
        policy.spec,
        policy.backend,
        policy.stream.encoder,
        policy.texts,
        vam_n_context=2,
        action_horizon=H_A,
        action_dim=37,
        time_cfg=policy.time_cfg,
        ttc=ttc,
        seed=3,
    )


def test_compiled_once_and_reproducible(jax_policy, jax_chunks, episode):
    n = jax_policy.compiled_programs()
    assert n >= 2 and n == jax_policy.backend.compiled_programs()  # proposals + RCS; pixel-pool compiles none
    again = run_episode(jax_policy, episode)  # a second episode: same seed, episode index 1
    assert jax_policy.compiled_programs() == n  # no recompilation per call or per episode
    assert jax_policy.episode == 1
    assert not np.allclose(again[0].actions, jax_chunks[0].actions)  # new episode, new noise
    twin = _twin(jax_policy)
    np.testing.assert_array_equal(run_episode(twin, episode)[2].actions, jax_chunks[2].actions)


def test_candidate_0_is_the_plain_sample(jax_policy, jax_chunks, episode):
    """The noise order: every noise stream of a decision is its own (future, candidate i, RCS,
    ACVS/LAR), so candidate 0 of N = 4 has the plain (N = 1) sample's noises bit for bit and
    its chunk is the plain chunk (to float32 reassociation: the batch shape differs)."""
    plain, four = (_twin(jax_policy, dataclasses.replace(TTC, num_candidates=n)) for n in (1, 4))
    for key in [(3, 0, 0), (3, 1, 2), (0, 5)]:
        a, b = plain.noises(key), four.noises(key)
        assert a.action.shape == (1, H_A, 37) and b.action.shape == (4, H_A, 37)
        np.testing.assert_array_equal(b.action[0], a.action[0])
        for got, want in zip(b[1:4], a[1:4], strict=True):  # future, RCS times and noise
            np.testing.assert_array_equal(got, want)
        assert b.seed == a.seed
    assert not np.array_equal(plain.noises((3, 0, 1)).action, plain.noises((3, 0, 0)).action)
    c1, c4 = (run_episode(x, episode, decisions=1)[0] for x in (plain, four))
    assert c1.record["branch"] == "sample" and c4.record["branch"] == "rcs"
    depth = 64 * 2 * 4  # the widest contraction (video FFN 64) x 2 layers x 4 sampler steps
    for got in (c4.record["candidates"][0], jax_chunks[0].record["candidates"][0]):  # N = 4 and the module's N = 2
        assert_fp32_close(got, c1.record["candidates"][0], depth=depth)
    assert_fp32_close(c4.record["candidate_actions"][0], c1.actions, depth=depth)
    assert np.abs(c4.record["candidates"][1] - c1.record["candidates"][0]).max() > 1e-2  # another noise


def test_export_policy_matches_jax(jax_chunks, export_dir, episode):
    """Same observations, same seed -> the PyTorch export policy returns the same chunks."""
    config = json.loads((export_dir / "tau0_config.json").read_text())
    assert config["policy"]["assets"] == {"vae": None, "text_embeddings": "text_embeddings"}  # pixel-pool: no VAE
    torch_policy = VAMPolicy.from_export(export_dir, ttc=TTC, seed=3)
    torch_chunks = run_episode(torch_policy, episode)
    for a, b in zip(jax_chunks, torch_chunks, strict=True):
        assert b.record["backend"] == "torch" and b.record["text_source"] == "export"
        ref = np.abs(a.record["candidates"]).max()
        assert np.abs(a.record["candidates"] - b.record["candidates"]).max() <= 1e-4 * ref
        np.testing.assert_allclose(b.record["scores"], a.record["scores"], rtol=1e-4)
        assert a.record["best"] == b.record["best"]
        assert np.abs(a.actions - b.actions).max() <= 1e-4 * np.abs(a.actions).max()


def test_x0_weighting_and_margin_gate_agree_across_backends(jax_policy, jax_chunks, export_dir, episode):
    """TTCConfig.rcs_weighting="x0" re-weights the same per-time errors by u² in both backends
    (the candidates are the same: the weighting only scores), and the record carries the gate
    value TTCConfig.gate compares with γ."""
    ttc = dataclasses.replace(TTC, rcs_weighting="x0", gate="margin")
    x0 = run_episode(_twin(jax_policy, ttc), episode)
    torch_x0 = run_episode(VAMPolicy.from_export(export_dir, ttc=ttc, seed=3), episode)
    for plain, a, b in zip(jax_chunks, x0, torch_x0, strict=True):
        np.testing.assert_array_equal(a.record["candidates"], plain.record["candidates"])
        assert np.abs(a.record["scores"] - plain.record["scores"]).max() > 1e-6
        np.testing.assert_allclose(b.record["scores"], a.record["scores"], rtol=1e-4)
        s = a.record["scores"]
        assert a.record["gate_value"] == pytest.approx(s.max() - np.delete(s, np.argmax(s)).mean())
        assert plain.record["gate_value"] == pytest.approx(plain.record["scores"].max())


def test_state_contrast_agrees_across_backends(jax_policy, jax_chunks, export_dir, episode):
    """TTCConfig.rcs_contrast="state" scores the same candidates by S_RCS minus S_RCS without
    the state, the same in both backends; a model that never trained the state-free field
    (this one: state_dropout 0) is refused when the policy is built."""
    ttc = dataclasses.replace(TTC, rcs_contrast="state")
    with pytest.raises(PolicyError, match=r"rcs_contrast='state'.*VAMConfig.state_dropout = 0"):
        VAMPolicy.from_export(export_dir, ttc=ttc, seed=3)
    torch_plain = VAMPolicy.from_export(export_dir, ttc=TTC, seed=3)
    contrast = run_episode(_twin(jax_policy, ttc), episode)
    torch_contrast = run_episode(_twin(torch_plain, ttc), episode)
    for plain, a, b in zip(jax_chunks, contrast, torch_contrast, strict=True):
        np.testing.assert_array_equal(a.record["candidates"], plain.record["candidates"])
        assert np.abs(a.record["scores"] - plain.record["scores"]).max() > 1e-6
        # a difference of two scores: the tolerance is relative to the scores it subtracts
        scale = np.abs(plain.record["scores"]).max()
        np.testing.assert_allclose(b.record["scores"], a.record["scores"], rtol=1e-4, atol=1e-4 * scale)


def test_relative_scale_agrees_across_backends(jax_policy, jax_chunks, export_dir, episode):
    """TTCConfig.rcs_scale="relative" divides each candidate's score by its chunk's energy, the
    same in both backends, on the same candidates."""
    ttc = dataclasses.replace(TTC, rcs_scale="relative")
    relative = run_episode(_twin(jax_policy, ttc), episode)
    torch_relative = run_episode(VAMPolicy.from_export(export_dir, ttc=ttc, seed=3), episode)
    for plain, a, b in zip(jax_chunks, relative, torch_relative, strict=True):
        np.testing.assert_array_equal(a.record["candidates"], plain.record["candidates"])
        c = plain.record["candidates"].astype(np.float64)
        energy = np.mean(c[..., ROBOT.mask > 0] ** 2, axis=(1, 2))  # masked_mean over [H_a, the robot's dims]
        np.testing.assert_allclose(a.record["scores"], plain.record["scores"] / energy, rtol=1e-4)
        np.testing.assert_allclose(b.record["scores"], a.record["scores"], rtol=1e-4)


def test_the_filter_pick_runs_proposal_0_unless_rcs_ranks_it_last(jax_policy, jax_chunks, episode):
    """TTCConfig.rcs_pick="filter" scores the same candidates the same way and executes
    `ttc.rcs_pick(scores, "filter")`: proposal 0 unless it scores lowest, then the best."""
    filtered = run_episode(_twin(jax_policy, dataclasses.replace(TTC, rcs_pick="filter")), episode)
    overruled = 0
    for plain, a in zip(jax_chunks, filtered, strict=True):
        np.testing.assert_array_equal(a.record["candidates"], plain.record["candidates"])
        np.testing.assert_array_equal(a.record["scores"], plain.record["scores"])
        s = a.record["scores"]
        want = int(np.argmax(s)) if int(np.argmin(s)) == 0 else 0
        assert a.record["best"] == want and plain.record["best"] == int(np.argmax(s))
        np.testing.assert_array_equal(a.actions, a.record["candidate_actions"][want])
        overruled += want != 0
    assert overruled  # this episode has a decision whose proposal 0 scores lowest


def test_refusals(vam_run, jax_policy, export_dir, episode):
    p = jax_policy
    obs = next(observations(episode, range(1), ROBOT))
    with pytest.raises(UnknownEmbodimentError, match=r"did not train on embodiment 'franka_dual'.*\['synthetic'\]"):
        VAMPolicy(
            p.spec,
            p.backend,
            p.stream.encoder,
            p.texts,
            vam_n_context=2,
            action_horizon=H_A,
            action_dim=37,
            time_cfg=p.time_cfg,
            embodiment="franka_dual",
        )
    p.reset(episode.instruction)
    with pytest.raises(
        UnknownCameraError, match=r"camera\(s\) \['gripper_cam'\] are not cameras.*'head', 'left_wrist'"
    ):
        p.infer(Observation(images={**obs.images, "gripper_cam": obs.images["head"]}, state=obs.state, timestamp=0.0))
    with pytest.raises(UnknownCameraError, match=r"camera set \['head'\] was never seen in training for synthetic"):
        p.infer(Observation(images={"head": obs.images["head"]}, state=obs.state, timestamp=0.0))
    with pytest.raises(ValueError, match=r"state of synthetic must have shape \(3,\)"):
        p.infer(Observation(images=obs.images, state=np.zeros(7), timestamp=0.0))
    with pytest.raises(ValueError, match="uint8"):
        p.infer(
            Observation(images={v: x.astype(np.float32) for v, x in obs.images.items()}, state=obs.state, timestamp=0)
        )
    with pytest.raises(PolicyError, match=r"gamma=0\.0 needs an ACVS run"):
        VAMPolicy.from_checkpoint(vam_run, ttc=TTCConfig(gamma=0.0))
    with pytest.raises(PolicyError, match="ACVS \\+ LAR is not available from a PyTorch export"):
        VAMPolicy.from_export(export_dir, acvs="runs/acvs")
    with pytest.raises(GuidanceError, match="trained without dropping state"):
        VAMPolicy.from_checkpoint(vam_run, ttc=TTCConfig(num_candidates=1, guidance=GuidanceConfig.cfg(2.0)))
    with pytest.raises(PolicyError, match=r"guidance acg\(λ=1.*not available from a PyTorch export"):
        VAMPolicy.from_export(export_dir, ttc=TTCConfig(num_candidates=1, guidance=GuidanceConfig.acg(1.0)))


def test_acg_guides_the_policy_and_keeps_rcs_plain(vam_run, jax_policy, jax_chunks, episode):
    """ACG (training-free) on the same run: the same noises give other proposals; RCS still
    scores with the plain field (the score of a candidate does not depend on the guidance)."""
    ttc = dataclasses.replace(TTC, guidance=GuidanceConfig.acg(2.0))
    guided = VAMPolicy.from_checkpoint(vam_run, ttc=ttc, seed=3)
    chunk = run_episode(guided, episode, decisions=1)[0]
    plain = jax_chunks[0]
    assert chunk.record["guidance"].startswith("acg(λ=2") and plain.record["guidance"] == "none"
    assert np.max(np.abs(chunk.record["candidates"] - plain.record["candidates"])) > 1e-4
    assert np.all(np.isfinite(chunk.actions))


def test_any_image_size_is_resized_as_the_build_did(jax_policy, episode):
    """A 96x80 camera image is resized to the build's 64x64 (PIL bilinear) before encoding."""
    from PIL import Image

    p = jax_policy
    obs = next(observations(episode, range(1), ROBOT))
    big = {v: np.asarray(Image.fromarray(x).resize((80, 96), Image.Resampling.BILINEAR)) for v, x in obs.images.items()}
    p.reset(episode.instruction)
    chunk = p.infer(Observation(images=big, state=obs.state, timestamp=0.0))
    assert chunk.actions.shape == (H_A, 3) and np.isfinite(chunk.actions).all()


def test_gamma_calibration_is_recorded(jax_policy, shard_dir, episode):
    """calibrate_gamma says how γ was set (a twin of the module's policy: same compiled programs)."""
    twin = _twin(jax_policy)
    assert twin.gamma_calibration is None and twin.horizon == H_A
    # one decision just before: jit's caches are process-wide and bounded, so what earlier
    # modules of this worker compiled must not decide what this one finds compiled
    run_episode(twin, episode, decisions=1)
    n = twin.compiled_programs()
    gamma, best = twin.calibrate_gamma([shard_dir], quantile=0.25, num_windows=3, seed=1)
    assert twin.compiled_programs() == n  # the decision's programs serve the held-out windows
    cal = twin.gamma_calibration
    assert cal is not None and cal["gamma"] == gamma == twin.ttc.gamma and cal["quantile"] == 0.25
    assert cal["windows"] == 3 and cal["shard_dirs"] == [str(shard_dir)] and cal["seed"] == 1
    assert cal["best_rcs"]["min"] == pytest.approx(best.min()) and cal["best_rcs"]["max"] == pytest.approx(best.max())
