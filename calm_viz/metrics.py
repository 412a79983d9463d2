"""Metrics computed from rollout records: J_500, transmissions, landscapes, Pareto fronts.

The paper's reported cost (NOTES, "The metric the paper reports") is the discounted sum over one
500-step trajectory ``J_500 = sum_{t=0}^{499} 0.9999^t (||x_t - xhat_t||^2 + lam delta_t)`` with
Gamma = I. We report its mean and a 95% confidence interval (normal approximation, 1.96 standard
errors) over seeded episodes, together with the mean number of transmissions.
"""

from __future__ import annotations

import math

import numpy as np
import torch

from .policies import PeriodicScheduler, ThresholdScheduler
from .rollout import Draws, Record, draw, simulate
from .scenarios import Scenario

EVAL_DISCOUNT = 0.9999
"""Discount of the reported metric J_500."""
EVAL_HORIZON = 500
"""Horizon of the reported metric J_500."""
Z95 = 1.96


def discounted_cost(record: Record, discount: float = EVAL_DISCOUNT) -> torch.Tensor:
    """Per-episode ``sum_t discount^t cost_t``: shape (N,)."""
    weights = discount ** torch.arange(record.horizon, dtype=torch.float64)
    return (weights[:, None] * record.cost.double()).sum(0)


def mean_ci(values: torch.Tensor) -> tuple[float, float]:
    """Mean and 95% half-width (1.96 standard errors) of a 1-D sample."""
    v = values.double()
    n = v.numel()
    half = Z95 * v.std().item() / math.sqrt(n) if n > 1 else float("nan")
    return v.mean().item(), half


def summarize(record: Record, discount: float = EVAL_DISCOUNT) -> dict:
    """The headline numbers of a record (floats, JSON-ready)."""
    cost_mean, cost_ci = mean_ci(discounted_cost(record, discount))
    tx_mean, tx_ci = mean_ci(record.delta.sum(0))
    err = ((record.x - record.xhat) ** 2).sum(-1)
    return {
        "cost_mean": cost_mean, "cost_ci95": cost_ci,
        "transmissions_mean": tx_mean, "transmissions_ci95": tx_ci,
        "error_per_step": err.mean().item(), "transmission_rate": record.delta.mean().item(),
        "diverged_episodes": int(record.diverged.sum().item()),
    }


def evaluate(scenario: Scenario, scheduler, estimator, *, episodes: int = 200, seed: int = 0,
             horizon: int = EVAL_HORIZON, discount: float = EVAL_DISCOUNT, sample: bool = False,
             draws: Draws | None = None, return_record: bool = False):
    """Simulate seeded episodes and summarise them; the result records its settings."""
    draws = draws if draws is not None else draw(scenario, episodes, horizon, seed)
    record = simulate(scenario, scheduler, estimator, draws, sample=sample)
    out = {"episodes": draws.episodes, "seed": draws.seed, "horizon": draws.horizon,
           "discount": discount, "lam": scenario.lam, **summarize(record, discount)}
    return (out, record) if return_record else out


# --------------------------------------------------------------------------------------- landscape
def landscape(scheduler, *, extent: float | tuple[float, float, float, float] = 10.0, resolution: int = 101,
              dims: tuple[int, int] = (0, 1), dim: int = 2, fixed=None) -> dict:
    """Transmission probability on a grid of lookahead errors.

    For n > 2 it is a slice through coordinates ``dims``, the others held at ``fixed`` (n,)
    (default 0). Returns ``{"e1": (R,), "e2": (R,), "prob": (R, R) [row = e2, column = e1], "dims"}``.
    """
    if isinstance(extent, (int, float)):
        extent = (-extent, extent, -extent, extent)
    x_lo, x_hi, y_lo, y_hi = extent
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


def sweep(scenario: Scenario, make_scheduler, values, estimator, *, episodes: int = 100, seed: int = 0,
          horizon: int = EVAL_HORIZON, discount: float = EVAL_DISCOUNT) -> dict:
    """Evaluate a scheduler family on common random numbers in one batched rollout.

    ``make_scheduler`` takes a (K * episodes,) tensor of parameter values. Returns arrays over the K
    values: ``value``, ``transmissions``, ``transmissions_ci95``, ``cost``, ``cost_ci95``.
    """
    values = np.asarray(values)
    k = len(values)
    draws = draw(scenario, episodes, horizon, seed).repeat(k)
    param = torch.as_tensor(values).repeat_interleave(episodes)
    record = simulate(scenario, make_scheduler(param), estimator, draws)
    cost = discounted_cost(record, discount).reshape(k, episodes)
    tx = record.delta.sum(0).reshape(k, episodes).double()
    half = lambda v: Z95 * v.std(1) / math.sqrt(episodes)  # noqa: E731
    return {"value": values, "transmissions": tx.mean(1).numpy(), "transmissions_ci95": half(tx).numpy(),
            "cost": cost.mean(1).numpy(), "cost_ci95": half(cost).numpy(), "episodes": episodes, "seed": seed}


def threshold_front(scenario: Scenario, estimator, taus=None, **kw) -> dict:
    """Event-triggered family ``||e||^2 >= tau`` over a log grid of tau."""
    taus = default_taus(scenario) if taus is None else taus
    return sweep(scenario, ThresholdScheduler, np.asarray(taus, dtype=np.float32), estimator, **kw)


def periodic_front(scenario: Scenario, estimator, ks=range(1, 11), **kw) -> dict:
    """Periodic family k = 1..10 (open loop)."""
    return sweep(scenario, PeriodicScheduler, np.asarray(list(ks)), estimator, **kw)


def best_of(front: dict) -> dict:
    """The point of a front with the lowest mean cost."""
    i = int(np.argmin(front["cost"]))
    return {key: (v[i].item() if isinstance(v, np.ndarray) else v) for key, v in front.items()}
