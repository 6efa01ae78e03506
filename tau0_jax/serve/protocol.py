"""The wire format of `tau0 serve`: openpi's websocket policy protocol (`openpi-client`).

Every message is a msgpack map; NumPy arrays and scalars travel as openpi-client's
`msgpack_numpy` encodes them (an array: {b"__ndarray__": True, b"data": raw bytes,
b"dtype": dtype.str, b"shape": [...]}; a scalar: {b"__npgeneric__": True, b"data": value,
b"dtype": dtype.str}), so `pack` / `unpack` here and `openpi_client.msgpack_numpy` read each
other's bytes. Object, void and complex arrays are refused both ways.

`RequestMapping` turns one request dict into a `Request` (the policy's views, state vector,
instruction, clock, reset / observe flags) under a `ServeConfig`, checking every key, dtype
and shape first, so a refused request leaves the connection's episode as it was; and turns
a chunk into the reply dict. A request key is looked up flat ("observation/image") and, when
absent, as a path through nested maps ({"observation": {"image": ...}}). docs/deployment.md
has the whole protocol.
"""

from __future__ import annotations

import dataclasses
import math
from collections.abc import Mapping, Sequence
from typing import Any

import msgpack
import numpy as np

from tau0_jax.configs.serve import ServeConfig
from tau0_jax.policy.api import ActionChunk

__all__ = ["Request", "RequestError", "RequestMapping", "error_reply", "pack", "unpack"]

_REFUSED_KINDS = ("O", "V", "c")  # object (pointers), void (records), complex


class RequestError(ValueError):
    """A request the server cannot use; `key` is the request key at fault (None: the whole message)."""

    def __init__(self, message: str, key: str | None = None):
        super().__init__(message)
        self.key = key


# ------------------------------------------------------------------ msgpack-numpy


def _encode(obj: Any) -> Any:
    if isinstance(obj, (np.ndarray, np.generic)) and obj.dtype.kind in _REFUSED_KINDS:
        raise TypeError(f"cannot send a {obj.dtype} array over msgpack-numpy")
    if isinstance(obj, np.ndarray):
        return {b"__ndarray__": True, b"data": obj.tobytes(), b"dtype": obj.dtype.str, b"shape": obj.shape}
    if isinstance(obj, np.generic):
        return {b"__npgeneric__": True, b"data": obj.item(), b"dtype": obj.dtype.str}
    raise TypeError(f"cannot send a {type(obj).__name__} over msgpack-numpy")


def _decode(obj: dict) -> Any:
    if b"__ndarray__" in obj:
        dtype = np.dtype(obj[b"dtype"])
        if dtype.kind in _REFUSED_KINDS:
            raise ValueError(f"{dtype} arrays are not accepted")
        shape = tuple(obj[b"shape"])
        data = obj[b"data"]
        need = dtype.itemsize * math.prod(shape)
        if len(data) != need:
            raise ValueError(f"a {dtype} array of shape {list(shape)} needs {need} bytes, the message has {len(data)}")
        return np.frombuffer(data, dtype=dtype).reshape(shape)
    if b"__npgeneric__" in obj:
        return np.dtype(obj[b"dtype"]).type(obj[b"data"])
    return obj


def pack(obj: Any) -> bytes:
    """One message: `obj` (dicts, lists, str, numbers, None, NumPy arrays and scalars) as msgpack-numpy."""
    data = msgpack.packb(obj, default=_encode)
    assert data is not None  # packb returns the bytes (None only for a Packer with autoreset=False)
    return data


def unpack(data: bytes) -> Any:
    """The message `pack` (or openpi-client's packer) wrote; arrays are read-only views of `data`."""
    return msgpack.unpackb(data, object_hook=_decode)


# ------------------------------------------------------------------ requests


@dataclasses.dataclass(frozen=True)
class Request:
    """One checked request. kind: "reset" (a reset flag and no observation), "observe" (an
    observation to stream in, no decision) or "infer" (an observation and a decision)."""

    kind: str
    images: dict[str, np.ndarray]  # view -> uint8 [H, W, 3]
    state: np.ndarray | None  # float64 [D], the state keys concatenated
    prompt: str | None
    timestamp: float | None
    reset: bool


