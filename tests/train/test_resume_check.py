"""A resumed run refuses config changes that would make it another run (tau0_jax.train.resume_check)."""

import dataclasses

import pytest
from train_helpers import mlp_experiment

from tau0_jax.configs import ConfigError, to_dict
from tau0_jax.train.checkpoint import CheckpointError
from tau0_jax.train.loop import train
from tau0_jax.train.resume_check import check_resume_config, config_changes


def _with(cfg, **train):
    return dataclasses.replace(cfg, train=dataclasses.replace(cfg.train, **train))


def test_changes_are_named_and_the_resumable_ones_allowed():
    base = mlp_experiment(steps=10, global_batch=8)
    allowed = _with(base, steps=20, log_every=5, checkpoint_every=7)
    logged = []
    changes = check_resume_config(to_dict(base), to_dict(allowed), log=logged.append)
    assert [c[0] for c in changes] == ["train.checkpoint_every", "train.log_every", "train.steps"]
    assert logged[2] == "resume: config train.steps changed from 10 to 20"
    breaking = dataclasses.replace(
        _with(base, global_batch=16, seed=3), optimizer=dataclasses.replace(base.optimizer, learning_rate=3e-2)
    )
    with pytest.raises(ConfigError, match=r"optimizer\.learning_rate: 0\.01 -> 0\.03; train\.global_batch: 8 -> 16"):
        check_resume_config(to_dict(base), to_dict(breaking), log=lambda _: None)
    assert len(check_resume_config(to_dict(base), to_dict(breaking), allow=True, log=lambda _: None)) == 3
    wider = dataclasses.replace(base, model=dataclasses.replace(base.model, hidden=64))
    assert config_changes(to_dict(base), to_dict(wider)) == [("model.hidden", 32, 64)]


def test_resume_refuses_a_changed_optimiser_unless_allowed(tmp_path, capsys):
    run = str(tmp_path / "run")
    first = _with(mlp_experiment(steps=2, checkpoint_every=2, log_every=1), run_dir=run, tensorboard=False)
    assert train(first)["step"] == 2
    more = _with(first, steps=3)
    changed = dataclasses.replace(more, optimizer=dataclasses.replace(more.optimizer, learning_rate=0.5))
    with pytest.raises(ConfigError, match=r"optimizer\.learning_rate: 0\.01 -> 0\.5.*--allow-config-change"):
        train(changed)
    assert train(changed, allow_config_change=True)["step"] == 3
    out = capsys.readouterr().out
    assert "resume: config optimizer.learning_rate changed from 0.01 to 0.5" in out
    assert train(_with(changed, steps=4))["step"] == 4  # more steps alone: allowed


def test_a_corrupted_latest_checkpoint_is_moved_aside_and_the_run_resumes_from_the_previous(tmp_path, capsys):
    run = tmp_path / "run"
    cfg = _with(mlp_experiment(steps=4, checkpoint_every=2, log_every=1), run_dir=str(run), tensorboard=False)
    cfg = _with(cfg, async_checkpointing=False)
    assert train(cfg)["step"] == 4
    ckpts = run / "checkpoints"
    assert sorted(int(p.name) for p in ckpts.iterdir() if p.name.isdigit()) == [2, 4]
    for f in (ckpts / "4" / "params").rglob("manifest.ocdbt"):  # the latest loses its array manifests
        f.unlink()
    assert train(_with(cfg, steps=6))["step"] == 6
    out = capsys.readouterr().out
    assert f"checkpoint {ckpts / '4'} does not restore" in out and f"resumed from {ckpts}/2" in out
    (moved,) = (run / "corrupt_checkpoints").iterdir()
    assert moved.name.startswith("4-")
    # none intact: the error names every step tried
    for step in (p for p in ckpts.iterdir() if p.name.isdigit()):
        for f in (step / "params").rglob("manifest.ocdbt"):
            f.unlink()
    with pytest.raises(CheckpointError, match=r"no intact checkpoint in .*tried: .*/6: .*/4: "):
        train(_with(cfg, steps=8))
