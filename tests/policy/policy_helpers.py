"""Shared pieces of the policy tests: tiny shard sets and runs, observations from episodes."""

from __future__ import annotations

import dataclasses
import os

import jax
import jax.numpy as jnp
import numpy as np

from data_pipeline import pipeline, shards, synthetic
from data_pipeline.loader import Loader
from tau0_jax import configs
from tau0_jax.base.schema import Episode
from tau0_jax.configs import LoaderConfig
from tau0_jax.models import params as P
from tau0_jax.policy import Observation, RobotInterface
from tau0_jax.policy.streaming import FrameClock, LatentStream
from tau0_jax.tasks import registry
from tau0_jax.train.checkpoint import Checkpointer
from tau0_jax.train.state import TrainState


def random_params(task, model_cfg, seed: int):
    """Random params of every leaf (NumPy: compiling the models' init takes a minute on a busy
    CPU): kernels N(0, 1/fan_in), norm scales 1 + 0.1·N, everything else 0.1·N, so no term
    (zero-initialised output layers, AdaLN tables, ψ) hides behind a zero."""
    rng = np.random.default_rng(seed)
    flat = P.flatten(P.abstract_params(task.init_boxed, model_cfg))
    out = {}
    for path, leaf in flat.items():
        x = rng.standard_normal(leaf.shape)
        name = path.rsplit("/", 1)[-1]
        if name == "kernel" and len(leaf.shape) >= 2:
            x = x / np.sqrt(leaf.shape[-2])
        elif name == "scale":
            x = 1.0 + 0.1 * x
        else:
            x = 0.1 * x
        out[path] = jnp.asarray(x.astype(leaf.dtype))
    return P.unflatten(out)


def make_shards(directory, encoder_spec: str, encoder, n_robot: int = 2, n_failure: int = 1):
    """A finished synthetic shard set whose index.json records `encoder_spec` / hash text."""
    directory.mkdir(parents=True, exist_ok=True)
    shards.check_build_record(directory, pipeline.build_record(encoder_spec, "hash", None))
    synthetic.tiny_shard_set(directory, n_robot=n_robot, n_failure=n_failure, n_umi=0, n_ego=0, encoder=encoder)
    return directory


def experiment(
    kind: str, shard_dir, run_dir, memory_frames: int | None = None, control_steps_per_frame: float | None = None
):
    """vam_tiny_demo / acvs_tiny_demo on the test shards (2 views of 4x4 latents, 30 Hz / 20 fps).
    `control_steps_per_frame` another clock (a VAM only): Meta-World's 2 gives H_a = 2 x 4 x 2 = 16."""
    # experiments/ is a package at the repo root (on sys.path under pytest's rootdir)
    from experiments.acvs_tiny_demo import config as acvs_config
    from experiments.vam_tiny_demo import config as vam_config

    cfg = vam_config() if kind == "vam" else acvs_config()
    data = cfg.data
    assert isinstance(data, LoaderConfig)
    if memory_frames is not None:  # a longer ACVS memory than VAM's context
        assert kind == "acvs"
        cfg = dataclasses.replace(
            cfg,
            model=dataclasses.replace(cfg.model, memory_frames=memory_frames),
            data=dataclasses.replace(data, geometry=dataclasses.replace(data.geometry, memory_frames=memory_frames)),
        )
    if control_steps_per_frame is not None:
        assert kind == "vam" and isinstance(cfg.model, configs.VAMConfig)
        horizon = round(cfg.model.future_frames * data.geometry.frames_per_latent * control_steps_per_frame)
        geometry = dataclasses.replace(
            data.geometry, action_horizon=horizon, control_steps_per_frame=control_steps_per_frame
        )
        model = dataclasses.replace(cfg.model, action=dataclasses.replace(cfg.model.action, horizon=horizon))
        cfg = dataclasses.replace(cfg, model=model)
        data = dataclasses.replace(data, geometry=geometry)
    return dataclasses.replace(
        cfg,
        data=dataclasses.replace(data, shard_dirs=(str(shard_dir),), num_workers=0),
        batch=dataclasses.replace(cfg.batch, views=2),
        train=dataclasses.replace(cfg.train, run_dir=str(run_dir)),
    )


def write_run(
    kind: str,
    shard_dir,
    run_dir,
    seed: int,
    memory_frames: int | None = None,
    control_steps_per_frame: float | None = None,
):
    """A one-checkpoint run of random-init (zero leaves filled) params with the config and
    stats items `tau0 train` writes for a loader run."""
    cfg = experiment(kind, shard_dir, run_dir, memory_frames, control_steps_per_frame)
    task = registry.trainable(kind)
    params = random_params(task, cfg.model, seed)
    assert isinstance(cfg.data, LoaderConfig)
    loader = Loader(cfg.data, process_index=0, process_count=1)
    state = TrainState(
        step=jnp.int32(1), params=params, opt_state=(), rng=jax.random.key_data(jax.random.key(0)), skipped=jnp.int32(0)
    )
    ckpt = Checkpointer(os.path.join(run_dir, "checkpoints"), async_checkpointing=False)
    ckpt.save(
        state,
        data_state={},
        config=configs.to_dict(cfg),
        stats={"shard_sets": [str(shard_dir)], "stats": loader.stats},
    )
    ckpt.close()
    return run_dir, cfg


def observations(ep: Episode, steps: range, robot: RobotInterface, views=None):
    """Observations at control steps of a synthetic episode: each camera shows the video frame
    nearest the step (ties to the earlier frame), the state is the episode's, in robot units."""
    views = views or ep.views
    assert ep.frames is not None
    n_frames = next(iter(ep.frames.values())).shape[0]
    for j in steps:
        t = j / ep.control_hz
        k = min(int(np.ceil(t * ep.video_fps - 0.5 - 1e-9)), n_frames - 1)  # nearest frame, ties earlier
        yield Observation(
            images={v: ep.frames[v][k] for v in views},
            state=robot.unpack_state(ep.state[j]),
            timestamp=t,
        )


def assert_forks_keep_their_own_cache(base, episodes, robot: RobotInterface, steps: range = range(31)) -> None:
    """Forks of the stream encoder `base` (`fork()`: one per served connection) fed two
    episodes interleaved give each episode's latents as a fork fed it alone (31 steps at 30 Hz:
    latents 0..5), and the episodes' latents differ."""
    feeds = [list(observations(ep, steps, robot)) for ep in episodes]

    def streams():
        return [(FrameClock(ep.video_fps), LatentStream(base.fork(), keep=1000)) for ep in episodes]

    alone = streams()
    for (clock, stream), feed in zip(alone, feeds, strict=True):
        for obs in feed:
            stream.add(clock.push(obs.timestamp, obs.images))
    together = streams()
    for pair in zip(*feeds, strict=True):
        for (clock, stream), obs in zip(together, pair, strict=True):
            stream.add(clock.push(obs.timestamp, obs.images))
    for (_, a), (_, b) in zip(alone, together, strict=True):
        assert len(a.latents) == len(b.latents) == 6
        for la, lb in zip(a.latents, b.latents, strict=True):
            for v in la:
                np.testing.assert_allclose(lb[v], la[v], rtol=1e-6, atol=1e-6 * float(np.abs(la[v]).max()))
    assert not np.allclose(alone[0][1].latents[-1]["head"], alone[1][1].latents[-1]["head"])
