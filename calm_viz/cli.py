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
    p.add_argument("--noise", default=None, metavar="JSON",
                   help='override the whole mixture: {"weights": [...], "means": [[...]], "covs": [[[...]]]}')


def scenario_from_args(args):
    if args.scenario not in PRESET_NAMES:
        raise CliError(f"unknown scenario {args.scenario!r}; valid: {', '.join(PRESET_NAMES)}")
    try:
        scenario = get_scenario(args.scenario, lam=args.lam, system=args.system)
        if args.noise is not None:
            from dataclasses import replace

            from .noise import GaussianMixture
            try:
                doc = json.loads(args.noise)
            except json.JSONDecodeError as exc:
                raise ValueError(f"--noise is not valid JSON ({exc})") from None
            if not isinstance(doc, dict):
                raise ValueError('--noise must be a JSON object {"weights", "means", "covs"}')
            scenario = replace(scenario, noise=GaussianMixture.from_dict(doc))
        return scenario if args.weights is None else scenario.with_weights(args.weights)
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


def _check_writable(path: str) -> None:
    """Fail early if ``path`` cannot be written (before any training starts)."""
    import os
    import tempfile
    from pathlib import Path

    p = Path(path)
    if p.is_dir():
        raise CliError(f"--out {path!r} is a directory; give a file path such as {path.rstrip('/')}/pair.safetensors")
    parent = p.parent if str(p.parent) else Path(".")
    try:
        parent.mkdir(parents=True, exist_ok=True)
        fd, tmp = tempfile.mkstemp(dir=parent, prefix=".calm-viz-write-test-")
        os.close(fd)
        os.unlink(tmp)
    except OSError as exc:
        raise CliError(f"--out {path!r} is not writable ({exc.strerror or exc})") from None


def _train_config(args):
    from dataclasses import fields

    from .train import TrainConfig, get_budget

    overrides = {f.name: getattr(args, f.name) for f in fields(TrainConfig)
                 if f.name != "budget" and getattr(args, f.name, None) is not None}
    try:
        return get_budget(args.budget, **overrides)
    except ValueError as exc:
        raise CliError(str(exc)) from None


def cmd_train(args) -> int:
    if args.all:
        from .pretrained import rebuild_all
        return rebuild_all(jobs=args.jobs, only=args.only)
    if not args.scenario or not args.out:
        raise CliError("train needs --scenario NAME and --out PATH (or --all)")
    scenario = scenario_from_args(args)
    config = _train_config(args)
    _check_writable(args.out)
    init = None
    if args.init:
        from .checkpoint import CheckpointError, load_pair
        try:
            init = load_pair(args.init, scenario=scenario)
        except CheckpointError as exc:
            raise CliError(str(exc)) from None

    import torch
    from tqdm import tqdm

    from .train import train_and_save

    torch.set_num_threads(args.threads)
    bar = tqdm(total=config.total_iterations, desc=scenario.name, unit="it", disable=args.quiet)

    def progress(p):
        bar.n = p["done_iterations"]
        if p["J"] is not None:
            bar.set_postfix_str(f"{p['phase']} J={p['J']:.1f} tx={p['transmission_rate']:.3f}", refresh=False)
        bar.refresh()

    result, metrics = train_and_save(scenario, config, args.out, seed=args.seed, eval_episodes=args.eval_episodes,
                                     init=init, callback=progress)
    bar.close()
    if result.status != "finished":
        print(f"calm-viz train: {result.message}", file=sys.stderr)
    print(f"{scenario.name}: J_500 {metrics['cost_mean']:.1f} +- {metrics['cost_ci95']:.1f}, "
          f"transmissions {metrics['transmissions_mean']:.1f} ({metrics['episodes']} episodes, seed 0); "
          f"trained in {result.pair.meta['train_seconds']:.1f} s; saved {args.out}")
    return 0 if result.status != "failed" else 1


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

    from .train import BUDGETS, TrainConfig, field_docs
    p = sub.add_parser("train", help="train a CALM pair (or rebuild every pretrained pair with --all)")
    add_scenario_args(p, required=False)
    p.add_argument("--seed", type=_nonneg_int("--seed"), default=0)
    p.add_argument("--budget", choices=list(BUDGETS), default="fast", help="named budget (paper = Algorithm 1's schedule)")
    p.add_argument("--out", metavar="PATH", help="checkpoint to write (.safetensors)")
    p.add_argument("--init", metavar="PATH", help="warm-start from this checkpoint")
    p.add_argument("--eval-episodes", type=_positive_int("--eval-episodes"), default=200)
    p.add_argument("--threads", type=_positive_int("--threads"), default=1, help="torch threads (default 1)")
    p.add_argument("--quiet", action="store_true", help="no progress bar")
    p.add_argument("--all", action="store_true", help="retrain every pretrained pair into pretrained/")
    p.add_argument("--jobs", type=_positive_int("--jobs"), default=2, help="processes for --all")
    p.add_argument("--only", nargs="+", metavar="NAME", help="with --all: only these pretrained entries")
    docs = field_docs()
    hp = p.add_argument_group("hyperparameters (override the budget)")
    from dataclasses import fields
    for f in fields(TrainConfig):
        if f.name == "budget":
            continue
        kind = {"int": int, "float": float, "bool": lambda t: t.lower() in ("1", "true", "yes")}[f.type]
        hp.add_argument(f"--{f.name.replace('_', '-')}", dest=f.name, type=kind, default=None, help=docs.get(f.name, ""))
    p.set_defaults(func=cmd_train)

    import importlib
    for module in ("calm_viz.reproduce", "calm_viz.app"):  # sub-commands that live with their subsystems
        try:
            mod = importlib.import_module(module)
        except ModuleNotFoundError as exc:
            if exc.name != module:
                raise
            continue
        if hasattr(mod, "register_cli"):
            mod.register_cli(sub)
    return parser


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
