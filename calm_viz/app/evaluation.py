"""What the dashboard shows after a settings change, computed in stages through :mod:`calm_viz.metrics`.

One :func:`Evaluator.stage` serves both stages: the *quick* one (the pair and every baseline on
``QUICK_EPISODES`` common episodes, meant to reach the browser within half a second of a slider move)
and the *full* one (``FULL_EPISODES`` episodes, the families with the pair's own estimator, CALM's
lambda sweep of pretrained pairs). The baselines (threshold and periodic families, always, never,
PPO + linear, offset + threshold where :mod:`calm_viz.baselines` provides it) run in one batched
rollout (:func:`metrics.measure_families`); every method sees the same episodes, so the results table reports
paired intervals against the pair (:meth:`metrics.Costs.paired`).

Lambda is a price: every rollout is cached as lambda-free :class:`metrics.Costs` (and its record),
keyed by what it depends on (the scenario's identity without lambda, :meth:`Scenario.key`; the
policies, seed, episodes), and priced at the current lambda.
"""

from __future__ import annotations

from dataclasses import dataclass, field
from typing import Any

import numpy as np
import torch

from .. import figures, metrics
from ..baselines import offset_threshold
from ..policies import AlwaysScheduler, LinearEstimator, NeverScheduler, PeriodicScheduler, ThresholdScheduler
from ..scenarios import Scenario, ScenarioCache

QUICK_EPISODES = 32
"""Episodes of the pair and of every baseline in the interactive (quick) stage."""
FULL_EPISODES = 200
"""Episodes of the pair and the baselines in the full stage (``calm-viz evaluate``'s default)."""
QUICK_TAUS = 14
"""Thresholds tau of the event-triggered family."""
PERIODS = metrics.PERIODS
LANDSCAPE_RESOLUTION = 81
"""Grid points per axis of the scheduling landscape."""
VISITED_POINTS = 2000
"""Visited errors drawn on the landscape (subsampled)."""


@dataclass(frozen=True)
class Status:
    """The status line: where the pair came from and its numbers at the current lambda."""

    source: str
    """``pretrained``, ``conditioned``, ``trained now`` or ``none``."""
    name: str
    state: str
    """``idle``, ``evaluating`` (a refinement follows), ``training``."""
    scenario: str
    lam: float
    trained_for_settings: bool = False
    trained_for: str | None = None
    nearest: bool = False
    """The pair is the nearest one available, trained for other settings."""
    box: str | None = None
    """A conditioned pair bound at these settings: its box (it was trained for every setting in it)."""
    refined: bool = False
    """That pair refined at these settings (:mod:`calm_viz.refine`)."""
    quick: bool = False
    """Refined by the quick refinement only so far (:func:`calm_viz.refine.quick_refined_at`)."""
    fast: bool = False
    """Bound with its offsets polished there only so far (:func:`calm_viz.refine.fast_polished_at`)."""
    J: float | None = None
    J_ci95: float | None = None
    transmissions: float | None = None
    transmission_rate: float | None = None
    diverged: int = 0
    episodes: int | None = None


@dataclass(frozen=True)
class Progress:
    """One training progress report, as the progress bar shows it."""

    state: str
    """``running``, ``finished``, ``stopped`` or ``failed``."""
    phase: str = ""
    outer: int = 0
    done: int = 0
    total: int = 0
    fraction: float = 0.0
    eta_s: float | None = None
    J: float | None = None
    steps_per_s: float = 0.0
    auto: bool = False
    """An auto-train run (its Training plot is drawn when it ends, sparing the browser)."""

    @classmethod
    def of(cls, report: dict, state: str = "running", auto: bool = False) -> "Progress":
        return cls(state, str(report.get("phase", "")), int(report.get("outer", 0)), int(report.get("done_iterations", 0)),
                   int(report.get("total_iterations", 0)), float(report.get("fraction") or 0.0), report.get("eta_s"),
                   report.get("J"), float(report.get("steps_per_s") or 0.0), auto)


@dataclass
class Evaluation:
    """What one stage found: data for the status line, the table and every figure."""

    settings: Any
    scenario: Scenario
    stage: str
    """``quick`` or ``full``."""
    status: Status
    episode: dict
    landscape: dict
    visited: dict
    curves: list[dict]
    points: list[dict]
    table: list[dict] = field(default_factory=list)
    iso: dict | None = None
    """The current lambda's iso-cost line through the pair in the (transmissions, error) plane."""
    timings: dict = field(default_factory=dict)


