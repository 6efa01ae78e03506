"""`tau0 eval --out DIR --set tasks=reach-v3,push-v3 --set variants=random,expert --set episodes=N`:
closed-loop evaluation in Meta-World. Every knob is a field of `EvalConfig`
(tau0_jax.configs; `--help` lists them with their defaults, and the command prints the fields
it was given). Every variant runs the same N layouts per task, executing `execute` of each
chunk's actions before it replans (the privileged expert and perturbed rows replan every
step); writes results.json, results.md, success.png and one contact sheet per variant
(tau0_jax.sim.evaluate, docs/inference.md "Simulation"). Variants: random, expert,
perturbed (baselines) and vam / vam-<mode> with `--set vam_checkpoint=PATH`
(tau0_jax.sim.policies.make_policy); their test-time computation is `ttc.*` (TTCConfig:
`--set ttc.num_candidates=8 --set ttc.rcs_times=16`), its guidance `ttc.guidance.*`
(vam-cfg / vam-acg are `vam` with that kind). Defaults for execute / horizon are the
benchmark's (experiments/eval_metaworld.py), and the command prints what each variant
executes of how long a chunk. `oracle=true` tries every candidate chunk of every VAM
decision from a snapshot of the simulator first and reports how well S_RCS, ACVS J, LAR and
the gate track the true outcomes (tau0_jax.sim.oracle); the `vam-oracle` row needs it. With
a `vam` row the others get the exact McNemar test against it.

`remote` drives a policy served by `tau0 serve` over openpi's websocket protocol
(tau0_jax.serve.client.RemotePolicy; `--set remote.url=ws://HOST:PORT`, the other
`remote.*` fields are RemotePolicyConfig's): a server started with `--set seed=S` (S the
eval's `seed`) and the row's TTC settings reproduces the in-process `vam` row over the wire."""

from __future__ import annotations

import argparse
import time

# the config modules are light (dataclasses only): `tau0 eval --help` lists the fields without
# loading MuJoCo or JAX
from tau0_jax.configs import EvalConfig
from tau0_jax.configs.cli import Alias, ConfigSurface, same_name

VARIANTS_HELP = """variants (--set variants=a,b,...): random, expert, perturbed (baselines); vam (one sample),
vam-cfg / vam-acg (vam with ttc.guidance.kind cfg / acg), vam-rcs (best of ttc.num_candidates
by RCS), vam-rcs-acvs-lar (RCS; below γ ACVS rollouts + LAR), vam-acvs-select (ACVS at every
decision, argmax J run), vam-critic-select (the ranking critic's pick, critic_checkpoint),
vam-oracle (the best proposal by true outcome; needs oracle=true), remote (a policy served by
`tau0 serve`: --set remote.url=ws://HOST:PORT). The VAM rows need vam_checkpoint."""

# `--guidance KIND` without a scale gave the kind its default scale (sim.policies.DEFAULT_SCALES)
_GUIDANCE_SCALES = {"cfg": {"ttc.guidance.scale": "1.5"}, "acg": {"ttc.guidance.scale": "1.0"}}

SURFACE = ConfigSurface(
    EvalConfig,
    aliases=(
        *same_name("--tasks", "--variants", "--episodes", "--seed", "--execute", "--horizon", "--max-steps"),
        *same_name("--cameras", "--image-size", "--control-hz", "--render-every", "--goal-marker-size"),
        *same_name("--vam-checkpoint", "--acvs-checkpoint", "--critic-checkpoint", "--gamma-quantile"),
        Alias("--heldout-shards", "heldout_shards", nargs="+"),
        Alias("--num-candidates", "ttc.num_candidates"),
        Alias("--guidance", "ttc.guidance.kind", implies=_GUIDANCE_SCALES),
        Alias("--guidance-scale", "ttc.guidance.scale"),
        Alias("--cfg-condition", "ttc.guidance.condition"),
        Alias("--acg-layers", "ttc.guidance.layers"),
        Alias("--oracle", "oracle", value="true"),
        Alias("--no-sheets", "sheets", value="false"),
        Alias("--no-progress", "progress", value="false"),
    ),
    legacy_prefix="ttc",
)


