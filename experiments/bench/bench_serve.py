"""`tau0 serve` under load: decisions per second and p50 / p99 latency over the wire (the
real `openpi_client` WebsocketClientPolicy against a `tau0 serve` subprocess on loopback) vs
the same decisions in process (`VAMPolicy.infer`), with 1 and 4 concurrent clients.

    .venv/bin/python experiments/bench/bench_serve.py [--checkpoint RUN] [--requests 100] [--max-seconds 60]

Without --checkpoint it builds the policy tests' tiny run (synthetic shards with the
pixel-pool encoder, `experiments/vam_tiny_demo.py`, random weights: two 64x64 views, chunks of
12 actions) in a temporary directory. The phases run one after the other (in process first,
then the server is started, warmed up and loaded), so they never share the cores; each is
bounded by `requests` decisions in all and `max_seconds`. Every request is a decision on
fresh random camera images, timestamps a chunk apart (the same sequence in every phase), plain
sampling (N = 1, `tau0 serve`'s default without ACVS).

Latency is what the caller waits for one decision: `policy.infer` in process; the client's
`infer` over the wire (pack, send, queue, decision, reply, unpack). With 4 clients the
server runs one decision at a time (one lock), so a request's latency includes the others'
decisions it queued behind and requests/s stays that of one stream. The server's own split
(`server_timing`: decode, queue, infer) is reported as p50s.
"""

from __future__ import annotations

import argparse
import dataclasses
import json
import os
import queue
import re
import signal
import subprocess
import sys
import tempfile
import threading
import time
from pathlib import Path

os.environ.setdefault("JAX_PLATFORMS", "cpu")  # before JAX is imported

import jax
import jax.numpy as jnp
import numpy as np
from openpi_client.websocket_client_policy import WebsocketClientPolicy

from data_pipeline import encode, pipeline, shards, synthetic
from data_pipeline.loader import Loader
from experiments.vam_tiny_demo import config as vam_tiny_demo
from tau0_jax import configs
from tau0_jax.configs import LoaderConfig
from tau0_jax.models import params as P
from tau0_jax.policy import Observation, VAMPolicy
from tau0_jax.tasks import registry
from tau0_jax.train.checkpoint import Checkpointer
from tau0_jax.train.state import TrainState

REPO = Path(__file__).resolve().parent.parent.parent
START_TIMEOUT = 600.0  # s: the server imports JAX, loads the run and compiles its warm-up decision


def tiny_run(directory: Path) -> str:
    """A one-checkpoint random-weight vam_tiny_demo run on a tiny synthetic shard set (what
    tests/policy's `vam_run` fixture trains "on"); returns the run directory."""
    shard_dir = directory / "shards"
    shard_dir.mkdir(parents=True)
    shards.check_build_record(shard_dir, pipeline.build_record("pixel-pool:8", "hash", None))
    synthetic.tiny_shard_set(shard_dir, n_robot=2, n_failure=1, n_umi=0, n_ego=0, encoder=encode.PixelPoolEncoder(8))
    cfg = vam_tiny_demo()
    assert isinstance(cfg.data, LoaderConfig)
    run_dir = directory / "vam"
    data = dataclasses.replace(cfg.data, shard_dirs=(str(shard_dir),), num_workers=0)
    cfg = dataclasses.replace(
        cfg,
        data=data,
        batch=dataclasses.replace(cfg.batch, views=2),
        train=dataclasses.replace(cfg.train, run_dir=str(run_dir)),
    )
    rng = np.random.default_rng(0)
    flat = {}
    for path, leaf in P.flatten(P.abstract_params(registry.trainable("vam").init_boxed, cfg.model)).items():
        fan_in = leaf.shape[-2] if path.endswith("kernel") and len(leaf.shape) >= 2 else 1
        scale = 1.0 / np.sqrt(fan_in) if path.endswith("kernel") else 0.1
        base = 1.0 if path.endswith("scale") else 0.0
        flat[path] = jnp.asarray((base + scale * rng.standard_normal(leaf.shape)).astype(leaf.dtype))
    state = TrainState(
        step=jnp.int32(1),
        params=P.unflatten(flat),
        opt_state=(),
        rng=jax.random.key_data(jax.random.key(0)),
        skipped=jnp.int32(0),
    )
    stats = Loader(data, process_index=0, process_count=1).stats
    ckpt = Checkpointer(str(run_dir / "checkpoints"), async_checkpointing=False)
    ckpt.save(state, data_state={}, config=configs.to_dict(cfg), stats={"shard_sets": [str(shard_dir)], "stats": stats})
    ckpt.close()
    return str(run_dir)


