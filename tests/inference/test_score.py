"""Offline scoring: input round trip, `tau0 score` on 2 devices == 1 device, resumption
writes each candidate exactly once (also from a record of the older release), the shard
builder, the plot, the deprecated `K` name, the RCS weighting, and outcomes in -> the
scores' rank correlation out."""

import argparse
import dataclasses
import json
import math
import os
from pathlib import Path
from typing import Any

import jax
import jax.numpy as jnp
import numpy as np
import pyarrow as pa
import pytest
from tiny_models import nonzero_params

from data_pipeline import synthetic
from tau0_jax import configs
from tau0_jax.base import stats
from tau0_jax.base.context import Context
from tau0_jax.commands import cli
from tau0_jax.commands import score as score_command
from tau0_jax.configs import ConfigError, WindowGeometry
from tau0_jax.inference import acvs as acvs_inference
from tau0_jax.inference import plots, rcs, score, score_input, score_output, score_shards, ttc
from tau0_jax.models import sharding, vam
from tau0_jax.models.acvs import ACVS
from tau0_jax.models.vam import VAM
from tau0_jax.train.checkpoint import Checkpointer
from tau0_jax.train.experiment import load_experiment
from tau0_jax.train.state import init_state, make_tx, replace_params

C, N, H = 5, 3, 12  # contexts, candidates, checkpoint horizon (12 = 2 future latents x 6 steps, the demo clock)
# scores across batch sizes / meshes differ by float32 reassociation only: measured at most
# 9.5e-7 absolute, 2.7e-7 relative (a few ulp) on CPU; docs/scoring.md
BATCH_RTOL = 1e-5


def write_checkpoint(experiment: str, run_dir, seed: int):
    """A real training checkpoint (tau0_jax.train layout) of a tiny model with random weights."""
    exp = load_experiment(experiment, [f"train.run_dir={run_dir}"])
    horizon = "model.action.horizon" if exp.kind == "vam" else "model.action_horizon"
    exp = configs.apply_overrides(exp, [f"{horizon}={H}"])
    mesh = sharding.make_mesh(exp.mesh)
    tx = make_tx(exp)
    state = init_state(exp, mesh, tx)
    state = replace_params(state, nonzero_params(state.params, seed))
    ckpt = Checkpointer(run_dir / "checkpoints", async_checkpointing=False)
    ckpt.save(state, data_state={"next_batch": 0}, config=configs.to_dict(exp))
    ckpt.close()
    return exp.model, state.params


def random_input(cfg, rng, contexts=C, views=2, h=4, w=4) -> dict:
    a = cfg.action
    r = np.random.default_rng(rng)
    action_mask = np.zeros((contexts, a.horizon, a.action_dim), np.float32)
    action_mask[..., :3] = 1.0
    return {
        "context_latents": r.standard_normal((contexts, cfg.n_context, h, views * w, cfg.video.in_channels)),
        "text": r.standard_normal((contexts, cfg.video.text_len, cfg.video.text_dim)),
        "state": r.standard_normal((contexts, a.state_dim)),
        "state_mask": np.ones((contexts, a.state_dim)),
        "view_mask": np.ones((contexts, views)),
        "action_mask": action_mask,
        "candidates": r.standard_normal((contexts, N, a.horizon, a.action_dim)) * action_mask[:, None],
        "candidate_kind": np.tile(np.array([0, 1, 2], np.int8), (contexts, 1)),
        "context_id": np.arange(100, 100 + contexts),
    }


@pytest.fixture(scope="module")
def setup(tmp_path_factory, tiny_vam):
    root = tmp_path_factory.mktemp("score")
    batch = random_input(tiny_vam[0], 0)
    return {
        "root": root,
        "vam": tiny_vam,
        "batch": batch,
        "input": score_input.write_input(root / "input.array_record", batch),
    }


