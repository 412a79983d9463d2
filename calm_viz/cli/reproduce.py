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
    p.add_argument("--scenario", nargs="+", default=None, choices=list(PRESET_NAMES), metavar="NAME",
                   help="the presets to reproduce (default: all)")
    p.add_argument("--scenario-file", type=Path, default=None, metavar="PATH",
                   help="your own scenario (docs/scenario-files.md) instead of the presets; needs --pair")
    p.add_argument("--pair", type=Path, default=None, metavar="PATH",
                   help="a saved pair (checkpoint): its table on the scenario it was trained for (its own lambda and "
                        "weights), or on --scenario-file's")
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
        if args.scenario_file is not None or args.pair is not None:
            return _cmd_pair(args)
        reproduce_presets(args.scenario or list(PRESET_NAMES), args.episodes, args.seed, args.out, args.figures,
                          sweep=args.sweep)
    except ValueError as exc:
        raise CliError(str(exc)) from None
    return 0


def _cmd_pair(args) -> int:
    """``reproduce --pair P [--scenario-file F]``: the table for a saved pair, on the scenario it was
    trained for (said so) or on F's (named in one line where it differs from the pair's own)."""
    import sys

    from ..checkpoint import load_pair, saved_scenario
    from ..reproduce import run_file
    from ..scenarios import load_scenario_file

    if args.pair is None:
        raise CliError("--scenario-file needs --pair PATH (a pair trained with calm-viz train --scenario-file)")
    if args.scenario is not None:
        raise CliError("--pair runs on the pair's own scenario or on --scenario-file's; --scenario NAME picks presets")
    if args.scenario_file is None:
        scenario, kind = saved_scenario(args.pair)
        print(f"scenario: the checkpoint's own, {scenario.name} ({scenario.summary()})", flush=True)
    else:
        scenario = load_scenario_file(args.scenario_file)
        own, kind = saved_scenario(args.pair)
        if kind != "conditioned" and not scenario.matches(own):
            print(f"note: the checkpoint {str(args.pair)!r} was trained for {own.summary()}; reproducing it at "
                  f"{scenario.summary()} ({scenario.name}), as given", file=sys.stderr)
    run_file(scenario, load_pair(args.pair, scenario=scenario), str(args.pair), args.episodes, args.seed, args.out)
    return 0
