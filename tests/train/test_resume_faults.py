"""A resumed run never loses the run: each fault is planted in a finished run and the real CLI
(`tau0 train` in a subprocess) is run on it. A refused resume leaves `checkpoints/` as it was
(listing and file hashes); an allowed one is bit-exact with an uninterrupted run; errors name
the file or parameter at fault.

Every test copies one finished 6-step MLP run (checkpoints 2, 4, 6) instead of training again;
the uninterrupted reference is one 8-step run.
"""

import hashlib
import json
import os
import shutil

import jax
import numpy as np
import pytest
from train_helpers import REPO, read_jsonl, subprocess_env, tau0, write_tiny_shards

from tau0_jax.configs import ConfigError, to_dict
from tau0_jax.train.checkpoint import Checkpointer, CheckpointError
from tau0_jax.train.metrics import MetricsFileError, drop_rows_after

EXPERIMENT = os.path.join(REPO, "experiments", "mlp_tiny.py")
STEPS, MORE = 6, 8


def train_args(run_dir, steps: int, *extra: str) -> list[str]:
    sets = [
        f"train.run_dir={run_dir}",
        f"train.steps={steps}",
        "train.checkpoint_every=2",
        "train.log_every=1",
        "train.tensorboard=false",
        "train.progress_bar=false",
        "optimizer.schedule=constant",
    ]
    return ["train", "--config", EXPERIMENT, *[a for s in sets for a in ("--set", s)], *extra]


def run_cli(args: list[str], timeout: int = 120) -> tuple[int, str]:
    p = tau0(args, env=subprocess_env(1, JAX_DEFAULT_MATMUL_PRECISION="highest"))
    out, _ = p.communicate(timeout=timeout)
    return p.returncode, out


def snapshot(directory) -> dict[str, str]:
    """Relative path -> sha256 of every file under `directory` (its listing and contents)."""
    return {
        os.path.relpath(os.path.join(root, f), directory): hashlib.sha256(
            open(os.path.join(root, f), "rb").read()
        ).hexdigest()
        for root, _, files in os.walk(directory)
        for f in files
    }


def losses(run_dir) -> dict[int, float]:
    return {s: r["loss"] for s, r in read_jsonl(str(run_dir / "metrics.jsonl")).items()}


@pytest.fixture(scope="module")
def finished(tmp_path_factory):
    """(run dir of a finished 6-step run, its output)."""
    run = tmp_path_factory.mktemp("finished") / "run"
    rc, out = run_cli(train_args(run, STEPS))
    assert rc == 0, out
    assert sorted(os.listdir(run / "checkpoints")) == ["2", "4", "6"], out
    return run, out


@pytest.fixture(scope="module")
def reference(tmp_path_factory) -> dict[int, float]:
    """Losses of an uninterrupted 8-step run."""
    run = tmp_path_factory.mktemp("reference") / "run"
    rc, out = run_cli(train_args(run, MORE))
    assert rc == 0, out
    return losses(run)


def copy_of(finished, tmp_path):
    run = tmp_path / "run"
    shutil.copytree(finished[0], run)
    return run


def test_the_first_step_says_it_compiles(finished):
    out = finished[1]
    start, compiling, compiled = (
        out.index("step 0/6"),
        out.index("compiling the train step..."),
        out.index("compiled the train step in "),
    )
    assert start < compiling < compiled < out.index("step 1:"), out


def test_a_changed_parameter_shape_is_refused_even_when_config_changes_are_allowed(finished, reference, tmp_path):
    run = copy_of(finished, tmp_path)
    before = snapshot(run / "checkpoints")
    for flags in ([], ["--allow-config-change"]):
        rc, out = run_cli(train_args(run, MORE, "--set", "model.hidden=64", *flags))
        assert rc == 2, out
        assert f"ConfigError: {run / 'checkpoints' / '6'} holds arrays of other shapes" in out, out
        assert "w1: (16, 32) in the checkpoint, (16, 64) now" in out and "b1: (32,) in the checkpoint, (64,) now" in out
        assert "not even with --allow-config-change" in out
        assert snapshot(run / "checkpoints") == before and not (run / "corrupt_checkpoints").exists()
    rc, out = run_cli(train_args(run, MORE))  # without the change: resumes, bit-exact
    assert rc == 0 and f"resumed from {run / 'checkpoints'}/6" in out, out
    assert losses(run) == reference


