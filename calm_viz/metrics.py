"""Metrics computed from rollout records: J_500, transmissions, landscapes, Pareto fronts.

The paper's reported cost (docs/paper-notes.md, "The metric") is the discounted sum over one
500-step trajectory ``J_500 = sum_{t=0}^{499} 0.9999^t (||x_t - xhat_t||^2 + lam delta_t)`` with
Gamma = I. Lambda is a *price*: for fixed policies neither the states nor the decisions depend on it,
so ``J_500(lam) = error + lam * sent`` per episode, with ``error`` the discounted squared-error sum and
``sent`` the discounted transmission count. :class:`Costs` keeps those two per episode (for K policies
on common episodes) and prices them at any lambda: :meth:`Costs.summary` (one policy) and
:meth:`Costs.front` (a family). Intervals are 95% Student-t intervals over episodes; since every
method sees the same episodes, comparisons use :meth:`Costs.paired` (the interval of the per-episode
difference).
"""

from __future__ import annotations

import math
from dataclasses import dataclass, replace

import numpy as np
import torch
from scipy.special import stdtrit

from .config import LAM, POSITIVE_INT, SEED, UNIT, Bound, check_type
from .policies import PeriodicScheduler, ThresholdScheduler
from .rollout import Draws, Record, draw, simulate
from .scenarios import Scenario

EVAL_DISCOUNT = 0.9999
"""Discount of the reported metric J_500."""
EVAL_HORIZON = 500
"""Horizon of the reported metric J_500."""
CONFIDENCE = 0.95
"""Level of every reported interval (Student t over episodes)."""


def discounted(values: torch.Tensor, discount: float = EVAL_DISCOUNT) -> torch.Tensor:
    """Per-episode ``sum_t discount^t values_t`` of a (T, N) tensor: shape (N,), float64."""
    weights = discount ** torch.arange(values.shape[0], dtype=torch.float64)
    return (weights[:, None] * values.double()).sum(0)


def discounted_cost(record: Record, lam: float, discount: float = EVAL_DISCOUNT) -> torch.Tensor:
    """Per-episode J at price ``lam``: shape (N,)."""
    return discounted(record.cost(lam), discount)


def t_half_width(values: np.ndarray, axis: int = -1) -> np.ndarray | float:
    """Half-width of the CONFIDENCE Student-t interval of the mean along ``axis`` (NaN for n < 2)."""
    v = np.asarray(values, dtype=np.float64)
    n = v.shape[axis]
    if n < 2:
        return np.full(np.delete(v.shape, axis), np.nan) if v.ndim > 1 else float("nan")
    q = float(stdtrit(n - 1, 0.5 + CONFIDENCE / 2))  # the Student-t quantile
    out = q * v.std(axis=axis, ddof=1) / math.sqrt(n)
    return out if np.ndim(out) else float(out)


def mean_ci(values) -> tuple[float, float]:
    """Mean and CONFIDENCE half-width of a 1-D sample."""
    v = np.asarray(values.double() if hasattr(values, "double") else values, dtype=np.float64)
    return float(v.mean()), t_half_width(v)