def offset_threshold_hook(scenario: Scenario):
    """(scheduler, estimator) of the "offset + threshold" baseline fitted on ``scenario``
    (:func:`calm_viz.baselines.offset_threshold`). Its fit takes seconds per new scenario, so the
    dashboard runs it only in the full stage and only when asked (the Offset baseline toggle)."""
    fitted = offset_threshold(scenario)
    return fitted.scheduler, fitted.estimator


def _const(scheduler):
    """A sweep family of one policy (the value is ignored)."""
    return lambda values: scheduler


def _error_stats(costs: metrics.Costs) -> tuple[np.ndarray, np.ndarray]:
    return costs.error.mean(1), np.asarray(metrics.t_half_width(costs.error, 1))


def curve(name: str, costs: metrics.Costs, lam: float, key: str, **style) -> dict:
    """A family as a curve for :func:`figures.pareto_figure`: J at ``lam`` and the discounted error."""
    front = costs.front(lam)
    err, err_ci = _error_stats(costs)
    return {"name": name, "transmissions": front["transmissions_mean"], "cost": front["cost_mean"],
            "cost_ci95": front["cost_ci95"], "error": err, "error_ci95": err_ci,
            "labels": [f"{key}={v:.3g}" for v in np.asarray(front["value"])], **style}


def point(name: str, costs: metrics.Costs, lam: float, i: int = 0, **style) -> dict:
    """One policy as a point for :func:`figures.pareto_figure`."""
    s = costs.summary(lam, i)
    err, err_ci = _error_stats(costs[i])
    return {"name": name, "transmissions": s["transmissions_mean"], "transmissions_ci95": s["transmissions_ci95"],
            "cost": s["cost_mean"], "cost_ci95": s["cost_ci95"], "error": float(err[0]), "error_ci95": float(err_ci[0]),
            **style}


def table_row(name: str, costs: metrics.Costs, lam: float, i: int = 0, pair: metrics.Costs | None = None) -> dict:
    """One row of the results table; with ``pair``, the paired difference J - J(pair) on the same episodes."""
    s = costs.summary(lam, i)
    diff = pair is not None and costs.paired(lam, pair, i, 0)
    return {"method": name, "J_500": s["cost_mean"], "J_500_ci95": s["cost_ci95"],
            "diff_vs_pair": diff["diff_mean"] if diff else None, "diff_vs_pair_ci95": diff["diff_ci95"] if diff else None,
            "transmissions": s["transmissions_mean"], "transmissions_ci95": s["transmissions_ci95"],
            "error_per_step": s["error_per_step"], "episodes": s["episodes"], "seed": s["seed"], "lam": lam}


@dataclass
class Baselines:
    """Every baseline's Costs on common episodes (lambda-free)."""

    threshold: metrics.Costs
    periodic: metrics.Costs
    singles: dict[str, metrics.Costs]
    """always, never, PPO + linear, offset + threshold (those that exist), one policy each."""


ROLLOUT_CACHE_BYTES = 64 << 20
"""Bytes of lambda-free results the dashboard keeps (least recently used dropped first): a quick
stage's pair rollout holds about 1 MB (32 episodes x 500 steps, 2 states), a full stage's about 6 MB,
the baselines' costs tens of kB."""


