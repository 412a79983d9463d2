"""``calm-viz``: list scenarios, evaluate, train, reproduce the paper, sweep, serve the dashboard.

Every sub-command's flags and handler live in this package, one module each (:mod:`.evaluate`:
``scenarios`` and ``evaluate``; :mod:`.train`, :mod:`.reproduce`, :mod:`.sweep`, :mod:`.serve`), with
what they share in :mod:`.args`. The library modules they call raise ValueError (or their own
subclass of it) and never import this package. Every module here is torch-free at import time:
``--help`` and argument errors come at once; each handler imports what it runs.
"""

from __future__ import annotations

import argparse
import sys
import warnings

from . import evaluate, reproduce, serve, sweep, train
from .args import CliError

COMMANDS = (evaluate, train, reproduce, serve, sweep)
"""The modules that add sub-commands, in the order ``--help`` lists them."""


def build_parser() -> argparse.ArgumentParser:
    from .. import __version__

    parser = argparse.ArgumentParser(prog="calm-viz", description=__doc__.split("\n\n")[0])
    parser.add_argument("--version", action="version", version=f"calm-viz {__version__}")
    sub = parser.add_subparsers(dest="command", required=True)
    for module in COMMANDS:
        module.add(sub)
    return parser


def main(argv=None) -> int:
    parser = build_parser()
    args = parser.parse_args(argv)
    try:
        with warnings.catch_warnings():  # the library's warnings as one line each
            warnings.showwarning = _warning_line(args.command)
            return args.func(args)
    except CliError as exc:
        print(f"calm-viz {args.command}: error: {exc}", file=sys.stderr)
        return 2
    except KeyboardInterrupt:  # Ctrl-C outside training (or a second one during it): no traceback
        print(f"\ncalm-viz {args.command}: interrupted", file=sys.stderr)
        return 130


def _warning_line(command: str):
    """A ``warnings.showwarning`` that prints ``calm-viz COMMAND: warning: MESSAGE``."""
    def show(message, category, filename, lineno, file=None, line=None):
        print(f"calm-viz {command}: warning: {message}", file=sys.stderr)
    return show