def _describe(value: Any) -> str:
    if isinstance(value, np.ndarray):
        return f"a {value.dtype} array of shape {list(value.shape)}"
    if isinstance(value, np.generic):
        return f"a {value.dtype} scalar"
    text = repr(value)
    return f"{type(value).__name__} {text if len(text) <= 40 else text[:37] + '...'}"


class RequestMapping:
    """A `ServeConfig`'s mapping for a policy with camera `views` and a state of `state_dim`
    values (None: not checked here, the policy checks it)."""

    def __init__(self, cfg: ServeConfig, views: Sequence[str], state_dim: int | None):
        self.cfg = cfg
        self.cameras = cfg.camera_keys(tuple(views))  # request key -> view
        self.state_dim = state_dim
        self.known = {*self.cameras, *cfg.state_keys, cfg.prompt_key, cfg.timestamp_key, cfg.reset_key, cfg.observe_key}

    def describe(self) -> dict[str, Any]:
        """The mapping as the connection metadata states it (docs/deployment.md)."""
        c = self.cfg
        return {
            "cameras": dict(self.cameras),
            "image_layout": c.image_layout,
            "state_keys": list(c.state_keys),
            "state_dim": self.state_dim,
            "prompt_key": c.prompt_key,
            "default_prompt": c.default_prompt,
            "timestamp_key": c.timestamp_key,
            "reset_key": c.reset_key,
            "observe_key": c.observe_key,
            "unknown_keys": c.unknown_keys,
            "actions_key": c.actions_key,
            "record_keys": list(c.record_keys),
        }

    def decode(self, message: bytes | str) -> Request:
        """Check and convert one websocket message; a `RequestError` names what is wrong."""
        if isinstance(message, str):
            raise RequestError("a text frame: requests are binary msgpack-numpy maps (openpi-client's packer)")
        try:
            msg = unpack(message)
        except Exception as e:  # noqa: BLE001 msgpack raises many types (ExtraData, FormatError, ValueError, ...)
            raise RequestError(
                f"the request is not msgpack-numpy ({type(e).__name__}: {e}); send openpi-client's packed dict"
            ) from None
        if not isinstance(msg, dict):
            raise RequestError(f"the request is {_describe(msg)}, not a map of observation keys")
        found, unknown = _flatten(msg, self.known)
        if unknown and self.cfg.unknown_keys == "error":
            raise RequestError(
                f"request key(s) {unknown} are not used by this server's mapping; it reads {sorted(self.known)} "
                "(set unknown_keys=ignore to drop them)",
                key=unknown[0],
            )
        c = self.cfg
        reset = _flag(found, c.reset_key)
        observe_only = _flag(found, c.observe_key)
        prompt = found.get(c.prompt_key)
        if prompt is not None and not isinstance(prompt, str):
            raise RequestError(
                f"{c.prompt_key!r} must be a str (the instruction), got {_describe(prompt)}", c.prompt_key
            )
        observation_keys = [k for k in (*self.cameras, *c.state_keys) if k in found]
        if reset and not observation_keys and not observe_only:
            return Request("reset", {}, None, prompt, None, True)
        images = {self.cameras[k]: self._image(k, found) for k in self.cameras}
        state = self._state(found)
        timestamp = found.get(c.timestamp_key)
        if timestamp is not None:
            if not _is_number(timestamp):
                raise RequestError(
                    f"{c.timestamp_key!r} must be a number of seconds, got {_describe(timestamp)}", c.timestamp_key
                )
            timestamp = float(timestamp)
            if not math.isfinite(timestamp):
                raise RequestError(f"{c.timestamp_key!r} is {timestamp}, not a finite time", c.timestamp_key)
        return Request("observe" if observe_only else "infer", images, state, prompt, timestamp, reset)

    def _image(self, key: str, found: Mapping[str, Any]) -> np.ndarray:
        view = self.cameras[key]
        if key not in found:
            raise RequestError(
                f"missing camera key {key!r} (view {view!r}); the request has {sorted(found)}, the mapping needs "
                f"{sorted(self.cameras)}",
                key,
            )
        x = found[key]
        chw = self.cfg.image_layout == "chw"
        layout = "[3, H, W]" if chw else "[H, W, 3]"
        ok = isinstance(x, np.ndarray) and x.dtype == np.uint8 and x.ndim == 3 and x.shape[0 if chw else 2] == 3
        if not ok or min(x.shape) == 0:
            raise RequestError(
                f"camera {key!r} (view {view!r}) must be a uint8 {layout} array, got {_describe(x)}", key
            )
        return np.ascontiguousarray(x.transpose(1, 2, 0)) if chw else x

    def _state(self, found: Mapping[str, Any]) -> np.ndarray:
        parts = []
        for key in self.cfg.state_keys:
            if key not in found:
                raise RequestError(
                    f"missing state key {key!r}; the request has {sorted(found)}, the state is "
                    f"{list(self.cfg.state_keys)} concatenated",
                    key,
                )
            x = found[key]
            if _is_number(x) or (isinstance(x, list) and x and all(_is_number(v) for v in x)):
                x = np.asarray(x if isinstance(x, list) else [x], np.float64)
            if not isinstance(x, np.ndarray) or x.dtype.kind not in "iuf" or x.ndim > 1:
                raise RequestError(f"state {key!r} must be a 1-D numeric array, got {_describe(x)}", key)
            x = x.astype(np.float64).reshape(-1)
            if not np.isfinite(x).all():
                raise RequestError(f"state {key!r} is not finite: {x.tolist()}", key)
            parts.append(x)
        state = np.concatenate(parts)
        if self.state_dim is not None and state.shape[0] != self.state_dim:
            sizes = ", ".join(f"{k!r}: {p.shape[0]}" for k, p in zip(self.cfg.state_keys, parts, strict=True))
            raise RequestError(
                f"the state has {state.shape[0]} values ({sizes}); the policy's embodiment takes {self.state_dim}",
                self.cfg.state_keys[0],
            )
        return state

    def reply(self, chunk: ActionChunk) -> dict[str, Any]:
        """The reply of a decision: the chunk under actions_key (float32 [H, D]) and the
        record keys the config names (a key the record lacks is None)."""
        out: dict[str, Any] = {self.cfg.actions_key: np.asarray(chunk.actions, np.float32)}
        for key in self.cfg.record_keys:
            out[key] = chunk.record.get(key)
        return out