@dataclass(frozen=True)
class Costs:
    """The lambda-free parts of J for K policies on the same N episodes (see the module docstring).

    error, sent, transmissions: (K, N); error_per_step, transmission_rate, diverged: (K,);
    values: (K,) the family's parameter (tau, k) or None.
    """

    error: np.ndarray
    sent: np.ndarray
    transmissions: np.ndarray
    error_per_step: np.ndarray
    transmission_rate: np.ndarray
    diverged: np.ndarray
    values: np.ndarray | None = None
    seed: int | None = None
    horizon: int = EVAL_HORIZON
    discount: float = EVAL_DISCOUNT

    @classmethod
    def of(cls, record: Record, k: int = 1, values=None, discount: float = EVAL_DISCOUNT,
           seed: int | None = None) -> "Costs":
        """Split a record of K blocks of consecutive episodes (K policies on tiled draws)."""
        check_type("record", record, Record)
        k = Bound(int, 1, record.episodes).check("k", k)
        if record.episodes % k:
            raise ValueError(f"k must divide the record's {record.episodes} episodes, got {k}")
        discount = UNIT.check("discount", discount)
        n = record.episodes // k
        per = lambda v: v.numpy().reshape(k, n)  # noqa: E731
        err_t = record.error.reshape(record.horizon, k, n)
        rate_t = record.delta.reshape(record.horizon, k, n)
        return cls(per(discounted(record.error, discount)), per(discounted(record.delta, discount)),
                   per(record.delta.sum(0).double()), err_t.double().mean((0, 2)).numpy(),
                   rate_t.double().mean((0, 2)).numpy(), record.diverged.reshape(k, n).sum(1).numpy(),
                   None if values is None else np.asarray(values), seed, record.horizon, discount)

    @property
    def episodes(self) -> int:
        return self.error.shape[1]

    def __len__(self) -> int:
        return self.error.shape[0]

    def __getitem__(self, sl) -> "Costs":
        """Policies ``sl`` (a slice or index array) as their own Costs."""
        sl = sl if isinstance(sl, slice) else np.atleast_1d(sl)
        return Costs(self.error[sl], self.sent[sl], self.transmissions[sl], self.error_per_step[sl],
                     self.transmission_rate[sl], self.diverged[sl],
                     None if self.values is None else self.values[sl], self.seed, self.horizon, self.discount)

    def costs(self, lam: float) -> np.ndarray:
        """(K, N) J of every episode at price ``lam`` (a number in 0..LAM_MAX)."""
        return self.error + LAM.check("lam", lam) * self.sent

    def block_means(self, lam) -> np.ndarray:
        """(K,) mean J of each policy's episodes, at one price or at a price per policy: ``lam`` a number
        or (K,) (the conditioned pair's rollouts, a block of episodes per setting). Internal: no range
        check, so a batch of settings costs one array operation."""
        lam = np.asarray(lam, dtype=np.float64)
        return (self.error + (lam[:, None] if lam.ndim else lam) * self.sent).mean(1)

    def summary(self, lam: float, i: int = 0) -> dict:
        """The headline numbers of policy ``i`` at ``lam`` (floats, JSON-ready)."""
        i = self._index("i", i)
        cost_mean, cost_ci = mean_ci(self.costs(lam)[i])
        tx_mean, tx_ci = mean_ci(self.transmissions[i])
        return {"lam": LAM.check("lam", lam), "cost_mean": cost_mean, "cost_ci95": cost_ci, "transmissions_mean": tx_mean,
                "transmissions_ci95": tx_ci, "error_per_step": float(self.error_per_step[i]),
                "transmission_rate": float(self.transmission_rate[i]), "diverged_episodes": int(self.diverged[i]),
                "episodes": self.episodes, "seed": self.seed, "horizon": self.horizon, "discount": self.discount}

    def _index(self, name: str, i) -> int:
        return Bound(int, 0, len(self) - 1).check(name, i)

    def front(self, lam: float) -> dict:
        """Arrays over the K policies at ``lam``: value, cost_mean, cost_ci95, transmissions_mean, ..."""
        costs = self.costs(lam)
        return {"value": self.values, "lam": float(lam), "cost_mean": costs.mean(1), "cost_ci95": t_half_width(costs, 1),
                "transmissions_mean": self.transmissions.mean(1),
                "transmissions_ci95": t_half_width(self.transmissions, 1),
                "error_per_step": self.error_per_step, "transmission_rate": self.transmission_rate,
                "episodes": self.episodes, "seed": self.seed}

    def best(self, lam: float) -> int:
        """Index of the policy with the lowest mean J at ``lam``."""
        return int(np.argmin(self.costs(lam).mean(1)))

    def paired(self, lam: float, other: "Costs", i: int = 0, j: int = 0) -> dict:
        """Per-episode difference J(self[i]) - J(other[j]) at ``lam`` on the same episodes: its mean,
        CONFIDENCE half-width and the ratio of means."""
        check_type("other", other, Costs)
        if other.episodes != self.episodes or other.seed != self.seed:
            raise ValueError("paired comparison needs the same episodes (same seed and count)")
        a, b = self.costs(lam)[self._index("i", i)], other.costs(lam)[other._index("j", j)]
        mean, half = mean_ci(a - b)
        return {"diff_mean": mean, "diff_ci95": half, "ratio": float(a.mean() / b.mean()) if b.mean() else math.nan}


