"""``calm-viz``: list scenarios, evaluate, train, reproduce the paper, serve the dashboard."""

from __future__ import annotations

import argparse
import json
import math
import signal
import sys
import threading
import time

from .config import INT_MAX, LAM_MAX, SEED_MAX, Bound
from .presets import PRESET_NAMES, PRESETS

# Every module imported above is torch-free: ``--help`` and argument errors come at once; each command
# imports what it runs.


class CliError(Exception):
    """A user error: printed as one message, exit status 2."""


EPISODES_MAX = 10_000
"""--episodes, --eval-episodes: at most this many episodes."""
HORIZON_MAX = 10_000
"""--horizon: at most this many steps."""
EPISODE_STEPS_MAX = 2_000_000
"""--episodes x --horizon: at most this many simulated steps in one evaluation (memory)."""
NOISE_JSON_MAX_CHARS = 100_000
"""--noise: at most this many characters ..."""
NOISE_JSON_MAX_DEPTH = 8
"""... nested at most this deep (a mixture needs 3 levels of lists inside the object)."""
_INT_LIMITS = {"--seed": SEED_MAX, "--episodes": EPISODES_MAX, "--eval-episodes": EPISODES_MAX,
               "--horizon": HORIZON_MAX, "--threads": 256, "--jobs": 64}
"""Upper bounds of integer flags; any other integer flag takes at most INT_MAX."""


def _positive_int(name, maximum: int | None = None):
    """An argparse type: an integer in 1..maximum (the flag's limit); the error names the flag and range."""
    return Bound(int, 1, maximum or _INT_LIMITS.get(name, INT_MAX)).argtype(name)


def _nonneg_int(name, maximum: int | None = None):
    return Bound(int, 0, maximum or _INT_LIMITS.get(name, INT_MAX)).argtype(name)


def _nonneg_float(name, maximum: float = LAM_MAX):
    return Bound(float, 0.0, maximum).argtype(name)


def _boolean(name):
    """An argparse type for true/false flags: 1/true/yes/on or 0/false/no/off, anything else an error."""
    return Bound(bool).argtype(name)


def _lazy(module: str, name: str):
    """A command handler imported only when the command runs (so ``--help`` never loads torch)."""
    def run(args):
        import importlib
        return getattr(importlib.import_module(module), name)(args)
    return run


def parse_noise_json(text: str) -> dict:
    """``--noise`` text -> a JSON object, with size and nesting limits checked before parsing
    (``json`` itself would recurse on 5000 nested brackets)."""
    if len(text) > NOISE_JSON_MAX_CHARS:
        raise ValueError(f"--noise is {len(text)} characters; at most {NOISE_JSON_MAX_CHARS}")
    depth = 0
    in_string = escaped = False
    for ch in text:
        if in_string:
            if escaped:
                escaped = False
            elif ch == "\\":
                escaped = True
            elif ch == '"':
                in_string = False
        elif ch == '"':
            in_string = True
        elif ch in "[{":
            depth += 1
            if depth > NOISE_JSON_MAX_DEPTH:
                raise ValueError(f"--noise is nested more than {NOISE_JSON_MAX_DEPTH} levels deep")
        elif ch in "]}":
            depth -= 1
    try:
        doc = json.loads(text, parse_constant=_reject_constant)
    except (json.JSONDecodeError, RecursionError) as exc:
        raise ValueError(f"--noise is not valid JSON ({exc})") from None
    except ValueError as exc:  # an integer beyond Python's digit limit, NaN, Infinity
        raise ValueError(f"--noise: {exc}") from None
    if not isinstance(doc, dict):
        raise ValueError('--noise must be a JSON object {"weights", "means", "covs"}')
    return doc


def _reject_constant(name: str):
    raise ValueError(f"{name} is not a number --noise accepts (use finite numbers)")


