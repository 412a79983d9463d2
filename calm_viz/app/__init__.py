"""The dashboard: ``calm-viz serve`` starts a viser server (see :mod:`calm_viz.app.server`)."""

from __future__ import annotations


def _port(text: str) -> int:
    import argparse
    try:
        v = int(text)
    except ValueError:
        raise argparse.ArgumentTypeError(f"--port must be an integer in 0..65535, got {text!r}") from None
    if not 0 <= v <= 65535:
        raise argparse.ArgumentTypeError(f"--port must be an integer in 0..65535, got {v}")
    return v


def cmd_serve(args) -> int:
    import sys

    from ..scenarios import PRESET_NAMES
    from .server import serve

    if args.scenario not in PRESET_NAMES:
        print(f"calm-viz serve: error: unknown scenario {args.scenario!r}; valid: {', '.join(PRESET_NAMES)}",
              file=sys.stderr)
        return 2
    if args.host not in ("127.0.0.1", "localhost", "::1"):
        print(f"warning: binding {args.host}: the dashboard has no authentication; anyone who can reach "
              "this address can use it", flush=True)
    serve(args.host, args.port, args.scenario)
    return 0


def register_cli(subparsers) -> None:
    """Add ``calm-viz serve [--host 127.0.0.1] [--port 8080] [--scenario NAME]``."""
    from ..scenarios import PRESET_NAMES
    from .server import DEFAULT_SCENARIO

    p = subparsers.add_parser("serve", help="start the interactive dashboard (a viser server)")
    p.add_argument("--host", default="127.0.0.1",
                   help="address to bind (default 127.0.0.1, this machine only; the server has no authentication)")
    p.add_argument("--port", type=_port, default=8080,
                   help="port (default 8080; a busy port is replaced by the next free one; 0 picks any)")
    p.add_argument("--scenario", default=DEFAULT_SCENARIO, metavar="NAME",
                   help=f"preset to open on (default {DEFAULT_SCENARIO}): {', '.join(PRESET_NAMES)}")
    p.set_defaults(func=cmd_serve)
