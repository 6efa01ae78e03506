"""The training loop: data source -> global arrays -> train step -> metrics / checkpoints.

    summary = train(cfg)        # cfg: ExperimentConfig; call initialize_distributed() first

Start: resume from the latest complete checkpoint in `<run_dir>/checkpoints` when there is
one (train state and loader iterator state, so the resumed run sees exactly the samples the
uninterrupted one would), else a fresh sharded state, optionally with all params from an
earlier run (`train.init_from`) or the video branch from a converted Wan checkpoint
(`train.init_video_from`). SIGTERM (preemption) saves a checkpoint after the current step
and returns.
"""

from __future__ import annotations

import os
import signal
import time
from typing import Any

import jax
import numpy as np
from jax.experimental import multihost_utils

from tau0_jax import configs
from tau0_jax.configs import ExperimentConfig
from tau0_jax.models import sharding
from tau0_jax.tasks import registry
from tau0_jax.train.checkpoint import Checkpointer, CheckpointError, SavedStep, restore_params, restore_video_params
from tau0_jax.train.data import SUMMED_COUNTERS, Source, make_source
from tau0_jax.train.metrics import MetricsWriter, sum_over_processes, throughput
from tau0_jax.train.resume_check import check_resume_config, check_shard_builds
from tau0_jax.train.state import TrainState, abstract_sharded_state, init_state, replace_params
from tau0_jax.train.step import TrainStep, make_train_step


class PreemptionFlag:
    """Set by SIGTERM; `requested()` agrees across processes (any process -> all stop)."""

    def __init__(self):
        self.flag = False
        self._previous = signal.signal(signal.SIGTERM, self._handle)

    def _handle(self, signum, frame):
        self.flag = True

    def requested(self) -> bool:
        if jax.process_count() == 1:
            return self.flag
        return bool(np.max(multihost_utils.process_allgather(np.int32(self.flag))))

    def restore(self) -> None:
        signal.signal(signal.SIGTERM, self._previous)


def source_counters(source: Source) -> dict[str, Any]:
    """The source's counters for the log, totals over processes: every process counts its
    own slice, so the additive counters (`SUMMED_COUNTERS` of tau0_jax.train.data) are summed
    (a collective: every process calls this at the same step); the rest (e.g.
    `loader/batches`, the same on every process) are process 0's."""
    local = source.metrics()
    summed = {k: v for k, v in local.items() if k.startswith(SUMMED_COUNTERS)}
    return {**local, **sum_over_processes(summed)}


def initial_state(
    cfg: ExperimentConfig,
    train_step: TrainStep,
    ckpt: Checkpointer,
    source: Source,
    *,
    allow_config_change: bool = False,
) -> TrainState:
    """Resume (after checking what the config and the data change), or initialise
    (optionally from earlier params / a Wan checkpoint)."""
    mesh, tx = train_step.mesh, train_step.tx
    log = print if jax.process_index() == 0 else (lambda *_: None)
    if cfg.train.resume and ckpt.latest_step() is not None:
        config_dict, stats = configs.to_dict(cfg), source.stats()

        def refuse_changes(saved: SavedStep) -> None:
            """Before anything is restored: what the run computes, and the data it reads."""
            check_resume_config(saved.config, config_dict, allow=allow_config_change, log=log)
            check_shard_builds(saved.stats, stats, allow=allow_config_change, log=log, where=str(saved.path))

        restored = ckpt.restore_latest_intact(
            abstract_sharded_state(cfg, tx, mesh),
            log=log,
            check=refuse_changes,
            validate=lambda r: source.set_state(r.data_state),  # a loader state that does not apply: broken
        )
        print(f"resumed from {ckpt.directory}/{restored.step}", flush=True)
        return restored.state
    if cfg.train.resume:
        refuse_restart_over_moved_aside(cfg, ckpt, log)
    state = init_state(cfg, mesh, tx)
    abstract = abstract_sharded_state(cfg, tx, mesh).params
    if cfg.train.init_from:
        state = replace_params(state, restore_params(cfg.train.init_from, abstract))
        print(f"params initialised from {cfg.train.init_from}", flush=True)
    if cfg.train.init_video_from:
        if not isinstance(abstract, dict) or "video" not in abstract:
            raise ValueError(f"train.init_video_from is set but kind {cfg.kind!r} has no params['video']")
        state = replace_params(state, restore_video_params(cfg.train.init_video_from, abstract["video"]), "video")
        print(f"video branch initialised from {cfg.train.init_video_from}", flush=True)
    return state


