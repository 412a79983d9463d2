"""Training a conditioned pair (:mod:`calm_viz.conditioned`): the closed form first, then CALM.

1. **Anchors.** At a lattice of weights inside the box, the offset + threshold baseline is fitted
   (:func:`calm_viz.baselines.fit`, one tau grid that covers the box's lambdas). The fit does not
   depend on lambda (lambda only picks the threshold), so each anchor gives, for every lambda of a log
   grid and every start s, the best threshold ``tau_s``, its per-age offsets and its J.
2. **Distillation.** The gate learns which start is best (minimising the expected relative regret),
   the quad head ``log tau_s`` and the table head the offsets, by regression on the anchors.
3. **CALM's alternation on the box.** PPO on the scheduler (estimator fixed) and gradient steps on
   the estimator through batched rollouts (scheduler fixed), every episode block with its own
   setting drawn from the box and its reward in units of its own lambda. A fixed set of validation
   settings (their own seed; the held-out test settings of ``benchmarks/conditioned.py`` use another)
   scores each phase by the mean ratio of the pair's J to offset + threshold fitted there; the best
   pair seen is kept.
"""

from __future__ import annotations

import contextlib
import copy
import math
import threading
import time
from dataclasses import asdict, dataclass, fields
from typing import Callable

import numpy as np
import torch
from torch import nn
from torch.distributions import Bernoulli

from .baselines import FIT_EPISODES, FIT_SEED, fit, offset_threshold, refit, start_offsets
from .conditioned import Batch, Box, ConditionedPair, est_input, vertex
from .metrics import EVAL_HORIZON, Costs, discounted_cost, measure
from .policies import AOI_CAP, AOI_ONEHOT, AlwaysScheduler, OffsetEstimator, Pair, ThresholdScheduler, ZeroMeanEstimator, \
    aoi_features, forward_linears, mlp
from .config import VALIDATION_SEED, ConditionedConfig, TrainConfig
from .rollout import Draws, Interrupted, check_interrupt, draw, interruptible, make_generator, simulate
from .scenarios import Scenario
from . import train as train_module
from .train import TrainingDiverged, gae, ppo_update

ANCHOR_TAUS = ConditionedConfig().anchor_taus
"""Thresholds in the anchors' common grid (log-spaced from 0.05 to 50 x the box's largest lambda)."""
ANCHOR_LAMS = ConditionedConfig().anchor_lams
"""Lambdas per anchor (log grid over the box)."""


@dataclass
class Targets:
    """Distillation targets, one row per setting: ``lam`` (R,), ``weights`` (R, M); per expert s:
    ``log_J`` (R, S) its log J at its best threshold, ``log_tau`` (R, S) its best threshold,
    ``tables`` (R, S, AOI_CAP + 1, n) its per-age offsets (the whole offset, as an OffsetEstimator's)
    and ``share`` (R, S, AOI_CAP + 1) of the silent predictions made at each age (the table's weights)."""

    lam: torch.Tensor
    weights: torch.Tensor
    log_J: torch.Tensor
    log_tau: torch.Tensor
    tables: torch.Tensor
    share: torch.Tensor

    def __len__(self) -> int:
        return self.lam.shape[0]

    @classmethod
    def cat(cls, parts: list["Targets"]) -> "Targets":
        return cls(*(torch.cat([getattr(p, f) for p in parts]) for f in
                     ("lam", "weights", "log_J", "log_tau", "tables", "share")))

    @property
    def regret(self) -> torch.Tensor:
        """(R, S) each expert's relative excess J over the best one at the row's setting."""
        return torch.exp(self.log_J - self.log_J.min(1, keepdim=True).values) - 1

    def last(self, count: int) -> "Targets":
        return Targets(*(getattr(self, f)[-count:] for f in ("lam", "weights", "log_J", "log_tau", "tables", "share")))


def simplex_lattice(box: Box, steps: int) -> list[tuple[float, ...]]:
    """Weights on the lattice ``k / steps`` of the simplex that lie inside the box's bounds (the box's
    centre where none does)."""
    M = box.modes
    out = []

    def rec(prefix, left):
        if len(prefix) == M - 1:
            out.append(prefix + (left,))
            return
        for k in range(left + 1):
            rec(prefix + (k,), left - k)
    rec((), steps)
    pts = [tuple(k / steps for k in p) for p in out]
    inside = [p for p in pts if all(a - 1e-9 <= v <= b + 1e-9 for v, a, b in zip(p, box.weight_lo, box.weight_hi))]
    return inside if inside else [box.centre()]


def anchor_taus(box: Box, count: int = ANCHOR_TAUS) -> np.ndarray:
    return np.geomspace(0.05, 50.0 * max(box.lam[1], 1.0), count).astype(np.float32)


ANCHOR_EVAL_EPISODES = 64
"""Episodes (seed + ANCHOR_EVAL_SEED, not the fit's) on which each anchor's starts and thresholds are scored."""
ANCHOR_EVAL_SEED = 3_000_017