def test_input_round_trip(setup, tmp_path):
    batch = setup["batch"]
    npz = score_input.write_input(tmp_path / "input.npz", batch)
    for path in (setup["input"], npz):
        inp = score_input.ScoreInput(path)
        assert len(inp) == C and inp.num_candidates == N
        got = inp.read(1, 4)
        for k in score_input.FIELDS + ("context_id",):
            np.testing.assert_array_equal(got[k], np.asarray(batch[k])[1:4].astype(got[k].dtype))
        inp.close()
    bad = dict(batch, candidates=batch["candidates"][:, :, :-1])
    with pytest.raises(ValueError, match="do not match the models"):
        score.score(
            score_input.write_input(tmp_path / "bad.npz", bad),
            tmp_path / "out.parquet",
            vam_cfg=setup["vam"][0],
            vam_params=setup["vam"][1],
        )
    with pytest.raises(ValueError, match="missing arrays"):
        score_input.write_input(tmp_path / "x.npz", {k: v for k, v in batch.items() if k != "text"})


def test_malformed_inputs_get_one_named_error(setup, tmp_path):
    (tmp_path / "empty.npz").write_bytes(b"")
    (tmp_path / "text.npz").write_text("context_id,candidates\n1,2\n")
    for name in ("empty.npz", "text.npz"):
        with pytest.raises(ValueError, match=f"score input .*{name}: not an .npz archive"):
            score_input.ScoreInput(tmp_path / name)
    data = Path(setup["input"]).read_bytes()
    for cut in (len(data) // 2, 100):
        (tmp_path / "cut.array_record").write_bytes(data[:cut])
        with pytest.raises(ValueError, match=r"cut.array_record: (\d+ bytes but no readable record|not a readable)"):
            score_input.ScoreInput(tmp_path / "cut.array_record")


def test_duplicate_ids_and_non_finite_values_are_named(setup, tmp_path):
    batch = {k: np.asarray(v) for k, v in setup["batch"].items()}
    # Any: pyright would match a dict of arrays against savez's `allow_pickle: bool` too
    dup: dict[str, Any] = dict(
        batch, context_id=np.where(np.arange(C) == 3, batch["context_id"][1], batch["context_id"])
    )
    np.savez(tmp_path / "dup.npz", **dup)  # another tool's file: write_input itself refuses duplicates
    with pytest.raises(ValueError, match=rf"duplicate context_id {int(batch['context_id'][1])} \(contexts 1 and 3\)"):
        score_input.ScoreInput(tmp_path / "dup.npz")
    cands = batch["candidates"].copy()
    cands[2, 1, 0, 0] = np.nan
    inp = score_input.ScoreInput(score_input.write_input(tmp_path / "nan.array_record", dict(batch, candidates=cands)))
    with pytest.raises(ValueError, match=rf"candidates of context_id \[{int(batch['context_id'][2])}\] holds NaN"):
        inp.read(0, C)
    inp.close()


def test_two_devices_equals_one_device(setup, tmp_path):
    vam_cfg, vam_params = setup["vam"]
    spec = score.ScoreSpec(rcs_times=3, part_size=2)
    two_devices = sharding.make_mesh(sharding.MeshConfig(data=2, fsdp=1, tensor=1))
    one_device = sharding.make_mesh(sharding.MeshConfig(1, 1, 1), devices=jax.devices()[:1])
    score.score(
        setup["input"],
        tmp_path / "two.parquet",
        vam_cfg=vam_cfg,
        vam_params=vam_params,
        spec=spec,
        batch_size=2,
        mesh=two_devices,
    )
    score.score(
        setup["input"],
        tmp_path / "one.parquet",
        vam_cfg=vam_cfg,
        vam_params=vam_params,
        spec=spec,
        batch_size=3,
        mesh=one_device,
    )
    two = score_output.read_table(tmp_path / "two.parquet").to_pydict()
    one = score_output.read_table(tmp_path / "one.parquet").to_pydict()
    assert list(two) == ["context_id", "candidate_id", "candidate_kind", "rcs_score"]
    assert two["context_id"] == one["context_id"] == list(np.repeat(np.arange(100, 100 + C), N))
    assert two["candidate_id"] == one["candidate_id"] and two["candidate_kind"] == one["candidate_kind"]
    assert set(two["candidate_kind"]) == {"logged", "sampled", "perturbed"}
    np.testing.assert_allclose(two["rcs_score"], one["rcs_score"], rtol=BATCH_RTOL, atol=0)  # batch 2 vs 3
    assert np.ptp(np.asarray(two["rcs_score"]).reshape(C, N), axis=1).min() > 1e-5
    # the plot helper draws the table
    png = plots.plot_scores(two, tmp_path / "scores.png", max_contexts=3)
    assert png.read_bytes()[:8] == b"\x89PNG\r\n\x1a\n" and png.stat().st_size > 2000


@pytest.mark.slow  # compiles the scorer for batch 1 (~40-90 s on 2 shared CPU cores)
def test_batch_size_changes_scores_only_by_rounding(setup, tmp_path):
    """Batch sizes 1 and 3 (C=5: the last batch of 3 is padded) on one device give the same
    table up to float32 reassociation in the batched matmuls (docs/scoring.md)."""
    vam_cfg, vam_params = setup["vam"]
    spec = score.ScoreSpec(rcs_times=3, part_size=2)
    one_device = sharding.make_mesh(sharding.MeshConfig(1, 1, 1), devices=jax.devices()[:1])
    tables = {}
    for bs in (1, 3):
        out = tmp_path / f"bs{bs}.parquet"
        score.score(
            setup["input"], out, vam_cfg=vam_cfg, vam_params=vam_params, spec=spec, batch_size=bs, mesh=one_device
        )
        tables[bs] = score_output.read_table(out).to_pydict()
    assert tables[1]["context_id"] == tables[3]["context_id"] and tables[1]["candidate_id"] == tables[3]["candidate_id"]
    np.testing.assert_allclose(tables[3]["rcs_score"], tables[1]["rcs_score"], rtol=BATCH_RTOL, atol=0)


def test_every_random_draw_is_the_same_for_every_context_in_any_batch(setup):
    """RCS times and noises, the future noise of the action-only cache and the ACVS rollout
    noise are keyed by the run's seed alone: a context sees the same draws whatever batch,
    place in it or padding it is scored with."""
    vam_cfg = setup["vam"][0]
    key = jax.random.key(0)
    latents = jnp.asarray(setup["batch"]["context_latents"], jnp.float32)
    alone, batched = rcs.future_noise(vam_cfg, key, latents[3:4]), rcs.future_noise(vam_cfg, key, latents)
    assert all(np.array_equal(np.asarray(batched[i]), np.asarray(alone[0])) for i in range(C))
    assert rcs.rcs_noise(vam_cfg, key, 3).shape == (3, vam_cfg.action.horizon, vam_cfg.action.action_dim)
    acvs_cfg = configs.ACVSConfig.tiny()
    z3, r3 = acvs_inference.rollout_noise(acvs_cfg, key, latents[3])
    z0, r0 = acvs_inference.rollout_noise(acvs_cfg, key, latents[0])
    assert np.array_equal(np.asarray(z3), np.asarray(z0)) and np.array_equal(np.asarray(r3), np.asarray(r0))


@pytest.mark.slow
def test_cli_with_acvs_writes_rcs_and_rollout_values(tmp_path):
    """`tau0 score` from real training checkpoints (VAM and ACVS), on the 2-device mesh."""
    vam_cfg, vam_params = write_checkpoint("experiments/vam_tiny.py", tmp_path / "vam_run", 20)
    acvs_cfg, acvs_params = write_checkpoint("experiments/acvs_tiny.py", tmp_path / "acvs_run", 21)
    b = random_input(vam_cfg, 0)
    path = score_input.write_input(tmp_path / "input.npz", b)
    out = tmp_path / "acvs.parquet"
    assert (
        cli.main(
            [
                "score",
                "--checkpoint",
                str(tmp_path / "vam_run"),
                "--input",
                str(path),
                "--output",
                str(out),
                "--acvs",
                str(tmp_path / "acvs_run"),
                "--part-size",
                "2",
                "--batch-size",
                "2",
                "--rcs-times",
                "3",
                "--acvs-steps",
                "2",
                "--no-progress",
            ]
        )
        == 0
    )
    got = score_output.read_table(out).to_pydict()
    assert list(got) == ["context_id", "candidate_id", "candidate_kind", "rcs_score", "acvs_value"]
    # the table holds RCS and ACVS values of the candidates, computed directly on the whole input
    ctx = Context(
        *(
            jnp.asarray(b[k], jnp.float32)
            for k in ("context_latents", "text", "state", "state_mask", "view_mask", "action_mask")
        )
    )
    cands = jnp.asarray(b["candidates"], jnp.float32)
    want = rcs.rcs_scores(VAM(vam_cfg, vam_params), ctx, cands, K=3, rng=jax.random.key(0))
    np.testing.assert_allclose(np.asarray(got["rcs_score"]).reshape(C, N), np.asarray(want), atol=1e-6, rtol=0)
    _, _, values = ttc.rollout_values(
        ACVS(acvs_cfg, acvs_params), ctx, cands, jax.random.fold_in(jax.random.key(0), 1), vam_cfg=vam_cfg, num_steps=2
    )
    got_values = np.asarray(got["acvs_value"]).reshape(C, N)
    np.testing.assert_allclose(got_values, np.asarray(values), atol=1e-6, rtol=0)
    assert np.ptp(got_values, axis=1).min() > 1e-6  # the value depends on the candidate


def test_interrupted_and_restarted_writes_each_candidate_once(setup, tmp_path):
    vam_cfg, vam_params = setup["vam"]
    spec = score.ScoreSpec(rcs_times=3, part_size=2)  # batch 2 on 2 devices: the program compiled above
    out = tmp_path / "out.parquet"
    first = score.score(
        setup["input"], out, vam_cfg=vam_cfg, vam_params=vam_params, spec=spec, batch_size=2, max_parts=1
    )  # interrupted after one part
    assert first == {"parts": 3, "written": 1, "skipped": 0, "rows": 2 * N}
    (out / ".part-00001.parquet.tmp-0").write_bytes(b"half a part from a killed run")
    second = score.score(setup["input"], out, vam_cfg=vam_cfg, vam_params=vam_params, spec=spec, batch_size=2)
    assert second == {"parts": 3, "written": 2, "skipped": 1, "rows": (C - 2) * N}
    table = score_output.read_table(out).to_pydict()
    pairs = list(zip(table["context_id"], table["candidate_id"], strict=True))
    assert len(pairs) == len(set(pairs)) == C * N
    full = tmp_path / "full.parquet"
    score.score(setup["input"], full, vam_cfg=vam_cfg, vam_params=vam_params, spec=spec, batch_size=2)
    np.testing.assert_allclose(table["rcs_score"], score_output.read_table(full).to_pydict()["rcs_score"], atol=1e-6)
    third = score.score(setup["input"], out, vam_cfg=vam_cfg, vam_params=vam_params, spec=spec)
    assert third["written"] == 0 and third["skipped"] == 3
    with pytest.raises(ValueError, match=r"changed \(old, new\): \{'rcs_times': \(3, 2\)\}"):
        score.score(
            setup["input"], out, vam_cfg=vam_cfg, vam_params=vam_params, spec=dataclasses.replace(spec, rcs_times=2)
        )
    # other params (another checkpoint) or a rewritten input: named, and --overwrite starts a new table
    other = jax.tree.map(lambda x: x * 1.001, vam_params)
    with pytest.raises(ValueError, match=r"changed \(old, new\): \{'vam_params': \('[0-9a-f]{16}', '[0-9a-f]{16}'\)\}"):
        score.score(setup["input"], out, vam_cfg=vam_cfg, vam_params=other, spec=spec)
    os.utime(setup["input"], ns=(0, 0))
    with pytest.raises(ValueError, match="'input_mtime_ns'"):
        score.score(setup["input"], out, vam_cfg=vam_cfg, vam_params=vam_params, spec=spec)
    fresh = score.score(setup["input"], out, vam_cfg=vam_cfg, vam_params=other, spec=spec, batch_size=2, overwrite=True)
    assert fresh["written"] == 3 and fresh["skipped"] == 0
    assert len(score_output.read_table(out).to_pydict()["context_id"]) == C * N


@pytest.mark.slow
def test_build_input_from_shards(tmp_path):
    synthetic.tiny_shard_set(tmp_path / "shards", n_robot=1, n_failure=0, n_umi=0, n_ego=0)
    exp = load_experiment("experiments/vam_tiny.py", [f"model.action.horizon={H}"])
    vam_cfg = exp.model
    assert isinstance(vam_cfg, configs.VAMConfig) and exp.data is not None
    vam_params = nonzero_params(jax.jit(vam.init_params, static_argnums=0)(vam_cfg, jax.random.key(0)), 1)
    geometry = WindowGeometry(
        memory_frames=vam_cfg.n_context - 1,
        future_frames=vam_cfg.future_frames,
        action_horizon=H,
        control_steps_per_frame=1.5,
    )  # 30 Hz control, 20 fps video
    loader_cfg = dataclasses.replace(
        exp.data, shard_dirs=(str(tmp_path / "shards"),), weights=(1.0, 0, 0, 0), geometry=geometry
    )
    path = score_shards.build_input_from_shards(
        tmp_path / "built.array_record",
        loader_cfg,
        vam_cfg=vam_cfg,
        vam_params=vam_params,
        num_contexts=2,
        num_sampled=1,
        num_perturbed=2,
        perturb_scale=0.5,
        num_steps=2,
    )
    inp = score_input.ScoreInput(path)
    got = inp.read(0, 2)
    np.testing.assert_array_equal(got["candidate_kind"], [[0, 1, 2, 2]] * 2)
    logged = got["candidates"][:, 0]
    mask = got["action_mask"]
    assert mask.sum() > 0 and np.all(logged[mask == 0] == 0)
    noise = got["candidates"][:, 2:] - logged[:, None]
    assert np.all(noise[:, :, mask[0] == 0] == 0) and 0.3 < noise[:, :, mask[0] > 0].std() < 0.7
    assert np.abs(got["candidates"][:, 1] - logged).max() > 1e-3  # the VAM sample is not the log
    assert got["context_latents"].shape[1:] == (vam_cfg.n_context, 4, 8, vam_cfg.video.in_channels)


def test_contexts_may_carry_acvs_memory_that_vam_does_not_read(setup, tiny_acvs, tmp_path):
    """With VAM on the current latent and ACVS on its memory, one input holds ACVS's
    frames; VAM's scores equal those of an input holding VAM's frames only."""
    vam_cfg, vam_params = setup["vam"]
    acvs_cfg, acvs_params = tiny_acvs
    long_acvs = dataclasses.replace(acvs_cfg, memory_frames=vam_cfg.n_context)  # one frame more than VAM
    batch = setup["batch"]
    older = np.random.default_rng(5).standard_normal(batch["context_latents"][:, :1].shape)
    longer = dict(batch, context_latents=np.concatenate([older, batch["context_latents"]], axis=1))
    path = score_input.write_input(tmp_path / "long.npz", longer)
    spec = score.ScoreSpec(rcs_times=2, part_size=8, acvs_num_steps=2)
    score.score(setup["input"], tmp_path / "short", vam_cfg=vam_cfg, vam_params=vam_params, spec=spec, batch_size=5)
    score.score(
        path,
        tmp_path / "long",
        vam_cfg=vam_cfg,
        vam_params=vam_params,
        acvs_cfg=long_acvs,
        acvs_params=acvs_params,
        spec=spec,
        batch_size=5,
    )
    short, long = (score_output.read_table(tmp_path / n).to_pydict() for n in ("short", "long"))
    np.testing.assert_array_equal(short["rcs_score"], long["rcs_score"])
    assert np.all(np.isfinite(long["acvs_value"]))
    with pytest.raises(ValueError, match="ACVS n_context=3: at least 3 context frames"):
        score.score(
            setup["input"],
            tmp_path / "x",
            vam_cfg=vam_cfg,
            vam_params=vam_params,
            acvs_cfg=long_acvs,
            acvs_params=acvs_params,
            spec=spec,
        )


# ----------------------------------------------------------------------------------------
# rcs_times (K's new name), the RCS weighting, and outcomes -> rank correlation. Every run
# below uses batch 2 on the default (2-device) mesh with rcs_times=3: the program compiled
# above (the "x0" weighting compiles once more).
# ----------------------------------------------------------------------------------------


def test_the_K_alias_warns_and_gives_the_same_table(setup, tmp_path):
    vam_cfg, vam_params = setup["vam"]
    with pytest.warns(DeprecationWarning, match=r"ScoreSpec\(K=\.\.\.\) is deprecated: use ScoreSpec\(rcs_times"):
        old = score.ScoreSpec(K=3, part_size=2)
    new = score.ScoreSpec(rcs_times=3, part_size=2)
    assert old == new and old.to_json() == new.to_json() and "K" not in new.to_json()
    for name, spec in (("old", old), ("new", new)):
        score.score(setup["input"], tmp_path / name, vam_cfg=vam_cfg, vam_params=vam_params, spec=spec, batch_size=2)
    assert score_output.read_table(tmp_path / "old").equals(score_output.read_table(tmp_path / "new"))
    with pytest.raises(ValueError, match="K=3 and rcs_times=5 disagree"), pytest.warns(DeprecationWarning):
        score.ScoreSpec(K=3, rcs_times=5)
    with pytest.raises(ValueError, match="RCS weighting 'u2' is not one of"):
        score.ScoreSpec(weighting="u2")  # pyright: ignore[reportArgumentType]
    with pytest.raises(ValueError, match="RCS contrast 'pmi' is not one of"):
        score.ScoreSpec(contrast="pmi")  # pyright: ignore[reportArgumentType]
    # the score's VAM trained no state-free field (state_dropout 0): contrast "state" is refused
    with pytest.raises(ValueError, match=r"contrast 'state' needs.*VAMConfig.state_dropout = 0"):
        score.score(
            setup["input"],
            tmp_path / "contrast",
            vam_cfg=vam_cfg,
            vam_params=vam_params,
            spec=score.ScoreSpec(rcs_times=3, part_size=2, contrast="state"),
            batch_size=2,
        )


def test_the_cli_K_alias_resolves_to_rcs_times(capsys):
    p = argparse.ArgumentParser()
    score_command.add_arguments(p)
    base = ["--checkpoint", "c", "--input", "i", "--output", "o"]
    resolve = lambda *argv: score_command.SURFACE.resolve(p.parse_args([*base, *argv]), "tau0 score")
    assert resolve().rcs_times == 4
    assert resolve("--set", "rcs_times=6").rcs_times == 6
    assert "deprecated" not in capsys.readouterr().err
    assert resolve("--K", "6").rcs_times == 6
    assert capsys.readouterr().err.startswith(
        "tau0 score: --K is deprecated, use --set rcs_times=6 (--K goes in the next release)\n"
    )
    with pytest.raises(ConfigError, match=r"--K 6 and --set rcs_times=5 disagree \(--K is the old name of rcs_times"):
        resolve("--K", "6", "--set", "rcs_times=5")
    assert resolve("--K", "6", "--set", "rcs_times=6").rcs_times == 6  # agreeing: fine
    assert resolve().rcs_weighting == "velocity"
    assert resolve("--rcs-weighting", "x0").rcs_weighting == "x0"
    assert score.ScoreSpec.of(resolve("--set", "rcs_grid=iid", "--set", "rcs_weighting=x0")) == score.ScoreSpec(
        grid="iid", weighting="x0"
    )
    assert score.ScoreSpec.of(resolve("--set", "rcs_contrast=state")) == score.ScoreSpec(contrast="state")
    assert score.ScoreSpec.of(resolve("--set", "rcs_scale=relative")) == score.ScoreSpec(scale="relative")


def test_a_record_of_the_old_release_resumes(setup, tmp_path):
    """A table begun by the release that named rcs_times "K" and had no weighting resumes
    with the same settings; other settings are named in the new names."""
    vam_cfg, vam_params = setup["vam"]
    spec = score.ScoreSpec(rcs_times=3, part_size=2)
    out = tmp_path / "old.parquet"
    run = lambda spec, **kw: score.score(
        setup["input"], out, vam_cfg=vam_cfg, vam_params=vam_params, spec=spec, batch_size=2, **kw
    )
    assert run(spec, max_parts=1)["written"] == 1
    record = json.loads((out / score_output.META_FILE).read_text())
    assert record["rcs_times"] == 3 and record["weighting"] == "velocity"
    record["K"] = record.pop("rcs_times")  # what the old release wrote
    del record["weighting"]
    (out / score_output.META_FILE).write_text(json.dumps(record, indent=1))
    with pytest.raises(ValueError, match=r"changed \(old, new\): \{'rcs_times': \(3, 2\)\}"):
        run(dataclasses.replace(spec, rcs_times=2))
    with pytest.raises(ValueError, match=r"changed \(old, new\): \{'weighting': \('velocity', 'x0'\)\}"):
        run(dataclasses.replace(spec, weighting="x0"))
    assert run(spec) == {"parts": 3, "written": 2, "skipped": 1, "rows": (C - 2) * N}
    paper = {"weighting": "velocity", "contrast": "none", "scale": "absolute"}
    assert score.upgrade_record({"K": 3}) == {"rcs_times": 3, **paper}
    assert score.upgrade_record({"rcs_times": 3, "weighting": "x0"}) == {"rcs_times": 3, **paper, "weighting": "x0"}


def _tables_by(setup, tmp_path, field: str, values: tuple[str, str]) -> dict[str, np.ndarray]:
    """The rcs_score table [C, N] of a `tau0 score` run per value of ScoreSpec field `field`, each
    run's record checked to carry it."""
    vam_cfg, vam_params = setup["vam"]
    tables = {}
    for v in values:
        spec = dataclasses.replace(score.ScoreSpec(rcs_times=3, part_size=2), **{field: v})
        score.score(setup["input"], tmp_path / v, vam_cfg=vam_cfg, vam_params=vam_params, spec=spec, batch_size=2)
        assert json.loads((tmp_path / v / score_output.META_FILE).read_text())[field] == v
        tables[v] = np.asarray(score_output.read_table(tmp_path / v)["rcs_score"]).reshape(C, N)
    return tables


def test_the_x0_weighting_gives_other_scores_and_is_recorded(setup, tmp_path):
    tables = _tables_by(setup, tmp_path, "weighting", ("velocity", "x0"))
    # the same K errors, weighted by u² ≤ 1 instead of 1: smaller in magnitude, and another column
    assert np.all(np.abs(tables["x0"]) < np.abs(tables["velocity"]))
    assert not np.allclose(tables["x0"], tables["velocity"], rtol=1e-3)


def test_the_relative_scale_divides_by_the_chunks_energy_and_is_recorded(setup, tmp_path):
    tables = _tables_by(setup, tmp_path, "scale", ("absolute", "relative"))
    c, m = setup["batch"]["candidates"].astype(np.float64), setup["batch"]["action_mask"][:, None]
    energy = (c**2 * m).sum(axis=(2, 3)) / m.sum(axis=(2, 3))
    np.testing.assert_allclose(tables["relative"], tables["absolute"] / energy, rtol=1e-5)
    with pytest.raises(ValueError, match="RCS scale 'rel' is not one of"):
        score.ScoreSpec(scale="rel")  # pyright: ignore[reportArgumentType]


def _with_outcome(batch: dict) -> dict:
    """setup's batch with outcomes: ties within contexts, and context 103's all equal."""
    outcome = np.array([[0.0, 1.0, 2.0], [5.0, 5.0, 1.0], [2.0, 0.5, 0.25], [3.0, 3.0, 3.0], [1.0, 0.0, 1.0]])
    return dict(batch, outcome=outcome)


def test_outcomes_give_an_outcome_column_and_the_rank_correlation(setup, tmp_path, capsys):
    vam_cfg, vam_params = setup["vam"]
    batch = _with_outcome(setup["batch"])
    path = score_input.write_input(tmp_path / "outcome.array_record", batch)
    for p in (path, score_input.write_input(tmp_path / "outcome.npz", batch)):
        inp = score_input.ScoreInput(p)
        assert inp.has_outcome and inp.read(0, C)["outcome"].dtype == np.float64
        np.testing.assert_array_equal(inp.read(0, C)["outcome"], batch["outcome"])
        inp.close()
    plain = score_input.ScoreInput(setup["input"])
    assert not plain.has_outcome and "outcome" not in plain.read(0, 1)
    plain.close()
    out = tmp_path / "out.parquet"
    spec = score.ScoreSpec(rcs_times=3, part_size=2)
    run = lambda **kw: score.score(path, out, vam_cfg=vam_cfg, vam_params=vam_params, spec=spec, batch_size=2, **kw)
    first = run(max_parts=1)
    assert first["rank_correlation"]["contexts"] == 2  # over the table written so far
    resumed = run()
    assert resumed["skipped"] == 1 and resumed["rank_correlation"]["contexts"] == C  # a resumed run: every part
    table = score_output.read_table(out)
    assert table.column_names == ["context_id", "candidate_id", "candidate_kind", "rcs_score", "outcome"]
    np.testing.assert_array_equal(np.asarray(table["outcome"]).reshape(C, N), batch["outcome"])
    report = json.loads((out / score_output.RANK_FILE).read_text())
    assert report == resumed["rank_correlation"]
    # by hand, from the table: the contexts whose outcomes differ (all but 103)
    s, o = np.asarray(table["rcs_score"]).reshape(C, N), batch["outcome"]
    keep = [i for i in range(C) if len(set(o[i])) > 1]
    assert keep == [0, 1, 2, 4]
    rcs_report = report["columns"]["rcs_score"]
    assert rcs_report["spearman"] == pytest.approx(np.mean([stats.spearman(s[i], o[i]) for i in keep]), abs=1e-12)
    top1 = np.mean([stats.top1_agreement(s[i], o[i]).agreement for i in keep])
    assert rcs_report["top1"] == pytest.approx(top1, abs=1e-12)
    assert (rcs_report["contexts"], rcs_report["chance"], report["distinct_outcome_contexts"]) == (4, 1 / N, 4)
    assert list(report["columns"]) == ["rcs_score"]  # no ACVS, no acvs_value column
    # the command prints it
    score_command._print_rank_correlation(report, out / score_output.RANK_FILE)
    printed = capsys.readouterr().out
    assert (
        "over 4 of 5 contexts whose outcomes differ" in printed
        and f"rcs_score: Spearman {rcs_report['spearman']:.3f}" in printed
    )


def test_rank_correlation_of_hand_made_tables():
    """Outcome a monotone function of the score: Spearman 1 and top-1 1. Scores that all tie
    count as ρ = 0; contexts whose outcomes all tie do not count; score ties split the pick."""
    score = np.array([[-3.0, -1.0, -2.0, -0.5], [0.1, 0.4, 0.3, 0.2]])
    table = lambda s, o: pa.table(
        {
            "context_id": np.repeat(np.arange(len(s)), s.shape[1]),
            "candidate_id": np.tile(np.arange(s.shape[1]), len(s)),
            "rcs_score": s.reshape(-1),
            "acvs_value": -s.reshape(-1),  # the reverse order
            "outcome": o.reshape(-1),
        }
    )
    r = score_output.rank_correlation(table(score, np.exp(2 * score) + 1))
    assert r["columns"]["rcs_score"] == {
        "spearman": 1.0,
        "contexts": 2,
        "top1": 1.0,
        "chance": 0.25,
        "top1_chance": 0.25,
        "constant_score_contexts": 0,
        "non_finite_contexts": 0,
    }
    assert r["columns"]["acvs_value"]["spearman"] == pytest.approx(-1.0) and r["columns"]["acvs_value"]["top1"] == 0
    flat = np.array([[1.0, 1.0, 1.0, 1.0], [0.1, 0.4, 0.4, 0.2], [0.0, 1.0, 2.0, 3.0]])
    outcome = np.array([[0.0, 1.0, 2.0, 3.0], [0.0, 2.0, 1.0, 0.0], [7.0, 7.0, 7.0, 7.0]])
    r = score_output.rank_correlation(table(flat, outcome))["columns"]["rcs_score"]
    assert r["contexts"] == 2 and r["constant_score_contexts"] == 1  # context 2's outcomes tie: left out
    assert r["spearman"] == pytest.approx((0.0 + stats.spearman(flat[1], outcome[1])) / 2)
    assert r["top1"] == pytest.approx((0.25 + 0.5) / 2)  # a 4-way and a 2-way score tie
    none = score_output.rank_correlation(table(flat[2:], outcome[2:]))
    assert none["distinct_outcome_contexts"] == 0 and none["columns"]["rcs_score"]["spearman"] is None
    assert math.isclose(none["columns"]["rcs_score"]["chance"], 0.25)


def test_a_nan_outcome_is_refused_naming_the_context(setup, tmp_path):
    batch = _with_outcome(setup["batch"])
    batch["outcome"] = batch["outcome"].copy()
    batch["outcome"][2, 1] = np.nan
    for name in ("nan.array_record", "nan.npz"):
        path = score_input.write_input(tmp_path / name, batch)
        inp = score_input.ScoreInput(path)
        with pytest.raises(ValueError, match=r"outcome of context_id \[102\] holds NaN or inf values"):
            inp.read(0, C)
        inp.close()
        with pytest.raises(ValueError, match=r"outcome of context_id \[102\] holds NaN"):
            score.score(path, tmp_path / f"{name}.parquet", vam_cfg=setup["vam"][0], vam_params=setup["vam"][1])
    with pytest.raises(ValueError, match=r"outcome must be \[C, N\] = \(5, 3\), got \(5, 2\)"):
        score_input.write_input(tmp_path / "x.npz", dict(batch, outcome=batch["outcome"][:, :2]))
