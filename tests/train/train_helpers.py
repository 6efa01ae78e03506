"""Shared pieces of the training tests: tiny experiment configs and subprocess helpers."""

from __future__ import annotations

import dataclasses
import json
import os
import socket
import subprocess
import sys

import jax
import numpy as np

from tau0_jax.configs import ExperimentConfig, MLPConfig, OptimizerConfig, TrainConfig
from tau0_jax.models import sharding

REPO = os.path.dirname(os.path.dirname(os.path.dirname(os.path.abspath(__file__))))
PYTHON = sys.executable


def mlp_experiment(**train) -> ExperimentConfig:
    return ExperimentConfig(
        model=MLPConfig(features=16, hidden=32),
        train=TrainConfig(**{"steps": 10, "global_batch": 8, **train}),
        optimizer=OptimizerConfig(learning_rate=1e-2, warmup_steps=0, schedule="constant"),
    )


def mesh_of(n_devices: int, fsdp: int = 1, data: int = 1):
    return sharding.make_mesh(sharding.MeshConfig(data=data, fsdp=fsdp, tensor=1), jax.devices()[:n_devices])


def put_batch(batch: dict, mesh) -> dict:
    return sharding.global_batch({k: np.asarray(v) for k, v in batch.items()}, mesh)


def host(tree):
    return jax.tree.map(lambda x: np.asarray(jax.device_get(x)), tree)


def free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


def subprocess_env(devices: int = 1, **extra) -> dict:
    env = dict(os.environ)
    kept = [f for f in env.get("XLA_FLAGS", "").split() if "xla_force_host_platform_device_count" not in f]
    env["XLA_FLAGS"] = " ".join([*kept, f"--xla_force_host_platform_device_count={devices}"])  # conftest's -O0 too
    env["JAX_PLATFORMS"] = "cpu"
    env["PYTHONPATH"] = REPO + os.pathsep + env.get("PYTHONPATH", "")
    env.update({k: str(v) for k, v in extra.items()})
    return env


def tau0(args: list[str], **popen) -> subprocess.Popen:
    return subprocess.Popen(
        [PYTHON, "-m", "tau0_jax.commands.cli", *args],
        cwd=REPO,
        stdout=subprocess.PIPE,
        stderr=subprocess.STDOUT,
        text=True,
        **popen,
    )


def read_jsonl(path: str) -> dict[int, dict]:
    """step -> the last record logged for that step."""
    out: dict[int, dict] = {}
    if not os.path.exists(path):
        return out
    with open(path) as f:
        for line in f:
            if line.strip():
                rec = json.loads(line)
                out[rec["step"]] = rec
    return out


def replace_train(cfg: ExperimentConfig, **kw) -> ExperimentConfig:
    return dataclasses.replace(cfg, train=dataclasses.replace(cfg.train, **kw))


def write_tiny_shards(directory, *, lat=(4, 4, 8), text_dim: int = 24, seed: int = 0) -> str:
    """A real ArrayRecord shard set (data_pipeline.shards.write_shard_set) of random episodes
    sized for the tiny VAM/ACVS: robot (2 views), UMI (wrist only), ego, failure."""
    from data_pipeline.shards import write_shard_set
    from tau0_jax.base.schema import ACTION_DIM, EMBODIMENT, Episode

    rng = np.random.default_rng(seed)

    def episode(eid, source, embodiment, views, num_latents, text_id):
        T = 4 * (num_latents - 1) + 1  # 1 control step per video frame, 4 frames per latent
        m = np.tile(EMBODIMENT[embodiment].mask(), (T, 1)).astype(np.float32)
        reward_mask = np.ones(T, np.float32) if source in ("robot", "failure") else np.zeros(T, np.float32)
        return Episode(
            episode_id=eid,
            source=source,
            embodiment=embodiment,
            control_hz=20.0,
            video_fps=20.0,
            timestamps=np.arange(T) / 20.0,
            state=rng.normal(size=(T, ACTION_DIM)).astype(np.float32) * m,
            state_mask=m,
            actions=rng.normal(size=(T, ACTION_DIM)).astype(np.float32) * m,
            action_mask=m,
            views=tuple(views),
            instruction=f"task {text_id}",
            text_id=text_id,
            latents={v: rng.normal(size=(num_latents,) + lat).astype(np.float32) for v in views},
            rewards=rng.uniform(-1, 1, T).astype(np.float32) * reward_mask,
            reward_mask=reward_mask,
            outcome="failure" if source == "failure" else "success",
        )

    eps = [episode(f"robot{i}", "robot", "franka_dual", ("head", "left_wrist"), 8, "pick") for i in range(3)]
    eps += [episode("umi0", "umi", "umi", ("left_wrist",), 8, "pick")]
    eps += [episode("ego0", "ego", "human", ("head",), 8, "")]
    eps += [episode("fail0", "failure", "arx", ("head",), 8, "pick")]
    texts = {"pick": ("pick up the block", rng.normal(size=(5, text_dim)).astype(np.float32))}
    write_shard_set(directory, eps, texts, episodes_per_shard=2, latents_per_record=4)
    return str(directory)