def add_scenario_args(p: argparse.ArgumentParser, required: bool = True) -> None:
    """--scenario NAME or --scenario-file PATH (one is required when ``required``), and overrides."""
    p.add_argument("--scenario", default=None, metavar="NAME",
                   help=f"a paper preset: {', '.join(PRESET_NAMES)}")
    p.add_argument("--scenario-file", default=None, metavar="PATH",
                   help="your own system, noise and lambda: a .toml or .json scenario file (docs/scenario-files.md)")
    p.set_defaults(scenario_required=required)
    p.add_argument("--lam", type=_nonneg_float("--lam"), default=None, help="override lambda (>= 0)")
    p.add_argument("--weights", type=_nonneg_float("--weights"), nargs="+", default=None, metavar="W",
                   help="override the mixture weights (one per mode, normalised)")
    p.add_argument("--system", default=None, help="override the system (e.g. vdp-literal for the paper's printed VdP)")
    p.add_argument("--noise", default=None, metavar="JSON",
                   help='override the whole mixture: {"weights": [...], "means": [[...]], "covs": [[[...]]]}')


def scenario_from_args(args):
    """The scenario the arguments name (a preset or a file) with its overrides; CliError on bad input."""
    import warnings

    from .scenarios import get_scenario, load_scenario_file
    if args.scenario is not None and args.scenario_file is not None:
        raise CliError("give --scenario or --scenario-file, not both")
    if args.scenario is None and args.scenario_file is None:
        raise CliError(f"give --scenario NAME ({', '.join(PRESET_NAMES)}) or --scenario-file PATH")
    if args.scenario is not None and args.scenario not in PRESET_NAMES:
        raise CliError(f"unknown scenario {args.scenario!r}; valid: {', '.join(PRESET_NAMES)} (or --scenario-file PATH)")
    try:
        with warnings.catch_warnings(record=True) as caught:
            warnings.simplefilter("always")
            if args.scenario_file is not None:
                if args.system is not None:
                    raise ValueError("--system overrides a preset's system; a scenario file defines its own")
                scenario = load_scenario_file(args.scenario_file)
                if args.lam is not None:
                    scenario = scenario.with_lam(args.lam)
            else:
                scenario = get_scenario(args.scenario, lam=args.lam, system=args.system)
        for w in caught:
            print(f"warning: {w.message}", file=sys.stderr)
        if args.noise is not None:
            from dataclasses import replace

            from .noise import GaussianMixture
            doc = parse_noise_json(args.noise)  # size and nesting limits, then json
            noise = GaussianMixture.from_dict(doc)
            if noise.dim != scenario.system.dim:
                raise ValueError(f"--noise has dimension {noise.dim}, the system has {scenario.system.dim}")
            scenario = replace(scenario, noise=noise)
        return scenario if args.weights is None else scenario.with_weights(args.weights)
    except ValueError as exc:
        raise CliError(str(exc)) from None


def cmd_scenarios(args) -> int:
    rows = [(name, p.description) for name, p in PRESETS.items()]
    if args.json:
        from .scenarios import get_scenario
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
        estimator = parse_estimator(args.estimator, scenario)  # first: a bad spec fails before a fit
        scheduler = parse_scheduler(args.scheduler, scenario)
    except SpecError as exc:
        raise CliError(str(exc)) from None
    if args.episodes * args.horizon > EPISODE_STEPS_MAX:
        raise CliError(f"--episodes x --horizon is {args.episodes * args.horizon:,} steps; at most "
                       f"{EPISODE_STEPS_MAX:,} in one evaluation (e.g. 200 x 500)")
    result, record = evaluate(scenario, scheduler, estimator, episodes=args.episodes, seed=args.seed,
                              horizon=args.horizon, sample=args.sample, return_record=True)
    out = {"scenario": scenario.name, "system": scenario.system_name, "scheduler": args.scheduler,
           "estimator": args.estimator, **result, "noise": scenario.noise.to_dict()}
    from .metrics import beyond_training_range
    out["beyond_training_range"] = beyond_training_range(record, estimator)
    problem = _nonfinite_reason(out, record)
    if args.json:
        doc = _json_safe(out)
        if problem:
            doc["error"] = problem
        print(json.dumps(doc, allow_nan=False))
    else:
        ci = lambda key: "n/a (one episode)" if out[key] is None or not math.isfinite(out[key]) else f"{out[key]:.2f}"  # noqa: E731
        print(f"scenario   {scenario.name} ({scenario.system_name}, lambda {scenario.lam:g})")
        print(f"scheduler  {args.scheduler}    estimator  {args.estimator}")
        print(f"episodes   {out['episodes']} x {out['horizon']} steps, seed {out['seed']}, discount {out['discount']}")
        print(f"J_{out['horizon']:<8} {out['cost_mean']:.2f} +- {ci('cost_ci95')} (95% CI)")
        print(f"transmissions {out['transmissions_mean']:.2f} +- {ci('transmissions_ci95')}")
        print(f"per step   error {out['error_per_step']:.4f}, transmission rate {out['transmission_rate']:.4f}")
        if out["diverged_episodes"]:
            print(f"warning    {out['diverged_episodes']} episodes diverged (states clamped)")
        if out["beyond_training_range"]:
            print(f"warning    on {100 * out['beyond_training_range']:.1f}% of steps the estimate left the range of "
                  "states seen in training (the residual network extrapolates there)")
    if problem:
        print(f"calm-viz evaluate: error: {problem}", file=sys.stderr)
        return 1
    return 0


