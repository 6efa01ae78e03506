"""Options every `tau0` subcommand with a config spells the same way."""

from __future__ import annotations

import argparse


def add_set_option(p: argparse.ArgumentParser, help: str) -> None:
    """`--set KEY=VALUE`, repeatable, collected in `args.overrides` (tau0_jax.configs.apply_overrides)."""
    p.add_argument("--set", dest="overrides", action="append", default=[], metavar="KEY=VALUE", help=help)
