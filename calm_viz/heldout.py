"""The held-out check of a conditioned pair: its J at settings it never saw, against the best simple
answer there.

Held-out settings are drawn from the pair's box with :data:`HELDOUT_SEED` (fixed before any pair was
trained; training draws its settings from the run's own generator and validates on seed +
``VALIDATION_SEED``), plus the setting of every shipped dedicated pair inside the box. At each, the
reference is the better of offset + threshold fitted at that setting (:func:`calm_viz.baselines.offset_threshold`)
and the dedicated pair where one ships; all methods run on the same episodes (seed 0), so the
interval is that of the paired difference.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from .baselines import offset_threshold
from .metrics import measure
from .rollout import draw, make_generator
from .scenarios import Scenario

HELDOUT_SEED = 20_261_216
"""Seed of the held-out settings (never used in training or validation)."""
SECOND_HELDOUT_SEED = 20_261_217
"""Seed of a second held-out set, fixed after the refinement (:mod:`calm_viz.refine`) was first designed
looking at the first set's worst settings. Its pendulum-3mode check then showed a setting (lambda
110) that led to the refinement's second version, so it is not untouched either."""
THIRD_HELDOUT_SEED = 20_261_218
"""Seed of a third held-out set, fixed with the refinement's second version. Its check (pendulum-3mode:
1.0101 at lambda 264) led to the third version (13 thresholds instead of 7)."""
FOURTH_HELDOUT_SEED = 20_261_219
"""Seed of a fourth held-out set, fixed with the refinement's third version and before any of its
settings was looked at. That version met the bar on it; its one miss on the first set (tracking,
lambda 624) then led to the fourth version (the polish: :data:`calm_viz.refine.POLISH_EPISODES`)."""
FIFTH_HELDOUT_SEED = 20_261_220
"""Seed of a fifth held-out set, fixed with the refinement's fourth version and before any of its
settings was looked at."""
SIXTH_HELDOUT_SEED = 20_261_221
"""Seed of a sixth held-out set, fixed with the threshold calibration of the shipped conditioned pairs
(:func:`calm_viz.refine.calibrate_threshold`, at their own validation settings) and before any of its
settings was looked at. The calibration itself was chosen after looking at the first set: there the
plain binding's misses wanted lower thresholds."""
SEVENTH_HELDOUT_SEED = 20_261_222
"""Seed of a seventh held-out set, fixed before the heads of the shipped conditioned pairs were fitted
again to their trained networks (the head refit, :mod:`calm_viz.train_conditioned`) and before any of
its settings was looked at. The refit was designed on settings of their own development seed."""
EIGHTH_HELDOUT_SEED = 20_261_223
"""Seed of an eighth held-out set, fixed before the shipped conditioned pairs' gates were fitted again
(first tried: a wider gate in the head refit; shipped: the gate's fit to the plain bindings,
:meth:`calm_viz.train_conditioned.ConditionedTrainer.refit_gate`) and before any of its settings was
looked at. The gate's fit was chosen on probes and settings of development seeds; the seventh set's
tracking misses (the gate's picks) had been looked at before."""
NINTH_HELDOUT_SEED = 20_261_224
"""Seed of a ninth held-out set, fixed before the threshold and table heads of the shipped conditioned
pairs were fitted to answers refined at many settings, and before any of its settings was looked at.
That fit is chosen on settings of a development seed; the eighth set's tracking misses had been
looked at before."""
TENTH_HELDOUT_SEED = 20_261_225
"""Seed of a tenth held-out set, fixed before the table refit of the shipped pendulum-3mode pair (after
its ninth-set misses had been looked at) and before any of its settings was looked at."""
ELEVENTH_HELDOUT_SEED = 20_261_226
"""Seed of an eleventh held-out set, fixed before a second table refit of the shipped conditioned pairs
(fresh settings polished from the refitted table head) and before any of its settings was looked at.
The tracking pair's ninth- and eighth-set misses had been looked at before."""
TWELFTH_HELDOUT_SEED = 20_261_227
"""Seed of a twelfth held-out set, fixed before the shipped tracking pair's gate was fitted again to the
plain bindings of its refitted table head (after the eleventh set's misses had been looked at) and before
any of its settings was looked at."""
THIRTEENTH_HELDOUT_SEED = 20_261_228
"""Seed of a thirteenth held-out set, fixed before a table refit whose targets are the best of every
expert's cold and warm polished offsets (after the twelfth set's misses had been looked at) and before
any of its settings was looked at."""
FOURTEENTH_HELDOUT_SEED = 20_261_229
"""Seed of a fourteenth held-out set, fixed before cold twins were tried on the shipped pendulum-3mode and
tracking pairs (after the twelfth and thirteenth sets' misses had been looked at; not kept:
docs/conditioned.md, "Cold twins") and before any of its settings was looked at. No shipped pair changed
after it was fixed."""
FIFTEENTH_HELDOUT_SEED = 20_261_230
"""Seed of a fifteenth held-out set, fixed once the quick refinement (:func:`calm_viz.refine.quick_refined_at`)
had been designed on the fourteenth set's plain misses, and before any of its settings was looked at."""
SIXTEENTH_HELDOUT_SEED = 20_261_231
"""Seed of a sixteenth held-out set, fixed once the quick refinement's probes of its winner's threshold
(:data:`calm_viz.refine.QUICK_WINNER_PROBES`) had been designed on the quick misses at the corners of the
weights (:data:`VERTEX_LAMS`), and before any of its settings was looked at."""
SEVENTEENTH_HELDOUT_SEED = 20_261_232
"""Seed of a seventeenth held-out set, fixed before the fast polish of the dashboard's second paint
(:func:`calm_viz.refine.fast_polished_at`) was designed, on the fourteenth to sixteenth sets and the corners
at :data:`HELDOUT_VERTEX_LAMS`, and before any of its settings was looked at. (Fixed first for table and
gate refits with some settings on the lower faces of the weights, which were tried and not kept.)"""
EIGHTEENTH_HELDOUT_SEED = 20_261_233
"""Seed of an eighteenth held-out set, fixed once the fast polish's runner-up (:data:`calm_viz.refine.FAST_RUNNER_UP`)
had been designed on the seventeenth set's one miss of the fast polish (boeing lambda 303, where the gate picks
the linear estimator), and before any of its settings was looked at."""
NINETEENTH_HELDOUT_SEED = 20_261_234
"""Seed of a nineteenth held-out set, fixed once the full refinement's polish path and cold restarts
(:data:`calm_viz.refine.POLISH_PATH`, :data:`calm_viz.refine.POLISH_RESTARTS`) had been designed on the
eighteenth set's one miss of the dashboard's end (pendulum-3mode lambda 188), and before any of its settings
was looked at."""
HELDOUT_SEEDS = {"first": HELDOUT_SEED, "second": SECOND_HELDOUT_SEED, "third": THIRD_HELDOUT_SEED,
                 "fourth": FOURTH_HELDOUT_SEED, "fifth": FIFTH_HELDOUT_SEED, "sixth": SIXTH_HELDOUT_SEED,
                 "seventh": SEVENTH_HELDOUT_SEED, "eighth": EIGHTH_HELDOUT_SEED,
                 "ninth": NINTH_HELDOUT_SEED, "tenth": TENTH_HELDOUT_SEED,
                 "eleventh": ELEVENTH_HELDOUT_SEED, "twelfth": TWELFTH_HELDOUT_SEED,
                 "thirteenth": THIRTEENTH_HELDOUT_SEED, "fourteenth": FOURTEENTH_HELDOUT_SEED,
                 "fifteenth": FIFTEENTH_HELDOUT_SEED, "sixteenth": SIXTEENTH_HELDOUT_SEED,
                 "seventeenth": SEVENTEENTH_HELDOUT_SEED, "eighteenth": EIGHTEENTH_HELDOUT_SEED,
                 "nineteenth": NINETEENTH_HELDOUT_SEED}
