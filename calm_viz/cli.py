"""``calm-viz``: list scenarios, evaluate, train, reproduce the paper, serve the dashboard."""

from __future__ import annotations

import argparse
import json
import sys

from .scenarios import PRESET_NAMES, describe_scenarios, get_scenario


class CliError(Exception):
    """A user error: printed as one message, exit status 2."""


def _positive_int(name):
    def parse(text):
        try:
            v = int(text)
        except ValueError:
            raise argparse.ArgumentTypeError(f"{name} must be an integer >= 1, got {text!r}") from None
        if v < 1:
            raise argparse.ArgumentTypeError(f"{name} must be an integer >= 1, got {v}")
        return v
    return parse


def _nonneg_int(name):
    def parse(text):
        try:
            v = int(text)
        except ValueError:
            raise argparse.ArgumentTypeError(f"{name} must be an integer >= 0, got {text!r}") from None
        if v < 0:
            raise argparse.ArgumentTypeError(f"{name} must be an integer >= 0, got {v}")
        return v
    return parse


def _nonneg_float(name):
    def parse(text):
        try:
            v = float(text)
        except ValueError:
            raise argparse.ArgumentTypeError(f"{name} must be a number >= 0, got {text!r}") from None
        if not v >= 0 or v == float("inf"):
            raise argparse.ArgumentTypeError(f"{name} must be a finite number >= 0, got {text}")
        return v
    return parse


def add_scenario_args(p: argparse.ArgumentParser, required: bool = True) -> None:
    p.add_argument("--scenario", required=required, metavar="NAME",
                   help=f"a paper preset: {', '.join(PRESET_NAMES)}")
    p.add_argument("--lam", type=_nonneg_float("--lam"), default=None, help="override lambda (>= 0)")
    p.add_argument("--weights", type=_nonneg_float("--weights"), nargs="+", default=None, metavar="W",
                   help="override the mixture weights (one per mode, normalised)")
    p.add_argument("--system", default=None, help="override the system (e.g. vdp-literal for the paper's printed VdP)")


def scenario_from_args(args):
    if args.scenario not in PRESET_NAMES:
        raise CliError(f"unknown scenario {args.scenario!r}; valid: {', '.join(PRESET_NAMES)}")
    try:
        return get_scenario(args.scenario, lam=args.lam, weights=args.weights, system=args.system)
    except ValueError as exc:
        raise CliError(str(exc)) from None


def cmd_scenarios(args) -> int:
    rows = describe_scenarios()
    if args.json:
        print(json.dumps([{"name": n, "description": d, **get_scenario(n).to_dict()} for n, d in rows]))
        return 0
    width = max(len(n) for n, _ in rows)
    for name, desc in rows:
        print(f"{name:<{width}}  {desc}")
    return 0


def cmd_evaluate(args) -> int:
    from .metrics import evaluate
    from .specs import SpecError, parse_estimator, parse_scheduler

    scenario = scenario_from_args(args)
    try:
        scheduler = parse_scheduler(args.scheduler, scenario)
        estimator = parse_estimator(args.estimator, scenario)
    except SpecError as exc:
        raise CliError(str(exc)) from None
    result = evaluate(scenario, scheduler, estimator, episodes=args.episodes, seed=args.seed,
                      horizon=args.horizon, sample=args.sample)
    out = {"scenario": scenario.name, "system": scenario.system_name, "scheduler": args.scheduler,
           "estimator": args.estimator, **result, "noise": scenario.noise.to_dict()}
    if args.json:
        print(json.dumps(out))
        return 0
    print(f"scenario   {scenario.name} ({scenario.system_name}, lambda {scenario.lam:g})")
    print(f"scheduler  {args.scheduler}    estimator  {args.estimator}")
    print(f"episodes   {out['episodes']} x {out['horizon']} steps, seed {out['seed']}, discount {out['discount']}")
    print(f"J_{out['horizon']:<8} {out['cost_mean']:.2f} +- {out['cost_ci95']:.2f} (95% CI)")
    print(f"transmissions {out['transmissions_mean']:.2f} +- {out['transmissions_ci95']:.2f}")
    print(f"per step   error {out['error_per_step']:.4f}, transmission rate {out['transmission_rate']:.4f}")
    if out["diverged_episodes"]:
        print(f"warning    {out['diverged_episodes']} episodes diverged (states clamped)")
    return 0


def build_parser() -> argparse.ArgumentParser:
    parser = argparse.ArgumentParser(prog="calm-viz", description=__doc__)
    sub = parser.add_subparsers(dest="command", required=True)

    p = sub.add_parser("scenarios", help="list the paper presets")
    p.add_argument("--json", action="store_true")
    p.set_defaults(func=cmd_scenarios)

    from .specs import ESTIMATOR_FORMS, SCHEDULER_FORMS
    p = sub.add_parser("evaluate", help="evaluate a scheduler/estimator pair on seeded episodes")
    add_scenario_args(p)
    p.add_argument("--scheduler", required=True, metavar="SPEC", help=SCHEDULER_FORMS)
    p.add_argument("--estimator", required=True, metavar="SPEC", help=ESTIMATOR_FORMS)
    p.add_argument("--episodes", type=_positive_int("--episodes"), default=200)
    p.add_argument("--seed", type=_nonneg_int("--seed"), default=0)
    p.add_argument("--horizon", type=_positive_int("--horizon"), default=500)
    p.add_argument("--sample", action="store_true", help="sample learned decisions instead of greedy p > 0.5")
    p.add_argument("--json", action="store_true", help="print exactly one JSON object")
    p.set_defaults(func=cmd_evaluate)

    for register in _extra_commands():
        register(sub)
    return parser


def _extra_commands():
    """Sub-commands that live with their subsystems (training, reproduction, the dashboard)."""
    regs = []
    for module in ("train", "reproduce", "app"):
        try:
            mod = __import__(f"calm_viz.{module}", fromlist=["register_cli"])
        except ImportError:
            continue
        if hasattr(mod, "register_cli"):
            regs.append(mod.register_cli)
    return regs


def main(argv=None) -> int:
    parser = build_parser()
    args = parser.parse_args(argv)
    try:
        return args.func(args)
    except CliError as exc:
        print(f"calm-viz {args.command}: error: {exc}", file=sys.stderr)
        return 2


if __name__ == "__main__":
    sys.exit(main())
