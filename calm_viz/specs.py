"""Scheduler and estimator specs as used on the command line and in scripts.

Scheduler SPEC: ``always``, ``never``, ``periodic:K`` (K >= 1), ``threshold:TAU`` (TAU >= 0),
``threshold:fit`` (the threshold of the fitted offset + threshold baseline), ``checkpoint:PATH`` (the
scheduler half of a saved pair), ``pretrained:NAME`` (that of a shipped pair, by its index name).
Estimator SPEC: ``linear``, ``zero-mean``, ``offset:fit`` (the per-age offsets of the offset + threshold
baseline, fitted on the scenario: :mod:`calm_viz.baselines`), ``checkpoint:PATH`` (the estimator half of
a saved pair), ``pretrained:NAME``.
"""

from __future__ import annotations

from typing import TYPE_CHECKING

if TYPE_CHECKING:  # the forms below are read by every --help: the policies (torch) load on first parse
    from .scenarios import Scenario

SCHEDULER_FORMS = ("always, never, periodic:K (integer K >= 1), threshold:TAU (number TAU >= 0), threshold:fit, "
                   "checkpoint:PATH, pretrained:NAME")
ESTIMATOR_FORMS = "linear, zero-mean, offset:fit, checkpoint:PATH, pretrained:NAME"


class SpecError(ValueError):
    """A malformed scheduler or estimator spec."""


def _saved_pair(kind: str, arg: str, scenario: Scenario):
    """The pair a ``checkpoint:PATH`` or ``pretrained:NAME`` spec names, checked against ``scenario``."""
    import os

    from .checkpoint import CheckpointError, load_pair
    from .pretrained import checkpoint_path, entry_named

    if kind == "pretrained":
        return load_pair(checkpoint_path(entry_named(arg)), scenario=scenario)
    try:
        return load_pair(arg, scenario=scenario)
    except CheckpointError as exc:
        if os.path.lexists(arg):
            raise
        raise CheckpointError(f"{exc} (in {os.getcwd()}); a shipped pair is pretrained:NAME "
                              "(calm-viz scenarios lists them)") from None


def saved_scenario(scheduler: str, estimator: str) -> tuple[Scenario, str] | None:
    """(scenario, what it is) of the first ``pretrained:NAME`` or ``checkpoint:PATH`` of the two specs:
    the scenario that pair was trained on, its own lambda and weights (None if neither spec names a
    saved pair). What ``calm-viz evaluate`` runs on when no scenario is given."""
    from .checkpoint import saved_scenario as checkpoint_scenario
    from .pretrained import entry_named, entry_scenario

    for role, spec in (("scheduler", scheduler), ("estimator", estimator)):
        kind, _, arg = spec.partition(":")
        if kind not in ("pretrained", "checkpoint") or not arg:
            continue
        try:
            if kind == "pretrained":
                entry = entry_named(arg)
                scenario, saved_kind, what = entry_scenario(entry), entry.get("kind"), f"pretrained pair {arg!r}"
            else:
                (scenario, saved_kind), what = checkpoint_scenario(arg), f"checkpoint {arg!r}"
            if scenario is not None:
                return scenario, what + (", a conditioned pair (at its reference setting)"
                                         if saved_kind == "conditioned" else "")
        except (ValueError, OSError) as exc:
            raise SpecError(f"bad {role} spec {spec!r}: {exc}") from None
    return None


def parse_scheduler(spec: str, scenario: Scenario):
    from .policies import AlwaysScheduler, NeverScheduler, PeriodicScheduler, ThresholdScheduler

    kind, sep, arg = spec.partition(":")
    try:
        if kind == "always" and not sep:
            return AlwaysScheduler()
        if kind == "never" and not sep:
            return NeverScheduler()
        if kind == "periodic" and arg:
            k = int(arg)
            return PeriodicScheduler(k)
        if kind == "threshold" and arg == "fit":
            from .baselines import offset_threshold
            return offset_threshold(scenario).scheduler
        if kind == "threshold" and arg:
            return ThresholdScheduler(float(arg))
        if kind in ("checkpoint", "pretrained") and arg:
            return _saved_pair(kind, arg, scenario).scheduler
    except (ValueError, OSError) as exc:
        raise SpecError(f"bad scheduler spec {spec!r}: {exc}. Valid forms: {SCHEDULER_FORMS}") from None
    raise SpecError(f"bad scheduler spec {spec!r}. Valid forms: {SCHEDULER_FORMS}")


def parse_estimator(spec: str, scenario: Scenario):
    from .policies import LinearEstimator, ZeroMeanEstimator

    kind, sep, arg = spec.partition(":")
    try:
        if kind == "linear" and not sep:
            return LinearEstimator(scenario.system, scenario.noise)
        if kind == "zero-mean" and not sep:
            return ZeroMeanEstimator(scenario.system)
        if kind == "offset" and arg == "fit":
            from .baselines import offset_threshold
            return offset_threshold(scenario).estimator
        if kind in ("checkpoint", "pretrained") and arg:
            return _saved_pair(kind, arg, scenario).estimator
    except (ValueError, OSError) as exc:
        raise SpecError(f"bad estimator spec {spec!r}: {exc}. Valid forms: {ESTIMATOR_FORMS}") from None
    raise SpecError(f"bad estimator spec {spec!r}. Valid forms: {ESTIMATOR_FORMS}")
