"""`tau0 serve` end to end on loopback: a server subprocess on the tiny VAM run, driven by the
real, unmodified `openpi_client.websocket_client_policy.WebsocketClientPolicy` (and a raw
websocket for what that client cannot send). Chunks over the wire equal an in-process
`VAMPolicy.from_checkpoint` fed the same observations with the same noise keys; concurrent
connections keep their own episodes (and `VAMPolicy.clone`'s forked causal-VAE streams their
own caches); malformed requests get error replies naming the key and the connection goes on;
GET /healthz answers; SIGTERM drains and exits 0.

Every wait is bounded: the subprocess's output is read by a thread into a queue, client calls
run on daemon threads joined with a timeout, raw websocket receives take a timeout."""

from __future__ import annotations

import re
import signal
import threading
import time
import urllib.error
import urllib.request
from collections.abc import Iterator

import numpy as np
import pytest
from openpi_client import msgpack_numpy
from openpi_client.websocket_client_policy import WebsocketClientPolicy
from policy_helpers import assert_forks_keep_their_own_cache, observations
from serve_helpers import CALL_TIMEOUT, Server, bounded
from websockets.exceptions import ConnectionClosed
from websockets.sync.client import connect

from data_pipeline import synthetic
from tau0_jax.configs import MeshConfig, TTCConfig
from tau0_jax.models import sharding
from tau0_jax.policy import Observation, RobotInterface, VAMPolicy, observe
from tau0_jax.policy.encoders import make_stream_encoder

# openpi-client 0.1.2 opens its connection without a context manager, which websockets 17 warns about
pytestmark = pytest.mark.filterwarnings("ignore:connect\\(\\) must be used as a context manager:DeprecationWarning")

H_A = 12  # vam_tiny_demo: 2 future latents x 6 control steps
SEED = 3
TTC = TTCConfig(num_candidates=2, rcs_times=2, num_steps=4)  # 2 proposals, RCS picks one
ROBOT = RobotInterface("synthetic")
CAMERAS = {"observation/image": "head", "observation/wrist_image": "left_wrist"}


# ------------------------------------------------------------------ helpers


def request(obs: Observation, prompt: str, **extra) -> dict:
    """An openpi-style request of one observation (flat keys, uint8 HWC images)."""
    images = {key: obs.images[view] for key, view in CAMERAS.items()}
    state = {"observation/state": np.asarray(obs.state, np.float32), "observation/timestamp": float(obs.timestamp)}
    return {**images, **state, "prompt": prompt, **extra}


def client_pack(obj) -> bytes:
    """`obj` as openpi-client's packer writes it."""
    data = msgpack_numpy.packb(obj)
    assert data is not None  # packb returns the bytes (None only for a Packer with autoreset=False)
    return data


def steps(episode, decisions: int, every: int = H_A) -> Iterator[tuple[bool, Observation]]:
    """(decide?, observation) of every control step: a decision every `every` steps."""
    for j, obs in enumerate(observations(episode, range(every * decisions), ROBOT)):
        yield j % every == 0, obs


def run_local(policy: VAMPolicy, episode, decisions: int) -> list[np.ndarray]:
    """The in-process reference: reset, observe every step, decide every H_A steps."""
    policy.reset(episode.instruction)
    chunks = []
    for decide, obs in steps(episode, decisions):
        if decide:
            chunks.append(policy.infer(obs).actions)
        else:
            observe(policy, obs)
    return chunks


def run_remote(client: WebsocketClientPolicy, episode, decisions: int) -> list[dict]:
    """The same over the wire: observe-only requests between the decisions."""
    replies = []
    for decide, obs in steps(episode, decisions):
        if decide:
            replies.append(client.infer(request(obs, episode.instruction)))
        else:
            reply = client.infer(request(obs, episode.instruction, observe=True))
            assert reply.get("observed") is True, reply
    return replies


def assert_same_chunk(wire: np.ndarray, local: np.ndarray) -> None:
    """≤ 1e-6 relative (one more process running the same compiled programs)."""
    assert wire.dtype == np.float32 and wire.shape == local.shape == (H_A, ROBOT.dim)
    np.testing.assert_allclose(wire, local, rtol=1e-6, atol=1e-6 * float(np.max(np.abs(local))))


# ------------------------------------------------------------------ fixtures