def _nonfinite_reason(out: dict, record) -> str | None:
    """Why a result is not a success: the non-finite numbers in it and the episodes behind them.
    A 95% interval of a single episode is undefined (null), not an error."""
    single = out.get("episodes") == 1
    bad = [k for k, v in out.items() if isinstance(v, float) and not math.isfinite(v)
           and not (single and k.endswith("_ci95"))]
    if not bad:
        return None
    episodes = ""
    try:
        import torch
        err = getattr(record, "error", None)
        per = ~torch.isfinite(err.double().sum(0)) if err is not None else None
        div = getattr(record, "diverged", None)
        if div is not None:
            per = div.bool() if per is None else per | div.bool()
        idx = torch.nonzero(per).flatten().tolist() if per is not None else []
        if idx:
            shown = ", ".join(map(str, idx[:10])) + (", ..." if len(idx) > 10 else "")
            episodes = f"; {len(idx)} of {out.get('episodes')} episodes diverged or overflowed float32 (episodes {shown})"
    except Exception:  # noqa: BLE001 - the reason is best effort; the failure is reported anyway
        pass
    values = ", ".join(f"{k} = {out[k]}" for k in bad[:6])
    return f"the result is not finite ({values}){episodes}"


def _json_safe(value):
    """``value`` with every non-finite float as null (so ``json.dumps(allow_nan=False)`` holds)."""
    if isinstance(value, float):
        return value if math.isfinite(value) else None
    if isinstance(value, dict):
        return {k: _json_safe(v) for k, v in value.items()}
    if isinstance(value, (list, tuple)):
        return [_json_safe(v) for v in value]
    return value


def _check_writable(path: str) -> None:
    """Fail early if ``path`` cannot be written (before any training starts)."""
    import os
    import tempfile
    from pathlib import Path

    p = Path(path)
    if p.is_symlink() or (p.exists() and not p.is_file() and not p.is_dir()):
        raise CliError(f"--out {path!r} is a symbolic link or a special file; give a regular file path")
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
    from .config import TrainConfig, get_budget

    overrides = {name: getattr(args, name) for name, _, _ in TrainConfig.knobs() if getattr(args, name) is not None}
    try:
        return get_budget(args.budget, **overrides)
    except ValueError as exc:
        raise CliError(str(exc)) from None


