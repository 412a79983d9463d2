"""The class's strong simple baseline: **offset + threshold**, fitted in closed form (no learning).

For a fixed scheduler, the best estimator of the form ``xhat_{t+1} = f(xhat_t, 0) + c_k`` (k the age
of information after the decision at t) is a least-squares fit of the one-step residuals
``r_t = x_{t+1} - f(xhat_t, 0)`` per age, over the steps whose prediction is actually used (silence at
t + 1): ``c_k = mean(r_t | aoi_t = k, delta_{t+1} = 0)``. The decisions depend on the offsets, so the fit
is iterated on fresh rollouts (``FIT_ITERS``), and alternated with the best threshold ``||e||^2 >= tau``
over a grid. Ages with fewer than ``MIN_COUNT`` samples keep the previous age's offset.

A fit can stall where every step transmits (no silence to learn from: e.g. low lambda from the
linear estimator's ``E[w]``), so it starts from several offsets: the mixture mean (the linear
estimator) and each mode's mean ``G mu_m`` ("silence means mode m"). Every start, every tau, and every
iteration run in one batched rollout (one offset table per episode block).

This is the baseline CALM must beat to claim anything beyond "knowing the modes". It is an estimator
spec (``offset:fit``, with ``threshold:fit`` for its threshold) and a family in ``evaluate``,
``reproduce`` and the dashboard.
"""

from __future__ import annotations

from dataclasses import dataclass, replace

import numpy as np
import torch

from .config import EPISODES, LAM, SEED, check_type
from .metrics import EVAL_HORIZON, Costs, default_taus
from .policies import AOI_CAP, OffsetEstimator, ThresholdScheduler
from .rollout import draw, simulate
from .scenarios import Scenario, ScenarioCache

FIT_ITERS = 4
"""Fixed-point iterations of the offset fit (rollout, refit) per start and tau."""
FIT_EPISODES = 32
"""Episodes per (start, tau) block in the fit."""
FIT_TAUS = 40
"""Thresholds in the fit's grid: the threshold family's log grid (metrics.default_taus)."""
FIT_SEED = 2_000_003
"""The fit uses seed + FIT_SEED, never the evaluation episodes."""
MIN_COUNT = 20
"""An age's offset is refitted only from at least this many silent samples."""


@dataclass(frozen=True)
class OffsetFit:
    """Fitted offsets for every (start, tau): ``offsets`` (S, K, AOI_CAP + 1, n); ``starts`` names."""

    taus: np.ndarray
    starts: tuple[str, ...]
    offsets: torch.Tensor

    def estimator(self, scenario: Scenario, start: int, tau: int) -> OffsetEstimator:
        return OffsetEstimator(scenario.system, self.offsets[start, tau])


LINEAR_START = "linear estimator (not refitted)"
"""The first start keeps the linear estimator's offset G E[w] at every age: the family then contains
threshold + linear on the same grid, so offset + threshold is never worse than it."""


def start_offsets(scenario: Scenario) -> tuple[tuple[str, ...], torch.Tensor]:
    """(names, (S, n) offsets) of the fit's starting points: the linear estimator (kept as it is), the
    mixture mean and each mode's mean (refitted)."""
    G = scenario.system.noise_gain.double()
    noise = scenario.noise
    names = (LINEAR_START, "mixture mean") + tuple(f"mode {m + 1} mean" for m in range(noise.n_modes))
    rows = [G @ noise.mean(), G @ noise.mean()] + [G @ noise.means[m] for m in range(noise.n_modes)]
    return names, torch.stack(rows).float()


def refit(system, record, offsets: torch.Tensor, blocks: int, *, from_prior: bool = False) -> torch.Tensor:
    """One least-squares step: per block and age, the mean one-step residual over silent next steps.

    ``offsets`` (B, AOI_CAP + 1, n), the record of B blocks of consecutive episodes; returns new offsets.
    ``from_prior``: the residual of the prediction the estimator actually made (``record.xhat_prior``,
    with whatever it adds beyond the offsets, such as a network), in float64, and the offsets moved by
    its mean: a least-squares step on offsets that a network sits on (:mod:`calm_viz.refine`)."""
    T, N, n = record.x.shape
    per = N // blocks
    x_next = record.x[1:]
    post = record.xhat[:-1]
    with torch.no_grad():
        if from_prior:
            resid = x_next.double() - record.xhat_prior[1:].double()
        else:
            resid = x_next - system.predict(post.reshape(-1, n)).reshape(post.shape)
    used = (record.delta[1:] < 0.5).float()                      # the prediction at t+1 is the estimate
    age = record.aoi[:-1].clamp(max=AOI_CAP)                     # the age the estimator was called with
    block = torch.arange(N).div(per, rounding_mode="floor").expand(T - 1, N)
    cell = (block * (AOI_CAP + 1) + age).reshape(-1)
    size = blocks * (AOI_CAP + 1)
    count = torch.zeros(size).index_add_(0, cell, used.reshape(-1))
    total = torch.zeros(size, n, dtype=resid.dtype).index_add_(0, cell, (resid * used.unsqueeze(-1)).reshape(-1, n))
    count = count.reshape(blocks, AOI_CAP + 1)
    mean = total.reshape(blocks, AOI_CAP + 1, n) / count.clamp(min=1).unsqueeze(-1)
    out = offsets.clone()
    for k in range(AOI_CAP + 1):
        fallback = out[:, k - 1] if k > 0 else out[:, 0]
        new = offsets[:, k] + mean[:, k].float() if from_prior else mean[:, k]
        out[:, k] = torch.where((count[:, k] >= MIN_COUNT).unsqueeze(-1), new, fallback)
    return out


