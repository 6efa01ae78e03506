"""`RemotePolicy`: a policy that lives behind a policy server (`tau0 serve`, or any server of
openpi's websocket protocol), driven over the wire through the policy interface
(`tau0_jax.policy.api`), so `tau0 eval --set variants=remote` reproduces a closed loop over the
network that an in-process `vam` row runs locally.

Each episode's first request carries the reset flag, so the server starts a new episode
even on the same instruction (its noise keys count episodes per connection, as one
in-process policy counts its `reset` calls); `observe` sends observe-only requests between
decisions, as the evaluation loop hands a streaming policy every video frame. An error
reply raises `RemotePolicyError` with the server's message and the key it names. The chunk
comes back in the robot's units; every other reply key (`record_keys` the server copies:
branch, gamma, scores, …) goes into the chunk's record, and the server's timings into
`record["timings"]` in seconds.
"""

from __future__ import annotations

from typing import Any

import numpy as np
from websockets.sync.client import connect

from tau0_jax.configs.serve import RemotePolicyConfig
from tau0_jax.policy.api import ActionChunk, Observation
from tau0_jax.serve.protocol import pack, unpack

__all__ = ["RemotePolicy", "RemotePolicyError"]


class RemotePolicyError(RuntimeError):
    """The server refused a request (its message, the request key it names) or went away."""


class RemotePolicy:
    needs_images = True

    def __init__(self, cfg: RemotePolicyConfig | None = None):
        self.cfg = cfg if cfg is not None else RemotePolicyConfig()
        try:
            self._ws = connect(
                self.cfg.url,
                open_timeout=self.cfg.timeout_s,
                compression=None,
                max_size=None,
                close_timeout=10,
                legacy=True,  # a connection held across calls, closed by close()
            )
        except (OSError, TimeoutError) as e:
            raise RemotePolicyError(f"cannot connect to the policy server at {self.cfg.url}: {e}") from e
        self.metadata: dict[str, Any] = unpack(self._recv())
        served = self.metadata.get("policy") or {}
        self.horizon: int | None = served.get("action_horizon")
        self.served = served  # what the server says it serves (checkpoint, views, TTC, …)
        self._keys = self.cfg.camera_keys()
        self.instruction = ""
        self._first = True

    def _recv(self) -> bytes:
        try:
            data = self._ws.recv(timeout=self.cfg.timeout_s)
        except TimeoutError as e:
            raise RemotePolicyError(f"{self.cfg.url}: no reply within {self.cfg.timeout_s:g} s") from e
        except Exception as e:  # the connection closed
            raise RemotePolicyError(f"{self.cfg.url}: the connection closed: {e}") from e
        if isinstance(data, str):
            raise RemotePolicyError(f"{self.cfg.url}: replied with a text frame, not msgpack: {data[:200]!r}")
        return data

    def _request(self, obs: Observation, **flags: bool) -> dict[str, Any]:
        c = self.cfg
        msg: dict[str, Any] = {
            self._keys.get(v, f"observation/images/{v}"): np.asarray(im) for v, im in obs.images.items()
        }
        msg[c.state_key] = np.asarray(obs.state, np.float32)
        msg[c.timestamp_key] = float(obs.timestamp)
        msg[c.prompt_key] = self.instruction
        if self._first:
            msg[c.reset_key] = True
        for flag, on in flags.items():
            if on:
                msg[getattr(c, f"{flag}_key")] = True
        self._ws.send(pack(msg))
        reply = unpack(self._recv())
        if not isinstance(reply, dict):
            raise RemotePolicyError(f"{self.cfg.url}: the reply is a {type(reply).__name__}, not a map")
        if "error" in reply:
            key = reply.get("error_key")
            where = f" (request key {key!r})" if key else ""
            raise RemotePolicyError(f"{self.cfg.url} refused the request{where}: {reply['error']}")
        self._first = False
        return reply

    def reset(self, instruction: str) -> None:
        self.instruction = instruction
        self._first = True  # the next request starts the server's episode

    def observe(self, obs: Observation) -> None:
        reply = self._request(obs, observe=True)
        if reply.get("observed") is not True:
            raise RemotePolicyError(f"{self.cfg.url}: an observe-only request got {sorted(reply)}, not 'observed'")

    def infer(self, obs: Observation) -> ActionChunk:
        reply = self._request(obs)
        if self.cfg.actions_key not in reply:
            raise RemotePolicyError(f"{self.cfg.url}: the reply has no {self.cfg.actions_key!r}: keys {sorted(reply)}")
        actions = np.asarray(reply.pop(self.cfg.actions_key), np.float32)
        timing = reply.get("server_timing") or {}
        reply["timings"] = {
            f"server_{k.removesuffix('_ms')}_s": v / 1e3 for k, v in timing.items() if isinstance(v, (int, float))
        }
        return ActionChunk(actions, reply)

    def close(self) -> None:
        self._ws.close()