def beyond_training_range(record: Record, estimator) -> float | None:
    """Share of steps whose estimate left the range of states met in training (``x_seen``), for a
    learned estimator that reads the state (None otherwise: an age-only residual cannot drift there)."""
    seen = getattr(estimator, "x_seen", None)
    if seen is None or getattr(estimator, "inputs", "age") == "age" or not bool((seen > 0).any()):
        return None
    return float((record.xhat.abs() > seen).any(-1).double().mean())


def summarize(record: Record, lam: float, discount: float = EVAL_DISCOUNT) -> dict:
    """The headline numbers of a record at price ``lam``."""
    return Costs.of(record, discount=discount).summary(lam)


def measure(scenario: Scenario, scheduler, estimator, *, episodes: int = 200, seed: int = 0,
            horizon: int = EVAL_HORIZON, discount: float = EVAL_DISCOUNT, sample: bool = False,
            draws: Draws | None = None) -> tuple[Costs, Record]:
    """Simulate seeded episodes; their :class:`Costs` (price them at any lambda) and the record.

    ``episodes`` in 1..65536, ``horizon`` in 1..10000, ``seed`` in 0..SEED_MAX, ``discount`` in (0, 1]
    (numpy and torch scalars too); ``draws`` replaces the three."""
    discount = UNIT.check("discount", discount)
    if draws is None:
        draws = draw(scenario, episodes, horizon, SEED.check("seed", seed))
    with torch.inference_mode():
        record = simulate(scenario, scheduler, estimator, draws, sample=sample)
    return Costs.of(record, discount=discount, seed=draws.seed), record


def evaluate(scenario: Scenario, scheduler, estimator, *, episodes: int = 200, seed: int = 0,
             horizon: int = EVAL_HORIZON, discount: float = EVAL_DISCOUNT, sample: bool = False,
             draws: Draws | None = None, return_record: bool = False):
    """Simulate seeded episodes and summarise them at the scenario's lambda; the result records its settings."""
    costs, record = measure(scenario, scheduler, estimator, episodes=episodes, seed=seed, horizon=horizon,
                            discount=discount, sample=sample, draws=draws)
    out = costs.summary(scenario.lam)
    return (out, record) if return_record else out


# --------------------------------------------------------------------------------------- landscape
def landscape(scheduler, *, extent: float | tuple[float, float, float, float] = 10.0, resolution: int = 101,
              dims: tuple[int, ...] | None = None, dim: int | None = None, fixed=None) -> dict:
    """Transmission probability on a grid of lookahead errors.

    ``dim`` defaults to the scheduler's own (``scheduler.dim``), else 2. For n = 1 the grid is a line
    (``e2`` has one point, 0, and ``prob`` one row); for n > 2 it is a slice through coordinates ``dims``
    (default (0, 1)), the others held at ``fixed`` (n,) (default 0). Returns
    ``{"e1": (R,), "e2": (R,) or (1,), "prob": (R2, R) [row = e2, column = e1], "dims"}``.
    """
    if dim is None:
        dim = int(getattr(scheduler, "dim", 2))
    own = getattr(scheduler, "dim", None)
    if own is not None and own != dim:
        raise ValueError(f"landscape: the scheduler is for a {own}-D system, dim={dim} was given")
    POSITIVE_INT.check("landscape: dim", dim)
    if isinstance(extent, (int, float)):
        extent = (-extent, extent, -extent, extent)
    x_lo, x_hi, y_lo, y_hi = extent
    dims = ((0,) if dim == 1 else (0, 1)) if dims is None else tuple(dims)
    if dim == 1:
        if dims != (0,) and dims != (0, 0):
            raise ValueError(f"dims of a 1-D landscape must be (0,), got {dims}")
        e1 = torch.linspace(x_lo, x_hi, resolution)
        with torch.no_grad():
            p = scheduler.transmit_prob(e1[:, None], 1, torch.zeros(resolution, dtype=torch.long))
        return {"e1": e1.numpy(), "e2": np.zeros(1, dtype=np.float32), "prob": p.reshape(1, -1).numpy(), "dims": (0, 0)}
    if len(dims) != 2:
        raise ValueError(f"dims must be two different coordinates in 0..{dim - 1}, got {dims}")
    i, j = dims
    if not (0 <= i < dim and 0 <= j < dim and i != j):
        raise ValueError(f"dims must be two different coordinates in 0..{dim - 1}, got {dims}")
    e1 = torch.linspace(x_lo, x_hi, resolution)
    e2 = torch.linspace(y_lo, y_hi, resolution)
    g2, g1 = torch.meshgrid(e2, e1, indexing="ij")
    base = torch.zeros(dim) if fixed is None else torch.as_tensor(fixed, dtype=torch.float32)
    e = base.repeat(resolution * resolution, 1)
    e[:, i] = g1.reshape(-1)
    e[:, j] = g2.reshape(-1)
    aoi = torch.zeros(e.shape[0], dtype=torch.long)
    with torch.no_grad():
        p = scheduler.transmit_prob(e, 1, aoi).reshape(resolution, resolution)
    return {"e1": e1.numpy(), "e2": e2.numpy(), "prob": p.numpy(), "dims": (i, j)}


