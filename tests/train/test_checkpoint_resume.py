"""Checkpoints: sharded round trip, exact resume after `kill -9`, init from an earlier run."""

import json
import os
import signal
import time

import jax
import numpy as np
import pytest
from train_helpers import (
    REPO,
    host,
    mesh_of,
    mlp_experiment,
    put_batch,
    read_jsonl,
    replace_train,
    subprocess_env,
    tau0,
)

from tau0_jax.configs import VAMConfig
from tau0_jax.train import state as S
from tau0_jax.train.checkpoint import Checkpointer, restore_params
from tau0_jax.train.loop import train
from tau0_jax.train.step import make_train_step

EXPERIMENT = os.path.join(REPO, "experiments", "mlp_tiny.py")


def test_sharded_round_trip_keeps_values_and_shardings(tmp_path):
    cfg = mlp_experiment()
    mesh = mesh_of(2, fsdp=2)
    step = make_train_step(cfg, mesh)
    state = S.init_state(cfg, mesh, step.tx)
    state, _ = step(state, put_batch(cfg_batch(cfg), mesh))
    ckpt = Checkpointer(tmp_path / "ckpt", keep=2)
    ckpt.save(state, data_state={"next_batch": 1}, config={"name": "t"}, stats={"robot": {"mean": [1.0]}})
    ckpt.wait()
    restored = ckpt.restore(S.abstract_sharded_state(cfg, step.tx, mesh))
    ckpt.close()
    assert restored.step == 1 and restored.data_state == {"next_batch": 1}
    assert restored.stats == {"robot": {"mean": [1.0]}} and restored.config == {"name": "t"}
    jax.tree.map(np.testing.assert_array_equal, host(restored.state), host(state))
    jax.tree.map(
        lambda a, b: a.sharding.is_equivalent_to(b.sharding, a.ndim) or pytest.fail("sharding"), restored.state, state
    )
    # a restored state feeds the jitted step directly
    step(restored.state, put_batch(cfg_batch(cfg), mesh))


def cfg_batch(cfg):
    from tau0_jax.tasks import registry

    make = registry.trainable(cfg.kind).synthetic_batch
    assert make is not None  # every trainable kind has one
    return make(cfg.model, cfg.batch, np.random.default_rng(0), cfg.train.global_batch)


def _train_args(run_dir, steps):
    return [
        "train",
        "--config",
        EXPERIMENT,
        "--set",
        f"train.run_dir={run_dir}",
        "--set",
        f"train.steps={steps}",
        "--set",
        "optimizer.schedule=constant",
        "--set",
        "train.checkpoint_every=5",
        "--set",
        "train.log_every=1",
        "--set",
        "train.tensorboard=false",
    ]


def _run(args, timeout=120):
    p = tau0(args, env=subprocess_env(2, JAX_DEFAULT_MATMUL_PRECISION="highest"))
    out, _ = p.communicate(timeout=timeout)
    assert p.returncode == 0, out
    return out


def test_kill_9_then_resume_is_bit_exact(tmp_path):
    killed, ref = tmp_path / "killed", tmp_path / "ref"
    p = tau0(_train_args(killed, 100_000), env=subprocess_env(2, JAX_DEFAULT_MATMUL_PRECISION="highest"))
    assert p.stdout is not None
    try:
        deadline = time.time() + 90
        while len(read_jsonl(str(killed / "metrics.jsonl"))) < 17:
            assert p.poll() is None, p.stdout.read()
            assert time.time() < deadline, "training subprocess did not reach step 17"
            time.sleep(0.01)
        os.kill(p.pid, signal.SIGKILL)
        p.wait(timeout=30)
    finally:
        if p.poll() is None:
            p.kill()
        p.stdout.close()
    assert p.returncode == -signal.SIGKILL
    ckpt = Checkpointer(killed / "checkpoints")
    resume_step = ckpt.latest_step()
    ckpt.close()
    # the latest *complete* checkpoint: a later async save may have been cut by the kill
    assert resume_step is not None and resume_step >= 5 and resume_step % 5 == 0
    # The loader state of that checkpoint points at the next sample.
    data = json.loads((killed / "checkpoints" / str(resume_step) / "data" / "process_0-of-1.json").read_text())
    assert data["dict"]["next_batch"] == resume_step

    end = resume_step + 10
    out = _run(_train_args(killed, end))
    assert f"resumed from {killed / 'checkpoints'}/{resume_step}" in out
    _run(_train_args(ref, end))
    resumed, uninterrupted = read_jsonl(str(killed / "metrics.jsonl")), read_jsonl(str(ref / "metrics.jsonl"))
    for s in range(resume_step + 1, end + 1):
        assert resumed[s]["loss"] == uninterrupted[s]["loss"], (s, resumed[s], uninterrupted[s])
    # the rows of the steps the kill undid were replaced when they ran again, not duplicated
    logged = [json.loads(line)["step"] for line in (killed / "metrics.jsonl").read_text().splitlines()]
    assert logged == sorted(set(logged)) and logged[-1] == end, logged
    data = json.loads((killed / "checkpoints" / str(end) / "data" / "process_0-of-1.json").read_text())
    assert data["dict"]["next_batch"] == end