@pytest.fixture(scope="module")
def server(vam_run):
    cameras = ",".join(f"{k}={v}" for k, v in CAMERAS.items())
    srv = Server(
        [
            "--checkpoint",
            str(vam_run),
            "--port",
            "0",
            "--set",
            f"cameras={cameras}",
            "--set",
            f"seed={SEED}",
            "--set",
            f"ttc.num_candidates={TTC.num_candidates}",
            "--set",
            f"ttc.rcs_times={TTC.rcs_times}",
            "--set",
            f"ttc.num_steps={TTC.num_steps}",
            "--set",
            "record_keys=episode,decision,branch",
        ]
    )
    yield srv
    srv.stop()


@pytest.fixture(scope="module")
def reference(vam_run):
    return VAMPolicy.from_checkpoint(vam_run, ttc=TTC, seed=SEED)


@pytest.fixture(scope="module")
def local_chunks(reference, episode):
    return run_local(reference, episode, decisions=2)


def client_of(server: Server) -> WebsocketClientPolicy:
    return bounded(WebsocketClientPolicy, server.host, server.port)


# ------------------------------------------------------------------ tests


def test_metadata_and_startup_lines(server):
    client = client_of(server)
    meta = client.get_server_metadata()
    assert meta["server"] == "tau0-jax" and meta["protocol"] == "openpi-websocket"
    assert meta["policy"]["views"] == ["head", "left_wrist"] and meta["policy"]["action_horizon"] == H_A
    assert meta["policy"]["action_dim"] == ROBOT.dim and meta["policy"]["ttc"]["num_candidates"] == 2
    assert meta["request"]["cameras"] == CAMERAS and meta["request"]["state_dim"] == ROBOT.dim
    assert any(line.startswith("serve: config {") for line in server.lines)
    assert any(line.startswith("serve: warm-up decision in") for line in server.lines)
    assert server.host == "127.0.0.1"


def test_chunks_over_the_wire_equal_in_process(server, local_chunks, episode):
    client = client_of(server)
    replies = bounded(run_remote, client, episode, 2)
    for i, (reply, local) in enumerate(zip(replies, local_chunks, strict=True)):
        assert set(reply) == {"actions", "server_timing", "episode", "decision", "branch"}
        assert (reply["episode"], reply["decision"], reply["branch"]) == (0, i, "rcs")  # the connection's own counters
        assert_same_chunk(reply["actions"], local)
        timing = reply["server_timing"]
        assert timing["infer_ms"] > 0 and timing["total_ms"] >= timing["infer_ms"] and timing["queue_ms"] >= 0
    # a reset request starts episode 1 on the same connection, as reset() does in process
    assert bounded(client.infer, {"reset": True, "prompt": episode.instruction})["reset"] is True
    first = next(obs for decide, obs in steps(episode, 1) if decide)
    again = bounded(client.infer, request(first, episode.instruction))
    assert (again["episode"], again["decision"]) == (1, 0)
    assert not np.allclose(again["actions"], local_chunks[0])  # episode 1's noise


def test_concurrent_clients_keep_their_own_episodes(server, reference):
    episodes = [synthetic.robot_episode(seed) for seed in (0, 1, 2)]
    want = [run_local(reference.clone(), ep, decisions=2) for ep in episodes]
    clients = [client_of(server) for _ in episodes]
    start = threading.Barrier(len(clients), timeout=60)
    got: dict[int, list[dict]] = {}

    def drive(i: int) -> None:
        start.wait()
        got[i] = run_remote(clients[i], episodes[i], 2)

    threads = [threading.Thread(target=drive, args=(i,), daemon=True) for i in range(len(clients))]
    for t in threads:
        t.start()
    deadline = time.monotonic() + 4 * CALL_TIMEOUT
    for t in threads:
        t.join(max(0.0, deadline - time.monotonic()))
        assert not t.is_alive(), "a client thread did not finish"
    assert sorted(got) == [0, 1, 2]
    for i in range(len(clients)):
        for j, (reply, local) in enumerate(zip(got[i], want[i], strict=True)):
            assert (reply["episode"], reply["decision"]) == (0, j)
            assert_same_chunk(reply["actions"], local)
    assert not np.allclose(want[0][1], want[1][1])  # the streams differ: each got its own


