"""``calm-viz train``: train a CALM pair on a scenario and save it, or rebuild every pretrained pair.

The hyperparameter flags are generated from :class:`calm_viz.config.TrainConfig`'s fields, bounds and
descriptions. Ctrl-C (or SIGTERM) ends training within a rollout step or a gradient step and saves the
best pair so far (a conditioned run first finishes its closed form, which makes its first validated pair).
"""

from __future__ import annotations

import math
import sys
import time

from ..config import BUDGETS, CONDITIONED_TRAIN, LAM, SEED, ConditionedConfig, TrainConfig, get_budget
from ..signals import StopOnSignals
from .args import WEIGHT, CliError, add_scenario_args, positive_int, scenario_from_args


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
    _knob_flags(hp, TrainConfig.knobs(), lambda name: f"fast: {getattr(BUDGETS['fast'], name)}")
    cond = p.add_argument_group(
        "conditioned pair (--conditioned: one pair for every lambda and weights in a box, docs/conditioned.md)")
    cond.add_argument("--conditioned", action="store_true",
                      help="train a conditioned pair; the CALM stage runs the budget with the conditioned defaults "
                           "(outer_iters 2, lr and est_lr 3e-4) unless given")
    cond.add_argument("--box-lam", type=LAM.argtype("--box-lam"), nargs=2, metavar=("LO", "HI"), default=None,
                      help="the box's lambda range (default: the scenario file's [conditioned] table, the shipped "
                           "box of a preset, else 0.1x .. 10x the scenario's lambda)")
    cond.add_argument("--box-weight-lo", type=WEIGHT.argtype("--box-weight-lo"), nargs="+", metavar="W", default=None,
                      help="lower bound of each mode's weight in the box (default 0)")
    cond.add_argument("--box-weight-hi", type=WEIGHT.argtype("--box-weight-hi"), nargs="+", metavar="W", default=None,
                      help="upper bound of each mode's weight in the box (default 1)")
    cond.add_argument("--no-teachers", action="store_true",
                      help="do not distil the shipped dedicated pairs inside the box (used by default for presets)")
    _knob_flags(cond, ConditionedConfig.knobs(), lambda name: f"default: {getattr(ConditionedConfig(), name)}")
    p.set_defaults(func=run)


def _knob_flags(group, knobs, default_text) -> None:
    """One flag per config field, typed and described by its bound."""
    for name, bound, doc in knobs:
        flag = f"--{name.replace('_', '-')}"
        metavar = "{" + ",".join(bound.choices) + "}" if bound.choices else bound.kind.__name__.upper()
        group.add_argument(flag, dest=name, type=bound.argtype(flag), default=None, metavar=metavar,
                           help=f"{doc} [{bound.describe()}; {default_text(name)}]")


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


def _train_config(args, defaults: dict | None = None):
    overrides = {name: getattr(args, name) for name, _, _ in TrainConfig.knobs() if getattr(args, name) is not None}
    try:
        return get_budget(args.budget, **{**(defaults or {}), **overrides})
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
    from pathlib import Path
    if Path(args.out).exists() and not getattr(args, "force", False):
        raise CliError(f"--out {args.out!r} exists; pass --force to overwrite it")
    _check_writable(args.out)
    if args.conditioned:
        return _run_conditioned(args, scenario)
    config = _train_config(args)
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

    with _stop_on_signals() as signals:
        # train_and_save's steps, so that a failed save still has the pair to write elsewhere
        result = train(scenario, config, seed=args.seed, init=init, callback=progress, stop=signals.stop)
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


def _stop_on_signals() -> StopOnSignals:
    """SIGINT (Ctrl-C) and SIGTERM end training within a step, keeping its best pair (status stopped); a
    second one aborts at once."""
    return StopOnSignals("calm-viz train: {signal}: stopping and saving the best pair so far "
                         "(again to abort without saving)")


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


