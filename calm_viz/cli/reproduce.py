"""``calm-viz reproduce``: the pretrained pairs against every baseline, beside the paper's numbers
(:mod:`calm_viz.reproduce`), for the presets or for a user's scenario file and its trained pair."""

from __future__ import annotations

from pathlib import Path

from ..config import SEED, Bound
from ..presets import PRESET_NAMES
from .args import EPISODES_MAX, CliError


def add(sub) -> None:
    """Add ``calm-viz reproduce``."""
    p = sub.add_parser("reproduce", help="evaluate the pretrained pairs against every baseline, beside the paper")
    p.add_argument("--scenario", nargs="+", default=list(PRESET_NAMES), choices=list(PRESET_NAMES), metavar="NAME")
    p.add_argument("--scenario-file", type=Path, default=None, metavar="PATH",
                   help="your own scenario (docs/scenario-files.md) instead of the presets; needs --pair")
    p.add_argument("--pair", type=Path, default=None, metavar="PATH", help="with --scenario-file: the trained pair")
    p.add_argument("--episodes", type=Bound(int, 2, EPISODES_MAX).argtype("--episodes"), default=200)
    p.add_argument("--seed", type=SEED.argtype("--seed"), default=0)
    p.add_argument("--out", type=Path, default=Path("artifacts"), help="folder for reproduce.json and reproduce.md")
    p.add_argument("--figures", type=Path, default=None, metavar="DIR", help="also export figures as HTML here")
    p.add_argument("--sweep", type=Path, default=None, metavar="DIR",
                   help="a calm-viz sweep directory: its pairs on each scenario's mixture as an extra CALM front")
    p.set_defaults(func=run)


def run(args) -> int:
    """Run ``calm-viz reproduce``."""
    from ..reproduce import run as reproduce_presets

    if args.sweep is not None and not (args.sweep / "results.jsonl").is_file():
        raise CliError(f"--sweep {str(args.sweep)!r} is not a sweep directory (no results.jsonl)")
    try:
        if args.scenario_file is not None:
            return _cmd_file(args)
        reproduce_presets(args.scenario, args.episodes, args.seed, args.out, args.figures, sweep=args.sweep)
    except ValueError as exc:
        raise CliError(str(exc)) from None
    return 0


def _cmd_file(args) -> int:
    """``reproduce --scenario-file F --pair P``: the table for a user scenario and its pair."""
    from ..checkpoint import load_pair
    from ..reproduce import run_file
    from ..scenarios import load_scenario_file

    if args.pair is None:
        raise CliError("--scenario-file needs --pair PATH (a pair trained with calm-viz train --scenario-file)")
    scenario = load_scenario_file(args.scenario_file)
    run_file(scenario, load_pair(args.pair, scenario=scenario), str(args.pair), args.episodes, args.seed, args.out)
    return 0
