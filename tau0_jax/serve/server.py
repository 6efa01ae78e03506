"""`PolicyServer`: one policy behind openpi's websocket protocol (asyncio + `websockets`).

    server = PolicyServer(policy.clone, ServeConfig(port=0), views=policy.spec.views,
                          state_dim=policy.robot.dim, metadata={...})
    server.run(on_ready=print)          # blocks until SIGTERM / SIGINT, then drains

A connection: the server sends the metadata map (`metadata`, plus "server", "protocol" and
the request mapping under "request"), then answers each request with one reply, in order
(`tau0_jax.serve.protocol` decodes and checks it; docs/deployment.md has the protocol):

    decision   the chunk under actions_key, the record keys asked for, "server_timing"
    observe    {"observed": true, "server_timing"}: cameras streamed in, no decision
    reset      {"reset": true, "prompt": ..., "server_timing"}: a new episode, no observation
    refused    {"error": message, "error_kind", "error_key", "server_timing"}; the connection stays
               open; a malformed request ("request") is refused before the policy sees it, so
               the connection's episode is as it was

Episodes: every connection has a policy of its own, `make_policy()` (called on its first
request; `VAMPolicy.clone` shares the loaded model), so each connection's video stream,
memory and noise counters (seed, episode, decision) are its own: the same requests on a fresh
connection give a fresh in-process policy's chunks. The first request's prompt starts
episode 0; a new prompt or a reset flag starts the next; a reconnect starts over.

Queueing: one `asyncio.Lock` around the policies and one worker thread that runs them, so
decisions of concurrent connections run one at a time, in arrival order; the event loop
stays free meanwhile (handshakes, health checks, pings). `server_timing.queue_ms` is the
wait for the lock.

Health: plain HTTP `GET /healthz` on the same port answers 200 "OK" (503 while draining).

Shutdown: SIGTERM or SIGINT stops the server: the decision in flight finishes and its reply
is sent, requests still queued get {"error_kind": "shutdown"}, new connections get HTTP 503,
then every connection is closed (1001, going away) and `run` returns (within
`drain_timeout_s`).

Logging (`logging.getLogger("tau0_jax.serve")`): one line when a connection opens, one when it
closes (duration, requests by kind, refusals, mean decision time).
"""

from __future__ import annotations

import asyncio
import concurrent.futures
import dataclasses
import http
import itertools
import logging
import signal
import time
from collections.abc import Callable, Sequence
from typing import Any

from websockets.asyncio.server import ServerConnection
from websockets.asyncio.server import serve as websocket_serve
from websockets.exceptions import ConnectionClosed
from websockets.http11 import Request as HTTPRequest
from websockets.http11 import Response

from tau0_jax.configs.serve import ServeConfig
from tau0_jax.policy.api import Observation, Policy, observe
from tau0_jax.serve.protocol import Request, RequestError, RequestMapping, error_reply, pack

__all__ = ["PROTOCOL", "PolicyServer"]

PROTOCOL = "openpi-websocket"  # openpi_client.websocket_client_policy speaks it
log = logging.getLogger("tau0_jax.serve")


@dataclasses.dataclass
class _Session:
    """One connection: its policy (made on its first request), episode and counters."""

    id: int
    peer: str
    opened: float = dataclasses.field(default_factory=time.monotonic)
    policy: Policy | None = None
    prompt: str | None = None  # the running episode's instruction (None: no episode yet)
    episode_t0: float = 0.0  # server clock at the episode's start (the fallback timestamps)
    counts: dict[str, int] = dataclasses.field(default_factory=lambda: {"infer": 0, "observe": 0, "reset": 0})
    refused: int = 0
    infer_s: float = 0.0  # total time in policy.infer
    prev_total_ms: float | None = None  # the previous request's receive-to-sent time


