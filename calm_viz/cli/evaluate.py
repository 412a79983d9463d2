"""``calm-viz scenarios`` (the presets, one line each, and the shipped pretrained pairs of each) and
``calm-viz evaluate`` (a scheduler and an estimator, each given by its spec, on seeded episodes)."""

from __future__ import annotations

import json
import math
import sys

from ..config import SEED
from ..presets import PRESETS
from ..specs import ESTIMATOR_FORMS, SCHEDULER_FORMS
from .args import EPISODE_STEPS_MAX, CliError, add_scenario_args, positive_int, scenario_from_args


def add(sub) -> None:
    """Add ``calm-viz scenarios`` and ``calm-viz evaluate``."""
    p = sub.add_parser("scenarios", help="list the paper presets and the shipped pretrained pairs")
    p.add_argument("--json", action="store_true", help="one JSON list with each preset's system, noise and lambda")
    p.set_defaults(func=run_scenarios)

    p = sub.add_parser("evaluate", help="evaluate a scheduler/estimator pair on seeded episodes")
    add_scenario_args(p)  # none given with a pretrained:NAME spec: the scenario that pair was trained on
    p.add_argument("--scheduler", required=True, metavar="SPEC", help=SCHEDULER_FORMS)
    p.add_argument("--estimator", required=True, metavar="SPEC", help=ESTIMATOR_FORMS)
    p.add_argument("--episodes", type=positive_int("--episodes"), default=200)
    p.add_argument("--seed", type=SEED.argtype("--seed"), default=0)
    p.add_argument("--horizon", type=positive_int("--horizon"), default=500)
    p.add_argument("--sample", action="store_true", help="sample learned decisions instead of greedy p > 0.5")
    p.add_argument("--json", action="store_true", help="print exactly one JSON object")
    p.add_argument("--refine", action="store_true",
                   help="a conditioned pair (the same pretrained:NAME or checkpoint:PATH as both specs) refined at "
                        "the scenario's setting, as the dashboard ends on it (calm_viz.refine.settled_at; about 6 s)")
    p.set_defaults(func=run_evaluate)


def run_scenarios(args) -> int:
    """Run ``calm-viz scenarios``: each preset, then the shipped pairs trained on it (torch-free)."""
    import textwrap

    from ..pretrained import load_index, pretrained_dir

    rows = [(name, p.description) for name, p in PRESETS.items()]
    entries = [e for e in load_index() if isinstance(e, dict)]
    pairs = {name: [] for name, _ in rows}
    for entry in entries:
        pairs.setdefault(entry.get("scenario"), []).append(entry)
    if args.json:
        from ..scenarios import get_scenario
        print(json.dumps([{"name": n, "description": d, **get_scenario(n).to_dict(),
                           "pretrained": [e.get("name") for e in pairs[n]],
                           "conditioned": {e.get("name"): e.get("box") for e in pairs[n] if _is_conditioned(e)}}
                          for n, d in rows]))
        return 0
    width = max(len(n) for n, _ in rows)
    for name, desc in rows:
        print(f"{name:<{width}}  {desc}")
    print(f"\npretrained pairs ({len(entries)}, in {pretrained_dir()}; a spec: pretrained:NAME):")
    for name, listed in pairs.items():
        if listed:
            print(textwrap.fill(", ".join(map(_pair_label, listed)), 110, initial_indent=f"{name:<{width}}  ",
                                subsequent_indent=" " * (width + 2), break_on_hyphens=False))
    return 0


def _is_conditioned(entry: dict) -> bool:
    return entry.get("kind") == "conditioned"


def _pair_label(entry: dict) -> str:
    """An entry's name; a conditioned pair's says so, with its box when the index records one."""
    from ..config import describe_box

    name = str(entry.get("name"))
    if not _is_conditioned(entry):
        return name
    box = entry.get("box")
    try:
        return f"{name} (conditioned: {describe_box(box['lam'], box['weight_lo'], box['weight_hi'])})"
    except (KeyError, IndexError, TypeError, ValueError):  # no box, or not one
        return f"{name} (conditioned)"


