"""`tau0 serve --checkpoint RUN [--acvs RUN] | --export DIR  [--port 0] [--set key=value ...]`:
serve a VAM policy (`VAMPolicy.from_checkpoint` in JAX, optionally with ACVS test-time
computation, or `VAMPolicy.from_export` in PyTorch: plain sampling or RCS among N) to robot
computers over openpi's websocket protocol, so an unmodified
`openpi_client.websocket_client_policy.WebsocketClientPolicy(host, port)` drives it
(tau0_jax.serve; the protocol, the request mapping and the figures: docs/deployment.md).

Every knob is a field of `ServeConfig` (tau0_jax.configs), each a `--set key=value`
(`--help` lists them with their defaults; `--host` / `--port` are shorthands for
`--set host=` / `--set port=`); the test-time computation is its `ttc` (`--set
ttc.num_candidates=4 --set ttc.guidance.kind=acg ...`), by default plain sampling (N = 1)
without `--acvs` and `TTCConfig()` with it, as `VAMPolicy.from_checkpoint` decides. The
command prints the resolved config, the policy it serves, the warm-up decision (which
compiles the programs before the first client waits for them), then one line

    serve: listening on ws://HOST:PORT

(with --port 0 the port the OS chose), one line per connection opened and closed, and serves
until SIGTERM / SIGINT, which finish the decision in flight and exit 0."""

from __future__ import annotations

import argparse
import dataclasses
import time

from tau0_jax.commands.options import add_set_option


def add_arguments(p: argparse.ArgumentParser) -> None:
    # the config module is light (dataclasses only): --help lists its fields without loading JAX
    from tau0_jax.configs import ServeConfig, TTCConfig

    which = p.add_mutually_exclusive_group(required=True)
    which.add_argument(
        "--checkpoint", default=None, help="VAM training run to serve in JAX (run dir, its checkpoints/ or a step dir)"
    )
    which.add_argument(
        "--export",
        default=None,
        help="policy export to serve in PyTorch (tau0_jax.policy.export_policy; on --set torch_device=, default cpu); "
        "no ACVS",
    )
    p.add_argument(
        "--acvs",
        default=None,
        help="ACVS training run: test-time computation (RCS among ttc.num_candidates proposals; below γ ACVS "
        "rollouts and ttc.rectify: select, or lar the paper's re-query; calibrate γ with --set gamma_shards=DIR,...); "
        "the default ttc becomes TTCConfig()",
    )
    p.add_argument("--host", default=None, help="address to listen on (shorthand for --set host=; default 127.0.0.1)")
    p.add_argument(
        "--port", type=int, default=None, help="TCP port (shorthand for --set port=; default 8000; 0 = a free port)"
    )
    add_set_option(p, "a ServeConfig field, repeatable (e.g. --set cameras=observation/image=head); see below")
    default = ServeConfig()
    rows = []
    for f in dataclasses.fields(default):
        if f.name == "ttc":
            continue
        rows.append(f"  {f.name} = {getattr(default, f.name)!r}\n      {f.metadata.get('help', '')}")
    ttc = TTCConfig(num_candidates=1)
    rows.append(f"  ttc.<field>   {ServeConfig.__dataclass_fields__['ttc'].metadata['help']}; defaults:")
    rows += [f"      ttc.{f.name} = {getattr(ttc, f.name)!r}" for f in dataclasses.fields(ttc)]
    p.formatter_class = argparse.RawDescriptionHelpFormatter
    p.epilog = (
        "ServeConfig fields (--set key=value), with their defaults (ttc: TTCConfig(num_candidates=1) without "
        "--acvs, TTCConfig() with it):\n" + "\n".join(rows)
    )


