"""``calm-viz serve``: the dashboard (:mod:`calm_viz.app.server`), bound to 127.0.0.1 unless told
otherwise, on the presets and any ``--scenario-file``."""

from __future__ import annotations

from ..config import Bound
from ..presets import DEFAULT_SCENARIO, PRESET_NAMES
from .args import CliError

PORT = Bound(int, 0, 65535)


def add(sub) -> None:
    """Add ``calm-viz serve [--host 127.0.0.1] [--port 8080] [--scenario NAME]``."""
    p = sub.add_parser("serve", help="start the interactive dashboard (a viser server)")
    p.add_argument("--host", default="127.0.0.1",
                   help="address to bind (default 127.0.0.1, this machine only; the server has no authentication)")
    p.add_argument("--allow-remote", action="store_true",
                   help="allow a --host that other machines can reach (0.0.0.0, a LAN address): refused without it")
    p.add_argument("--allow-origin", action="append", metavar="ORIGIN",
                   help="also accept browser pages from this origin (http://host:port; repeatable); "
                        "by default only the dashboard's own page may connect")
    p.add_argument("--port", type=PORT.argtype("--port"), default=8080,
                   help="port (default 8080; a busy port is replaced by the next free one; 0 picks any)")
    p.add_argument("--scenario", default=None, metavar="NAME",
                   help=f"scenario to open on (default {DEFAULT_SCENARIO}, or the first --scenario-file): "
                        f"{', '.join(PRESET_NAMES)}")
    p.add_argument("--sweep", default=None, metavar="DIR",
                   help="a calm-viz sweep directory: its runs on the current mixture show as an extra CALM front")
    p.add_argument("--scenario-file", action="append", metavar="PATH",
                   help="your own scenario (docs/scenario-files.md), listed next to the presets; repeatable")
    p.add_argument("--no-refine", dest="refine", action="store_false",
                   help="show a conditioned pair as bound at the settings only; by default it is refined at the "
                        "settings you stop at (quick, under a second; then fully, about 5 s on 2 cores) and at the "
                        "next slider steps (quick), each given up when you move on; docs/conditioned.md")
    p.set_defaults(func=run)


def run(args) -> int:
    """Run ``calm-viz serve`` until Ctrl-C (or SIGTERM)."""
    from pathlib import Path

    from ..app.hosts import check_bind_host, normalize_origin
    from ..app.server import serve
    from ..scenarios import load_scenario_file, register_scenario, scenario_names

    scenario = args.scenario
    try:
        for path in args.scenario_file or ():
            user = load_scenario_file(path)
            register_scenario(user)
            scenario = scenario or user.name
        scenario = scenario or DEFAULT_SCENARIO
        if scenario not in scenario_names():
            raise ValueError(f"unknown scenario {scenario!r}; valid: {', '.join(scenario_names())} "
                             "(or --scenario-file PATH)")
        origins = [normalize_origin(o) for o in args.allow_origin or ()]
        bind = check_bind_host(args.host, allow_remote=args.allow_remote)
        if bind.remote:
            print(f"warning: binding {args.host!r} ({', '.join(bind.addresses)}): the dashboard has no "
                  "authentication; anyone who can reach this address can use it", flush=True)
        if args.sweep is not None and not (Path(args.sweep) / "results.jsonl").is_file():
            raise ValueError(f"--sweep {args.sweep!r} is not a sweep directory (no results.jsonl)")
        session_kw = {**({"sweep_dir": args.sweep} if args.sweep else {}), **({} if args.refine else {"refine": False})}
        serve(args.host, args.port, scenario, allow_remote=args.allow_remote, allow_origins=origins,
              session_kw=session_kw or None)
    except (ValueError, OSError) as exc:
        raise CliError(str(exc)) from None
    return 0