def _summary(latencies_s: list[float], wall_s: float) -> dict:
    ms = np.asarray(latencies_s) * 1e3
    return {
        "requests": int(ms.size),
        "requests_per_s": float(ms.size / wall_s),
        "p50_ms": float(np.percentile(ms, 50)),
        "p99_ms": float(np.percentile(ms, 99)),
        "mean_ms": float(ms.mean()),
    }


class _Stream:
    """The decision requests of one client: random images of `views`, zero state, timestamps
    one chunk apart."""

    def __init__(self, views: list[str], size: tuple[int, int], state_dim: int, chunk_s: float, seed: int):
        self.views, self.size, self.state_dim, self.chunk_s = views, size, state_dim, chunk_s
        self.rng = np.random.default_rng(seed)

    def observation(self, k: int) -> Observation:
        images = {v: self.rng.integers(0, 256, (*self.size, 3), dtype=np.uint8) for v in self.views}
        return Observation(images=images, state=np.zeros(self.state_dim), timestamp=k * self.chunk_s)

    @staticmethod
    def request(obs: Observation, prompt: str) -> dict:
        out: dict = {f"observation/images/{v}": img for v, img in obs.images.items()}
        return {**out, "observation/state": obs.state, "observation/timestamp": obs.timestamp, "prompt": prompt}


def in_process(run: str, requests: int, max_seconds: float, prompt: str) -> tuple[dict, dict]:
    """(the in-process phase's summary, the policy's geometry for the streams)."""
    policy = VAMPolicy.from_checkpoint(run)
    geometry = {
        "views": list(policy.spec.views),
        "size": tuple(policy.spec.image_size),
        "state_dim": policy.robot.dim,
        "chunk_s": policy.horizon / policy.control_hz,
    }
    stream = _Stream(**geometry, seed=0)
    policy.reset(prompt)
    policy.infer(stream.observation(0))  # compiles
    policy.reset(prompt)
    latencies, t0 = [], time.perf_counter()
    for k in range(requests):
        obs = stream.observation(k)
        t = time.perf_counter()
        policy.infer(obs)
        latencies.append(time.perf_counter() - t)
        if time.perf_counter() - t0 > max_seconds:
            break
    return _summary(latencies, time.perf_counter() - t0), geometry


class _ServerProcess:
    """`tau0 serve --checkpoint RUN --port 0` with its output read by a thread."""

    def __init__(self, run: str):
        env = dict(os.environ, PYTHONPATH=str(REPO) + os.pathsep + os.environ.get("PYTHONPATH", ""))
        cmd = [sys.executable, "-m", "tau0_jax.commands.cli", "serve", "--checkpoint", run, "--port", "0"]
        self.proc = subprocess.Popen(
            cmd, cwd=REPO, env=env, stdout=subprocess.PIPE, stderr=subprocess.STDOUT, text=True
        )
        self.lines: queue.Queue[str | None] = queue.Queue()
        threading.Thread(target=self._read, daemon=True).start()
        deadline = time.monotonic() + START_TIMEOUT
        while True:
            line = self.lines.get(timeout=max(0.01, deadline - time.monotonic()))
            if line is None:
                raise RuntimeError(f"tau0 serve exited with {self.proc.wait()} before listening")
            match = re.search(r"serve: listening on ws://([\d.]+):(\d+)", line)
            if match:
                self.host, self.port = match.group(1), int(match.group(2))
                return

    def _read(self) -> None:
        assert self.proc.stdout is not None
        for line in self.proc.stdout:
            self.lines.put(line.rstrip("\n"))
        self.lines.put(None)

    def stop(self) -> int:
        self.proc.send_signal(signal.SIGTERM)
        try:
            return self.proc.wait(timeout=120)
        except subprocess.TimeoutExpired:
            self.proc.kill()
            return self.proc.wait(timeout=30)


