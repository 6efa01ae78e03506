"""`tau0 eval --tasks reach-v3,push-v3 --variants random,expert --episodes N --out DIR`:
closed-loop evaluation in Meta-World. Every variant runs the same N layouts per task,
executing `--execute` of each chunk's actions before it replans (the privileged expert and
perturbed rows replan every step); writes results.json, results.md, success.png and one
contact sheet per variant (tau0_jax.sim.evaluate, docs/inference.md "Simulation").
Variants: random, expert, perturbed (baselines) and vam / vam-<mode> with
`--vam-checkpoint PATH` (tau0_jax.sim.policies.make_policy); `--guidance cfg|acg
--guidance-scale X` guides the VAM proposals (vam-cfg / vam-acg are `vam` with it).
Defaults for --execute / --horizon are the benchmark's (experiments/eval_metaworld.py), and
the command prints what each variant executes of how long a chunk. `--oracle` tries every
candidate chunk of every VAM decision from a snapshot of the simulator first and reports how
well S_RCS, ACVS J, LAR and the gate track the true outcomes (tau0_jax.sim.oracle); the
`vam-oracle` row needs it. With a `vam` row the others get the exact McNemar test against it.

`remote` drives a policy served by `tau0 serve` over openpi's websocket protocol
(tau0_jax.serve.client.RemotePolicy; `--set remote.url=ws://HOST:PORT`, the other
`remote.*` fields are RemotePolicyConfig's): a server started with `--set seed=S` (S the
eval's `--seed`) and the row's TTC settings reproduces the in-process `vam` row over the wire."""

from __future__ import annotations

import argparse
import time

from tau0_jax.commands.options import add_set_option
from tau0_jax.sim import EXECUTE, HORIZON


def add_arguments(p: argparse.ArgumentParser) -> None:
    p.add_argument("--tasks", required=True, help="comma-separated Meta-World tasks, e.g. reach-v3,push-v3")
    p.add_argument(
        "--variants",
        default="random,expert",
        help="comma-separated variants: random, expert, perturbed, vam, vam-cfg, vam-acg, vam-rcs, vam-rcs-acvs-lar, "
        "vam-acvs-select (ACVS at every decision, argmax J run), vam-critic-select (the ranking critic's pick, "
        "--critic-checkpoint), vam-oracle (needs --oracle), remote (a policy "
        "served by `tau0 serve`: --set remote.url=ws://HOST:PORT)",
    )
    p.add_argument("--episodes", type=int, default=10, help="episodes per task and variant")
    p.add_argument("--out", required=True, help="output directory")
    p.add_argument("--seed", type=int, default=10_000, help="first layout seed (episode i: seed + i)")
    p.add_argument(
        "--execute",
        type=int,
        default=EXECUTE,
        help=f"actions executed per decision before replanning (default {EXECUTE}, the benchmark's); "
        "the privileged expert and perturbed rows replan every step",
    )
    p.add_argument(
        "--horizon",
        type=int,
        default=HORIZON,
        help=f"chunk length H of the baseline policies (default {HORIZON}, the benchmark's; a VAM's is its model's)",
    )
    p.add_argument("--max-steps", type=int, default=150, help="episode cap in control steps")
    p.add_argument("--cameras", default="head=corner,left_wrist=gripperPOV", help="VIEW=CAMERA,... (MuJoCo cameras)")
    p.add_argument("--image-size", type=int, default=64, help="square image size in pixels")
    p.add_argument("--control-hz", type=float, default=20.0, help="control clock")
    p.add_argument("--render-every", type=int, default=2, help="control steps per video frame")
    p.add_argument(
        "--goal-marker-size",
        type=float,
        default=None,
        help="radius [m] of the rendered goal marker (default: Meta-World's 0.02); a VAM trained on demonstrations "
        "rendered with another size (tau0 sim-demos --goal-marker-size; the headroom benchmark's 0.08) is "
        "evaluated with that size",
    )
    p.add_argument("--vam-checkpoint", default=None, help="VAM training run/checkpoint for the vam variants")
    p.add_argument(
        "--acvs-checkpoint", default=None, help="ACVS training run/checkpoint (vam-rcs-acvs-lar, vam-acvs-select)"
    )
    p.add_argument(
        "--critic-checkpoint",
        default=None,
        help="ranking critic directory (vam-critic-select; tau0_jax.inference.critic, fitted by "
        "experiments/critic_select.py on a decision bank)",
    )
    p.add_argument("--num-candidates", type=int, default=4, help="proposals N of the RCS variants")
    p.add_argument(
        "--heldout-shards", nargs="+", default=None, help="held-out shard sets that calibrate gamma (vam-rcs-acvs-lar)"
    )
    p.add_argument("--gamma-quantile", type=float, default=0.5, help="gamma = this quantile of the held-out best RCS")
    p.add_argument(
        "--guidance",
        choices=("none", "cfg", "acg"),
        default="none",
        help="guidance of the VAM proposals (vam, vam-rcs, vam-rcs-acvs-lar); vam-cfg / vam-acg imply cfg / acg",
    )
    p.add_argument(
        "--guidance-scale",
        type=float,
        default=None,
        help="CFG w (1 = plain; default 1.5) or ACG lambda (0 = plain; default 1.0)",
    )
    p.add_argument(
        "--cfg-condition",
        choices=("text", "state", "both"),
        default="state",
        help="what CFG's unconditional field drops (the model must be trained with that dropout)",
    )
    p.add_argument(
        "--acg-layers", default="", help="comma-separated action blocks ACG perturbs (default: the middle third)"
    )
    p.add_argument(
        "--oracle",
        action="store_true",
        help="at every decision of the VAM variants, try each candidate chunk (the N proposals, the LAR chunk, "
        "the chosen one) from a snapshot of the simulator for --execute steps, record its true outcome (success, "
        "max reward; whether the scripted expert can still finish) and restore; report the oracle diagnostics "
        "(tau0_jax.sim.oracle) and run the vam-oracle row (the best proposal by true outcome)",
    )
    add_set_option(
        p,
        "a TTCConfig field of the VAM variants (tau0_jax.configs.TTCConfig), e.g. rcs_times=16, "
        "rcs_weighting=x0, gate=margin, or gamma=-0.05 (a γ calibrated elsewhere, e.g. on closed-loop decisions: "
        "--heldout-shards is then not needed); `remote.<field>` sets a RemotePolicyConfig field of the remote "
        "variant (remote.url=ws://HOST:PORT, remote.timeout_s=...); repeatable",
    )
    p.add_argument("--no-sheets", action="store_true", help="no contact sheets (no rendering for non-looking variants)")
    p.add_argument("--no-progress", action="store_true", help="no progress bar")