def fit(scenario: Scenario, taus=None, *, episodes: int = FIT_EPISODES, horizon: int = EVAL_HORIZON,
        seed: int = 0, iters: int = FIT_ITERS) -> OffsetFit:
    """Fit per-age offsets for every start and tau (one batched rollout per iteration)."""
    taus = np.asarray(default_taus(scenario, FIT_TAUS) if taus is None else taus, dtype=np.float32)
    names, starts = start_offsets(scenario)
    S, K, n = len(names), len(taus), scenario.system.dim
    blocks = S * K
    offsets = starts[:, None, None, :].expand(S, K, AOI_CAP + 1, n).reshape(blocks, AOI_CAP + 1, n).clone()
    draws = draw(scenario, episodes, horizon, seed + FIT_SEED).repeat(blocks)
    tau_per_episode = torch.as_tensor(np.tile(taus, S)).repeat_interleave(episodes)
    scheduler = ThresholdScheduler(tau_per_episode)
    fixed = torch.tensor([name == LINEAR_START for name in names]).repeat_interleave(K)
    for _ in range(iters):
        est = OffsetEstimator(scenario.system, offsets.repeat_interleave(episodes, dim=0))
        with torch.inference_mode():
            record = simulate(scenario, scheduler, est, draws)
        offsets = torch.where(fixed[:, None, None], offsets, refit(scenario.system, record, offsets, blocks))
    return OffsetFit(taus, names, offsets.reshape(S, K, AOI_CAP + 1, n))


@dataclass(frozen=True)
class OffsetThreshold:
    """The fitted baseline at one lambda: its threshold, estimator, and where it came from."""

    scheduler: ThresholdScheduler
    estimator: OffsetEstimator
    tau: float
    start: str
    fit: OffsetFit

    def describe(self) -> str:
        return f"offset + threshold (tau {self.tau:.4g}, offsets fitted from the {self.start})"


def family(scenario: Scenario, fitted: OffsetFit, *, episodes: int, seed: int, horizon: int = EVAL_HORIZON,
           lam: float | None = None) -> tuple[Costs, list[int]]:
    """The offset + threshold family over tau on evaluation episodes: for each tau the start that is
    best at ``lam`` (default the scenario's). Returns its Costs (values = tau) and the chosen starts."""
    lam = scenario.lam if lam is None else lam
    S, K = fitted.offsets.shape[:2]
    blocks = S * K
    draws = draw(scenario, episodes, horizon, seed).repeat(blocks)
    est = OffsetEstimator(scenario.system, fitted.offsets.reshape(blocks, AOI_CAP + 1, -1)
                          .repeat_interleave(episodes, dim=0))
    sched = ThresholdScheduler(torch.as_tensor(np.tile(fitted.taus, S)).repeat_interleave(episodes))
    with torch.inference_mode():
        costs = Costs.of(simulate(scenario, sched, est, draws), blocks, seed=seed)
    J = costs.costs(lam).mean(1).reshape(S, K)
    chosen = J.argmin(0).tolist()
    rows = np.array([chosen[k] * K + k for k in range(K)])
    return replace(costs[rows], values=fitted.taus), chosen


def offset_threshold(scenario: Scenario, *, seed: int = 0, episodes: int = FIT_EPISODES,
                     lam: float | None = None) -> OffsetThreshold:
    """The best (start, tau) at ``lam`` (default the scenario's), chosen on the fit's own episodes."""
    check_type("scenario", scenario, Scenario)
    seed, episodes = SEED.check("seed", seed), EPISODES.check("episodes", episodes)
    lam = None if lam is None else LAM.check("lam", lam)
    fitted = fitted_for(scenario, seed, episodes)
    costs, chosen = family(scenario, fitted, episodes=episodes, seed=seed + FIT_SEED, lam=lam)
    k = costs.best(scenario.lam if lam is None else lam)
    s = chosen[k]
    tau = float(fitted.taus[k])
    return OffsetThreshold(ThresholdScheduler(tau), fitted.estimator(scenario, s, k), tau, fitted.starts[s], fitted)


def fitted_for(scenario: Scenario, seed: int = 0, episodes: int = FIT_EPISODES) -> OffsetFit:
    """:func:`fit` with its defaults, cached by the scenario's identity with lambda (the fit's grid of
    thresholds depends on lambda), the seed and the episode count (the fit is deterministic)."""
    return _FITS.get(scenario, (seed, episodes), lambda: fit(scenario, seed=seed, episodes=episodes))


FIT_CACHE_BYTES = 16 << 20
"""Bytes of offset + threshold fits kept (each is a few tables of per-age offsets; at most 32 kept)."""
_FITS = ScenarioCache(FIT_CACHE_BYTES, max_items=32, lam=True)