HELDOUT_SETTINGS = 25
"""Held-out settings drawn per system (besides the dedicated pairs' settings)."""


@dataclass(frozen=True)
class Row:
    """One setting: the conditioned pair's J, the references' and the paired difference to the best."""

    lam: float
    weights: tuple[float, ...]
    source: str
    """``held-out`` or the dedicated pair's name."""
    expert: str
    J: float
    J_offset: float
    J_dedicated: float | None
    diff_mean: float
    diff_ci95: float
    J_refined: float | None = None
    """The pair refined at the setting (``check(refine=True)``), on the same episodes."""
    kept: str | None = None
    """``refined`` or ``plain``: which binding the refinement kept."""

    @property
    def reference(self) -> float:
        return self.J_offset if self.J_dedicated is None else min(self.J_offset, self.J_dedicated)

    @property
    def ratio(self) -> float:
        return self.J / self.reference

    @property
    def ratio_refined(self) -> float | None:
        return None if self.J_refined is None else self.J_refined / self.reference


def heldout_settings(box, count: int = HELDOUT_SETTINGS, seed: int = HELDOUT_SEED) -> list[tuple[float, tuple[float, ...]]]:
    """``count`` settings drawn from ``box`` with ``seed`` (default :data:`HELDOUT_SEED`; another seed
    gives a second held-out set, e.g. for a method designed after looking at the first)."""
    lam, w = box.sample(count, make_generator(seed))
    return [(float(a), tuple(float(v) for v in b)) for a, b in zip(lam, w)]