def error_reply(message: str, kind: str, key: str | None = None) -> dict[str, Any]:
    """The reply of a refused request: {"error": message, "error_kind": kind, "error_key": key}.
    kind: "request" (the request is malformed), "policy" (the policy refused it), "shutdown"
    (the server is draining), "internal" (a server bug: the episode may be inconsistent)."""
    return {"error": message, "error_kind": kind, "error_key": key}


def _is_number(x: Any) -> bool:
    return isinstance(x, (int, float, np.integer, np.floating)) and not isinstance(x, (bool, np.bool_))


def _flag(found: Mapping[str, Any], key: str) -> bool:
    value = found.get(key, False)
    if not isinstance(value, (bool, np.bool_)):
        raise RequestError(f"{key!r} must be true or false, got {_describe(value)}", key)
    return bool(value)


def _flatten(msg: Mapping, known: set[str], prefix: str = "") -> tuple[dict[str, Any], list[str]]:
    """(known key -> value, unknown keys): a key is read flat, or through nested maps along its '/' path."""
    found: dict[str, Any] = {}
    unknown: list[str] = []
    for k, v in msg.items():
        path = prefix + (k if isinstance(k, str) else repr(k))
        if path in known:
            found[path] = v
        elif isinstance(v, dict) and any(p.startswith(path + "/") for p in known):
            inner, bad = _flatten(v, known, path + "/")
            found.update(inner)
            unknown += bad
        else:
            unknown.append(path)
    return found, sorted(unknown)