def _box(args, scenario):
    """The box: the flags, else the scenario file's [conditioned] table, else a preset's shipped box,
    else around the scenario's lambda (any weights)."""
    from ..conditioned import Box
    from ..pretrained import CONDITIONED, conditioned_box
    modes = scenario.noise.n_modes
    try:
        if args.box_lam is not None or args.box_weight_lo is not None or args.box_weight_hi is not None:
            if args.box_lam is None:
                raise ValueError("--box-weight-lo/--box-weight-hi need --box-lam LO HI")
            doc = {"lam": args.box_lam, **({"weight_lo": args.box_weight_lo} if args.box_weight_lo else {}),
                   **({"weight_hi": args.box_weight_hi} if args.box_weight_hi else {})}
            return Box.from_doc(doc, modes, "--box-lam/--box-weight-lo/--box-weight-hi")
        if args.scenario_file is not None:
            from ..scenarios import read_scenario_doc
            doc = read_scenario_doc(args.scenario_file)
            if "conditioned" in doc:
                return Box.from_doc(doc["conditioned"], modes, f"scenario file {args.scenario_file!r}: [conditioned]")
        elif args.noise is None and args.system is None:
            preset = next((p for p in CONDITIONED if p == args.scenario or
                           p.startswith("tracking-4mode") and args.scenario.startswith("tracking-4mode")), None)
            if preset is not None:
                return conditioned_box(preset)
        return Box.around(scenario.lam, modes)
    except ValueError as exc:
        raise CliError(str(exc)) from None


def _run_conditioned(args, scenario) -> int:
    """``train --conditioned``: the closed-form stages and CALM on the box; save the conditioned pair."""
    if args.init is not None:
        raise CliError("--init warm-starts a pair for one setting; it is not supported with --conditioned")
    box = _box(args, scenario)
    config = _train_config(args, CONDITIONED_TRAIN)
    overrides = {name: getattr(args, name) for name, _, _ in ConditionedConfig.knobs() if getattr(args, name) is not None}
    try:
        cconfig = ConditionedConfig(**overrides)
    except ValueError as exc:
        raise CliError(str(exc)) from None

    import torch
    from tqdm import tqdm

    from ..conditioned import save_conditioned
    from ..pretrained import dedicated_in, load_entry
    from ..train_conditioned import ConditionedTrainer

    torch.set_num_threads(args.threads)
    teachers = [] if args.no_teachers else [(e["name"], load_entry(e)) for e, _ in dedicated_in(box, scenario)]
    try:
        trainer = ConditionedTrainer(scenario, box, cconfig, config, seed=args.seed, teachers=teachers)
    except ValueError as exc:
        raise CliError(str(exc)) from None
    bar = tqdm(desc=f"{scenario.name} (conditioned: {box.describe()})", unit="step", disable=args.quiet)

    def progress(p):
        bar.update(1)
        if p.get("ratio_mean") is not None:
            bar.set_postfix_str(f"{p['phase']} J/offset+threshold {p['ratio_mean']:.4f} (worst {p['ratio_max']:.3f})",
                                refresh=False)

    with _stop_on_signals() as signals:
        result = trainer.run(callback=progress, stop=signals.stop)
        bar.close()
        if result.status != "finished":
            print(f"calm-viz train: {result.message}", file=sys.stderr)
        result.pair.meta.update({"scenario_name": scenario.name, "teachers": [n for n, _ in teachers]})
        save_conditioned(result.pair, args.out, overwrite=True)
    meta = result.pair.meta
    ratio = meta["validation_ratio"]
    print(f"{scenario.name}: conditioned pair for {box.describe()}; validation J / offset + threshold "
          f"{'n/a' if ratio is None else f'{ratio:.4f}'} (mean over {len(meta['validation_settings']['lam'])} "
          f"settings); {len(teachers)} teachers; trained in {meta['train_seconds']:.1f} s; saved {args.out} "
          f"(status {result.status})")
    return 0 if result.status != "failed" else 1