def refuse_restart_over_moved_aside(cfg: ExperimentConfig, ckpt: Checkpointer, log) -> None:
    """A run dir with no checkpoint left but steps moved aside to corrupt_checkpoints/ (none
    of them restored) is a run, not a new one: starting it again from step 0 would replace
    its metrics and its checkpoints. CheckpointError unless `train.restart_from_scratch`."""
    aside = ckpt.aside_directory
    moved = sorted(p.name for p in aside.iterdir()) if aside.is_dir() else []
    if not moved:
        return
    if not cfg.train.restart_from_scratch:
        raise CheckpointError(
            f"{ckpt.directory} has no checkpoint left, and {aside} holds the steps moved aside because they "
            f"did not restore ({', '.join(moved)}): refusing to start this run again from step 0. Repair one "
            "and move it back into checkpoints/, or start over with --set train.restart_from_scratch=true "
            "(or train in a new train.run_dir)"
        )
    log(f"starting again from step 0 (train.restart_from_scratch): {aside} keeps {', '.join(moved)}")


def train(cfg: ExperimentConfig, *, allow_config_change: bool = False) -> dict[str, Any]:
    """Run (or continue) the experiment until `cfg.train.steps`; returns a summary dict.
    Resuming with a config that changes what the run computes is refused unless
    `allow_config_change` (tau0_jax.train.resume_check)."""
    task = registry.trainable(cfg.kind)
    # every trainable kind in tau0_jax.tasks.registry.KINDS defines both
    assert task.tokens_per_sample is not None and task.train_flops_per_sample is not None
    tc = cfg.train
    mesh = sharding.make_mesh(cfg.mesh)
    train_step = make_train_step(cfg, mesh)
    ckpt = Checkpointer(
        os.path.join(tc.run_dir, "checkpoints"), keep=tc.keep_checkpoints, async_checkpointing=tc.async_checkpointing
    )
    source = make_source(cfg, jax.process_index(), jax.process_count())
    stats = source.stats()
    config_dict = configs.to_dict(cfg)
    state = initial_state(cfg, train_step, ckpt, source, allow_config_change=allow_config_change)
    step = int(jax.device_get(state.step))
    writer = MetricsWriter(
        tc.run_dir, total_steps=tc.steps, tensorboard=tc.tensorboard, progress_bar=tc.progress_bar, start_step=step
    )
    preemption = PreemptionFlag()
    rate = {
        "samples_per_step": tc.global_batch,
        "tokens_per_sample": task.tokens_per_sample(cfg.model, cfg.batch),
        "train_flops_per_sample": task.train_flops_per_sample(cfg.model, cfg.batch),
        "num_devices": mesh.devices.size,
        "peak_flops_per_device": tc.peak_flops_per_device,
    }
    if jax.process_index() == 0:
        print(
            f"{cfg.name}: kind={cfg.kind} {sharding.describe(mesh)} step {step}/{tc.steps} "
            f"global batch {tc.global_batch} x {tc.micro_batches} micro-batches",
            flush=True,
        )
    last_time, last_step, metrics, preempted = None, step, {}, False
    say = print if jax.process_index() == 0 else (lambda *_, **__: None)
    first_call = True  # it compiles the step: minutes of silence for a large model otherwise
    try:
        while step < tc.steps:
            local = next(source)  # this process's numpy slice; extra fields (e.g. window ids) are dropped
            batch = sharding.global_batch({k: local[k] for k in train_step.batch_shardings}, mesh)
            if first_call:
                say("compiling the train step...", flush=True)
                started = time.perf_counter()
                state, metrics = train_step(state, batch)
                jax.block_until_ready(metrics)
                say(f"compiled the train step in {time.perf_counter() - started:.1f} s", flush=True)
                first_call = False
            else:
                state, metrics = train_step(state, batch)
            step += 1
            if step % tc.log_every == 0 or step == tc.steps:
                values = jax.device_get(metrics)
                values.update(source_counters(source))  # e.g. the loader's per-source sample counts
                now = time.perf_counter()
                if last_time is not None:  # the first interval includes compilation
                    values.update(throughput(step_time_s=(now - last_time) / (step - last_step), **rate))
                last_time, last_step = now, step
                writer.write(step, values)
            preempted = preemption.requested()
            if step % tc.checkpoint_every == 0 or step == tc.steps or preempted:
                ckpt.save(state, data_state=source.get_state(), config=config_dict, stats=stats)
            if preempted:
                print(f"preempted (SIGTERM): checkpoint at step {step} saved", flush=True)
                break
    finally:
        ckpt.close()
        writer.close()
        preemption.restore()
    return {
        "step": step,
        "skipped": int(jax.device_get(state.skipped)),
        "preempted": preempted,
        "checkpoint_step": ckpt.latest_step(),
        "metrics": {k: float(v) for k, v in jax.device_get(metrics).items()},
    }