class PolicyServer:
    """See the module docstring. `make_policy()` -> a `tau0_jax.policy.api.Policy` (one per
    connection); `views` are the camera views it takes (the mapping's targets), `state_dim`
    the length of its state vector (None: not checked before the policy)."""

    def __init__(
        self,
        make_policy: Callable[[], Policy],
        cfg: ServeConfig,
        *,
        views: Sequence[str],
        state_dim: int | None,
        metadata: dict[str, Any] | None = None,
    ):
        self.cfg = cfg
        self.make_policy = make_policy
        self.mapping = RequestMapping(cfg, views, state_dim)
        self.metadata = {"server": "tau0-jax", "protocol": PROTOCOL, **(metadata or {})}
        self.metadata["request"] = self.mapping.describe()
        pack(self.metadata)  # refuse metadata the wire cannot carry now, not at the first connection
        self.url: str | None = None  # ws://host:port once listening
        self._ids = itertools.count(1)
        self._draining = False
        self._pending = 0  # requests received and not yet answered
        self._lock: asyncio.Lock | None = None
        self._idle: asyncio.Event | None = None
        self._stop: asyncio.Event | None = None
        self._worker: concurrent.futures.ThreadPoolExecutor | None = None  # runs the policies, one call at a time

    # ------------------------------------------------------------------ lifecycle

    def run(self, on_ready: Callable[[str], None] | None = None) -> None:
        """Serve until SIGTERM / SIGINT (or `stop()`), then drain; `on_ready(url)` once listening."""
        asyncio.run(self.serve(on_ready))

    async def serve(self, on_ready: Callable[[str], None] | None = None) -> None:
        """`run` as a coroutine (installs the SIGTERM / SIGINT handlers on the running loop)."""
        loop = asyncio.get_running_loop()
        self._lock, self._idle, self._stop = asyncio.Lock(), asyncio.Event(), asyncio.Event()
        self._idle.set()
        self._worker = concurrent.futures.ThreadPoolExecutor(1, thread_name_prefix="tau0-serve-policy")
        for sig in (signal.SIGTERM, signal.SIGINT):
            loop.add_signal_handler(sig, self.stop)
        try:
            async with websocket_serve(
                self._connection,
                self.cfg.host,
                self.cfg.port,
                process_request=self._http,
                compression=None,
                max_size=int(self.cfg.max_message_mb * 2**20),
            ) as server:
                host, port = next(iter(server.sockets)).getsockname()[:2]
                self.url = f"ws://[{host}]:{port}" if ":" in host else f"ws://{host}:{port}"
                if on_ready is not None:
                    on_ready(self.url)
                await self._stop.wait()
                await self._drain()
            log.info("serve: stopped")
        finally:
            for sig in (signal.SIGTERM, signal.SIGINT):
                loop.remove_signal_handler(sig)
            self._worker.shutdown(wait=False, cancel_futures=True)

    def stop(self) -> None:
        """Begin the shutdown (from the event loop's thread; the signal handlers call it)."""
        if self._stop is not None:
            self._stop.set()

    async def _drain(self) -> None:
        assert self._idle is not None
        self._draining = True
        log.info("serve: shutting down: finishing %d request(s) in flight", self._pending)
        try:
            async with asyncio.timeout(self.cfg.drain_timeout_s):
                await self._idle.wait()
        except TimeoutError:
            log.warning("serve: %d request(s) still running after %.0f s", self._pending, self.cfg.drain_timeout_s)

    def _http(self, connection: ServerConnection, request: HTTPRequest) -> Response | None:
        """websockets' process_request hook: the health check, and 503 while draining."""
        if request.path.split("?", 1)[0] == "/healthz":
            if self._draining:
                return connection.respond(http.HTTPStatus.SERVICE_UNAVAILABLE, "draining\n")
            return connection.respond(http.HTTPStatus.OK, "OK\n")
        if self._draining:
            return connection.respond(http.HTTPStatus.SERVICE_UNAVAILABLE, "the server is shutting down\n")
        return None

    # ------------------------------------------------------------------ connections

    async def _connection(self, ws: ServerConnection) -> None:
        peer = ws.remote_address
        session = _Session(next(self._ids), f"{peer[0]}:{peer[1]}" if peer else "?")
        log.info("serve: connection %d open from %s", session.id, session.peer)
        try:
            await ws.send(pack(self.metadata))
            async for message in ws:
                t0 = time.perf_counter()
                self._begin()
                try:
                    await ws.send(await self._respond(session, message))
                finally:
                    self._end()
                session.prev_total_ms = 1e3 * (time.perf_counter() - t0)
        except ConnectionClosed:
            pass  # the client went away mid-request: nothing to answer
        finally:
            c = session.counts
            mean = f"{1e3 * session.infer_s / c['infer']:.1f} ms" if c["infer"] else "-"
            log.info(
                "serve: connection %d closed (%s, code %s) after %.1f s: %d requests (%d decisions, %d observe, "
                "%d reset), %d refused; mean decision %s",
                session.id,
                session.peer,
                ws.close_code,
                time.monotonic() - session.opened,
                sum(c.values()) + session.refused,
                c["infer"],
                c["observe"],
                c["reset"],
                session.refused,
                mean,
            )

    def _begin(self) -> None:
        assert self._idle is not None
        self._pending += 1
        self._idle.clear()

    def _end(self) -> None:
        assert self._idle is not None
        self._pending -= 1
        if self._pending == 0:
            self._idle.set()

    async def _respond(self, session: _Session, message: bytes | str) -> bytes:
        """The packed reply to one message (never raises for a bad request)."""
        assert self._lock is not None and self._worker is not None
        t0 = time.perf_counter()
        timing: dict[str, float] = {}
        try:
            request = self.mapping.decode(message)
            timing["decode_ms"] = 1e3 * (time.perf_counter() - t0)
            t_wait = time.perf_counter()
            async with self._lock:
                timing["queue_ms"] = 1e3 * (time.perf_counter() - t_wait)
                if self._draining:
                    reply = error_reply("the server is shutting down; the request was not run", "shutdown")
                else:
                    loop = asyncio.get_running_loop()
                    reply, policy_s = await loop.run_in_executor(self._worker, self._apply, session, request)
                    timing["infer_ms"] = 1e3 * policy_s
        except RequestError as e:
            reply = error_reply(str(e), "request", e.key)
        except (ValueError, LookupError) as e:  # the policy refused the observation (PolicyError, ...)
            reply = error_reply(f"{type(e).__name__}: {e}", "policy")
        except Exception as e:  # a bug must not take the server down: reply, log the traceback
            log.exception("serve: connection %d: internal error", session.id)
            reply = error_reply(f"internal server error: {type(e).__name__}: {e}", "internal")
        if "error" in reply:
            session.refused += 1
        timing["total_ms"] = 1e3 * (time.perf_counter() - t0)
        if session.prev_total_ms is not None:
            timing["prev_total_ms"] = session.prev_total_ms
        reply["server_timing"] = timing
        try:
            return pack(reply)
        except (TypeError, ValueError) as e:  # a record value msgpack cannot carry
            session.refused += 1
            return pack(error_reply(f"the reply cannot be packed: {e}", "internal") | {"server_timing": timing})

    def _apply(self, session: _Session, request: Request) -> tuple[dict[str, Any], float]:
        """Run one checked request on the session's policy (on the worker thread, under the
        lock): (reply without timing, seconds in the policy)."""
        if session.policy is None:
            session.policy = self.make_policy()
        policy = session.policy
        c = self.cfg
        prompt = request.prompt if request.prompt is not None else (session.prompt or c.default_prompt)
        if prompt is None:
            raise RequestError(
                f"no instruction: send {c.prompt_key!r} with the first request (or start the server with "
                "--set default_prompt=...)",
                c.prompt_key,
            )
        t0 = time.perf_counter()
        if request.reset or prompt != session.prompt:
            policy.reset(prompt)
            session.prompt, session.episode_t0 = prompt, time.monotonic()
        if request.kind == "reset":
            session.counts["reset"] += 1
            return {"reset": True, "prompt": prompt}, time.perf_counter() - t0
        assert request.state is not None
        timestamp = request.timestamp if request.timestamp is not None else time.monotonic() - session.episode_t0
        obs = Observation(images=request.images, state=request.state, timestamp=timestamp)
        if request.kind == "observe":
            observe(policy, obs)
            session.counts["observe"] += 1
            return {"observed": True}, time.perf_counter() - t0
        chunk = policy.infer(obs)
        elapsed = time.perf_counter() - t0
        session.counts["infer"] += 1
        session.infer_s += elapsed
        return self.mapping.reply(chunk), elapsed
