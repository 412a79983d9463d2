"""Scheduler and estimator specs as used on the command line and in scripts.

Scheduler SPEC: ``always``, ``never``, ``periodic:K`` (K >= 1), ``threshold:TAU`` (TAU >= 0),
``threshold:fit`` (the threshold of the fitted offset + threshold baseline), ``checkpoint:PATH`` (the
scheduler half of a saved pair).
Estimator SPEC: ``linear``, ``zero-mean``, ``offset:fit`` (the per-age offsets of the offset + threshold
baseline, fitted on the scenario: :mod:`calm_viz.baselines`), ``checkpoint:PATH`` (the estimator half of
a saved pair).
"""

from __future__ import annotations

from typing import TYPE_CHECKING

if TYPE_CHECKING:  # the forms below are read by every --help: the policies (torch) load on first parse
    from .scenarios import Scenario

SCHEDULER_FORMS = ("always, never, periodic:K (integer K >= 1), threshold:TAU (number TAU >= 0), threshold:fit, "
                   "checkpoint:PATH")
ESTIMATOR_FORMS = "linear, zero-mean, offset:fit, checkpoint:PATH"


class SpecError(ValueError):
    """A malformed scheduler or estimator spec."""


def parse_scheduler(spec: str, scenario: Scenario):
    from .policies import AlwaysScheduler, NeverScheduler, PeriodicScheduler, ThresholdScheduler

    kind, _, arg = spec.partition(":")
    try:
        if kind == "always" and not arg:
            return AlwaysScheduler()
        if kind == "never" and not arg:
            return NeverScheduler()
        if kind == "periodic" and arg:
            k = int(arg)
            return PeriodicScheduler(k)
        if kind == "threshold" and arg == "fit":
            from .baselines import offset_threshold
            return offset_threshold(scenario).scheduler
        if kind == "threshold" and arg:
            return ThresholdScheduler(float(arg))
        if kind == "checkpoint" and arg:
            from .checkpoint import load_pair
            return load_pair(arg, scenario=scenario).scheduler
    except (ValueError, OSError) as exc:
        raise SpecError(f"bad scheduler spec {spec!r}: {exc}. Valid forms: {SCHEDULER_FORMS}") from None
    raise SpecError(f"bad scheduler spec {spec!r}. Valid forms: {SCHEDULER_FORMS}")


def parse_estimator(spec: str, scenario: Scenario):
    from .policies import LinearEstimator, ZeroMeanEstimator

    kind, _, arg = spec.partition(":")
    try:
        if kind == "linear" and not arg:
            return LinearEstimator(scenario.system, scenario.noise)
        if kind == "zero-mean" and not arg:
            return ZeroMeanEstimator(scenario.system)
        if kind == "offset" and arg == "fit":
            from .baselines import offset_threshold
            return offset_threshold(scenario).estimator
        if kind == "checkpoint" and arg:
            from .checkpoint import load_pair
            return load_pair(arg, scenario=scenario).estimator
    except (ValueError, OSError) as exc:
        raise SpecError(f"bad estimator spec {spec!r}: {exc}. Valid forms: {ESTIMATOR_FORMS}") from None
    raise SpecError(f"bad estimator spec {spec!r}. Valid forms: {ESTIMATOR_FORMS}")