def run(args: argparse.Namespace) -> int:
    # Imported here, not at the top: `tau0 eval --help` should not load MuJoCo and
    # Meta-World
    from tau0_jax.sim import evaluate, policies

    names = [v.strip() for v in args.variants.split(",") if v.strip()]
    remote = [o.removeprefix("remote.") for o in args.overrides if o.startswith("remote.")]
    args.overrides = [o for o in args.overrides if not o.startswith("remote.")]
    if remote and "remote" not in names:
        raise ValueError(f"--set remote.* ({remote}) configures the remote variant: add it to --variants")
    variants = {name: _remote(remote) if name == "remote" else _build(name, args, policies) for name in names}
    results = evaluate.evaluate(
        variants,
        [t.strip() for t in args.tasks.split(",") if t.strip()],
        episodes=args.episodes,
        seed=args.seed,
        execute=args.execute,
        max_steps=args.max_steps,
        cameras=args.cameras,
        image_size=args.image_size,
        control_hz=args.control_hz,
        render_every=args.render_every,
        out=args.out,
        sheets=not args.no_sheets,
        progress=False if args.no_progress else None,
        oracle=args.oracle,
        goal_marker_size=args.goal_marker_size,
    )
    for policy in variants.values():  # a remote variant's connection closes cleanly
        close = getattr(policy, "close", None)
        if callable(close):
            close()
    for line in evaluate.summary(results):
        print(line, flush=True)
    print(f"eval: wrote {args.out}/results.json, results.md, success.png ({results['settings']['sheets']})")
    return 0


def _remote(overrides: list[str]):
    """The remote variant: a connection to the policy server, saying what it serves."""
    # Imported here, not at the top: the other variants run without the websocket client
    from tau0_jax.configs import RemotePolicyConfig, apply_overrides
    from tau0_jax.serve.client import RemotePolicy

    cfg = apply_overrides(RemotePolicyConfig(), overrides)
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


def _build(name: str, args: argparse.Namespace, policies):
    """One variant's policy; the VAM variants say what they load and, when they calibrate γ
    (which compiles the proposal and RCS programs), what they found."""
    if name not in policies.VAM_VARIANTS:
        return policies.make_policy(name, args)
    ttc = policies.variant_ttc(name, args)
    if policies.calibrates_gamma(name, ttc):  # γ is calibrated on --heldout-shards
        print(
            f"eval: {name}: loading the checkpoints, calibrating γ (compiles the proposal and RCS programs) …",
            flush=True,
        )
    elif policies.VAM_VARIANTS[name][1]:
        print(f"eval: {name}: loading the checkpoints (γ = {ttc.gamma:g}) …", flush=True)
    else:
        print(f"eval: {name}: loading the checkpoint …", flush=True)
    t0 = time.perf_counter()
    policy = policies.make_policy(name, args)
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