def silent_visits(record, blocks: int) -> torch.Tensor:
    """(blocks, AOI_CAP + 1): the silent predictions made at each age (the estimate used at the next step)
    in each of ``blocks`` blocks of consecutive episodes of ``record`` (the table's regression weights)."""
    used = (record.delta[1:] < 0.5).double()
    cell = (torch.arange(record.episodes) // (record.episodes // blocks)) * (AOI_CAP + 1) \
        + record.aoi[:-1].clamp(max=AOI_CAP)
    return torch.zeros(blocks * (AOI_CAP + 1), dtype=torch.float64).index_add_(
        0, cell.reshape(-1), used.reshape(-1)).reshape(blocks, AOI_CAP + 1)


def fit_anchor(scenario: Scenario, taus: np.ndarray, lams: np.ndarray, seed: int = 0):
    """One anchor at the lambdas ``lams``: J (L, S) of each start at its best threshold, log tau (L, S)
    (the vertex of a parabola in log tau through the best grid point and its neighbours), the offsets
    (L, S, A, n) and the share of silent predictions made at each age (L, S, A)."""
    f = fit(scenario, taus, seed=seed)
    S, K = f.offsets.shape[:2]
    blocks, N = S * K, ANCHOR_EVAL_EPISODES
    draws = draw(scenario, N, EVAL_HORIZON, seed + ANCHOR_EVAL_SEED).repeat(blocks)
    est = OffsetEstimator(scenario.system, f.offsets.reshape(blocks, AOI_CAP + 1, -1).repeat_interleave(N, dim=0))
    sched = ThresholdScheduler(torch.as_tensor(np.tile(taus, S)).repeat_interleave(N))
    with torch.inference_mode():
        record = simulate(scenario, sched, est, draws)
        costs = Costs.of(record, blocks)
        visits = silent_visits(record, blocks)
    visits = visits.reshape(S, K, AOI_CAP + 1)
    J = torch.as_tensor(np.stack([costs.costs(lam).mean(1).reshape(S, K) for lam in lams]))  # (L, S, K)
    k = J.argmin(-1)                                                                           # (L, S)
    Jbest = J.min(-1).values
    top = vertex(J, torch.log(torch.as_tensor(taus, dtype=torch.float64)))
    ss = torch.arange(S)[None, :]
    share = visits[ss, k]
    share = share / share.sum(-1, keepdim=True).clamp(min=1.0)
    return Jbest, top, f.offsets[ss, k], share.float()


def make_anchors(scenario: Scenario, box: Box, steps: int, lams: int = ANCHOR_LAMS, seed: int = 0,
                 progress: Callable[[int, int], None] | None = None, taus: int = ANCHOR_TAUS) -> Targets:
    """Offset + threshold fitted at the weights of :func:`simplex_lattice` (``steps``), read at ``lams``
    lambdas of a log grid over the box."""
    taus = anchor_taus(box, taus)
    lam_grid = np.geomspace(box.lam[0], box.lam[1], lams)
    rows = {k: [] for k in ("lam", "weights", "J", "log_tau", "tables", "share")}
    lattice = simplex_lattice(box, steps)
    for i, w in enumerate(lattice):
        J, lt, tab, share = fit_anchor(scenario.with_weights(w), taus, lam_grid, seed)
        rows["share"].append(share)
        rows["lam"].append(torch.as_tensor(lam_grid))
        rows["weights"].append(torch.tensor(w, dtype=torch.float64).expand(lams, -1))
        rows["J"].append(J)
        rows["log_tau"].append(lt)
        rows["tables"].append(tab)
        if progress is not None:
            progress(i + 1, len(lattice))
    cat = {k: torch.cat(v) for k, v in rows.items()}
    return Targets(cat["lam"], cat["weights"], torch.log(cat["J"]).float(), cat["log_tau"].float(),
                   cat["tables"].float(), cat["share"])


@dataclass
class Teacher:
    """A dedicated pair at its setting, as distillation targets: its logits at the errors it visited,
    and its residual (beyond ``f(xhat, 0)``) at the estimates and ages it visited."""

    name: str
    lam: float
    weights: tuple[float, ...]
    e: torch.Tensor
    logits: torch.Tensor
    xhat: torch.Tensor
    aoi: torch.Tensor
    residual: torch.Tensor


TEACHER_EPISODES = 64
TEACHER_POINTS = 2048
"""Visited errors (and estimates) kept per teacher."""
LOGIT_CAP = 6.0
"""Teacher logits are matched up to +-LOGIT_CAP (beyond, the decision is certain either way)."""
TEACHER_SEED = 4_000_037
TEACHERS_PER_STEP = 4
"""Teachers in each distillation step's loss (drawn at random)."""


def teacher(name: str, dedicated: Pair, seed: int = 0) -> Teacher:
    """Roll the dedicated pair out at its own setting (seed + TEACHER_SEED) and keep what it visited."""
    s = dedicated.scenario
    draws = draw(s, TEACHER_EPISODES, EVAL_HORIZON, seed + TEACHER_SEED)
    with torch.inference_mode():
        rec = simulate(s, dedicated.scheduler, dedicated.estimator, draws)
        n = s.system.dim
        e = rec.e[1:].reshape(-1, n)
        post, aoi = rec.xhat[:-1].reshape(-1, n), rec.aoi[:-1].reshape(-1)
        gen = make_generator(seed + TEACHER_SEED)
        pick = torch.randperm(e.shape[0], generator=gen)[:TEACHER_POINTS]
        logits = dedicated.scheduler.logits(e[pick]).clamp(-LOGIT_CAP, LOGIT_CAP)
        residual = dedicated.estimator.residual(post[pick], aoi[pick])
    return Teacher(name, s.lam, tuple(s.noise.weights.tolist()), e[pick].clone(), logits.clone(), post[pick].clone(),
                   aoi[pick].clone(), residual.clone())


def _teacher_loss(pair: ConditionedPair, t: Teacher) -> torch.Tensor:
    """Squared logit error (in units of LOGIT_CAP) and residual error (in units of e_scale) at the
    teacher's visited points, through the expert the gate picks at its setting."""
    w = torch.tensor(t.weights, dtype=torch.float64)
    ctx, expert = pair.context(torch.tensor(t.lam, dtype=torch.float64), w)
    P = t.e.shape[0]
    b_ctx = ctx.expand(P, -1)
    quad = pair.quad(ctx, expert)
    logits = forward_linears(pair.sched_net, torch.cat((t.e / pair.e_scale, b_ctx), -1)).squeeze(-1) \
        + quad[0] * (t.e * t.e).sum(-1) + quad[1]
    sched = ((logits.clamp(-LOGIT_CAP, LOGIT_CAP) - t.logits) / LOGIT_CAP).pow(2).mean()
    table = pair.table(ctx, expert, w)
    idx = t.aoi.clamp(max=AOI_CAP)
    parts = [] if pair.inputs == "age" else [est_input(pair, t.xhat)]
    inp = torch.cat(parts + [pair.aoi_basis.index_select(0, idx), b_ctx], dim=-1)
    resid = pair.mean_offset(w) + table.index_select(0, idx) + forward_linears(pair.est_net, inp)
    est = (((resid - t.residual) / pair.e_scale) ** 2).mean()
    return sched + est


def _quiet_nets(pair: ConditionedPair, ctx: torch.Tensor, gen: torch.Generator) -> torch.Tensor:
    """The nets' outputs at settings ``ctx`` (away from the teachers), pulled to zero: there the
    pair is its experts' threshold and table (the closed form)."""
    B = ctx.shape[0]
    e = torch.randn(B, pair.dim, generator=gen) * 2.0
    s_out = forward_linears(pair.sched_net, torch.cat((e, ctx), -1))
    aoi = torch.randint(0, AOI_CAP + 1, (B,), generator=gen)
    parts = [] if pair.inputs == "age" else [torch.randn(B, pair.dim, generator=gen)]
    e_out = forward_linears(pair.est_net, torch.cat(parts + [pair.aoi_basis.index_select(0, aoi), ctx], -1))
    return (s_out / LOGIT_CAP).pow(2).mean() + (e_out / pair.e_scale).pow(2).mean()


def distill(pair: ConditionedPair, targets: Targets, steps: int = 1500, batch: int = 256, lr: float = 3e-3,
            generator: torch.Generator | None = None, anneal: bool = True,
            teachers: list[Teacher] | None = None) -> dict:
    """Fit the gate (each expert's log J relative to the others at the setting: the gate picks the
    lowest), the quad head (log tau) and the table head (share-weighted offsets) to ``targets``; the
    threshold and offsets of an expert count where it is near the best (RELEVANCE). With ``teachers``
    (dedicated pairs) the nets are fitted too: to each teacher's logits and residuals at its setting,
    and to zero at the targets' settings."""
    gen = generator if generator is not None else make_generator(0)
    phi = pair.box.features(targets.lam, targets.weights)
    rel_J = targets.log_J - targets.log_J.mean(1, keepdim=True)
    relevance = torch.exp(-targets.regret / RELEVANCE)                                    # (R, S)
    scale = pair.e_scale
    # the table head holds the offsets beyond the linear estimator's G E_c[w] (added in both forms)
    offsets = targets.tables - pair.mean_offset(targets.weights)[:, None, None, :]
    params = list(pair.gate.parameters()) + list(pair.quad_head.parameters()) + list(pair.table_head.parameters())
    if teachers:
        params += list(pair.sched_net.parameters()) + list(pair.est_net.parameters())
    opt = torch.optim.Adam(params, lr=lr)
    sched = torch.optim.lr_scheduler.CosineAnnealingLR(opt, steps) if anneal else None
    R, S = len(targets), len(pair.experts)
    losses = {}
    for step in range(steps):
        check_interrupt()
        idx = torch.randint(R, (min(batch, R),), generator=gen)
        ctx = torch.cat((phi[idx], torch.zeros(len(idx), S)), dim=-1)
        pred = forward_linears(pair.gate, phi[idx])
        w = relevance[idx]
        gate_loss = _gate_loss(pred, rel_J[idx], w)
        tau_loss = (w * (pair.log_tau(ctx) - targets.log_tau[idx]) ** 2).sum() / w.sum()
        sq = (((pair.tables(ctx, targets.weights[idx]) - offsets[idx]) / scale) ** 2).mean(-1)   # (B, S, A)
        table_loss = (w * ((targets.share[idx] + 1e-3) * sq).sum(-1)).sum() / w.sum()
        loss = gate_loss + tau_loss + table_loss
        if teachers:
            with torch.no_grad():
                ctx_full, _ = pair.context(targets.lam[idx], targets.weights[idx])
            some = torch.randperm(len(teachers), generator=gen)[:TEACHERS_PER_STEP].tolist()
            teach = sum(_teacher_loss(pair, teachers[i]) for i in some) / len(some)
            loss = loss + teach + _quiet_nets(pair, ctx_full, gen)
            losses_t = {"teachers": teach.item()}
        else:
            losses_t = {}
        opt.zero_grad()
        loss.backward()
        opt.step()
        if sched is not None:
            sched.step()
        losses = {"gate": gate_loss.item(), "log_tau": tau_loss.item(), "table": table_loss.item(), **losses_t}
    with torch.no_grad():
        _, expert = pair.context(targets.lam, targets.weights)
        chosen = targets.regret.gather(1, expert[:, None]).squeeze(1)
    return {**losses, "gate_regret_mean": float(chosen.mean()), "gate_regret_max": float(chosen.max())}


def _gate_loss(pred: torch.Tensor, rel_J: torch.Tensor, relevance: torch.Tensor) -> torch.Tensor:
    """The gate's loss: its centred predictions against the centred log J targets (R, S), each expert
    weighted by its relevance + GATE_FLOOR, in units of GATE_SCALE."""
    return ((relevance + GATE_FLOOR) * (pred - pred.mean(1, keepdim=True) - rel_J) ** 2).mean() / GATE_SCALE ** 2


def plain_costs(pair: ConditionedPair, scenario: Scenario, lam: torch.Tensor, weights: torch.Tensor, episodes: int,
                generator: torch.Generator) -> torch.Tensor:
    """(B, S) log J of each expert's plain binding (the pair bound at the setting with that expert: its
    heads' threshold and offsets, the networks on; what :meth:`ConditionedPair.at` gives where the gate
    picks it) at B settings, on common episodes within a setting (500 steps)."""
    B, S, E = len(lam), len(pair.experts), episodes
    draws = draw_settings(scenario, weights, E, EVAL_HORIZON, generator, repeat=S)
    block_lam = lam.repeat_interleave(S)
    ep = lambda v: v.repeat_interleave(E, dim=0)  # noqa: E731
    with torch.inference_mode():
        batch = Batch(pair, ep(block_lam), ep(weights.repeat_interleave(S, dim=0)), ep(torch.arange(S).repeat(B)))
        costs = Costs.of(simulate(scenario, batch.scheduler, batch.estimator, draws), B * S)
    J = torch.as_tensor(costs.block_means(block_lam.numpy())).reshape(B, S)
    return torch.log(J).float()


@contextlib.contextmanager
def seeded_from(generator: torch.Generator):
    """Modules initialised inside draw from torch's global generator seeded from ``generator`` (and the
    global state is restored after): a fresh head is the same for the same run seed."""
    with torch.random.fork_rng(devices=[]):
        torch.manual_seed(int(torch.randint(2 ** 31 - 1, (1,), generator=generator)))
        yield


def fit_gate(box: Box, lam: torch.Tensor, weights: torch.Tensor, log_J: torch.Tensor, hidden: int, layers: int,
             steps: int, generator: torch.Generator, batch: int = 256, lr: float = 3e-3) -> nn.Sequential:
    """A fresh gate (``hidden`` x ``layers``) fitted to each expert's log J (R, S) at R settings (the
    gate's loss of :func:`distill`, annealed)."""
    phi = box.features(lam, weights)
    rel_J = log_J - log_J.mean(1, keepdim=True)
    relevance = torch.exp(-(torch.exp(log_J - log_J.min(1, keepdim=True).values) - 1) / RELEVANCE)
    with seeded_from(generator):
        gate = mlp(phi.shape[-1], log_J.shape[1], hidden, layers)
    opt = torch.optim.Adam(gate.parameters(), lr=lr)
    sched = torch.optim.lr_scheduler.CosineAnnealingLR(opt, steps)
    for _ in range(steps):
        check_interrupt()
        idx = torch.randint(len(lam), (min(batch, len(lam)),), generator=generator)
        loss = _gate_loss(forward_linears(gate, phi[idx]), rel_J[idx], relevance[idx])
        opt.zero_grad()
        loss.backward()
        opt.step()
        sched.step()
    return gate


def pick_regret(gate: nn.Sequential, box: Box, lam: torch.Tensor, weights: torch.Tensor, log_J: torch.Tensor) -> float:
    """The mean relative excess J of the gate's pick over the best expert at the settings (log J (R, S))."""
    with torch.no_grad():
        pick = forward_linears(gate, box.features(lam, weights)).argmin(-1, keepdim=True)
    return float((torch.exp(log_J.gather(1, pick).squeeze(1) - log_J.min(1).values) - 1).mean())


def polished_tables(pair: ConditionedPair, scenario: Scenario, lam: torch.Tensor, weights: torch.Tensor,
                    episodes: int, steps: int, generator: torch.Generator, chunk: int = 16,
                    progress: Callable[[int, int], None] | None = None,
                    ) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
    """Each setting's plain binding (the gate's expert, the heads' threshold, the networks on) with its
    offsets taken ``steps`` least-squares steps further (:func:`calm_viz.baselines.refit` on the
    predictions made, ``episodes`` fresh episodes a step): refining's polish at the head's own
    threshold, ``chunk`` settings to a rollout. Returns (expert (B,), tables (B, AOI_CAP + 1, n) beyond
    ``G E_c[w]``, share (B, AOI_CAP + 1) of the silent predictions at each age in the last step).
    ``progress(done, total)`` after each chunk (it may raise to stop)."""
    with torch.no_grad():
        ctx, expert = pair.context(lam, weights)
        tables = pair.table(ctx, expert, weights).clone()
    fitted = pair.refitted[expert] > 0.5
    share = torch.zeros(len(lam), AOI_CAP + 1)
    E = episodes
    for start in range(0, len(lam), chunk):
        sl = slice(start, start + chunk)
        B = len(lam[sl])
        ep = lambda v: v.repeat_interleave(E, dim=0)  # noqa: E731
        for _ in range(steps):
            draws = draw_settings(scenario, weights[sl], E, EVAL_HORIZON, generator)
            with torch.inference_mode():
                batch = Batch(pair, ep(lam[sl]), ep(weights[sl]), ep(expert[sl]), tables=ep(tables[sl]))
                record = simulate(scenario, batch.scheduler, batch.estimator, draws)
                new = refit(scenario.system, record, tables[sl].clone(), B, from_prior=True)
            tables[sl] = torch.where(fitted[sl, None, None], new, tables[sl])
        visits = silent_visits(record, B)  # the last step's
        share[sl] = (visits / visits.sum(-1, keepdim=True).clamp(min=1.0)).float()
        del record
        if progress is not None:
            progress(min(start + chunk, len(lam)), len(lam))
    return expert, tables, share


def cold_repair_tables(pair: ConditionedPair, scenario: Scenario, lam: torch.Tensor, weights: torch.Tensor,
                       episodes: int, steps: int, generator: torch.Generator, margin: float, chunk: int = 2,
                       progress: Callable[[int, int], None] | None = None,
                       ) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
    """Targets only where the table head is clearly wrong: at each setting every refitted expert's
    offsets are polished from its starting offset at every age (*cold*: the closed form's start), at
    the heads' threshold with the networks on, ``steps`` least-squares steps on ``episodes`` episodes
    a step; where their J is below ``1 - margin`` times the J of the head's own offsets, both measured
    afterwards on common episodes (``episodes`` more), they are that expert's target there; elsewhere
    the expert has none (the fit holds the head). Why: the steps
    land in the basin of their start, and at some settings the head's offsets sit in a worse one than
    the closed form's (pendulum-3mode at lambda 121: polished from the head 1.061 x offset + threshold,
    from the cold start 1.006), while where the head is right its offsets, shaped by CALM's rollouts,
    beat the least-squares fixed point. ``chunk`` settings to a rollout. Returns (mask (B, S): which
    experts have a target, tables (B, S, AOI_CAP + 1, n) beyond ``G E_c[w]``, share (B, S, AOI_CAP + 1)
    of the silent predictions at each age in the comparison)."""
    S, B = len(pair.experts), len(lam)
    ks = [k for k in range(S) if pair.refitted[k] > 0.5]
    K, E = len(ks), episodes
    with torch.no_grad():
        ctx, _ = pair.context(lam, weights)
        warm = pair.tables(ctx, weights)                                                      # (B, S, A, n)
        cold = pair.start_offsets(weights) - pair.mean_offset(weights)[..., None, :]         # (B, S, n)
    A, n = warm.shape[2:]
    tables, share = warm.clone(), torch.zeros(B, S, A)
    mask = torch.zeros(B, S, dtype=torch.bool)
    ep = lambda v: v.repeat_interleave(E, dim=0)  # noqa: E731

    def rollout(b, sl, run, fit):
        C = run.shape[1]
        block_lam = lam[sl].repeat_interleave(C)
        draws = draw_settings(scenario, weights[sl], E, EVAL_HORIZON, generator, repeat=C)
        with torch.inference_mode():
            batch = Batch(pair, ep(block_lam), ep(weights[sl].repeat_interleave(C, dim=0)),
                          ep(torch.tensor(ks * (C // K)).repeat(b)), tables=ep(run.reshape(b * C, A, n)))
            record = simulate(scenario, batch.scheduler, batch.estimator, draws)
            costs = Costs.of(record, b * C)
            out = refit(scenario.system, record, run.reshape(b * C, A, n).clone(), b * C, from_prior=True) if fit \
                else silent_visits(record, b * C)
        J = torch.as_tensor(costs.block_means(block_lam.numpy())).reshape(b, C // K, K)
        return J, out.reshape(b, C // K, K, *out.shape[1:])

    for start in range(0, B, chunk):
        sl = slice(start, start + chunk)
        b = len(lam[sl])
        tabs = cold[sl][:, ks, None, :].expand(b, K, A, n)
        for _ in range(steps):
            tabs = rollout(b, sl, tabs, fit=True)[1][:, 0]
        J, visits = rollout(b, sl, torch.cat((warm[sl][:, ks], tabs), 1), fit=False)  # common episodes
        wins = J[:, 1] < (1.0 - margin) * J[:, 0]                                             # (b, K)
        visits = visits[:, 1]
        mask[sl, ks] = wins
        tables[sl, ks] = torch.where(wins[..., None, None], tabs.float(), warm[sl][:, ks])
        share[sl, ks] = torch.where(wins[..., None], visits / visits.sum(-1, keepdim=True).clamp(min=1.0), 0.0).float()
        if progress is not None:
            progress(min(start + chunk, B), B)
    return mask, tables, share


def own_targets(expert: torch.Tensor, tables: torch.Tensor, share: torch.Tensor, experts: int
                ) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
    """:func:`polished_tables`' answer (one target per setting, the gate's expert) as
    :func:`cold_repair_tables`' (mask (B, S), tables (B, S, A, n), share (B, S, A))."""
    mask = nn.functional.one_hot(expert, experts).bool()
    B = len(expert)
    return (mask, tables[:, None].expand(B, experts, *tables.shape[1:]),
            share[:, None].expand(B, experts, share.shape[-1]))


def fit_tables(pair: ConditionedPair, lam: torch.Tensor, weights: torch.Tensor, mask: torch.Tensor,
               tables: torch.Tensor, share: torch.Tensor, steps: int, generator: torch.Generator, batch: int = 128,
               lr: float = 1e-3, hold: tuple[torch.Tensor, torch.Tensor] | None = None) -> dict:
    """The table head fitted to polished offsets at R settings (:func:`cold_repair_tables`, or
    :func:`polished_tables` through :func:`own_targets`: ``mask`` (R, S) the experts with a target there,
    ``tables`` (R, S, AOI_CAP + 1, n) their offsets beyond ``G E_c[w]``, ``share`` (R, S, AOI_CAP + 1) the
    tables' weights per age), and held to what it gave before for the other
    experts there and for every expert at ``hold`` (lam, weights), the teachers' settings: there CALM's
    networks learned a dedicated pair's answer, which a least-squares step on the offsets would undo
    (the answers' mean share weights the ages of what is held). With settings drawn uniformly from the
    box, every expert has a target at every setting. Holding every expert at 256 more settings drawn
    each step changed nothing on tracking's development settings, and held a head that was off
    everywhere half way to where it had been. The gate, the threshold head and the networks do not move."""
    S = len(pair.experts)
    age_w = (share[mask].mean(0) if mask.any() else share.new_full(share.shape[-1:], 1.0 / share.shape[-1])) + 1e-3
    scale = pair.e_scale
    if hold is not None:  # every step's batch: R's rows idx, then every hold setting
        lam, weights = torch.cat((lam, hold[0].to(lam.dtype))), torch.cat((weights, hold[1].to(weights.dtype)))
    R, rows_hold = len(mask), torch.arange(len(mask), len(lam))
    ctx_all = torch.cat((pair.box.features(lam, weights), torch.zeros(len(lam), S)), dim=-1)
    with torch.no_grad():
        before_all = pair.tables(ctx_all, weights)                                              # what it gave
    opt = torch.optim.Adam(pair.table_head.parameters(), lr=lr)
    sched = torch.optim.lr_scheduler.CosineAnnealingLR(opt, steps)
    losses = {}
    for _ in range(steps):
        check_interrupt()
        idx = torch.randint(R, (min(batch, R),), generator=generator)
        k = len(idx)
        rows = torch.cat((idx, rows_hold))
        tab, before = pair.tables(ctx_all[rows], weights[rows]), before_all[rows]               # (B, S, A, n)
        mine = mask[idx]
        sq = (((tab[:k][mine] - tables[idx][mine]) / scale) ** 2).mean(-1)                       # (targets, A)
        table_fit = ((share[idx][mine] + 1e-3) * sq).sum(-1).mean() if mine.any() else tab.sum() * 0.0
        held = torch.cat((~mine, torch.ones(len(rows) - k, S, dtype=torch.bool)))
        table_hold = ((((tab - before) / scale) ** 2).mean(-1)[held] * age_w).sum(-1).mean()
        loss = table_fit + table_hold
        opt.zero_grad()
        loss.backward()
        opt.step()
        sched.step()
        losses = {"table_fit": table_fit.item(), "table_hold": table_hold.item()}
    return losses


RELEVANCE = 0.1
"""An expert's threshold and offsets are fitted with weight exp(-regret / RELEVANCE) at a setting."""
GATE_SCALE = 0.01
"""The gate's log-J regression is scaled so that an error of 1% counts as 1 ..."""
GATE_FLOOR = 0.02
"""... weighted by relevance + GATE_FLOOR: the order of the experts near the best matters most."""

REFIT_WARMUP = 5
"""Head-refit rounds probed before the first distillation: one round's 64 settings left holes in the
gate between them (tracking's validation score went from 1.009 to 1.042 after 5 rounds of 64, and was
back only to 1.010 after 30)."""

AMBIGUOUS_POOL = 16
"""Candidates per ambiguous setting a refinement round draws (it keeps the least sure)."""

TAU_PROBES = (-0.6, -0.4, -0.2, 0.0, 0.2, 0.4, 0.6)
"""Shifts of log tau probed around each expert's threshold in a refinement round."""


def probe(pair: ConditionedPair, scenario: Scenario, lam: torch.Tensor, weights: torch.Tensor, episodes: int,
          generator: torch.Generator, experts: list[int] | None = None) -> Targets:
    """One round of the closed form, amortised over the box: at B settings, every expert with its
    threshold moved by each of TAU_PROBES (common episodes within a setting, greedy, 500 steps). New
    targets: each expert's regret, the parabola vertex of J over the probes (log tau) and the offsets
    refitted by least squares on its unshifted block (:func:`calm_viz.baselines.refit`). ``experts``:
    only these (the targets' expert axis in that order)."""
    chosen = list(range(len(pair.experts))) if experts is None else list(experts)
    B, S, P, E = len(lam), len(chosen), len(TAU_PROBES), episodes
    per_setting = S * P
    draws = draw_settings(scenario, weights, E, EVAL_HORIZON, generator, repeat=per_setting)
    block_lam = lam.repeat_interleave(per_setting)
    block_w = weights.repeat_interleave(per_setting, dim=0)
    block_expert = torch.tensor(chosen).repeat_interleave(P).repeat(B)
    block_shift = torch.tensor(TAU_PROBES, dtype=torch.float32).repeat(B * S)
    ep = lambda v: v.repeat_interleave(E, dim=0)  # noqa: E731
    with torch.inference_mode():
        batch = Batch(pair, ep(block_lam), ep(block_w), ep(block_expert), ep(block_shift))
        record = simulate(scenario, batch.scheduler, batch.estimator, draws)
        costs = Costs.of(record, B * per_setting)
        J = torch.as_tensor(costs.block_means(block_lam.numpy())).reshape(B, S, P)
        ctx, _ = pair.context(lam, weights)
        log_tau = pair.log_tau(ctx)[:, chosen]                                      # (B, S)
        full = batch.estimator.table.reshape(B * per_setting, E, AOI_CAP + 1, -1)[:, 0] \
            + batch.estimator.offset.reshape(B * per_setting, E, -1)[:, 0, None, :]
        refitted = refit(scenario.system, record, full, B * per_setting).reshape(B, S, P, AOI_CAP + 1, -1)
        visits = silent_visits(record, B * per_setting).reshape(B, S, P, AOI_CAP + 1)
    centre = TAU_PROBES.index(0.0)
    log_J = torch.log(J.min(-1).values).float()
    top = vertex(J, torch.tensor(TAU_PROBES, dtype=torch.float64))
    share = visits[:, :, centre]
    share = (share / share.sum(-1, keepdim=True).clamp(min=1.0)).float()
    return Targets(lam.double(), weights.double(), log_J, (log_tau.double() + top).float(),
                   refitted[:, :, centre].float(), share)


# ---------------------------------------------------------------------------------- CALM on the box
def draw_settings(scenario: Scenario, weights: torch.Tensor, episodes: int, horizon: int,
                  generator: torch.Generator, repeat: int = 1) -> Draws:
    """``episodes`` episodes per setting (each with its own mixture weights), every setting's block
    repeated ``repeat`` times (common random numbers within a setting), concatenated along N."""
    parts = [draw(scenario.with_weights(w.tolist()), episodes, horizon, generator=generator).repeat(repeat)
             for w in weights]
    return Draws(*(torch.cat([getattr(d, f) for d in parts], dim=0 if f == "x0" else 1)
                   for f in ("x0", "w", "mode", "u")))


class ConditionedValue(nn.Module):
    """Critic on (e, aoi, setting)."""

    def __init__(self, pair: ConditionedPair, hidden: int, layers: int):
        super().__init__()
        self.net = mlp(pair.dim + AOI_ONEHOT + 1 + pair.n_ctx, 1, hidden, layers)
        self.register_buffer("e_scale", pair.e_scale.clone())

    def forward(self, e, aoi, ctx):
        return forward_linears(self.net, torch.cat((e / self.e_scale, aoi_features(aoi), ctx), -1)).squeeze(-1)


@dataclass
class ConditionedResult:
    pair: ConditionedPair
    history: list
    status: str
    message: str = ""


class _Stopped(Exception):
    pass


WORST_WEIGHT = 0.5
"""Validation score = mean ratio + WORST_WEIGHT x (worst ratio - 1)+: the best pair is good on
average and nowhere much worse than the simple answer."""


class ConditionedTrainer:
    """One conditioned run: the closed-form stages, then CALM's alternation on the box."""

    def __init__(self, scenario: Scenario, box: Box, cconfig: ConditionedConfig, config: TrainConfig,
                 seed: int = 0, init: ConditionedPair | None = None, teachers: list[tuple[str, Pair]] = ()):
        """``teachers``: (name, dedicated pair) at settings inside the box, distilled with the anchors."""
        self.scenario, self.box, self.cconfig, self.config, self.seed = scenario, box, cconfig, config, seed
        self.teachers = [teacher(name, p, seed) for name, p in teachers]
        self.gen = make_generator(seed)
        sys = scenario.system
        with torch.random.fork_rng(devices=[]):
            torch.manual_seed(seed)
            e_scale = torch.sqrt(torch.diagonal(scenario.noise.covariance()) + scenario.noise.mean() ** 2).float()
            e_scale = e_scale * sys.noise_gain.diagonal().abs()
            probe_draws = draw(scenario, 64, 200, generator=self.gen)
            x = simulate(scenario, AlwaysScheduler(), ZeroMeanEstimator(sys), probe_draws).x
            x_scale = x.reshape(-1, sys.dim).std(0).clamp(min=1e-3)
            self.pair = ConditionedPair(scenario, box, start_offsets(scenario)[0], config.hidden, config.layers,
                                        cconfig.head_hidden, e_scale, x_scale, config.est_inputs,
                                        cconfig.gate_hidden, cconfig.gate_layers)
            if init is not None:  # a warm start skips the closed-form stages
                if init.box != box or init.scenario.system.dim != sys.dim or init.experts != self.pair.experts:
                    raise ValueError("init: a conditioned pair for another box, system or mixture")
                self.pair = copy.deepcopy(init)
            self.value = ConditionedValue(self.pair, config.hidden, config.layers)
        self.warm = init is not None
        p = self.pair
        self.opt_ppo = torch.optim.Adam(list(p.sched_net.parameters()) + list(p.quad_head.parameters())
                                        + list(self.value.parameters()), lr=config.lr)
        self.opt_est = torch.optim.AdamW(list(p.table_head.parameters()) + list(p.est_net.parameters()),
                                         lr=config.est_lr, weight_decay=config.est_weight_decay)
        self._validation_set(list(teachers))
        self.ret_scale: float | None = None
        self.best_score, self.best_state, self.last, self._best_ratio = math.inf, None, {}, None
        self.anchors: dict = {}
        self.steps = 0

    # ---------------------------------------------------------------------------------- validation
    def _validation_set(self, teachers: list[tuple[str, Pair]]) -> None:
        """Fixed validation settings and episodes (seed + VALIDATION_SEED), each with its reference:
        offset + threshold fitted at the setting, and at each teacher's setting the better of that and
        the teacher."""
        gen = make_generator(self.seed + VALIDATION_SEED)
        lam, w = self.box.sample(self.cconfig.val_settings, gen)
        pairs = [None] * len(lam) + [p for _, p in teachers]
        lam, w = self.with_teachers(lam, w)  # self.teachers: the same pairs' settings
        self.val_lam, self.val_w = lam, w
        E, T = self.cconfig.val_setting_episodes, self.config.val_horizon
        self.val_draws = draw_settings(self.scenario, self.val_w, E, T, gen)
        ref = []
        for i, (a, b, ded) in enumerate(zip(lam.tolist(), w, pairs)):
            s = self.scenario.with_lam(a).with_weights(b.tolist())
            d = Draws(*(v[i * E:(i + 1) * E] if f == "x0" else v[:, i * E:(i + 1) * E]
                        for f, v in zip(("x0", "w", "mode", "u"), (self.val_draws.x0, self.val_draws.w,
                                                                   self.val_draws.mode, self.val_draws.u))))
            ot = offset_threshold(s, seed=self.seed)
            policies = [(ot.scheduler, ot.estimator)] + ([] if ded is None else [(ded.scheduler, ded.estimator)])
            ref.append(min(measure(s, sc, es, draws=d)[0].summary(a)["cost_mean"] for sc, es in policies))
        self.val_ref = torch.tensor(ref, dtype=torch.float64)

    def validate(self) -> dict:
        """The pair's J over the box's validation settings relative to offset + threshold there."""
        E = self.cconfig.val_setting_episodes
        ep = lambda v: v.repeat_interleave(E, dim=0)  # noqa: E731
        with torch.inference_mode():
            b = self.pair.batch(ep(self.val_lam), ep(self.val_w))
            rec = simulate(self.scenario, b.scheduler, b.estimator, self.val_draws)
            costs = Costs.of(rec, len(self.val_lam))
        J = torch.as_tensor(costs.block_means(self.val_lam.numpy()))
        if not torch.isfinite(J).all():
            raise TrainingDiverged("validation cost is NaN or inf")
        ratio = J / self.val_ref
        out = {"ratio_mean": float(ratio.mean()), "ratio_max": float(ratio.max()),
               "transmission_rate": float(costs.transmission_rate.mean())}
        out["score"] = out["ratio_mean"] + WORST_WEIGHT * max(0.0, out["ratio_max"] - 1.0)
        self.last = out
        if out["score"] < self.best_score:
            self.best_score, self._best_ratio = out["score"], out["ratio_mean"]
            self.best_state = (copy.deepcopy(self.pair.state_dict()), copy.deepcopy(self.value.state_dict()))
        return out

    # ------------------------------------------------------------------------------ closed form
    def closed_form(self, report: Callable[[str, int, int, dict], None], stop) -> None:
        cc = self.cconfig
        anchors = make_anchors(self.scenario, self.box, cc.anchor_steps, cc.anchor_lams, self.seed,
                               progress=lambda i, n: report("anchors", i, n, {}), taus=cc.anchor_taus)
        self.anchors = {"weights": simplex_lattice(self.box, cc.anchor_steps),
                        "lams": np.geomspace(*self.box.lam, cc.anchor_lams).tolist(),
                        "taus": anchor_taus(self.box, cc.anchor_taus).tolist(), "seed": self.seed}
        teachers = self.teachers or None
        info = distill(self.pair, anchors, steps=cc.distill_steps, generator=self.gen, teachers=teachers)
        report("distill", 1, 1, {**info, **self.validate()})
        memory: list[Targets] = []
        for r in range(1, cc.refine_rounds + 1):
            if stop is not None and stop.is_set():
                raise _Stopped()
            lam, w = self.refine_settings(cc.refine_settings)
            memory = (memory + [probe(self.pair, self.scenario, lam, w, cc.refine_episodes, self.gen)])[-cc.refine_memory:]
            info = distill(self.pair, Targets.cat([anchors] + memory), steps=cc.refine_steps, lr=1e-3,
                           generator=self.gen, anneal=False, teachers=teachers)
            extra = self.validate() if r % 5 == 0 or r == cc.refine_rounds else {}
            report("refine", r, cc.refine_rounds, {**info, **extra})

    def teacher_settings(self) -> tuple[torch.Tensor, torch.Tensor]:
        """The teachers' settings: lambda (T,) and weights (T, M), float64 (T = 0 without teachers)."""
        lam = torch.tensor([t.lam for t in self.teachers], dtype=torch.float64)
        w = torch.tensor([list(t.weights) for t in self.teachers], dtype=torch.float64)
        return lam, w.reshape(len(self.teachers), self.box.modes)

    def with_teachers(self, lam: torch.Tensor, w: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
        """``lam`` and ``w`` with every teacher's setting after them (the settings where CALM's networks
        learned a dedicated pair's answer, measured in every round of the finishing stages)."""
        t_lam, t_w = self.teacher_settings()
        return torch.cat((lam, t_lam.to(lam.dtype))), torch.cat((w, t_w.to(w.dtype)))

    def refine_settings(self, count: int, teacher: bool = True) -> tuple[torch.Tensor, torch.Tensor]:
        """Half of a round's settings uniform on the box, half where the gate is least sure (the two
        lowest predicted costs closest: the switch between experts must be placed well); with
        ``teacher``, the first is one teacher's setting instead."""
        lam, w = self.box.sample(count - count // 2, self.gen)
        if self.teachers and teacher:  # one teacher's setting per round: the gate and thresholds see its imprint
            t = self.teachers[int(torch.randint(len(self.teachers), (1,), generator=self.gen))]
            lam[0], w[0] = t.lam, torch.tensor(t.weights, dtype=w.dtype)
        pool_lam, pool_w = self.box.sample(AMBIGUOUS_POOL * count, self.gen)
        with torch.no_grad():
            pred = forward_linears(self.pair.gate, self.box.features(pool_lam, pool_w))
            two = pred.topk(2, dim=-1, largest=False).values
            pick = (two[:, 1] - two[:, 0]).argsort()[:count // 2]
        return torch.cat((lam, pool_lam[pick])), torch.cat((w, pool_w[pick]))

    # -------------------------------------------------------------------------------------- CALM
    def _settings(self, episodes: int) -> tuple[torch.Tensor, torch.Tensor, Draws]:
        blocks = max(1, episodes // self.cconfig.block)
        lam, w = self.box.sample(blocks, self.gen)
        draws = draw_settings(self.scenario, w, self.cconfig.block, self.config.horizon, self.gen)
        E = self.cconfig.block
        return lam.repeat_interleave(E), w.repeat_interleave(E, dim=0), draws

    def collect(self) -> dict:
        cfg = self.config
        lam, w, draws = self._settings(cfg.n_envs)
        N = lam.shape[0]
        b = self.pair.batch(lam, w)
        rec = simulate(self.scenario, b.scheduler, b.estimator, draws, sample=True)
        self.steps += N * cfg.horizon
        lam_f = lam.float()
        rewards = -(rec.error + lam_f * rec.delta) / lam_f  # each episode in units of its own lambda
        aoi_b = torch.cat((torch.zeros_like(rec.aoi[:1]), rec.aoi[:-1] + 1))
        aoi_last = rec.aoi[-1] + 1
        T = rec.horizon
        rows = torch.arange(T * N) % N
        ctx_t = b.ctx.expand(T, N, -1)
        with torch.no_grad():
            logp_old = Bernoulli(logits=b.logits(rec.e.reshape(-1, self.pair.dim), rows).reshape(T, N),
                                 validate_args=False).log_prob(rec.delta)
            if self.ret_scale is None:
                _, ret0 = gae(rewards, torch.zeros_like(rewards), torch.zeros(N), cfg.gamma, 1.0)
                self.ret_scale = max(ret0.std().item(), 1e-3)
            values = self.value(rec.e, aoi_b, ctx_t) * self.ret_scale
            v_last = self.value(rec.e_next, aoi_last, b.ctx) * self.ret_scale
            adv, ret = gae(rewards, values, v_last, cfg.gamma, cfg.gae_lambda)
        n = self.pair.dim
        return dict(batch=b, rows=rows, e=rec.e.reshape(-1, n), aoi=aoi_b.reshape(-1), d=rec.delta.reshape(-1),
                    logp=logp_old.reshape(-1), adv=adv.reshape(-1), ret=ret.reshape(-1) / self.ret_scale,
                    values=values.reshape(-1) / self.ret_scale, rate=rec.delta.mean().item())

    def ppo_iteration(self) -> dict:
        data = self.collect()
        b, rows = data["batch"], data["rows"]
        p = self.pair
        params = list(p.sched_net.parameters()) + list(p.quad_head.parameters()) + list(self.value.parameters())
        stats = ppo_update(self.config, self.gen, data, lambda idx: b.logits(data["e"][idx], rows[idx]),
                           lambda idx: self.value(data["e"][idx], data["aoi"][idx], b.ctx[rows[idx]]),
                           params, self.opt_ppo)
        if not all(torch.isfinite(q).all() for q in params):
            raise TrainingDiverged("scheduler parameters became NaN or inf")
        return {**stats, "train_transmission_rate": data["rate"]}

    def estimator_iteration(self) -> dict:
        cfg = self.config
        lam, w, draws = self._settings(cfg.est_batch)
        b = self.pair.batch(lam, w)
        rec = simulate(self.scenario, b.scheduler, b.estimator, draws, sample=cfg.est_sample, grad=True)
        self.steps += lam.shape[0] * cfg.horizon
        weights = cfg.est_discount ** torch.arange(rec.horizon, dtype=torch.float32)
        per_episode = (weights[:, None] * (rec.error + lam.float() * rec.delta)).sum(0) / lam.float()
        loss = per_episode.mean() / cfg.horizon
        if not torch.isfinite(loss):
            raise TrainingDiverged("estimator loss is NaN or inf")
        params = list(self.pair.table_head.parameters()) + list(self.pair.est_net.parameters())
        self.opt_est.zero_grad()
        loss.backward()
        nn.utils.clip_grad_norm_(params, cfg.max_grad_norm)
        self.opt_est.step()
        if not all(torch.isfinite(q).all() for q in params):
            raise TrainingDiverged("estimator parameters became NaN or inf")
        return {"loss": loss.item(), "train_transmission_rate": rec.delta.mean().item()}

    # ----------------------------------------------------------------------------- head refit
    def refit_heads(self, report, stop=None) -> dict | None:
        """The heads fitted again to the trained networks (None where ``refit_rounds`` is 0).

        The closed form's heads were distilled with the networks off; CALM then trained the networks
        (and moved the quad and table heads along with them). Each round probes ``refit_settings``
        settings (half uniform on the box, half where the gate is least sure) and every teacher's
        setting (there the networks learned the teacher's answer for one expert) with the networks on
        (:func:`probe`: every expert at TAU_PROBES, ``refit_episodes`` episodes each) and distils the
        gate, the quad head and the table head on every round's targets so far (``refine_steps``
        steps; in the last round ``distill_steps``, annealed; none before REFIT_WARMUP rounds have
        been probed); the networks stay as they are.
        Validated every 5 rounds and after the last: the best pair seen, before the refit included, is kept
        (the caller loads it)."""
        cc = self.cconfig
        if cc.refit_rounds <= 0:
            return None
        if self.best_state is None:
            self.validate()
        before = self.best_score
        memory: list[Targets] = []
        for r in range(1, cc.refit_rounds + 1):
            if stop is not None and stop.is_set():
                raise _Stopped()
            # and every teacher's setting, every round: there CALM's networks shaped the answer
            lam, w = self.with_teachers(*self.refine_settings(cc.refit_settings, teacher=False))
            memory.append(probe(self.pair, self.scenario, lam, w, cc.refit_episodes, self.gen))
            if r < min(REFIT_WARMUP, cc.refit_rounds):  # too few settings yet: the heads would learn holes
                report("refit", r, cc.refit_rounds, {})
                continue
            last = r == cc.refit_rounds  # the last round: a longer, annealed distillation
            info = distill(self.pair, Targets.cat(memory), steps=cc.distill_steps if last else cc.refine_steps,
                           lr=1e-3, generator=self.gen, anneal=last)
            extra = self.validate() if r % 5 == 0 or r == cc.refit_rounds else {}
            report("refit", r, cc.refit_rounds, {**info, **extra})
        return {"rounds": cc.refit_rounds, "settings": cc.refit_settings, "episodes": cc.refit_episodes,
                "score_before": before, "score_after": self.last["score"], "kept": self.best_score < before}

    def refit_gate(self, report, stop=None) -> dict | None:
        """A fresh gate (``gate_hidden`` x ``gate_layers``) fitted to the plain bindings of the finished heads
        (None where ``gate_rounds`` is 0).

        The refit's gate learns each expert's J at its best threshold probe, while the pair bound at a
        setting uses the threshold head's: where that head is off for an expert, the gate rates the
        expert better than its binding is. Here the heads stay as they are and every round measures each
        expert's plain binding (:func:`plain_costs`, ``gate_episodes`` common episodes) at
        ``gate_settings`` settings (a quarter near the simplex's faces, the others half uniform on the
        box, half where the gate is least sure) and every teacher's setting; one measurement per expert, not seven threshold probes, so many more
        settings than the refit's. After the last round a fresh gate is fitted to them all
        (:func:`fit_gate`, ``gate_steps`` steps) and kept only where it lowers the validation score."""
        cc = self.cconfig
        if cc.gate_rounds <= 0:
            return None
        first = self.validate()
        lams, ws, costs = [], [], []
        for r in range(1, cc.gate_rounds + 1):
            if stop is not None and stop.is_set():
                raise _Stopped()
            near = cc.gate_settings // 4  # a quarter near the simplex's faces, where uniform draws are few
            lam, w = self.refine_settings(cc.gate_settings - near, teacher=False)
            face_lam, face_w = self.box.sample(near, self.gen, faces=True)
            lam, w = self.with_teachers(torch.cat((lam, face_lam)), torch.cat((w, face_w)))
            lams.append(lam)
            ws.append(w)
            costs.append(plain_costs(self.pair, self.scenario, lam, w, cc.gate_episodes, self.gen))
            if r < cc.gate_rounds:  # the last round's report comes with the fitted gate's validation
                report("gate", r, cc.gate_rounds, {})
        lam, w, log_J = torch.cat(lams), torch.cat(ws), torch.cat(costs)
        old = (self.pair.gate, self.pair.gate_hidden, self.pair.gate_layers)
        new = fit_gate(self.box, lam, w, log_J, cc.gate_hidden, cc.gate_layers, cc.gate_steps, self.gen)
        self.pair.gate, self.pair.gate_hidden, self.pair.gate_layers = new, cc.gate_hidden, cc.gate_layers

        def restore():
            self.pair.gate, self.pair.gate_hidden, self.pair.gate_layers = old
        scores = self._kept_if_better("gate", first, restore, report, cc.gate_rounds)
        record = {"rounds": cc.gate_rounds, "settings": len(lam), "episodes": cc.gate_episodes, "steps": cc.gate_steps,
                  "size": [cc.gate_hidden, cc.gate_layers], "previous_size": [old[1], old[2]], **scores,
                  "pick_regret_before": pick_regret(old[0], self.box, lam, w, log_J),
                  "pick_regret_after": pick_regret(new, self.box, lam, w, log_J)}
        return record

    def refit_tables(self, report, stop=None) -> dict | None:
        """The table head fitted to polished offsets (None where ``table_settings`` is 0).

        The table head is one regression over the box, fitted to targets of a few episodes each, so the
        offsets it gives at a setting are off by some tenths of a percent of J, more at a low or middle
        lambda; refining at one setting mends that with a few least-squares steps on many episodes.
        Here those steps run at ``table_settings`` settings drawn from the box: each plain binding's
        offsets at the heads' own threshold, ``table_steps`` steps on ``table_episodes`` episodes each
        (:func:`polished_tables`); the table head is then fitted to them (:func:`fit_tables`,
        ``table_fit_steps`` steps), held to its outputs elsewhere and at the teachers' settings, and kept
        only where it lowers the validation score. With ``table_seed`` set, its settings, episodes and
        batches come from a generator of their own (a further refit on fresh settings)."""
        cc = self.cconfig
        if cc.table_settings <= 0:
            return None
        first = self.validate()
        gen = self.gen if cc.table_seed == 0 else torch.Generator().manual_seed(cc.table_seed)
        lam, w = self.box.sample(cc.table_settings, gen)
        lam, w = lam.double(), w.double()

        def progress(done, total):
            if stop is not None and stop.is_set():
                raise _Stopped()
            report("tables", done, total, {})

        if cc.table_starts == "cold":
            mask, tables, share = cold_repair_tables(self.pair, self.scenario, lam, w, cc.table_episodes,
                                                     cc.table_steps, gen, cc.table_margin, progress=progress)
        else:
            mask, tables, share = own_targets(*polished_tables(self.pair, self.scenario, lam, w, cc.table_episodes,
                                                               cc.table_steps, gen, progress=progress),
                                              len(self.pair.experts))
        saved = copy.deepcopy(self.pair.table_head.state_dict())
        hold = self.teacher_settings() if self.teachers else None
        losses = fit_tables(self.pair, lam, w, mask, tables, share, cc.table_fit_steps, gen, hold=hold)
        scores = self._kept_if_better("tables", first, lambda: self.pair.table_head.load_state_dict(saved), report,
                                      cc.table_settings)
        return {"settings": cc.table_settings, "starts": cc.table_starts, "margin": cc.table_margin,
                "targets": int(mask.sum()), "episodes": cc.table_episodes,
                "steps": cc.table_steps, "fit_steps": cc.table_fit_steps, "seed": cc.table_seed, **scores, **losses}

    def on_candidate(self, stage: str, pair: ConditionedPair) -> None:
        """Called with a guarded finishing stage's name (``tables``, ``gate``) and the changed pair before
        the guard keeps or undoes the change; nothing by default. Set it on a trainer to see those
        changes (``refit_conditioned.py --save-candidates``)."""

    def _kept_if_better(self, stage: str, first: dict, restore: Callable[[], object], report, done: int) -> dict:
        """The finishing stages' guard: the changed pair (shown to ``on_candidate`` first) validated
        again, ``restore()`` called to undo the change where that does not lower ``first``'s score (the
        validation before it), and the stage's last report (``done`` of ``done``: the score, kept or
        not). The record's scores: ``score_before``/``score_after``, ``ratio_before``/``ratio_after`` and
        ``kept``."""
        self.on_candidate(stage, self.pair)
        second = self.validate()
        kept = second["score"] < first["score"]
        if not kept:
            restore()
        report(stage, done, done, {"score": second["score"], "kept": kept})
        return {"score_before": first["score"], "score_after": second["score"], "kept": kept,
                "ratio_before": first["ratio_mean"], "ratio_after": second["ratio_mean"]}

    def calibrate(self, report) -> dict | None:
        """The threshold calibration at the validation settings (:func:`calm_viz.refine.calibrate_threshold`;
        None where ``calibrate_episodes`` is 0)."""
        episodes = self.cconfig.calibrate_episodes
        if episodes <= 0:
            return None
        from .refine import calibrate_threshold
        return calibrate_threshold(self.pair, self.val_lam.tolist(), self.val_w.tolist(), episodes=episodes,
                                   progress=lambda i, n: report("calibration", i, n, {}))

    # --------------------------------------------------------------------------------------- run
    def _train(self, report, stop) -> None:
        """The closed-form stages (or the warm start's validation), then CALM's alternation."""
        cfg = self.config
        if self.warm:
            report("start", 0, 0, self.validate())
        else:
            self.closed_form(report, stop)
        for outer in range(1, cfg.outer_iters + 1):
            for phase, iters, step in (("scheduler", cfg.ppo_iters, self.ppo_iteration),
                                       ("estimator", cfg.est_iters, self.estimator_iteration)):
                for it in range(1, iters + 1):
                    if stop is not None and stop.is_set():
                        raise _Stopped()
                    extra = step()
                    if it == iters or it % cfg.val_every == 0:
                        extra = {**extra, **self.validate()}
                    report(phase, it, iters, {"outer": outer, **extra})

    def finish(self, report, stop=None) -> tuple[str, str, dict]:
        """The stages after CALM's alternation, from the best pair so far: the head refit (kept where it
        lowers the validation score), then the threshold calibration (of a refit that ran to its end),
        the table refit and the gate's fit to the plain bindings (each kept where it lowers the
        validation score). ``(status, message, records)``: the records of the stages that ran, under
        their checkpoint keys (``head_refit``, ``threshold_calibration``, ``table_refit``,
        ``gate_refit``); ``self.pair`` is the result."""
        self._load_best()
        status, message, refit = self._guarded(lambda: self.refit_heads(report, stop))
        records = {"head_refit": refit}
        self._load_best()
        self.pair.eval()
        # a stop within one of the next stages (Interrupted, mid-change) leaves the pair as that stage found it
        if status == "finished":
            status, message, records["threshold_calibration"] = self._guarded(
                lambda: self._restoring(lambda: self.calibrate(report)))
        if status == "finished":
            status, message, records["table_refit"] = self._guarded(
                lambda: self._restoring(lambda: self.refit_tables(report, stop)))
        if status == "finished":
            status, message, records["gate_refit"] = self._guarded(
                lambda: self._restoring(lambda: self.refit_gate(report, stop)))
        self.pair.eval()
        return status, message, {k: v for k, v in records.items() if v is not None}

    def _restoring(self, stage):
        """``stage()``; where it is interrupted (:class:`~calm_viz.rollout.Interrupted`: a stop within a
        step, perhaps halfway through a fit), the pair is put back as the stage found it, then re-raised."""
        gate = (self.pair.gate, self.pair.gate_hidden, self.pair.gate_layers)  # the gate's fit replaces the module
        saved = copy.deepcopy(self.pair.state_dict())
        try:
            return stage()
        except Interrupted:
            self.pair.gate, self.pair.gate_hidden, self.pair.gate_layers = gate
            self.pair.load_state_dict(saved)
            raise

    def final_score(self, records: dict) -> tuple[float | None, float | None]:
        """(validation score, mean ratio) of the finished pair: the last finishing stage that validated
        it (the gate's fit, else the table refit), else the best pair's."""
        for key in ("gate_refit", "table_refit"):
            if key in records:
                r = records[key]
                return (r["score_after"], r["ratio_after"]) if r["kept"] else (r["score_before"], r["ratio_before"])
        return (self.best_score if math.isfinite(self.best_score) else None), self._best_ratio

    def _load_best(self) -> None:
        if self.best_state is not None:
            self.pair.load_state_dict(self.best_state[0])

    @staticmethod
    def _guarded(stage):
        """``(status, message, stage())``: a stop or a divergence ends the run and keeps the best pair."""
        try:
            return "finished", "", stage()
        except (_Stopped, Interrupted):
            return "stopped", "stopped; kept the best pair so far", None
        except TrainingDiverged as exc:
            return "failed", f"training stopped: {exc}; kept the last good pair", None

    def run(self, callback: Callable[[dict], None] | None = None, stop: threading.Event | None = None
            ) -> ConditionedResult:
        cfg = self.config
        history: list[dict] = []
        t0 = time.perf_counter()

        def report(phase, it, total, extra):
            prog = {"phase": phase, "iteration": it, "total": total, "elapsed_s": time.perf_counter() - t0,
                    "best_score": self.best_score if math.isfinite(self.best_score) else None, **self.last, **extra}
            history.append({k: v for k, v in prog.items() if isinstance(v, (int, float, str, type(None)))})
            if callback is not None:
                callback(prog)

        # once a validated pair exists, a stop ends the run within a rollout step or a gradient step
        # (before, at the closed form's own checks: what it has made so far is not yet a pair)
        kept = None if stop is None or not train_module.STOP_WITHIN_STEP else (
            lambda: stop.is_set() and self.best_state is not None)
        with interruptible(kept):
            status, message, _ = self._guarded(lambda: self._train(report, stop))
            records: dict = {}
            if status == "finished":  # the finishing stages leave their result in self.pair
                status, message, records = self.finish(report, stop)
            else:
                self._load_best()
        self.pair.eval()
        score, ratio = self.final_score(records)
        self.pair.meta = {"config": asdict(cfg), "conditioned_config": asdict(self.cconfig), "seed": self.seed,
                          "warm_start": self.warm,
                          "status": status, "validation_score": score, "validation_ratio": ratio,
                          "validation_settings": {"lam": self.val_lam.tolist(), "weights": self.val_w.tolist()},
                          "anchors": self.anchors, "box": self.box.to_dict(),
                          "teachers": [t.name for t in self.teachers],
                          "train_seconds": time.perf_counter() - t0, "history": history}
        self.pair.meta.update(records)
        report("done", 0, 0, {"status": status, "message": message})
        return ConditionedResult(self.pair, history, status, message)
