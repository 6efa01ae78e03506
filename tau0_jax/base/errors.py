"""How the command lines report an error: one line naming it, the traceback only with --debug.

The project's errors name the file, key or shape at fault (ConfigError, ShardError,
BadRecordError, ExportError, ConversionError, ...); they derive from ValueError,
RuntimeError, OSError or LookupError, so `report_errors` catches those. Anything else is a
bug and keeps its traceback.
"""

from __future__ import annotations

import sys
from collections.abc import Callable

__all__ = ["NAMED_ERRORS", "add_debug_flag", "report_errors"]

NAMED_ERRORS: tuple[type[BaseException], ...] = (ValueError, RuntimeError, OSError, LookupError)


def add_debug_flag(parser) -> None:
    """`--debug` on an argparse parser: show the full traceback of an error."""
    parser.add_argument("--debug", action="store_true", help="on an error, show the full traceback")


def report_errors(prog: str, run: Callable[[], int | None], *, debug: bool) -> int:
    """`run()`'s exit code; a named error is printed as one line on stderr (exit code 2), or
    raised with its traceback when `debug`."""
    try:
        return int(run() or 0)
    except NAMED_ERRORS as e:
        if debug:
            raise
        message = e.args[0] if isinstance(e, KeyError) and e.args else e
        print(f"{prog}: error: {type(e).__name__}: {message}  (--debug shows the traceback)", file=sys.stderr)
        return 2
