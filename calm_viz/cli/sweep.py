"""``calm-viz sweep``: a study over lambda, mixture weights (and their flips), seeds and budgets, from
flags or a sweep file, trained into one resumable directory (:mod:`calm_viz.sweep`)."""

from __future__ import annotations

import json
import sys
from typing import Any

from .. import sweep
from ..config import LAM, SEED
from ..signals import StopOnSignals
from .args import CliError, positive_int


def _weights_arg(text: str) -> list[float]:
    import argparse

    try:
        w = [float(v) for v in text.split(",")]
    except ValueError:
        raise argparse.ArgumentTypeError(f"weights must be comma-separated numbers, e.g. 0.3,0.7; got {text!r}") from None
    if any(not v >= 0 for v in w) or not any(v > 0 for v in w):
        raise argparse.ArgumentTypeError(f"weights must be >= 0 with a positive sum, got {text!r}")
    return w


def _override_arg(text: str) -> tuple[str, Any]:
    import argparse

    key, sep, value = text.partition("=")
    if not sep or not key:
        raise argparse.ArgumentTypeError(f"--set takes KEY=VALUE (a TrainConfig field), got {text!r}")
    try:
        parsed = json.loads(value)
    except ValueError:
        parsed = value
    return key.replace("-", "_"), parsed


def add(sub) -> None:
    """Add ``calm-viz sweep``."""
    p = sub.add_parser("sweep", help="train a study (lambda x weights x seeds x budgets) into one directory",
                       description=sweep.__doc__.split("\n\n")[0])
    p.add_argument("file", nargs="?", metavar="SWEEP_FILE", help="a sweep file (.json or .toml); flags override its keys")
    p.add_argument("--out", required=True, metavar="DIR", help="the sweep directory (created; resumed if it exists)")
    p.add_argument("--scenario", nargs="+", metavar="NAME|FILE", help="presets or scenario files")
    p.add_argument("--lam", nargs="+", type=LAM.argtype("--lam"), metavar="LAM", help="lambdas (default: each scenario's)")
    p.add_argument("--weights", nargs="+", type=_weights_arg, metavar="W1,W2,..",
                   help="mixture weight vectors, e.g. 0.3,0.7 0.5,0.5 (default: each scenario's)")
    p.add_argument("--flip", action="store_true", help="also run each weight vector reversed")
    p.add_argument("--seed", nargs="+", type=SEED.argtype("--seed"), metavar="S", help="training seeds (default 0)")
    p.add_argument("--budget", nargs="+", metavar="NAME", help="budgets: tiny, fast, paper (default tiny)")
    p.add_argument("--system", default=None, help="system override for presets (e.g. vdp-literal)")
    p.add_argument("--set", dest="overrides", action="append", type=_override_arg, default=[], metavar="KEY=VALUE",
                   help="a TrainConfig override, e.g. --set outer_iters=0 (repeatable)")
    p.add_argument("--eval-episodes", type=positive_int("--eval-episodes"), default=None,
                   help=f"episodes (seed 0) behind each run's metrics (default {sweep.DEFAULT_EVAL_EPISODES})")
    p.add_argument("--backend", choices=sweep.BACKENDS, default="local", help="local process pool (default) or ray")
    p.add_argument("--address", default=None, help="with --backend ray: the cluster to join (default: a local instance)")
    p.add_argument("--jobs", type=positive_int("--jobs"), default=2, help="workers (local) / CPUs of a local ray instance")
    p.add_argument("--dry-run", action="store_true", help="list the runs (and which are done) and exit")
    p.add_argument("--quiet", action="store_true", help="no progress bar")
    p.set_defaults(func=run)


def run(args) -> int:
    """Run ``calm-viz sweep``; a signal while the runs are built stops it as one while they run."""
    with StopOnSignals("sweep: {signal}: stopping; finished runs are kept (again to stop at once)"):
        return _sweep(args)


def _sweep(args) -> int:
    try:
        doc = sweep.read_sweep_file(args.file) if args.file else {}
        for key, value in (("scenario", args.scenario), ("lam", args.lam), ("weights", args.weights),
                           ("seed", args.seed), ("budget", args.budget), ("system", args.system),
                           ("eval_episodes", args.eval_episodes)):
            if value is not None:
                doc[key] = value
        if args.flip:
            doc["flip"] = True
        if args.overrides:
            doc["overrides"] = {**doc.get("overrides", {}), **dict(args.overrides)}
        if "scenario" not in doc and not doc.get("runs"):
            raise ValueError("give --scenario NAME|FILE or a sweep file")
        runs = sweep.runs_from_doc(doc, f"sweep file {args.file!r}" if args.file else "sweep")
        if args.dry_run:
            done = {r["name"] for r in sweep.load_results(args.out)
                    if r.get("status") == "finished" and sweep.checkpoint_problem(args.out, r) is None}
            for r in runs:
                print(f"{'done ' if r['name'] in done else 'todo '} {r['name']}")
            print(f"{len(runs)} runs, {sum(r['name'] in done for r in runs)} done")
            return 0
        summary = sweep.run_sweep(runs, args.out, backend=args.backend, jobs=args.jobs, address=args.address,
                                  quiet=args.quiet)
    except ValueError as exc:
        raise CliError(str(exc)) from None
    print(f"sweep {args.out}: {len(summary.finished)} finished, {len(summary.failed)} failed, "
          f"{len(summary.skipped)} already done, in {summary.seconds:.1f} s ({args.backend})"
          + ("; interrupted" if summary.interrupted else ""), file=sys.stderr)
    return summary.exit_code
