"""The `tau0` command. Each subcommand lives in its own module with `add_arguments(parser)`
and `run(args)`; modules are imported only when their subcommand runs, so `tau0 --help`
is fast. Add a subcommand by adding one line to `COMMANDS`."""

from __future__ import annotations

import argparse
import importlib
import sys

from tau0_jax.base.errors import add_debug_flag, report_errors

# name -> (module, one-line help)
COMMANDS: dict[str, tuple[str, str]] = {
    "mesh": ("tau0_jax.commands.mesh", "build a model's params on a device mesh and print the shardings"),
    "convert-wan": (
        "tau0_jax.commands.convert_wan",
        "convert a Wan2.2 DiT checkpoint (diffusers or Wan) to orbax params",
    ),
    "train": (
        "tau0_jax.commands.train",
        "train an experiment (experiments/<name>.py), resuming from its latest checkpoint",
    ),
    "plan": (
        "tau0_jax.commands.plan",
        "AOT-compile an experiment's train step for N devices: per-device memory and FLOPs",
    ),
    "convert-vae": (
        "tau0_jax.commands.convert_vae",
        "convert Wan2.2 VAE weights (diffusers or original) to an orbax checkpoint",
    ),
    "export-torch": (
        "tau0_jax.commands.export_torch",
        "export a VAM/ACVS training checkpoint to PyTorch (diffusers backbone + safetensors)",
    ),
    "score": (
        "tau0_jax.commands.score",
        "score candidate action chunks (RCS, optional ACVS value) into Parquet, resumably",
    ),
    "score-input": (
        "tau0_jax.commands.score_input",
        "build a `tau0 score` input from held-out shards: logged, VAM-sampled and perturbed chunks",
    ),
    "sim-demos": ("tau0_jax.commands.sim_demos", "write Meta-World expert / perturbed rollouts as robot MCAP logs"),
    "eval": ("tau0_jax.commands.eval", "closed-loop evaluation of policy variants in Meta-World"),
    "serve": ("tau0_jax.commands.serve", "serve a VAM policy to robot clients over openpi's websocket protocol"),
}


def main(argv: list[str] | None = None) -> int:
    argv = sys.argv[1:] if argv is None else argv
    # Build only the chosen subcommand's parser when one is given (fast --help per command).
    if argv and argv[0] in COMMANDS:
        name = argv[0]
        module = importlib.import_module(COMMANDS[name][0])
        parser = argparse.ArgumentParser(prog=f"tau0 {name}", description=COMMANDS[name][1])
        module.add_arguments(parser)
        add_debug_flag(parser)
        args = parser.parse_args(argv[1:])
        return report_errors(f"tau0 {name}", lambda: module.run(args), debug=args.debug)
    parser = argparse.ArgumentParser(prog="tau0", description="tau0-jax: the tau0-WM world model in JAX.")
    parser.add_argument("command", nargs="?", choices=sorted(COMMANDS), help="subcommand")
    parser.epilog = "commands:\n" + "\n".join(f"  {n:<14} {h}" for n, (_, h) in COMMANDS.items())
    parser.formatter_class = argparse.RawDescriptionHelpFormatter
    args = parser.parse_args(argv)
    if args.command is None:
        parser.print_help()
        return 0
    return main([args.command])


if __name__ == "__main__":
    sys.exit(main())