def run(args: argparse.Namespace) -> int:
    # Imported here, not at the top: `tau0 serve --help` should not wait for JAX and the models
    import json
    import logging
    import sys

    import numpy as np

    from tau0_jax.configs import ConfigError, ServeConfig, TTCConfig, apply_overrides, to_dict
    from tau0_jax.policy import Observation, VAMPolicy
    from tau0_jax.serve.server import PolicyServer

    shorthands = [f"{k}={v}" for k, v in (("host", args.host), ("port", args.port)) if v is not None]
    base = ServeConfig() if args.acvs is None else ServeConfig(ttc=TTCConfig())
    cfg = apply_overrides(base, [*args.overrides, *shorthands])
    if cfg.gamma_shards and args.acvs is None:
        raise ConfigError("gamma_shards calibrates γ of ACVS test-time computation: pass --acvs RUN too")
    if args.export is not None and (args.acvs is not None or cfg.shard_dirs):
        raise ConfigError(
            "--export serves a PyTorch policy export: it takes no --acvs (the export has no ACVS rollout sampler) "
            "and no shard_dirs (its statistics are in the export)"
        )
    print(f"serve: config {json.dumps(to_dict(cfg))}", flush=True)

    t0 = time.perf_counter()
    common = {
        "embodiment": cfg.embodiment,
        "ttc": cfg.ttc,
        "seed": cfg.seed,
        "text_encoder": cfg.text_encoder,
        "strict_cameras": cfg.strict_cameras,
    }
    if args.export is not None:
        policy = VAMPolicy.from_export(args.export, device=cfg.torch_device, **common)
    else:
        shard_dirs = list(cfg.shard_dirs) or None
        policy = VAMPolicy.from_checkpoint(args.checkpoint, acvs=args.acvs, shard_dirs=shard_dirs, **common)
    source = str(args.export if args.export is not None else args.checkpoint)
    if cfg.gamma_shards:
        gamma, _ = policy.calibrate_gamma(list(cfg.gamma_shards), quantile=cfg.gamma_quantile)
        print(f"serve: γ = {gamma:.4g}, the {cfg.gamma_quantile:g} quantile of {list(cfg.gamma_shards)}", flush=True)
    spec, robot = policy.spec, policy.robot
    metadata = {
        "policy": {
            "kind": "VAMPolicy",
            "backend": "torch" if args.export is not None else "jax",
            "checkpoint": None if args.checkpoint is None else str(args.checkpoint),
            "export": None if args.export is None else str(args.export),
            "acvs": None if args.acvs is None else str(args.acvs),
            "embodiment": policy.embodiment,
            "views": list(spec.views),
            "image_size": list(spec.image_size),
            "action_horizon": policy.horizon,
            "action_dim": robot.dim,
            "action_kind": robot.action_kind,
            "state_dim": robot.dim,
            "control_hz": policy.control_hz,
            "video_fps": policy.video_fps,
            "seed": cfg.seed,
            "ttc": to_dict(policy.ttc),
            "gamma_calibration": policy.gamma_calibration,
        }
    }
    server = PolicyServer(policy.clone, cfg, views=spec.views, state_dim=robot.dim, metadata=metadata)
    print(
        f"serve: {source}: {policy.embodiment}, views {list(spec.views)} at {spec.image_size[0]}x"
        f"{spec.image_size[1]}, chunks [{policy.horizon}, {robot.dim}] at {policy.control_hz:g} Hz, "
        f"N = {policy.ttc.num_candidates}{', ACVS' if policy.has_acvs else ''}; loaded in "
        f"{time.perf_counter() - t0:.1f} s",
        flush=True,
    )
    print(f"serve: request mapping {json.dumps(server.mapping.describe())}", flush=True)

    if cfg.warmup:  # one decision of a throw-away clone: compiles what the first client would wait for
        t1 = time.perf_counter()
        warm = policy.clone()
        warm.reset(cfg.default_prompt or next(iter(spec.texts), "warm-up"))
        views = server.mapping.cameras.values()
        blank = {v: np.zeros((*spec.image_size, 3), np.uint8) for v in views}
        warm.infer(Observation(images=blank, state=np.zeros(robot.dim), timestamp=0.0))
        print(
            f"serve: warm-up decision in {time.perf_counter() - t1:.1f} s ({policy.compiled_programs()} programs "
            "compiled)",
            flush=True,
        )

    handler = logging.StreamHandler(sys.stdout)
    handler.setFormatter(logging.Formatter("%(message)s"))
    logger = logging.getLogger("tau0_jax.serve")
    logger.addHandler(handler)
    logger.setLevel(logging.INFO)
    logger.propagate = False
    health = "http://{}/healthz"
    server.run(
        on_ready=lambda url: print(
            f"serve: listening on {url} (health check: {health.format(url.removeprefix('ws://'))})", flush=True
        )
    )
    return 0
