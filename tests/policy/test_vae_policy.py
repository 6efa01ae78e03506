"""The policy on shards encoded by the (tiny, random) Wan VAE: the streamed camera latents
equal the shards', in JAX and with the export's diffusers AutoencoderKLWan, and the JAX and
PyTorch policies agree from pixels to chunks."""

from __future__ import annotations

import json

import numpy as np
import pytest
import torch
from policy_helpers import make_shards, observations, write_run

from data_pipeline import encode
from data_pipeline.shards import ShardSet
from tau0_jax import sharding
from tau0_jax.configs import MeshConfig, TTCConfig
from tau0_jax.policy import RobotInterface, VAMPolicy, export_policy
from tau0_jax.policy.encoders import TorchVAEStream, make_stream_encoder
from tau0_jax.policy.streaming import FrameClock, LatentStream
from tau0_jax.torch_models.vae import StreamingVAEEncoder

ROBOT = RobotInterface("synthetic")
TTC = TTCConfig(num_candidates=2, rcs_times=2, num_steps=4)


@pytest.fixture(scope="module")
def vae_setup(tmp_path_factory):
    root = tmp_path_factory.mktemp("policy_vae")
    shards = make_shards(root / "shards", "vae-tiny:0", encode.VAEEncoder.tiny(0, batch_size=2), n_robot=1, n_failure=0)
    run, _ = write_run("vam", shards, str(root / "vam"), seed=0)
    return shards, run, export_policy(run, root / "export")


def stream_latents(encoder, episode, steps):
    clock, stream = FrameClock(episode.video_fps), LatentStream(encoder, keep=1000)
    for obs in observations(episode, steps, ROBOT):
        stream.add(clock.push(obs.timestamp, obs.images))
    return {v: np.stack([lat[v] for lat in stream.latents]) for v in episode.views}


@pytest.mark.slow
def test_vae_streams_equal_the_shards_jax_and_torch(vae_setup, episode):
    shards, _, export = vae_setup
    assert json.loads((export / "tau0_config.json").read_text())["policy"]["assets"]["vae"] == "vae"
    ss = ShardSet.open(shards)
    stored = ss.read_episode(ss.episodes[0], latent_range=(0, 6)).latents
    assert stored is not None
    steps = range(31)  # 1 s at 30 Hz: 21 video frames, latents 0..5
    mesh = sharding.make_mesh(MeshConfig(data=1, fsdp=-1, tensor=1))
    jax_z = stream_latents(make_stream_encoder("vae-tiny:0", mesh), episode, steps)
    torch.set_num_threads(1)
    torch_z = stream_latents(TorchVAEStream(StreamingVAEEncoder.from_pretrained(export / "vae")), episode, steps)
    for v in episode.views:
        assert jax_z[v].shape == (6, 4, 4, 8)
        scale = np.abs(stored[v]).max()
        assert np.abs(jax_z[v] - stored[v]).max() <= 2e-3 * scale  # the shards store float16
        assert np.abs(torch_z[v] - jax_z[v]).max() <= 1e-4 * scale


@pytest.mark.slow
def test_jax_and_torch_policies_agree_from_pixels(vae_setup, episode):
    _, run, export = vae_setup
    chunks = {}
    for name, policy in (
        ("jax", VAMPolicy.from_checkpoint(run, ttc=TTC, seed=5)),
        ("torch", VAMPolicy.from_export(export, ttc=TTC, seed=5)),
    ):
        policy.reset(episode.instruction)
        out = []
        for j, obs in enumerate(observations(episode, range(13), ROBOT)):
            if j % 12 == 0:
                out.append(policy.infer(obs))
            else:
                policy.observe(obs)
        chunks[name] = out
    for a, b in zip(chunks["jax"], chunks["torch"]):
        assert a.record["best"] == b.record["best"]
        assert np.abs(a.actions - b.actions).max() <= 1e-4 * np.abs(a.actions).max()