def add_arguments(p: argparse.ArgumentParser) -> None:
    p.add_argument("--out", required=True, help="output directory")
    SURFACE.add_arguments(p, note=VARIANTS_HELP)


def run(args: argparse.Namespace) -> int:
    cfg = SURFACE.resolve(args, "tau0 eval")
    tasks = cfg.require_tasks()
    # Imported here, not at the top: `tau0 eval --help` should not load MuJoCo and
    # Meta-World
    from tau0_jax.sim import evaluate, policies

    remote = [o.removeprefix("remote.") for o in args.overrides if o.startswith("remote.")]
    if remote and "remote" not in cfg.variants:
        raise ValueError(
            f"--set remote.* ({remote}) configures the remote variant: add it to --variants (--set variants=...,remote)"
        )
    variants = {name: _remote(cfg) if name == "remote" else _build(name, cfg, policies) for name in cfg.variants}
    results = evaluate.evaluate(
        variants,
        list(tasks),
        episodes=cfg.episodes,
        seed=cfg.seed,
        policy_seed=policies.policy_seed(cfg),
        execute=cfg.execute,
        max_steps=cfg.max_steps,
        cameras=cfg.cameras,
        image_size=cfg.image_size,
        control_hz=cfg.control_hz,
        render_every=cfg.render_every,
        out=args.out,
        sheets=cfg.sheets,
        progress=cfg.progress,
        oracle=cfg.oracle,
        goal_marker_size=cfg.goal_marker_size,
    )
    for policy in variants.values():  # a remote variant's connection closes cleanly
        close = getattr(policy, "close", None)
        if callable(close):
            close()
    for line in evaluate.summary(results):
        print(line, flush=True)
    print(f"eval: wrote {args.out}/results.json, results.md, success.png ({results['settings']['sheets']})")
    return 0


def _remote(eval_cfg: EvalConfig):
    """The remote variant: a connection to the policy server, saying what it serves."""
    # Imported here, not at the top: the other variants run without the websocket client
    from tau0_jax.serve.client import RemotePolicy

    cfg = eval_cfg.remote
    print(f"eval: remote: connecting to {cfg.url} …", flush=True)
    policy = RemotePolicy(cfg)
    served = policy.served
    what = served.get("checkpoint") or served.get("export") or "?"
    ttc = served.get("ttc") or {}
    print(
        f"eval: remote: {cfg.url} serves {what} ({served.get('backend', '?')}; views {served.get('views')}, chunks of "
        f"{policy.horizon}, N = {ttc.get('num_candidates', '?')}, seed {served.get('seed', '?')})",
        flush=True,
    )
    return policy


def _build(name: str, cfg: EvalConfig, policies):
    """One variant's policy; the VAM variants say what they load and, when they calibrate γ
    (which compiles the proposal and RCS programs), what they found."""
    if name not in policies.VAM_VARIANTS:
        return policies.make_policy(name, cfg)
    ttc = policies.variant_ttc(name, cfg)
    if policies.calibrates_gamma(name, ttc):  # γ is calibrated on heldout_shards
        print(
            f"eval: {name}: loading the checkpoints, calibrating γ (compiles the proposal and RCS programs) …",
            flush=True,
        )
    elif policies.VAM_VARIANTS[name][1]:
        print(f"eval: {name}: loading the checkpoints (γ = {ttc.gamma:g}) …", flush=True)
    else:
        print(f"eval: {name}: loading the checkpoint …", flush=True)
    t0 = time.perf_counter()
    policy = policies.make_policy(name, cfg)
    found = ""
    cal = getattr(policy, "gamma_calibration", None)
    if cal is not None:
        found = (
            f"; γ = {cal['gamma']:.4g}, the {cal['quantile']:g} quantile of the gate value ({cal.get('gate', 'best')}) "
            f"of {cal['windows']} held-out windows of {', '.join(cal['shard_dirs'])}"
        )
    ttc = getattr(policy, "ttc", None)
    if ttc is not None:
        found += f"; TTC {ttc}"
    print(f"eval: {name}: ready in {time.perf_counter() - t0:.1f} s{found}", flush=True)
    return policy