def test_sigterm_saves_a_checkpoint_and_exits_cleanly(tmp_path):
    run = tmp_path / "run"
    p = tau0(_train_args(run, 100_000), env=subprocess_env(1))
    assert p.stdout is not None
    try:
        deadline = time.time() + 90
        while len(read_jsonl(str(run / "metrics.jsonl"))) < 7:
            assert p.poll() is None, p.stdout.read()
            assert time.time() < deadline
            time.sleep(0.01)
        p.send_signal(signal.SIGTERM)
        out, _ = p.communicate(timeout=60)
    finally:
        if p.poll() is None:
            p.kill()
    assert p.returncode == 0, out
    last = max(read_jsonl(str(run / "metrics.jsonl")))
    assert f"preempted (SIGTERM): checkpoint at step {last} saved" in out
    ckpt = Checkpointer(run / "checkpoints")
    assert ckpt.latest_step() == last
    ckpt.close()


def test_init_from_earlier_run_and_mismatch_error(tmp_path):
    first = replace_train(
        mlp_experiment(), steps=3, run_dir=str(tmp_path / "a"), checkpoint_every=3, tensorboard=False, log_every=100
    )
    train(first)
    second = replace_train(first, run_dir=str(tmp_path / "b"), init_from=str(tmp_path / "a"), steps=1)
    mesh = mesh_of(2, fsdp=2)
    tx = S.make_tx(second)
    loaded = restore_params(tmp_path / "a", S.abstract_sharded_state(second, tx, mesh).params)
    ckpt = Checkpointer(tmp_path / "a" / "checkpoints")
    saved = ckpt.restore(S.abstract_sharded_state(first, tx, mesh))
    ckpt.close()
    jax.tree.map(np.testing.assert_array_equal, host(loaded), host(saved.state.params))
    assert train(second)["step"] == 1  # fresh optimiser, params from the earlier run
    import dataclasses

    from tau0_jax.configs import MLPConfig

    wider = dataclasses.replace(second, model=MLPConfig(features=16, hidden=64))
    with pytest.raises(ValueError, match="do not match"):
        restore_params(tmp_path / "a", S.abstract_sharded_state(wider, S.make_tx(wider), mesh).params)


@pytest.mark.slow  # compiles the tiny VAM init twice (~40 s CPU)
def test_vam_video_branch_from_a_converted_wan_checkpoint(tmp_path):
    """`train.init_video_from` loads a checkpoint written by tau0_jax.convert.wan.save_params
    (what `tau0 convert-wan` writes) into params["video"]; the action branch keeps its init."""
    from tau0_jax.convert import wan as convert
    from tau0_jax.models import params as P
    from tau0_jax.models import wan
    from tau0_jax.train.data import make_source
    from tau0_jax.train.experiment import load_experiment
    from tau0_jax.train.loop import initial_state

    cfg = load_experiment(os.path.join(REPO, "experiments", "vam_tiny.py"))
    assert isinstance(cfg.model, VAMConfig)
    wan_params = P.init_params(wan.init_boxed, cfg.model.video, jax.random.key(7))
    convert.save_params(tmp_path / "wan", wan_params, cfg.model.video)
    cfg = replace_train(cfg, run_dir=str(tmp_path / "run"), init_video_from=str(tmp_path / "wan"))
    mesh = mesh_of(2, fsdp=2)
    step = make_train_step(cfg, mesh)
    ckpt = Checkpointer(tmp_path / "run" / "checkpoints")
    state = initial_state(cfg, step, ckpt, make_source(cfg, 0, 1))
    ckpt.close()
    jax.tree.map(np.testing.assert_array_equal, host(state.params["video"]), host(wan_params))
    fresh = S.init_state(cfg, mesh, step.tx)
    jax.tree.map(np.testing.assert_array_equal, host(state.params["action"]), host(fresh.params["action"]))
    assert (
        state.params["video"]["blocks"]["ffn_0"]["kernel"].sharding.spec
        == fresh.params["video"]["blocks"]["ffn_0"]["kernel"].sharding.spec
    )


