"""The policy server's config (`tau0 serve`, `tau0_jax.serve`): where it listens, how a
client's request maps onto the policy's observation (cameras, state, prompt, clock) and its
chunk back onto the reply, and the test-time-computation knobs of the policy it serves.
docs/deployment.md describes the protocol these fields shape."""

from __future__ import annotations

import dataclasses
from typing import Literal

from tau0_jax.configs.base import ConfigError, register
from tau0_jax.configs.inference import TTCConfig

# reply keys the server writes itself (record_keys may not take them)
RESERVED_REPLY_KEYS = ("server_timing", "error", "error_kind", "error_key", "reset", "observed", "prompt")


def _help(default, text: str):
    """A field with its `--help` text (`tau0 serve --help` lists every field with it)."""
    return dataclasses.field(default=default, metadata={"help": text})


@register
class ServeConfig:
    """`tau0 serve`: one policy behind openpi's websocket protocol. Every field is a
    `--set key=value` (nested: `--set ttc.num_candidates=4`)."""

    host: str = _help("127.0.0.1", "address to listen on (loopback by default; 0.0.0.0 = every interface)")
    port: int = _help(8000, "TCP port; 0 = a free port the OS picks (the listening line says which)")
    cameras: tuple[str, ...] = _help(
        (),
        "CLIENT_KEY=VIEW pairs: which request key holds which of the checkpoint's camera views, e.g. "
        "observation/image=head,observation/wrist_image=left_wrist; () = every view V from 'observation/images/V'. "
        "Every listed key is required in a decision request",
    )
    state_keys: tuple[str, ...] = _help(
        ("observation/state",),
        "request keys of the robot state, concatenated in this order into the embodiment's state vector",
    )
    prompt_key: str = _help("prompt", "request key of the instruction; a new instruction starts a new episode")
    default_prompt: str | None = _help(None, "the instruction when a connection sends none (None: it must send one)")
    timestamp_key: str = _help(
        "observation/timestamp",
        "request key of the observation time in seconds since the episode started (optional; without it the "
        "server's clock since the episode's first request is used)",
    )
    reset_key: str = _help(
        "reset", "request key of the reset flag: true starts a new episode (also on the same prompt)"
    )
    observe_key: str = _help(
        "observe", "request key of the observe-only flag: true streams the cameras in and replies without actions"
    )
    image_layout: Literal["hwc", "chw"] = _help("hwc", "layout of the uint8 camera arrays clients send")
    unknown_keys: Literal["error", "ignore"] = _help(
        "error", "a request key the mapping does not use: an error reply naming it, or ignored"
    )
    actions_key: str = _help("actions", "reply key of the action chunk [H, D] (float32, robot units)")
    record_keys: tuple[str, ...] = _help(
        (), "keys of the policy's decision record copied into the reply, e.g. branch,scores,chunk_start_s"
    )
    max_message_mb: float = _help(64.0, "largest request accepted, in MiB (a larger one closes the connection)")
    drain_timeout_s: float = _help(120.0, "on SIGTERM, how long to wait for the request in flight")
    warmup: bool = _help(True, "run one decision on blank cameras before listening (compiles the programs)")
    seed: int = _help(0, "noise seed: decision j of episode e draws from (seed, e, j); episodes count per connection")
    embodiment: str | None = _help(None, "the robot's embodiment (None: the checkpoint's only one)")
    shard_dirs: tuple[str, ...] = _help(
        (), "where the run's training shard sets are on this machine (their index.json is enough); () = as recorded"
    )
    text_encoder: str | None = _help(
        None, "text encoder spec for instructions the shards hold no embedding of, e.g. umt5:<dir>; None = recorded"
    )
    strict_cameras: bool = _help(True, "refuse a camera set the embodiment never had in training")
    torch_device: str = _help("cpu", "with --export: the torch device the PyTorch policy runs on (cpu, cuda, cuda:1)")
    gamma_shards: tuple[str, ...] = _help(
        (), "with --acvs: held-out shard sets that calibrate γ at start (else ttc.gamma as set)"
    )
    gamma_quantile: float = _help(0.5, "γ = this quantile of the held-out windows' gate values (ttc.gate)")
    ttc: TTCConfig = dataclasses.field(
        default_factory=lambda: TTCConfig(num_candidates=1),
        metadata={"help": "test-time computation of every decision (ttc.num_candidates, ttc.guidance.kind, ...)"},
    )

    def __post_init__(self):
        if not 0 <= self.port <= 65535:
            raise ConfigError(f"ServeConfig.port must be in 0..65535, got {self.port}")
        if self.max_message_mb <= 0 or self.drain_timeout_s < 0:
            raise ConfigError(
                f"ServeConfig: max_message_mb must be > 0 and drain_timeout_s >= 0, got {self.max_message_mb}, "
                f"{self.drain_timeout_s}"
            )
        if not 0.0 <= self.gamma_quantile <= 1.0:
            raise ConfigError(f"ServeConfig.gamma_quantile must be in [0, 1], got {self.gamma_quantile}")
        if not self.state_keys:
            raise ConfigError("ServeConfig.state_keys is empty: a decision needs the robot state")
        pairs = [_camera_pair(entry) for entry in self.cameras]
        keys = [k for k, _ in pairs] + list(self.state_keys)
        keys += [self.prompt_key, self.timestamp_key, self.reset_key, self.observe_key]
        if any(not k for k in keys) or not self.actions_key:
            raise ConfigError(f"ServeConfig: a request or reply key is empty: {keys + [self.actions_key]}")
        doubled = sorted({k for k in keys if keys.count(k) > 1})
        if doubled:
            raise ConfigError(f"ServeConfig: request key(s) {doubled} are used twice (cameras, state, prompt, ...)")
        views = [v for _, v in pairs]
        if len(set(views)) != len(views):
            raise ConfigError(f"ServeConfig.cameras maps two keys onto one view: {list(self.cameras)}")
        taken = sorted(set(self.record_keys) & {self.actions_key, *RESERVED_REPLY_KEYS})
        if taken:
            raise ConfigError(f"ServeConfig.record_keys {taken} collide with reply keys the server writes")

    def camera_keys(self, views: tuple[str, ...] | list[str]) -> dict[str, str]:
        """Request key -> view of the policy's `views` (the checkpoint's canvas views); an
        unknown view in `cameras` is an error naming the known ones."""
        if not self.cameras:
            return {f"observation/images/{v}": v for v in views}
        out = dict(_camera_pair(entry) for entry in self.cameras)
        unknown = sorted(set(out.values()) - set(views))
        if unknown:
            raise ConfigError(f"ServeConfig.cameras names view(s) {unknown}; the checkpoint's views are {list(views)}")
        return out