class Evaluator:
    """Lambda-free rollouts of the pair and the baselines, cached by the scenario's identity without
    lambda (:meth:`Scenario.key`: system, weights, means, covariances) and what else they depend on."""

    def __init__(self, cache: ScenarioCache | None = None):
        self.cache = cache if cache is not None else ScenarioCache(ROLLOUT_CACHE_BYTES)

    def pair(self, scenario: Scenario, scheduler, estimator, seed: int, episodes: int,
             ident=None) -> tuple[metrics.Costs, Any]:
        """(Costs, Record) of one policy pair; ``ident`` names it in the cache (default: the objects)."""
        parts = (seed, "pair", ident if ident is not None else (scheduler, estimator), episodes)
        return self.cache.get(scenario, parts,
                              lambda: metrics.measure(scenario, scheduler, estimator, episodes=episodes, seed=seed))

    def baselines(self, scenario: Scenario, taus: np.ndarray, seed: int, episodes: int, *, estimator=None,
                  ppo=None, singles: bool = True) -> Baselines:
        """The threshold and periodic families and (with ``singles``) always, never and the PPO
        scheduler ``ppo`` (if given), all with one estimator (default: linear) in one rollout."""
        parts = (seed, "baselines", tuple(taus.tolist()), estimator if estimator is not None else "linear", ppo, singles,
                 episodes)

        def compute() -> Baselines:
            est = estimator if estimator is not None else LinearEstimator(scenario.system, scenario.noise)
            extra = self.single_baselines(ppo) if singles else {}
            fams = [(ThresholdScheduler, taus), (PeriodicScheduler, np.asarray(PERIODS))]
            fams += [(_const(s), np.zeros(1)) for s in extra.values()]
            out = metrics.measure_families(scenario, fams, est, episodes=episodes, seed=seed)
            return Baselines(out[0], out[1], dict(zip(extra, out[2:])))
        return self.cache.get(scenario, parts, compute)

    @staticmethod
    def single_baselines(ppo=None) -> dict:
        """The schedulers run with the linear estimator beside the families: always, never, PPO."""
        out = {"always + linear": AlwaysScheduler(), "never + linear": NeverScheduler()}
        if ppo is not None:
            out["PPO + linear"] = ppo
        return out

    def conditioned_front(self, scenario: Scenario, pair, ident, lams: tuple, seed: int, episodes: int) -> metrics.Costs:
        """A conditioned pair's front over ``lams`` at the scenario's weights (``ident`` names the pair)."""
        return self.cache.get(scenario, (seed, "conditioned", ident, lams, episodes),
                              lambda: metrics.conditioned_front(scenario, pair, lams, episodes=episodes, seed=seed))

    def pairs_front(self, scenario: Scenario, pairs: list, values: list, seed: int, episodes: int) -> metrics.Costs:
        parts = (seed, "pairs", tuple((p.scheduler, p.estimator) for p in pairs), episodes)
        return self.cache.get(scenario, parts,
                              lambda: metrics.pairs_front(scenario, pairs, values, episodes=episodes, seed=seed))


def iso_line(costs: metrics.Costs, lam: float, tx_range: tuple[float, float]) -> dict:
    """The iso-cost line of ``costs`` (one policy) at ``lam``, through its point."""
    tx = float(costs.transmissions[0].mean())
    ratio = float(costs.sent[0].mean()) / tx if tx > 0 else 1.0
    return figures.iso_cost_line(lam, float(costs.costs(lam)[0].mean()), ratio, tx_range)


def landscape(scheduler, record, dims: tuple[int, int], dim: int, through: int = -1,
              extent: tuple | None = None) -> tuple[dict, dict]:
    """The scheduling landscape over ``extent`` (default: the visited errors' range,
    :func:`metrics.error_extent`) and the visited errors. For n > 2 the slice holds the other
    coordinates at 0 (``through`` -1) or at the mean of the visited errors of mode ``through``."""
    visited = metrics.visited_errors(record, max_points=VISITED_POINTS)
    fixed = None
    if dim > 2 and through >= 0:
        sel = visited["mode"] == through
        if sel.any():
            fixed = visited["e"][sel].mean(0)
    extent = metrics.error_extent(record, dims) if extent is None else extent
    land = metrics.landscape(scheduler, extent=extent, resolution=LANDSCAPE_RESOLUTION,
                             dims=dims, dim=dim, fixed=None if fixed is None else torch.as_tensor(fixed))
    land["through"] = through if fixed is not None else -1
    land["fixed"] = None if fixed is None else np.asarray(fixed)
    return land, visited


@dataclass
class StageInput:
    """What one stage evaluates: the scenario, the pair (or None) and the baselines on offer."""

    scenario: Scenario
    seed: int
    taus: np.ndarray
    pair: Any = None
    pair_label: str = "CALM"
    ppo: Any = None
    """A PPO + linear scheduler, or None."""
    ppo_label: str = "PPO + linear"
    offset: Any = None
    """(scheduler, estimator) of offset + threshold, or None."""
    lambda_family: list = field(default_factory=list)
    """(pair, lambda it was trained at) of the pretrained pairs on this mixture at any lambda (full stage only)."""
    sweep_runs: list = field(default_factory=list)
    """(pair, lambda it was trained at) of a ``calm-viz sweep`` directory's runs (``serve --sweep``)."""
    conditioned_front: tuple | None = None
    """(label, networks, their name in the cache, lambdas): the conditioned pair's front over its box at
    the scenario's weights (full stage only)."""
    standin: bool = False
    """``pair`` is the offset + threshold baseline standing in for a missing CALM pair (no CALM-estimator
    families then)."""