def run_evaluate(args) -> int:
    """Run ``calm-viz evaluate``."""
    from ..metrics import evaluate
    from ..specs import SpecError, parse_estimator, parse_scheduler

    scenario, origin = scenario_of(args, args.scheduler, args.estimator)
    refined = None
    try:
        if args.refine:
            pair = refined_pair(args.scheduler, args.estimator, scenario)
            scheduler, estimator, refined = pair.scheduler, pair.estimator, pair.meta["refined"]
        else:
            estimator = parse_estimator(args.estimator, scenario)  # first: a bad spec fails before a fit
            scheduler = parse_scheduler(args.scheduler, scenario)
    except (SpecError, ValueError, OSError) as exc:
        raise CliError(str(exc)) from None
    if args.episodes * args.horizon > EPISODE_STEPS_MAX:
        raise CliError(f"--episodes x --horizon is {args.episodes * args.horizon:,} steps; at most "
                       f"{EPISODE_STEPS_MAX:,} in one evaluation (e.g. 200 x 500)")
    result, record = evaluate(scenario, scheduler, estimator, episodes=args.episodes, seed=args.seed,
                              horizon=args.horizon, sample=args.sample, return_record=True)
    out = {"scenario": scenario.name, "system": scenario.system_name, "scheduler": args.scheduler,
           "estimator": args.estimator, **result, "noise": scenario.noise.to_dict()}
    from ..metrics import beyond_training_range
    out["beyond_training_range"] = beyond_training_range(record, estimator)
    problem = _nonfinite_reason(out, record)
    out["scenario_from"] = origin
    if refined is not None:
        out["refined"] = refined
    if args.json:
        doc = _json_safe(out)
        if problem:
            doc["error"] = problem
        print(json.dumps(doc, allow_nan=False))
    else:
        ci = lambda key: "n/a (one episode)" if out[key] is None or not math.isfinite(out[key]) else f"{out[key]:.2f}"  # noqa: E731
        print(f"scenario   {scenario.name} ({scenario.summary()}){'; ' + origin if origin else ''}")
        print(f"scheduler  {args.scheduler}    estimator  {args.estimator}")
        if refined is not None:
            how = (f"the {refined['start']} {refined['expert']!r} candidate, log tau {refined['tau_shift']:+.2f}"
                   if refined["kept"] == "refined" else "the plain binding was kept: no candidate beat it")
            print(f"refined    at this setting: {how} (on {refined['select_episodes']} selection episodes, seed "
                  f"{refined['seed']})")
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


def refined_pair(scheduler: str, estimator: str, scenario):
    """The conditioned pair both specs name, refined at the scenario's setting
    as the dashboard ends on it (:func:`calm_viz.refine.settled_at`); ValueError unless both are the same conditioned
    ``pretrained:NAME`` or ``checkpoint:PATH`` and the setting is inside its box."""
    from ..checkpoint import load_conditioned
    from ..pretrained import entry_named, load_conditioned_entry
    from ..refine import settled_at

    kind, _, arg = scheduler.partition(":")
    if scheduler != estimator or kind not in ("pretrained", "checkpoint") or not arg:
        raise ValueError(f"--refine needs --scheduler and --estimator to name the same conditioned pair "
                         f"(pretrained:NAME or checkpoint:PATH), got {scheduler!r} and {estimator!r}")
    if kind == "pretrained":
        entry = entry_named(arg)
        if entry.get("kind") != "conditioned":
            raise ValueError(f"--refine: pretrained pair {arg!r} is a pair for one setting, not a conditioned pair")
        cond = load_conditioned_entry(entry)
    else:
        cond = load_conditioned(arg)
    cond.at_scenario(scenario, where=scheduler)  # outside the box or other modes: refused, naming the box
    return settled_at(cond, scenario.lam, scenario.noise.weights.tolist(), name=scenario.name)


def scenario_of(args, scheduler: str, estimator: str):
    """(scenario, where it came from) of a command that evaluates a saved pair: the scenario the
    arguments name; or, with none given, the one the ``pretrained:NAME`` or ``checkpoint:PATH`` spec
    was trained on, its own lambda and weights ("the ... 's own", said in the output). A given scenario
    other than a dedicated pair's own is named in one line on stderr (a conditioned pair binds at it)."""
    from ..specs import SpecError, saved_scenario

    given = args.scenario is not None or args.scenario_file is not None
    try:
        saved = saved_scenario(scheduler, estimator)
    except SpecError as exc:
        if not given:
            raise CliError(str(exc)) from None
        saved = None  # loading the spec on the given scenario reports it in full
    scenario = scenario_from_args(args, None if given or saved is None else saved[0])
    if saved is None:
        return scenario, None
    own, what = saved
    if not given and not _overridden(args):
        return scenario, f"the {what}'s own scenario (no --scenario given)"
    if not given:
        return scenario, f"the {what}'s scenario, with the overrides given"
    if scenario.same_system(own) and not scenario.matches(own) and "conditioned" not in what:  # else: refused
        print(f"note: the {what} was trained for {own.summary()}; evaluating it at {scenario.summary()} "
              f"({scenario.name}), as given", file=sys.stderr)
    return scenario, None


def _overridden(args) -> bool:
    return any(getattr(args, k, None) is not None for k in ("lam", "weights", "system", "noise"))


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