def test_malformed_requests_get_named_errors(server, local_chunks, episode):
    client = client_of(server)
    obs = next(o for decide, o in steps(episode, 1) if decide)
    good = request(obs, episode.instruction)

    def refused(req: dict) -> dict:
        reply = bounded(client.infer, req)
        assert "actions" not in reply and reply["error_kind"] == "request", reply
        return reply

    r = refused({**good, "observation/image": good["observation/image"].astype(np.float32)})
    assert r["error_key"] == "observation/image" and "float32" in r["error"] and "uint8" in r["error"]
    missing = dict(good)
    del missing["observation/wrist_image"]
    r = refused(missing)
    assert r["error_key"] == "observation/wrist_image" and "missing camera" in r["error"]
    assert "left_wrist" in r["error"]
    r = refused({**good, "observation/state": np.zeros(ROBOT.dim + 2, np.float32)})
    assert r["error_key"] == "observation/state" and f"{ROBOT.dim + 2} values" in r["error"]
    r = refused({**good, "observation/depth": np.zeros((4, 4), np.float32)})
    assert r["error_key"] == "observation/depth" and "not used" in r["error"]
    r = refused({**good, "observation/image": good["observation/image"][..., :1]})  # [H, W, 1]
    assert r["error_key"] == "observation/image" and "[64, 64, 1]" in r["error"]
    no_prompt = {k: v for k, v in good.items() if k != "prompt"}
    r = bounded(client_of(server).infer, no_prompt)  # a fresh connection: no episode to continue
    assert r["error_key"] == "prompt" and "no instruction" in r["error"]
    # none of them touched the episode: the next good request is the in-process first decision
    reply = bounded(client.infer, good)
    assert (reply["episode"], reply["decision"]) == (0, 0)
    assert_same_chunk(reply["actions"], local_chunks[0])


def test_garbage_on_a_raw_websocket(server, episode):
    obs = next(o for decide, o in steps(episode, 1) if decide)
    with connect(f"ws://{server.host}:{server.port}", open_timeout=30, compression=None, max_size=None) as ws:
        meta = msgpack_numpy.unpackb(ws.recv(timeout=30))
        assert meta["protocol"] == "openpi-websocket"
        for junk, says in (
            (b"\xc1\xc1 not msgpack", "not msgpack-numpy"),
            (client_pack([1, 2, 3]), "not a map"),
            ("a text frame", "text frame"),
        ):
            ws.send(junk)
            reply = msgpack_numpy.unpackb(ws.recv(timeout=CALL_TIMEOUT))
            assert reply["error_kind"] == "request" and says in reply["error"], reply
        ws.send(client_pack(request(obs, episode.instruction)))
        reply = msgpack_numpy.unpackb(ws.recv(timeout=CALL_TIMEOUT))
        assert "error" not in reply and reply["actions"].shape == (H_A, ROBOT.dim)


def test_healthz(server):
    with urllib.request.urlopen(f"http://{server.host}:{server.port}/healthz", timeout=30) as r:
        assert r.status == 200 and r.read() == b"OK\n"
    with pytest.raises(urllib.error.HTTPError):  # any other plain HTTP request is not a websocket handshake
        urllib.request.urlopen(f"http://{server.host}:{server.port}/", timeout=30)


def test_forked_vae_streams_keep_their_own_cache(episode):
    """Each connection's `VAMPolicy.clone` forks the video stream: with the causal VAE (its
    feature cache carried between calls) two forks fed interleaved give each one's latents alone."""
    base = make_stream_encoder("vae-tiny:0", sharding.make_mesh(MeshConfig(data=1, fsdp=-1, tensor=1)))
    assert_forks_keep_their_own_cache(base, (episode, synthetic.robot_episode(1)), ROBOT)


def test_sigterm_drains_and_exits_0(server, episode):
    """Last in the module (it stops the module's server): three decisions pipelined on one
    connection, SIGTERM once the first reply is in: the second (running by then) is answered
    with its chunk, the third with a chunk or a shutdown error, then the server exits 0."""
    obs = next(o for decide, o in steps(episode, 1) if decide)
    data = client_pack(request(obs, episode.instruction, reset=True))
    with connect(f"ws://{server.host}:{server.port}", open_timeout=30, compression=None, max_size=None) as ws:
        msgpack_numpy.unpackb(ws.recv(timeout=30))  # metadata
        for _ in range(3):
            ws.send(data)
        first = msgpack_numpy.unpackb(ws.recv(timeout=CALL_TIMEOUT))
        assert "actions" in first, first
        server.proc.send_signal(signal.SIGTERM)
        second = msgpack_numpy.unpackb(ws.recv(timeout=CALL_TIMEOUT))
        assert "actions" in second, second
        try:
            third = msgpack_numpy.unpackb(ws.recv(timeout=CALL_TIMEOUT))
            assert "actions" in third or third["error_kind"] == "shutdown", third
        except ConnectionClosed:
            pass  # the server closed before it read the third
    assert server.proc.wait(timeout=60) == 0
    server.wait_for(r"serve: stopped", 30)
    assert any("shutting down" in line for line in server.lines)
    assert any(re.search(r"serve: connection \d+ closed", line) for line in server.lines)