@dataclass
class StageResult:
    costs: metrics.Costs
    """The shown pair's (the best threshold + linear without a pair)."""
    record: Any
    curves: list[dict]
    points: list[dict]
    table: list[dict]
    iso: dict
    scheduler: Any
    """The scheduler whose landscape is drawn."""


def run_stage(ev: Evaluator, inp: StageInput, episodes: int, *, full: bool, stale=lambda: False) -> StageResult | None:
    """Evaluate ``inp`` on ``episodes`` common episodes (None if ``stale()`` turned true on the way)."""
    s, lam, seed = inp.scenario, inp.scenario.lam, inp.seed
    base = ev.baselines(s, inp.taus, seed, episodes, ppo=inp.ppo)
    best = base.threshold.best(lam)
    tau = float(base.threshold.values[best])
    linear = LinearEstimator(s.system, s.noise)
    if inp.pair is not None:
        scheduler = inp.pair.scheduler
        costs, record = ev.pair(s, scheduler, inp.pair.estimator, seed, episodes)
    else:
        scheduler = ThresholdScheduler(tau)
        costs, record = ev.pair(s, scheduler, linear, seed, episodes, ident=("tau", tau))
    curves = [curve("threshold + linear", base.threshold, lam, "tau", **figures.style("threshold")),
              curve("periodic + linear", base.periodic, lam, "k", **figures.style("periodic"))]
    rows = [(inp.pair_label if inp.pair is not None else f"best threshold + linear (tau {tau:.3g})", costs, 0, "pair"),
            (f"best threshold + linear (tau {tau:.3g})", base.threshold, best, "best threshold")]
    if inp.offset is not None:
        off, _ = ev.pair(s, inp.offset[0], inp.offset[1], seed, episodes)
        rows.append(("offset + threshold", off, 0, "offset threshold"))
    kinds = {"always + linear": "always", "never + linear": "never", "PPO + linear": "ppo"}
    for name, c in base.singles.items():
        rows.append((inp.ppo_label if name == "PPO + linear" else name, c, 0, kinds[name]))
    if inp.pair is None:
        rows = rows[1:]
    look = lambda kind: "offset threshold" if inp.standin and kind == "pair" else kind  # noqa: E731
    points = [point(name, c, lam, i, **figures.style(look(kind))) for name, c, i, kind in rows]
    table = [table_row(name, c, lam, i, None if kind == "pair" else costs) for name, c, i, kind in rows]
    if full and inp.pair is not None and not inp.standin and not stale():
        fam = ev.baselines(s, inp.taus, seed, episodes, estimator=inp.pair.estimator, singles=False)
        curves += [curve("threshold + CALM estimator", fam.threshold, lam, "tau", **figures.style("threshold", dash="dash")),
                   curve("periodic + CALM estimator", fam.periodic, lam, "k", **figures.style("periodic", dash="dash"))]
    for label, pairs, dash in (("CALM lambda sweep (pretrained)", inp.lambda_family, "dot"),
                               ("CALM runs of the sweep directory", inp.sweep_runs, "dashdot")):
        if full and pairs and not stale():
            front = ev.pairs_front(s, [p for p, _ in pairs], [lam_ for _, lam_ in pairs], seed, episodes)
            curves.append(curve(label, front, lam, "trained at lambda", **figures.style("sweep", dash=dash)))
    if full and inp.conditioned_front is not None and not stale():
        label, cond, ident, lams = inp.conditioned_front
        front = ev.conditioned_front(s, cond, ident, lams, seed, episodes)
        curves.append(curve(label, front, lam, "bound at lambda", **figures.style("conditioned")))
    if stale():
        return None
    tx_hi = max(float(np.max(c["transmissions"])) for c in curves)
    return StageResult(costs, record, curves, points, table, iso_line(costs, lam, (0.0, tx_hi)), scheduler)