def test_a_run_whose_checkpoints_were_all_moved_aside_is_not_restarted_silently(finished, reference, tmp_path):
    run = copy_of(finished, tmp_path)
    for f in (run / "checkpoints").rglob("manifest.ocdbt"):  # no step restores
        f.unlink()
    rc, out = run_cli(train_args(run, MORE))
    assert rc == 2 and "CheckpointError: no intact checkpoint" in out, out
    aside = run / "corrupt_checkpoints"
    assert os.listdir(run / "checkpoints") == [] and sorted(p.split("-")[0] for p in os.listdir(aside)) == [
        "2",
        "4",
        "6",
    ]
    kept, metrics = snapshot(run), (run / "metrics.jsonl").read_bytes()

    rc, out = run_cli(train_args(run, MORE))
    assert rc == 2, out
    assert f"CheckpointError: {run / 'checkpoints'} has no checkpoint left, and {aside} holds" in out, out
    assert "--set train.restart_from_scratch=true" in out
    assert snapshot(run) == kept and (run / "metrics.jsonl").read_bytes() == metrics

    rc, out = run_cli(train_args(run, MORE, "--set", "train.restart_from_scratch=true"))
    assert rc == 0 and "starting again from step 0 (train.restart_from_scratch)" in out, out
    assert losses(run) == reference
    assert snapshot(aside) == {k[len("corrupt_checkpoints/") :]: v for k, v in kept.items() if k.startswith("corrupt")}


def test_a_loader_state_that_does_not_apply_is_moved_aside_and_the_previous_step_resumes(finished, reference, tmp_path):
    run = copy_of(finished, tmp_path)
    ckpts = run / "checkpoints"
    bad = ckpts / "6" / "data" / "process_0-of-1.json"
    bad.write_text('{"dict": {}}')  # parses, but is no synthetic source's state
    rc, out = run_cli(train_args(run, MORE))
    assert rc == 0, out
    assert f"checkpoint {ckpts / '6'} does not restore (its loader state {bad} does not apply" in out, out
    assert f"resumed from {ckpts}/4" in out
    (moved,) = os.listdir(run / "corrupt_checkpoints")
    assert moved.startswith("6-")
    assert losses(run) == reference


def test_when_no_loader_state_applies_nothing_is_moved(finished, tmp_path):
    """The data source and every checkpoint disagree: a data change, not corruption (in-process)."""
    from tau0_jax.train.experiment import load_experiment
    from tau0_jax.train.loop import train

    run = copy_of(finished, tmp_path)
    for step in ("2", "4", "6"):
        (run / "checkpoints" / step / "data" / "process_0-of-1.json").write_text('{"dict": {"next_batch": -1}}')
    before = snapshot(run / "checkpoints")
    cfg = load_experiment(EXPERIMENT, train_args(run, MORE)[4::2])
    with pytest.raises(CheckpointError, match=r"Steps \[6, 4, 2\] stay in .*: their loader states do not apply"):
        train(cfg)
    assert snapshot(run / "checkpoints") == before and not (run / "corrupt_checkpoints").exists()


def test_a_metrics_file_cut_in_its_last_line_resumes(finished, reference, tmp_path):
    run = copy_of(finished, tmp_path)
    metrics = run / "metrics.jsonl"
    cut = metrics.read_bytes()[:-40]
    metrics.write_bytes(cut)
    shutil.rmtree(run / "checkpoints" / "6")  # a crash right after step 6's row began
    rc, out = run_cli(train_args(run, MORE))
    assert rc == 0, out
    partial = len(cut.rsplit(b"\n", 1)[1])
    assert f"{metrics}: dropped its last line, {partial} bytes cut short by a crash" in out, out
    assert [json.loads(line)["step"] for line in metrics.read_text().splitlines()] == list(range(1, MORE + 1))
    assert losses(run) == reference


def test_a_bad_line_in_the_middle_of_metrics_is_an_error_naming_it(tmp_path):
    path = tmp_path / "metrics.jsonl"
    path.write_text('{"step": 1, "loss": 0.5}\n{"step": 2, "loss"\n{"step": 3, "loss": 0.4}\n')
    before = path.read_bytes()
    with pytest.raises(MetricsFileError, match=rf"{path}: line 2 is not a logged row \(not JSON"):
        drop_rows_after(str(path), 1, log=lambda _: None)
    assert path.read_bytes() == before


def _vam_on_shards(shards, run):
    from tau0_jax.train.experiment import load_experiment

    overrides = [
        "data_source=loader",
        f"data.shard_dirs={shards}",
        f"train.run_dir={run}",
        "train.steps=4",
        "train.tensorboard=false",
    ]
    return load_experiment(os.path.join(REPO, "experiments", "vam_tiny.py"), overrides), overrides


def _shards_built_with(directory, encoder: str, view_sizes=None, seed: int = 0):
    from data_pipeline import pipeline, shards

    directory.mkdir(parents=True)
    shards.check_build_record(directory, pipeline.build_record(encoder, "hash", view_sizes))
    return write_tiny_shards(directory, seed=seed)