VERTEX_LAMS = (0.25, 0.5, 0.9)
"""Where on the box's log-lambda range :func:`vertex_settings` puts its lambdas."""
HELDOUT_VERTEX_LAMS = (0.15, 0.4, 0.65, 0.8, 0.95)
"""Other lambdas for the corners, fixed with :data:`SIXTEENTH_HELDOUT_SEED` (the winner's threshold probes
were designed on the corners at :data:`VERTEX_LAMS`)."""
SEVENTEENTH_VERTEX_LAMS = (0.05, 0.3, 0.55, 0.72, 0.88)
"""Lambdas for fresh corners, fixed with :data:`SEVENTEENTH_HELDOUT_SEED` (the fast polish was designed on the
corners at :data:`HELDOUT_VERTEX_LAMS`)."""


def vertex_settings(box, lams: tuple[float, ...] = VERTEX_LAMS) -> list[tuple[float, tuple[float, ...]]]:
    """The corners of the box's weights, at a few lambdas: for each mode, the weights that give it as
    much as the bounds allow (one mode alone where the box holds the whole simplex), the rest shared
    equally by the others; at lambda lo * (hi / lo) ** f for each f in ``lams``. Uniform draws (what
    :func:`heldout_settings` gives) come near a corner seldom (with 4 modes, every other weight below
    0.05 in about 0.1% of draws), but a slider pushed to its end lands on one."""
    lo, hi = box.lam
    out = []
    for f in lams:
        lam = float(lo * (hi / lo) ** f)
        for k in range(box.modes):
            others = [j for j in range(box.modes) if j != k]
            wk = min(box.weight_hi[k], 1.0 - sum(box.weight_lo[j] for j in others))
            rest = (1.0 - wk - sum(box.weight_lo[j] for j in others)) / max(len(others), 1)
            w = [wk if j == k else box.weight_lo[j] + rest for j in range(box.modes)]
            if box.contains(lam, w):
                out.append((lam, tuple(w)))
    return out


def check(pair, settings: list[tuple[float, tuple[float, ...], str, object]], *, episodes: int = 1000,
          seed: int = 0, refine: bool | str = False) -> list[Row]:
    """``settings``: (lambda, weights, source, dedicated pair or None). One row each. ``refine``: also
    the pair refined at each setting (True or ``full``: :func:`calm_viz.refine.refined_at`; ``quick``:
    :func:`calm_viz.refine.quick_refined_at`; ``fast``: :func:`calm_viz.refine.fast_polished_at`, the dashboard's
    second paint; ``dashboard``: :func:`calm_viz.refine.settled_at`, what the dashboard ends on; each on its own
    episodes), evaluated on the same episodes as the plain binding."""
    from .refine import fast_polished_at, quick_refined_at, refined_at, settled_at
    tunes = {True: refined_at, "full": refined_at, "quick": quick_refined_at, "fast": fast_polished_at,
             "dashboard": settled_at}
    if refine is not False and refine not in tunes:
        raise ValueError(f"refine must be False, True, 'full', 'quick', 'fast' or 'dashboard', not {refine!r}")
    tune = tunes.get(refine)
    rows = []
    for lam, weights, source, dedicated in settings:
        bound = pair.at(lam, weights)
        s: Scenario = bound.scenario
        draws = draw(s, episodes, 500, seed)
        ours = measure(s, bound.scheduler, bound.estimator, draws=draws)[0]
        ot = offset_threshold(s)
        base = measure(s, ot.scheduler, ot.estimator, draws=draws)[0]
        refs = [base]
        J_ded = None
        if dedicated is not None:
            ded = measure(s, dedicated.scheduler, dedicated.estimator, draws=draws)[0]
            J_ded = ded.summary(lam)["cost_mean"]
            refs.append(ded)
        best = min(refs, key=lambda c: c.summary(lam)["cost_mean"])
        diff = ours.paired(lam, best)
        J_refined = kept = None
        if refine:
            tuned = tune(pair, lam, weights)
            J_refined = measure(s, tuned.scheduler, tuned.estimator, draws=draws)[0].summary(lam)["cost_mean"]
            kept = tuned.meta["refined"]["kept"]
        rows.append(Row(lam, tuple(weights), source, bound.meta["expert"], ours.summary(lam)["cost_mean"],
                        base.summary(lam)["cost_mean"], J_ded, diff["diff_mean"], diff["diff_ci95"], J_refined, kept))
    return rows


def summary(rows: list[Row], refined: bool = False) -> dict:
    """Worst, median and best ratio over the rows (``refined``: of the refined pair's J)."""
    ratios = np.array([r.ratio_refined if refined else r.ratio for r in rows])
    return {"settings": len(rows), "ratio_worst": float(ratios.max()), "ratio_median": float(np.median(ratios)),
            "ratio_best": float(ratios.min())}
