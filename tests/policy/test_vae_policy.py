"""The policy on shards encoded by the (tiny, random) Wan VAE: the streamed camera latents
equal the shards', in JAX and with the export's diffusers AutoencoderKLWan, and the JAX and
PyTorch policies agree from pixels to chunks; the PyTorch policy is served over the wire
(`tau0 serve --export`) with a stream of its own per connection."""

from __future__ import annotations

import json
import threading

import numpy as np
import pytest
import torch
from openpi_client.websocket_client_policy import WebsocketClientPolicy
from policy_helpers import assert_forks_keep_their_own_cache, make_shards, observations, write_run
from serve_helpers import CALL_TIMEOUT, Server, bounded

from data_pipeline import encode, synthetic
from data_pipeline.shards import ShardSet
from tau0_jax.configs import MeshConfig, TTCConfig
from tau0_jax.models import sharding
from tau0_jax.policy import RobotInterface, VAMPolicy, export_policy
from tau0_jax.policy.encoders import TorchVAEStream, make_stream_encoder
from tau0_jax.policy.streaming import FrameClock, LatentStream
from tau0_jax.torch_models.vae import StreamingVAEEncoder

# openpi-client 0.1.2 opens its connection without a context manager, which websockets 17 warns about
pytestmark = pytest.mark.filterwarnings("ignore:connect\\(\\) must be used as a context manager:DeprecationWarning")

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
    for a, b in zip(chunks["jax"], chunks["torch"], strict=True):
        assert a.record["best"] == b.record["best"]
        assert np.abs(a.actions - b.actions).max() <= 1e-4 * np.abs(a.actions).max()


def test_torch_vae_forks_keep_their_own_cache(vae_setup, episode):
    """The export's diffusers VAE keeps its causal cache per stream, not in the model, so
    `VAMPolicy.clone` of a PyTorch policy (one per `tau0 serve --export` connection) works."""
    torch.set_num_threads(1)
    base = TorchVAEStream(StreamingVAEEncoder.from_pretrained(vae_setup[2] / "vae"))
    assert_forks_keep_their_own_cache(base, (episode, synthetic.robot_episode(1)), ROBOT)


@pytest.mark.slow
def test_serve_an_export_over_the_wire(vae_setup, episode):
    """`tau0 serve --export`: the PyTorch policy behind the protocol; two concurrent
    connections each get the chunks of an in-process `VAMPolicy.from_export` clone."""
    export = vae_setup[2]
    reference = VAMPolicy.from_export(export, ttc=TTC, seed=5)
    episodes = (episode, synthetic.robot_episode(1))
    feeds = [list(observations(ep, range(13), ROBOT)) for ep in episodes]  # decisions at steps 0 and 12

    def drive(policy_or_client, ep, feed, wire: bool) -> list[np.ndarray]:
        if not wire:
            policy_or_client.reset(ep.instruction)
        out = []
        for j, obs in enumerate(feed):
            if wire:
                req = {"observation/state": obs.state.astype(np.float32), "observation/timestamp": obs.timestamp}
                req.update({f"observation/images/{v}": im for v, im in obs.images.items()}, prompt=ep.instruction)
                reply = policy_or_client.infer(req if j % 12 == 0 else {**req, "observe": True})
                if j % 12 == 0:
                    out.append(reply["actions"])
            elif j % 12 == 0:
                out.append(policy_or_client.infer(obs).actions)
            else:
                policy_or_client.observe(obs)
        return out

    want = [drive(reference.clone(), ep, feed, wire=False) for ep, feed in zip(episodes, feeds, strict=True)]
    server = Server(
        ["--export", str(export), "--port", "0", "--set", "seed=5", "--set", "ttc.num_candidates=2"]
        + ["--set", "ttc.rcs_times=2", "--set", "ttc.num_steps=4"]
    )
    try:
        clients = [bounded(WebsocketClientPolicy, server.host, server.port) for _ in episodes]
        assert clients[0].get_server_metadata()["policy"]["backend"] == "torch"
        got: dict[int, list[np.ndarray]] = {}
        threads = [
            threading.Thread(target=lambda i=i: got.__setitem__(i, drive(clients[i], episodes[i], feeds[i], True)))
            for i in range(2)
        ]
        for t in threads:
            t.start()
        for t in threads:
            t.join(4 * CALL_TIMEOUT)
            assert not t.is_alive(), "a client thread did not finish"
        for i in range(2):
            for wire, local in zip(got[i], want[i], strict=True):
                np.testing.assert_allclose(wire, local, rtol=1e-5, atol=1e-5 * float(np.abs(local).max()))
        assert not np.allclose(want[0][1], want[1][1])
    finally:
        server.stop()
    assert server.proc.returncode == 0