def cmd_train(args) -> int:
    if args.all:
        from .pretrained import rebuild_all
        return rebuild_all(jobs=args.jobs, only=args.only)
    if not (args.scenario or args.scenario_file) or not args.out:
        raise CliError("train needs --scenario NAME (or --scenario-file PATH) and --out PATH (or --all)")
    scenario = scenario_from_args(args)
    config = _train_config(args)
    from pathlib import Path
    if Path(args.out).exists() and not getattr(args, "force", False):
        raise CliError(f"--out {args.out!r} exists; pass --force to overwrite it")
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

    from .train import train

    torch.set_num_threads(args.threads)
    bar = tqdm(total=config.total_iterations, desc=scenario.name, unit="it", disable=args.quiet)

    def progress(p):
        bar.total = p["total_iterations"]  # several starts: known once the first reports
        bar.n = p["done_iterations"]
        if p["J"] is not None:
            bar.set_postfix_str(f"{p['phase']} J={p['J']:.1f} tx={p['transmission_rate']:.3f}", refresh=False)
        bar.refresh()

    stop = threading.Event()
    with _stop_on_signals(stop):
        # train_and_save's steps, so that a failed save still has the pair to write elsewhere
        result = train(scenario, config, seed=args.seed, init=init, callback=progress, stop=stop)
        bar.close()
        if result.status != "finished":
            print(f"calm-viz train: {result.message}", file=sys.stderr)
        metrics = _evaluate_trained(scenario, result.pair, args.eval_episodes)
        result.pair.meta.update({"metrics": metrics, "scenario_name": scenario.name})
        saved = _save_with_fallback(result.pair, args.out, scenario.name)
    J = metrics["cost_mean"]
    print(f"{scenario.name}: J_500 {J:.1f} +- {metrics['cost_ci95']:.1f}, "
          f"transmissions {metrics['transmissions_mean']:.1f} ({metrics['episodes']} episodes, seed 0); "
          f"trained in {result.pair.meta['train_seconds']:.1f} s; saved {saved} (status {result.status})")
    if saved != args.out:
        return 1
    if not math.isfinite(J):
        print(f"calm-viz train: error: the trained pair's J_500 is not finite ({J}); "
              f"{metrics.get('diverged_episodes', '?')} evaluation episodes diverged", file=sys.stderr)
        return 1
    return 0 if result.status != "failed" else 1


def _evaluate_trained(scenario, pair, episodes: int) -> dict:
    from .metrics import evaluate
    return evaluate(scenario, pair.scheduler, pair.estimator, episodes=episodes, seed=0)


class _stop_on_signals:
    """While active, SIGINT (Ctrl-C) and SIGTERM set ``stop`` (training ends at the next iteration
    and keeps its best pair, status ``stopped``); a second signal aborts at once."""

    def __init__(self, stop: threading.Event):
        self.stop = stop
        self.previous = {}

    def _handle(self, signum, frame):
        if self.stop.is_set():
            raise KeyboardInterrupt
        self.stop.set()
        name = signal.Signals(signum).name
        print(f"\ncalm-viz train: {name}: stopping after this iteration and saving the best pair so far "
              "(again to abort without saving)", file=sys.stderr, flush=True)

    def __enter__(self):
        if threading.current_thread() is threading.main_thread():
            for sig in (signal.SIGINT, signal.SIGTERM):
                self.previous[sig] = signal.signal(sig, self._handle)
        return self

    def __exit__(self, *exc):
        for sig, handler in self.previous.items():
            signal.signal(sig, handler)
        return False


def _save_with_fallback(pair, out: str, name: str) -> str:
    """Save to ``out``; if that fails (full disk, removed directory), save to a fallback path
    (next to ``out``, then the current directory, then the temporary directory) and print it."""
    import os
    import tempfile
    from pathlib import Path

    from .checkpoint import CheckpointError, save_pair
    try:
        save_pair(pair, out)
        return out
    except (OSError, CheckpointError) as exc:
        reason = getattr(exc, "strerror", None) or str(exc)
    stamp = time.strftime("%Y%m%d-%H%M%S")
    file = f"calm-viz-rescued-{name}-{stamp}-{os.getpid()}.safetensors"
    for folder in (Path(out).parent, Path.cwd(), Path(tempfile.gettempdir())):
        candidate = folder / file
        try:
            save_pair(pair, candidate)
        except (OSError, CheckpointError):
            continue
        print(f"calm-viz train: error: could not write --out {out!r} ({reason}); saved the trained pair to "
              f"{candidate} instead", file=sys.stderr)
        return str(candidate)
    raise CliError(f"could not write --out {out!r} ({reason}), nor a fallback copy; the trained pair is lost")