def over_the_wire(server: _ServerProcess, clients: int, requests: int, max_seconds: float, geometry, prompt: str):
    """`clients` threads, each its own connection sending its share of `requests` decisions."""
    conns = [WebsocketClientPolicy(server.host, server.port) for _ in range(clients)]
    for c in conns:  # each connection's first decision: its episode starts, nothing compiles
        c.infer(_Stream.request(_Stream(**geometry, seed=99).observation(0), prompt))
    per_client = max(1, requests // clients)
    latencies: list[list[float]] = [[] for _ in conns]
    timing: list[list[dict]] = [[] for _ in conns]
    start = threading.Barrier(clients + 1, timeout=60)
    refused: list[str] = []

    def drive(i: int) -> None:
        stream = _Stream(**geometry, seed=i)
        reqs = [_Stream.request(stream.observation(k + 1), prompt) for k in range(per_client)]
        start.wait()
        stop_at = time.perf_counter() + max_seconds
        for req in reqs:
            t = time.perf_counter()
            reply = conns[i].infer(req)
            latencies[i].append(time.perf_counter() - t)
            if "error" in reply:
                refused.append(reply["error"])
                return
            timing[i].append(reply["server_timing"])
            if time.perf_counter() > stop_at:
                return

    threads = [threading.Thread(target=drive, args=(i,), daemon=True) for i in range(clients)]
    for t in threads:
        t.start()
    start.wait()
    t0 = time.perf_counter()
    for t in threads:
        t.join(max_seconds + 120)
        if t.is_alive():
            raise RuntimeError("a bench client did not finish")
    wall = time.perf_counter() - t0
    if refused:
        raise RuntimeError(f"the server refused a bench request: {refused[0]}")
    for c in conns:
        c._ws.close()  # openpi-client has no close(); its connection object does
    out = _summary([x for lat in latencies for x in lat], wall)
    flat = [s for per in timing for s in per]
    for key in ("decode_ms", "queue_ms", "infer_ms"):
        out[f"server_{key.removesuffix('_ms')}_p50_ms"] = float(np.median([s[key] for s in flat]))
    return out


def main(checkpoint: str | None = None, requests: int = 100, max_seconds: float = 60.0) -> dict:
    with tempfile.TemporaryDirectory(prefix="bench_serve_") as tmp:
        run = checkpoint or tiny_run(Path(tmp))
        prompt = "bench"
        local, geometry = in_process(run, requests, max_seconds, prompt)
        server = _ServerProcess(run)
        try:
            one = over_the_wire(server, 1, requests, max_seconds, geometry, prompt)
            four = over_the_wire(server, 4, requests, max_seconds, geometry, prompt)
        finally:
            code = server.stop()
    results = {
        "checkpoint": checkpoint or "tiny (vam_tiny_demo, random weights)",
        "devices": f"{jax.device_count()} x {jax.devices()[0].platform}",
        "in_process": local,
        "wire_1_client": one,
        "wire_4_clients": four,
        "wire_overhead_p50_ms": one["p50_ms"] - local["p50_ms"],
        "server_exit_code": code,
    }
    rows = [("in process", local), ("over the wire, 1 client", one), ("over the wire, 4 clients", four)]
    print("| | requests | requests/s | p50 ms | p99 ms |")
    print("|---|---|---|---|---|")
    for name, r in rows:
        print(f"| {name} | {r['requests']} | {r['requests_per_s']:.1f} | {r['p50_ms']:.2f} | {r['p99_ms']:.2f} |")
    print(json.dumps(results, indent=1))
    return results


if __name__ == "__main__":
    parser = argparse.ArgumentParser(description=(__doc__ or "").split("\n\n")[0])
    parser.add_argument("--checkpoint", default=None, help="VAM run to serve (default: build the tiny one)")
    parser.add_argument("--requests", type=int, default=100, help="decisions per phase, over all clients")
    parser.add_argument("--max-seconds", type=float, default=60.0, help="time limit of each phase")
    a = parser.parse_args()
    main(a.checkpoint, a.requests, a.max_seconds)
