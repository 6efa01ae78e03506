"""A real 2-process run on localhost (jax.distributed, gloo CPU collectives, one CPU device
each) trains a few steps and writes one checkpoint; a 1-process run restores it."""

import os

import jax
import numpy as np
import pytest
from train_helpers import (
    REPO,
    free_port,
    host,
    mesh_of,
    read_jsonl,
    replace_train,
    subprocess_env,
    tau0,
    write_tiny_shards,
)

from tau0_jax.train import state as S
from tau0_jax.train.checkpoint import Checkpointer
from tau0_jax.train.experiment import load_experiment
from tau0_jax.train.loop import train

EXPERIMENT = os.path.join(REPO, "experiments", "mlp_tiny.py")
STEPS = 3


def test_two_processes_train_and_one_process_restores(tmp_path):
    run_dir = tmp_path / "run"
    overrides = [
        f"train.run_dir={run_dir}",
        f"train.steps={STEPS}",
        f"train.checkpoint_every={STEPS}",
        "train.tensorboard=false",
    ]
    args = ["train", "--config", EXPERIMENT] + [a for o in overrides for a in ("--set", o)]
    port = free_port()
    procs = [
        tau0(
            args,
            env=subprocess_env(
                1,
                TAU0_COORDINATOR=f"127.0.0.1:{port}",
                TAU0_NUM_PROCESSES=2,
                TAU0_PROCESS_ID=i,
                JAX_DEFAULT_MATMUL_PRECISION="highest",
            ),
        )
        for i in range(2)
    ]
    try:
        outs = [p.communicate(timeout=180)[0] for p in procs]
    finally:
        for p in procs:
            if p.poll() is None:
                p.kill()
    for i, (p, out) in enumerate(zip(procs, outs, strict=True)):
        assert p.returncode == 0, f"process {i}:\n{out}"
    assert "Mesh(data=1, fsdp=2, tensor=1; 2 devices)" in outs[0]
    steps = sorted(int(d) for d in os.listdir(run_dir / "checkpoints") if d.isdigit())
    assert steps == [STEPS]
    assert sorted(os.listdir(run_dir / "checkpoints" / str(STEPS) / "data")) == [
        "commit_success.txt",
        "process_0-of-2.json",
        "process_1-of-2.json",
    ]

    # One process (this one, two local devices) restores the checkpoint ...
    cfg = load_experiment(EXPERIMENT, overrides)
    mesh = mesh_of(2, fsdp=2)
    tx = S.make_tx(cfg)
    ckpt = Checkpointer(run_dir / "checkpoints")
    restored = ckpt.restore(S.abstract_sharded_state(cfg, tx, mesh))
    ckpt.close()
    assert restored.step == STEPS and restored.data_state == {"next_batch": STEPS, "seed": 0}
    # ... and it equals the same 3 steps trained by one process.
    ref_cfg = replace_train(cfg, run_dir=str(tmp_path / "ref"))
    train(ref_cfg)
    ckpt = Checkpointer(tmp_path / "ref" / "checkpoints")
    ref = ckpt.restore(S.abstract_sharded_state(cfg, tx, mesh))
    ckpt.close()
    jax.tree.map(
        lambda a, b: np.testing.assert_allclose(a, b, atol=1e-6), host(restored.state.params), host(ref.state.params)
    )
    two, one = read_jsonl(str(run_dir / "metrics.jsonl")), read_jsonl(str(tmp_path / "ref" / "metrics.jsonl"))
    np.testing.assert_allclose(
        [two[s]["loss"] for s in range(1, STEPS + 1)], [one[s]["loss"] for s in range(1, STEPS + 1)], atol=1e-6
    )
    # The 1-process run continues training from the 2-process checkpoint.
    summary = train(replace_train(cfg, steps=STEPS + 2))
    assert summary["step"] == STEPS + 2 and summary["skipped"] == 0


def _vam_loader_args(shards, run_dir, steps):
    overrides = [
        "data_source=loader",
        f"data.shard_dirs={shards}",
        f"train.run_dir={run_dir}",
        f"train.steps={steps}",
        f"train.checkpoint_every={10 * steps}",
        "train.log_every=1",
        "train.tensorboard=false",
    ]
    return ["train", "--config", os.path.join(REPO, "experiments", "vam_tiny.py")] + [
        a for o in overrides for a in ("--set", o)
    ]


@pytest.mark.slow  # three processes that each compile the tiny VAM step
def test_two_process_vam_on_the_grain_loader_equals_one_process(tmp_path):
    """2 processes x 1 device and 1 process x 2 devices see the same global batches; with
    per-sample randomness keyed by `sample_id` they compute the same losses, and the logged
    loader counters are the totals over processes."""
    shards = write_tiny_shards(tmp_path / "shards")
    steps = 3
    port = free_port()
    two, one = tmp_path / "two", tmp_path / "one"
    precision = {"JAX_DEFAULT_MATMUL_PRECISION": "highest"}
    procs = [
        tau0(
            _vam_loader_args(shards, two, steps),
            env=subprocess_env(
                1, TAU0_COORDINATOR=f"127.0.0.1:{port}", TAU0_NUM_PROCESSES=2, TAU0_PROCESS_ID=i, **precision
            ),
        )
        for i in range(2)
    ]
    procs.append(tau0(_vam_loader_args(shards, one, steps), env=subprocess_env(2, **precision)))
    try:
        outs = [p.communicate(timeout=900)[0] for p in procs]
    finally:
        for p in procs:
            if p.poll() is None:
                p.kill()
    for i, (p, out) in enumerate(zip(procs, outs, strict=True)):
        assert p.returncode == 0, f"process {i}:\n{out}"
    a, b = read_jsonl(str(two / "metrics.jsonl")), read_jsonl(str(one / "metrics.jsonl"))
    assert sorted(a) == sorted(b) == list(range(1, steps + 1))
    for key in ("loss", "video", "action"):
        got, want = [a[s][key] for s in a], [b[s][key] for s in b]
        print(key, "2-process", got, "1-process", want)
        np.testing.assert_allclose(got, want, rtol=1e-5, err_msg=key)
    for s in range(1, steps + 1):
        counts = {k: v for k, v in a[s].items() if k.startswith("loader/samples/")}
        assert counts == {k: v for k, v in b[s].items() if k.startswith("loader/samples/")}
        assert sum(counts.values()) == 4 * s  # global batch 4: the total over both processes