LANDSCAPE_QUANTILE = 0.99
"""The landscape spans the central LANDSCAPE_QUANTILE of the visited errors ..."""
LANDSCAPE_MARGIN = 0.15
"""... padded by this share of that range on each side."""


def error_extent(record: Record, dims=(0, 1)) -> tuple[float, float, float, float]:
    """A landscape range (x_lo, x_hi, y_lo, y_hi) that holds the visited lookahead errors (t >= 1)
    of coordinates ``dims``; finite and non-empty for any record."""
    dims = list(dims) if record.e.shape[-1] > 1 else [0, 0]
    e = record.e[1:].reshape(-1, record.e.shape[-1]).double().numpy()[:, dims]
    e = e[np.isfinite(e).all(1)]
    if len(e) == 0:
        return (-1.0, 1.0, -1.0, 1.0)
    tail = (1 - LANDSCAPE_QUANTILE) / 2
    lo, hi = np.quantile(e, tail, axis=0), np.quantile(e, 1 - tail, axis=0)
    pad = LANDSCAPE_MARGIN * (hi - lo) + 1e-3
    return (float(lo[0] - pad[0]), float(hi[0] + pad[0]), float(lo[1] - pad[1]), float(hi[1] + pad[1]))


def visited_errors(record: Record, max_points: int = 4000) -> dict:
    """Lookahead errors the scheduler saw (t >= 1), its decisions, and the noise mode behind each.

    ``mode`` is the mode of ``w_{t-1}``, the draw that produced the error at t.
    """
    e = record.e[1:].reshape(-1, record.e.shape[-1])
    delta = record.delta[1:].reshape(-1)
    mode = record.mode[:-1].reshape(-1)
    aoi_before = torch.cat((torch.zeros_like(record.aoi[:1]), record.aoi[:-1] + 1))[1:].reshape(-1)
    step = max(1, e.shape[0] // max_points)
    sl = slice(0, None, step)
    return {"e": e[sl].numpy(), "delta": delta[sl].numpy(), "mode": mode[sl].numpy(),
            "aoi": aoi_before[sl].numpy()}


# ------------------------------------------------------------------------------------------ Pareto
def default_taus(scenario: Scenario, count: int = 40) -> np.ndarray:
    """A log grid of thresholds on ||e||^2 wide enough to go from always to rarely transmitting."""
    return np.geomspace(0.05, 50.0 * max(scenario.lam, 1.0), count)


class Blocks:
    """Several schedulers side by side on consecutive slices of one batch (one rollout for all)."""

    def __init__(self, parts: list[tuple[object, int]]):
        self.parts = parts

    def transmit_prob(self, e, t, aoi):
        out, a = [], 0
        for scheduler, n in self.parts:
            out.append(scheduler.transmit_prob(e[a:a + n], t, aoi[a:a + n]))
            a += n
        return torch.cat(out)


def measure_families(scenario: Scenario, families, estimator, *, episodes: int = 100, seed: int = 0,
          horizon: int = EVAL_HORIZON, discount: float = EVAL_DISCOUNT) -> list[Costs]:
    """Scheduler families ``[(make_scheduler, values), ...]`` with one estimator on common random
    numbers, all in one batched rollout. ``make_scheduler`` takes a (K * episodes,) tensor of parameter
    values. Returns one :class:`Costs` per family (K policies each)."""
    values = [np.asarray(v) for _, v in families]
    sizes = [len(v) for v in values]
    draws = draw(scenario, episodes, horizon, seed).repeat(sum(sizes))
    parts = [(make(torch.as_tensor(v).repeat_interleave(episodes)), len(v) * episodes)
             for (make, _), v in zip(families, values)]
    with torch.inference_mode():
        record = simulate(scenario, Blocks(parts), estimator, draws)
    whole = Costs.of(record, sum(sizes), discount=discount, seed=seed)
    out, a = [], 0
    for v, k in zip(values, sizes):
        out.append(replace(whole[a:a + k], values=v))
        a += k
    return out


PERIODS = tuple(range(1, 11))
"""Periods k of the periodic family."""


def threshold_front(scenario: Scenario, estimator, taus=None, **kw) -> Costs:
    """Event-triggered family ``||e||^2 >= tau`` over a log grid of tau."""
    taus = default_taus(scenario) if taus is None else taus
    return measure_families(scenario, [(ThresholdScheduler, np.asarray(taus, dtype=np.float32))], estimator, **kw)[0]


def periodic_front(scenario: Scenario, estimator, ks=PERIODS, **kw) -> Costs:
    """Periodic family k = 1..10 (open loop)."""
    return measure_families(scenario, [(PeriodicScheduler, np.asarray(list(ks)))], estimator, **kw)[0]


def pairs_front(scenario: Scenario, pairs, values, *, episodes: int = 100, seed: int = 0,
                horizon: int = EVAL_HORIZON, discount: float = EVAL_DISCOUNT) -> Costs:
    """Several (scheduler, estimator) pairs (objects with ``.scheduler``, ``.estimator``) on the same
    episodes, stacked as one :class:`Costs` with ``values`` (e.g. the lambda each was trained at)."""
    draws = draw(scenario, episodes, horizon, seed)
    parts = [measure(scenario, p.scheduler, p.estimator, draws=draws, discount=discount)[0] for p in pairs]
    cat = lambda name: np.concatenate([getattr(c, name) for c in parts])  # noqa: E731
    return Costs(cat("error"), cat("sent"), cat("transmissions"), cat("error_per_step"), cat("transmission_rate"),
                 cat("diverged"), np.asarray(values), seed, horizon, discount)


def conditioned_front(scenario: Scenario, pair, lams, *, episodes: int = 100, seed: int = 0,
                      horizon: int = EVAL_HORIZON, discount: float = EVAL_DISCOUNT) -> Costs:
    """A conditioned pair (:class:`calm_viz.conditioned.ConditionedPair`) at each of ``lams`` and the
    scenario's weights, on the same episodes, stacked as one :class:`Costs` with ``values`` = ``lams``:
    :func:`pairs_front` of the pair bound at each lambda, in one batched rollout (one setting per block
    of episodes, :meth:`ConditionedPair.batch`)."""
    lams = np.asarray(lams, dtype=np.float64)
    draws = draw(scenario, episodes, horizon, seed).repeat(len(lams))
    lam = torch.as_tensor(lams).repeat_interleave(episodes)
    weights = scenario.noise.weights.double().expand(len(lam), -1)
    with torch.inference_mode():
        batch = pair.batch(lam, weights)
        record = simulate(scenario, batch.scheduler, batch.estimator, draws)
    return Costs.of(record, len(lams), values=lams, discount=discount, seed=seed)


def best_of(front: dict) -> dict:
    """The point of a front (as from :meth:`Costs.front`) with the lowest mean cost."""
    i = int(np.argmin(front["cost_mean"]))
    return {key: (v[i].item() if isinstance(v, np.ndarray) else v) for key, v in front.items()}