def _camera_pair(entry: str, where: str = "ServeConfig.cameras", form: str = "CLIENT_KEY=VIEW") -> tuple[str, str]:
    """`A=B` of a `cameras` entry, both sides non-empty (ConfigError naming the field and the form)."""
    a, sep, b = entry.partition("=")
    if not sep or not a.strip() or not b.strip():
        raise ConfigError(f"{where} entry {entry!r} is not {form}")
    return a.strip(), b.strip()


@register
class RemotePolicyConfig:
    """The client side of the protocol (`tau0_jax.serve.client.RemotePolicy`; `tau0 eval
    --variants remote --set remote.url=ws://HOST:PORT`): where the policy server listens and
    which request keys carry a simulator observation. The defaults are `ServeConfig`'s, so
    a `tau0 serve` started without a request mapping reads them as they are."""

    url: str = _help("ws://127.0.0.1:8000", "the policy server's address (ws://HOST:PORT, as `tau0 serve` prints)")
    timeout_s: float = _help(300.0, "longest wait for the connection and for each reply (a first decision compiles)")
    cameras: tuple[str, ...] = _help(
        (), "VIEW=REQUEST_KEY pairs: which request key carries each camera view; () = 'observation/images/VIEW'"
    )
    state_key: str = _help("observation/state", "request key of the robot state")
    prompt_key: str = _help("prompt", "request key of the instruction")
    timestamp_key: str = _help("observation/timestamp", "request key of the observation time (s since the start)")
    reset_key: str = _help("reset", "request key of the reset flag (sent with an episode's first request)")
    observe_key: str = _help("observe", "request key of the observe-only flag (frames between decisions)")
    actions_key: str = _help("actions", "reply key of the action chunk [H, D]")

    def __post_init__(self):
        if not self.url.startswith(("ws://", "wss://")):
            raise ConfigError(f"RemotePolicyConfig.url must be ws://HOST:PORT (or wss://), got {self.url!r}")
        if self.timeout_s <= 0:
            raise ConfigError(f"RemotePolicyConfig.timeout_s must be > 0, got {self.timeout_s}")
        self.camera_keys()  # malformed pairs named now

    def camera_keys(self) -> dict[str, str]:
        """View -> request key of the views `cameras` names (empty: the default pattern)."""
        return dict(_camera_pair(e, "RemotePolicyConfig.cameras", "VIEW=REQUEST_KEY") for e in self.cameras)