def _save_zero_checkpoint(cfg, source, stats) -> None:
    """A checkpoint of `cfg`'s abstract state filled with zeros (nothing compiled)."""
    from tau0_jax.models import sharding
    from tau0_jax.train import state as S

    abstract = S.abstract_sharded_state(cfg, S.make_tx(cfg), sharding.make_mesh(cfg.mesh))
    state = jax.tree.map(lambda a: jax.device_put(np.zeros(a.shape, a.dtype), a.sharding), abstract)
    ckpt = Checkpointer(os.path.join(cfg.train.run_dir, "checkpoints"))
    ckpt.save(state, data_state=source.get_state(), config=to_dict(cfg), stats=stats)
    ckpt.close()


def test_resuming_on_shards_rebuilt_with_another_encoder_is_refused(tmp_path):
    """The checkpoint records each shard set's build record; a rebuild with another encoder or
    view size is refused by the real CLI before anything compiles, nothing moved."""
    from tau0_jax.train.data import make_source

    shards, run = tmp_path / "shards", tmp_path / "run"
    _shards_built_with(shards, "vae-tiny:0")
    cfg, overrides = _vam_on_shards(shards, run)
    source = make_source(cfg, 0, 1)
    assert source.stats()["builds"][str(shards)]["encoder"] == "vae-tiny:0"
    _save_zero_checkpoint(cfg, source, source.stats())
    shutil.rmtree(shards)  # rebuilt in place with another encoder and view size
    _shards_built_with(shards, "vae-tiny:1", {"head": (64, 64)}, seed=1)

    before = snapshot(run / "checkpoints")
    vam = os.path.join(REPO, "experiments", "vam_tiny.py")
    rc, out = run_cli(["train", "--config", vam, *[a for o in overrides for a in ("--set", o)]])
    assert rc == 2, out
    assert f"ConfigError: resuming would train on shard sets encoded otherwise than in {run / 'checkpoints'}/0" in out
    assert f"{shards}: " in out and "'encoder': ('vae-tiny:0', 'vae-tiny:1')" in out, out
    assert "'view_sizes': ({}, {'head': [64, 64]})" in out
    assert snapshot(run / "checkpoints") == before and not (run / "corrupt_checkpoints").exists()


def test_a_checkpoint_without_build_records_resumes_and_says_so(tmp_path, capsys):
    from tau0_jax.models import sharding
    from tau0_jax.train.data import make_source
    from tau0_jax.train.loop import initial_state
    from tau0_jax.train.step import make_train_step

    shards, run = tmp_path / "shards", tmp_path / "run"
    _shards_built_with(shards, "vae-tiny:0")
    cfg, _ = _vam_on_shards(shards, run)
    source = make_source(cfg, 0, 1)
    old_stats = {k: v for k, v in source.stats().items() if k != "builds"}  # as written before build records
    _save_zero_checkpoint(cfg, source, old_stats)
    step = make_train_step(cfg, sharding.make_mesh(cfg.mesh))
    ckpt = Checkpointer(run / "checkpoints")
    initial_state(cfg, step, ckpt, make_source(cfg, 0, 1))
    ckpt.close()
    out = capsys.readouterr().out
    assert f"resume: {run / 'checkpoints'}/0 records no shard build records" in out, out
    assert f"resumed from {run / 'checkpoints'}/0" in out


def test_rebuilt_shards_resume_with_allow_config_change(tmp_path, capsys):
    from tau0_jax.models import sharding
    from tau0_jax.train.data import make_source
    from tau0_jax.train.loop import initial_state
    from tau0_jax.train.step import make_train_step

    shards, run = tmp_path / "shards", tmp_path / "run"
    _shards_built_with(shards, "vae-tiny:0")
    cfg, _ = _vam_on_shards(shards, run)
    source = make_source(cfg, 0, 1)
    _save_zero_checkpoint(cfg, source, source.stats())
    shutil.rmtree(shards)
    _shards_built_with(shards, "vae-tiny:1")
    step = make_train_step(cfg, sharding.make_mesh(cfg.mesh))
    ckpt = Checkpointer(run / "checkpoints")
    with pytest.raises(ConfigError, match="encoded otherwise"):
        initial_state(cfg, step, ckpt, make_source(cfg, 0, 1))
    initial_state(cfg, step, ckpt, make_source(cfg, 0, 1), allow_config_change=True)
    ckpt.close()
    out = capsys.readouterr().out
    assert f"resume: shard set {shards} was rebuilt since {run / 'checkpoints'}/0" in out
