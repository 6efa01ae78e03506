"""`tau0 score-input` end to end on the policy fixtures' tiny run and shards: the input it
builds from the shards (logged, VAM-sampled, perturbed chunks) is what `tau0 score` scores
into a table; bad settings are named before anything is loaded."""

from __future__ import annotations

import json

import numpy as np

from tau0_jax.commands import cli
from tau0_jax.inference import score_input, score_output


def test_score_input_builds_what_tau0_score_scores(vam_run, shard_dir, tmp_path, capsys):
    contexts = tmp_path / "contexts.array_record"
    build = ["score-input", "--checkpoint", vam_run, "--shards", str(shard_dir), "--output", str(contexts)]
    knobs = ["num_contexts=3", "num_sampled=1", "num_perturbed=2", "perturb_scale=0.5", "num_steps=2"]
    assert cli.main(build + [x for k in knobs for x in ("--set", k)]) == 0
    out = capsys.readouterr().out
    assert "score-input: 3 windows of" in out and "source weights [31.0, 0.0, 0.0, 13.0]" in out  # robot, failure
    assert "wrote " + str(contexts) + ": 3 contexts x 4 candidates (1 logged, 1 VAM-sampled, 2 perturbed)" in out

    inp = score_input.ScoreInput(contexts)
    got = inp.read(0, 3)
    inp.close()
    np.testing.assert_array_equal(got["candidate_kind"], [[0, 1, 2, 2]] * 3)
    assert got["context_latents"].shape == (3, 2, 4, 8, 8)  # VAM context 2; 2 views of 4x4 pixel-pool:8 latents
    mask, logged = got["action_mask"], got["candidates"][:, 0]
    assert mask.sum() > 0 and np.all(logged[mask == 0] == 0)
    noise = got["candidates"][:, 2:] - logged[:, None]
    assert np.all(noise[np.broadcast_to(mask[:, None], noise.shape) == 0] == 0) and noise.std() > 0.1
    assert np.abs(got["candidates"][:, 1] - logged).max() > 1e-3  # the VAM proposal is not the log

    table = tmp_path / "scores.parquet"
    score = ["score", "--checkpoint", vam_run, "--input", str(contexts), "--output", str(table)]
    assert cli.main(score + ["--rcs-times", "2", "--batch-size", "2", "--part-size", "2", "--no-progress"]) == 0
    capsys.readouterr()
    # the deprecated --K still works (the same settings: the table resumes, nothing to write) and says so
    assert cli.main(score + ["--K", "2", "--batch-size", "2", "--part-size", "2", "--no-progress"]) == 0
    resumed = capsys.readouterr()
    assert resumed.err.count("--K is deprecated, use --set rcs_times=2") == 1
    assert 'score: {"parts": 2, "written": 0, "skipped": 2, "rows": 0}' in resumed.out
    rows = score_output.read_table(table).to_pydict()
    assert len(rows["rcs_score"]) == 3 * 4 and np.all(np.isfinite(rows["rcs_score"]))
    assert rows["candidate_kind"][:4] == ["logged", "sampled", "perturbed", "perturbed"]

    # the same knobs spelled --set: printed before the run, recorded with the table
    other = tmp_path / "scores-set.parquet"
    sets = ["rcs_times=3", "rcs_weighting=x0", "batch_size=2", "part_size=3", "progress=false"]
    score_set = ["score", "--checkpoint", vam_run, "--input", str(contexts), "--output", str(other)]
    assert cli.main(score_set + [x for k in sets for x in ("--set", k)]) == 0
    printed = capsys.readouterr()
    assert "tau0 score: config ScoreConfig, the fields set" in printed.err and "deprecated" not in printed.err
    assert all(f"  {k.split('=')[0]}=" in printed.err for k in sets)
    assert 'score: {"parts": 1, "written": 1, "skipped": 0, "rows": 12}' in printed.out
    record = json.loads((other / score_output.META_FILE).read_text())
    assert (record["rcs_times"], record["weighting"], record["part_size"]) == (3, "x0", 3)

    # more windows than the shards hold: named, nothing written
    assert cli.main(build[:-1] + [str(tmp_path / "x.npz"), "--set", "num_contexts=100000"]) == 2
    assert "windows 0 .. 99999 asked for, but the sample stream" in capsys.readouterr().err
    assert not (tmp_path / "x.npz").exists()


def test_score_input_names_a_bad_setting(tmp_path, capsys):
    base = ["score-input", "--checkpoint", "x", "--shards", "y", "--output", str(tmp_path / "z.npz")]
    assert cli.main(base + ["--set", "num_context=3"]) == 2
    assert "unknown config key 'num_context': ScoreInputConfig has no field" in capsys.readouterr().err
    assert cli.main(base + ["--set", "num_sampled=-1"]) == 2
    assert "ScoreInputConfig.num_sampled must be >= 0, got -1" in capsys.readouterr().err