def build_parser() -> argparse.ArgumentParser:
    parser = argparse.ArgumentParser(prog="calm-viz", description=__doc__)
    sub = parser.add_subparsers(dest="command", required=True)

    p = sub.add_parser("scenarios", help="list the paper presets")
    p.add_argument("--json", action="store_true", help="one JSON list with each preset's system, noise and lambda")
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

    _add_train(sub)
    _add_reproduce(sub)
    from . import app, sweep  # torch-free modules: their commands live with their subsystems
    app.register_cli(sub)
    sweep.register_cli(sub)
    return parser


def _add_train(sub) -> None:
    from .config import BUDGETS, TrainConfig

    p = sub.add_parser("train", help="train a CALM pair (or rebuild every pretrained pair with --all)")
    add_scenario_args(p, required=False)
    p.add_argument("--seed", type=_nonneg_int("--seed"), default=0)
    p.add_argument("--budget", choices=list(BUDGETS), default="fast", help="named budget (paper = Algorithm 1's schedule)")
    p.add_argument("--out", metavar="PATH", help="checkpoint to write (.safetensors)")
    p.add_argument("--init", metavar="PATH", help="warm-start from this checkpoint")
    p.add_argument("--force", action="store_true", help="overwrite --out if it exists")
    p.add_argument("--eval-episodes", type=_positive_int("--eval-episodes"), default=200)
    p.add_argument("--threads", type=_positive_int("--threads"), default=1, help="torch threads (default 1)")
    p.add_argument("--quiet", action="store_true", help="no progress bar")
    p.add_argument("--all", action="store_true", help="retrain every pretrained pair into pretrained/")
    p.add_argument("--jobs", type=_positive_int("--jobs"), default=2, help="processes for --all")
    p.add_argument("--only", nargs="+", metavar="NAME", help="with --all: only these pretrained entries")
    hp = p.add_argument_group("hyperparameters (each overrides the budget's value; generated from TrainConfig)")
    for name, bound, doc in TrainConfig.knobs():
        flag = f"--{name.replace('_', '-')}"
        metavar = "{" + ",".join(bound.choices) + "}" if bound.choices else bound.kind.__name__.upper()
        hp.add_argument(flag, dest=name, type=bound.argtype(flag), default=None, metavar=metavar,
                        help=f"{doc} [{bound.describe()}; fast: {getattr(BUDGETS['fast'], name)}]")
    p.set_defaults(func=cmd_train)


def _add_reproduce(sub) -> None:
    from pathlib import Path

    p = sub.add_parser("reproduce", help="evaluate the pretrained pairs against every baseline, beside the paper")
    p.add_argument("--scenario", nargs="+", default=list(PRESET_NAMES), choices=list(PRESET_NAMES), metavar="NAME")
    p.add_argument("--scenario-file", type=Path, default=None, metavar="PATH",
                   help="your own scenario (docs/scenario-files.md) instead of the presets; needs --pair")
    p.add_argument("--pair", type=Path, default=None, metavar="PATH", help="with --scenario-file: the trained pair")
    p.add_argument("--episodes", type=Bound(int, 2, EPISODES_MAX).argtype("--episodes"), default=200)
    p.add_argument("--seed", type=_nonneg_int("--seed"), default=0)
    p.add_argument("--out", type=Path, default=Path("artifacts"), help="folder for reproduce.json and reproduce.md")
    p.add_argument("--figures", type=Path, default=None, metavar="DIR", help="also export figures as HTML here")
    p.add_argument("--sweep", type=Path, default=None, metavar="DIR",
                   help="a calm-viz sweep directory: its pairs on each scenario's mixture as an extra CALM front")
    p.set_defaults(func=_lazy("calm_viz.reproduce", "cmd_reproduce"))


def main(argv=None) -> int:
    parser = build_parser()
    args = parser.parse_args(argv)
    try:
        return args.func(args)
    except CliError as exc:
        print(f"calm-viz {args.command}: error: {exc}", file=sys.stderr)
        return 2
    except KeyboardInterrupt:  # Ctrl-C outside training (or a second one during it): no traceback
        print(f"\ncalm-viz {args.command}: interrupted", file=sys.stderr)
        return 130


if __name__ == "__main__":
    sys.exit(main())
