"""``calm-viz train``: train a CALM pair on a scenario and save it, or rebuild every pretrained pair.

The hyperparameter flags are generated from :class:`calm_viz.config.TrainConfig`'s fields, bounds and
descriptions. Ctrl-C (or SIGTERM) ends training at the next iteration and saves the best pair so far.
"""

from __future__ import annotations

import math
import signal
import sys
import threading
import time

from ..config import BUDGETS, SEED, TrainConfig, get_budget
from .args import CliError, add_scenario_args, positive_int, scenario_from_args


def add(sub) -> None:
    """Add ``calm-viz train``."""
    p = sub.add_parser("train", help="train a CALM pair (or rebuild every pretrained pair with --all)")
    add_scenario_args(p, required=False)
    p.add_argument("--seed", type=SEED.argtype("--seed"), default=0)
    p.add_argument("--budget", choices=list(BUDGETS), default="fast", help="named budget (paper = Algorithm 1's schedule)")
    p.add_argument("--out", metavar="PATH", help="checkpoint to write (.safetensors)")
    p.add_argument("--init", metavar="PATH", help="warm-start from this checkpoint")
    p.add_argument("--force", action="store_true", help="overwrite --out if it exists")
    p.add_argument("--eval-episodes", type=positive_int("--eval-episodes"), default=200)
    p.add_argument("--threads", type=positive_int("--threads"), default=1, help="torch threads (default 1)")
    p.add_argument("--quiet", action="store_true", help="no progress bar")
    p.add_argument("--all", action="store_true", help="retrain every pretrained pair into pretrained/")
    p.add_argument("--jobs", type=positive_int("--jobs"), default=2, help="processes for --all")
    p.add_argument("--only", nargs="+", metavar="NAME", help="with --all: only these pretrained entries")
    hp = p.add_argument_group("hyperparameters (each overrides the budget's value; generated from TrainConfig)")
    for name, bound, doc in TrainConfig.knobs():
        flag = f"--{name.replace('_', '-')}"
        metavar = "{" + ",".join(bound.choices) + "}" if bound.choices else bound.kind.__name__.upper()
        hp.add_argument(flag, dest=name, type=bound.argtype(flag), default=None, metavar=metavar,
                        help=f"{doc} [{bound.describe()}; fast: {getattr(BUDGETS['fast'], name)}]")
    p.set_defaults(func=run)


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
    overrides = {name: getattr(args, name) for name, _, _ in TrainConfig.knobs() if getattr(args, name) is not None}
    try:
        return get_budget(args.budget, **overrides)
    except ValueError as exc:
        raise CliError(str(exc)) from None


def run(args) -> int:
    """Run ``calm-viz train``."""
    if args.all:
        from ..pretrained import rebuild_all
        try:
            return rebuild_all(jobs=args.jobs, only=args.only)
        except ValueError as exc:  # an unknown --only entry
            raise CliError(str(exc)) from None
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
        from ..checkpoint import CheckpointError, load_pair
        try:
            init = load_pair(args.init, scenario=scenario)
        except CheckpointError as exc:
            raise CliError(str(exc)) from None

    import torch
    from tqdm import tqdm

    from ..train import train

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
    from ..metrics import evaluate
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

    from ..checkpoint import CheckpointError, save_pair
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
