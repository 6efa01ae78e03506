"""The command line every bank report shares: `--bank DIR [--critic DIR] [--json FILE]`,
the report written as JSON when asked and printed as Markdown."""

from __future__ import annotations

import argparse
import json
import os
from collections.abc import Callable
from pathlib import Path
from typing import Any


def report_main(
    argv: list[str] | None,
    doc: str | None,
    report: Callable[[Path, Path | None], dict[str, Any]],
    markdown: Callable[[dict[str, Any]], str],
    *,
    bank_help: str,
    critic_help: str,
) -> int:
    p = argparse.ArgumentParser(description=doc, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--bank", required=True, help=bank_help)
    p.add_argument("--critic", default=None, help=critic_help)
    p.add_argument("--json", default=None, help="write the report here")
    args = p.parse_args(argv)
    os.environ.setdefault("JAX_PLATFORMS", "cpu")
    rep = report(Path(args.bank), Path(args.critic) if args.critic else None)
    if args.json:
        Path(args.json).write_text(json.dumps(rep, indent=1))
    print(markdown(rep))
    return 0