@pytest.mark.slow  # three subprocesses that each compile the tiny VAM step (~1 min CPU each)
def test_vam_on_real_shards_kill_9_then_resume_is_bit_exact(tmp_path):
    """The same check with the grain loader over real ArrayRecord shards and the tiny VAM."""
    from train_helpers import write_tiny_shards

    shards = write_tiny_shards(tmp_path / "shards")
    experiment = os.path.join(REPO, "experiments", "vam_tiny.py")

    def args(run_dir, steps):
        return [
            "train",
            "--config",
            experiment,
            "--set",
            "data_source=loader",
            "--set",
            f"data.shard_dirs={shards}",
            "--set",
            f"train.run_dir={run_dir}",
            "--set",
            f"train.steps={steps}",
            "--set",
            "optimizer.schedule=constant",
            "--set",
            "train.checkpoint_every=3",
            "--set",
            "train.log_every=1",
            "--set",
            "train.tensorboard=false",
        ]

    env = subprocess_env(2, JAX_DEFAULT_MATMUL_PRECISION="highest")
    killed, ref = tmp_path / "killed", tmp_path / "ref"
    p = tau0(args(killed, 10_000), env=env)
    assert p.stdout is not None
    try:
        deadline = time.time() + 400
        while len(read_jsonl(str(killed / "metrics.jsonl"))) < 8:
            assert p.poll() is None, p.stdout.read()
            assert time.time() < deadline, "training subprocess did not reach step 8"
            time.sleep(0.05)
        os.kill(p.pid, signal.SIGKILL)
        p.wait(timeout=30)
    finally:
        if p.poll() is None:
            p.kill()
        p.stdout.close()
    ckpt = Checkpointer(killed / "checkpoints")
    resume = ckpt.latest_step()
    ckpt.close()
    assert resume is not None and resume >= 3 and resume % 3 == 0  # a later async save may be unfinished
    state = json.loads((killed / "checkpoints" / str(resume) / "data" / "process_0-of-1.json").read_text())
    assert state["dict"]["batches"] == resume  # the loader's position is the next sample's

    end = resume + 10
    for a in (args(killed, end), args(ref, end)):
        q = tau0(a, env=env)
        out, _ = q.communicate(timeout=400)
        assert q.returncode == 0, out
    resumed, uninterrupted = read_jsonl(str(killed / "metrics.jsonl")), read_jsonl(str(ref / "metrics.jsonl"))
    keys = ["loss", "video", "action", "loader/batches"] + [
        f"loader/samples/{s}" for s in ("robot", "umi", "ego", "failure")
    ]
    for s in range(resume + 1, end + 1):
        for k in keys:
            assert resumed[s][k] == uninterrupted[s][k], (s, k, resumed[s][k], uninterrupted[s][k])


def test_async_saves_report_each_commit_and_never_overlap(tmp_path, monkeypatch, capsys):
    """A tiny run saving every step asynchronously: every save is reported when it commits
    (with its time), and each save starts only after the previous one committed."""
    from tau0_jax.train import loop

    made = []

    class Recording(Checkpointer):
        def __init__(self, *args, **kwargs):
            super().__init__(*args, **kwargs)
            made.append(self)
            self.busy_at_save = []  # was a save still in flight when orbax was asked for the next?
            orbax_save = self.manager.save

            def save(step, *a, **k):
                self.busy_at_save.append(self.manager.is_saving_in_progress())
                return orbax_save(step, *a, **k)

            self.manager.save = save

    monkeypatch.setattr(loop, "Checkpointer", Recording)
    cfg = replace_train(
        mlp_experiment(),
        steps=6,
        run_dir=str(tmp_path / "run"),
        checkpoint_every=1,
        async_checkpointing=True,
        tensorboard=False,
        log_every=100,
        progress_bar=False,
    )
    assert train(cfg)["checkpoint_step"] == 6
    out = capsys.readouterr().out
    (ckpt,) = made
    assert [c["step"] for c in ckpt.commits] == [1, 2, 3, 4, 5, 6]
    for c in ckpt.commits:
        assert f"checkpoint {c['step']} committed in {c['seconds']:.2f} s ({c['blocking_s']:.2f} s blocking" in out
        assert 0 <= c["blocking_s"] <= c["seconds"]
    assert ckpt.busy_at_save == [False] * 6 and ckpt.max_in_flight == 1
