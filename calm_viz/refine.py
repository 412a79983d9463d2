"""Refining a conditioned pair at one setting: the closed form's own fixed point, started from the
pair's answer there.

A conditioned pair bound at a setting (:meth:`calm_viz.conditioned.ConditionedPair.at`) is exact and
instant, but its heads are a regression over the whole box, so at a few settings the threshold or the
per-age offsets are off by some percent. :func:`refined_at` repairs that at one setting, the way
offset + threshold is fitted (:mod:`calm_viz.baselines`), keeping the pair's networks:

1. **Candidates.** Every expert twice: *warm*, with the table head's offsets and threshold, and *cold*,
   with the expert's starting offset at every age (as the closed form starts; the linear expert has
   one, its offsets are fixed). Both keep the scheduler's and the estimator's networks. Besides
   them, the *plain* binding with only its threshold moved: where CALM's networks shaped the answer
   (a dedicated pair distilled into it), a least-squares step on the offsets undoes what the
   networks learned through whole rollouts, and only the threshold is worth moving.
2. **Rounds** (``REFINE_ROUNDS``). Each candidate runs at 7 thresholds (log tau moved by TAU_PROBES,
   twice as wide in the first round) on common episodes. Its threshold moves to the vertex of the
   parabola through its best probes, and its offsets take one least-squares step: per age, the mean
   prediction error over the silent steps of its unmoved probe, *with* the estimator's network (the
   offsets are fitted to what the network leaves). After the first round the threshold candidate and the
   best ``REFINE_KEEP`` others go on.
3. **Selection.** The plain binding and the candidates left are compared on other episodes
   (``SELECT_EPISODES``, in one rollout: the plain binding is the gate's expert with the heads'
   threshold and offsets); the best is kept, so refining never makes a setting worse on them.

About 3 s on these 2 cores (a rollout per round and one for the selection; ``stale()`` is asked at
every step of each, so a newer request stops it at once).
Deterministic in its seed; the probe seeds are REFINE_SEED + round, the selection's REFINE_SEED +
SELECT_OFFSET, none an evaluation seed (``calm-viz evaluate`` and the held-out check use 0).
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Callable

import torch

from .baselines import MIN_COUNT
from .conditioned import Batch, ConditionedPair
from .metrics import EVAL_HORIZON, Costs
from .policies import AOI_CAP, Pair
from .rollout import draw, simulate
from .train_conditioned import TAU_PROBES, _vertex

REFINE_EPISODES = 32
"""Episodes per candidate and threshold probe."""
REFINE_ROUNDS = 4
"""Rounds of probes and least-squares steps."""
REFINE_KEEP = 3
"""Warm and cold candidates that go on after the first round (besides the plain one)."""
FIRST_SPREAD = 2.0
"""The first round probes log tau this many times wider (the head may be off by more than 0.6)."""
SELECT_EPISODES = 128
"""Episodes on which the plain binding and the refined candidates are compared."""
REFINE_SEED = 5_000_011
SELECT_OFFSET = 1_000
"""The selection's seed is REFINE_SEED + SELECT_OFFSET (the probes use REFINE_SEED + round)."""


@dataclass
class _Candidate:
    expert: int
    start: str
    """``warm`` (the table head's offsets), ``cold`` (the expert's starting offset at every age),
    ``threshold`` (the plain binding: the gate's expert with the head's offsets, kept as they are) or
    ``plain`` (the plain binding itself, in the selection)."""
    table: torch.Tensor
    """(AOI_CAP + 1, n) offsets beyond ``G E_c[w]``."""
    fit_table: bool = True
    """Its offsets take the least-squares steps (not the plain candidate's: only its threshold moves)."""
    shift: float = 0.0
    """log tau moved from the threshold head's."""
    J: float = float("inf")
    """Its best probe's J in the last round it ran."""


def _candidates(pair: ConditionedPair, lam: torch.Tensor, w: torch.Tensor) -> tuple[_Candidate, list[_Candidate]]:
    """(the threshold candidate, the warm and cold ones)."""
    with torch.no_grad():
        ctx, gate = pair.context(lam, w)
        warm = pair.tables(ctx, w)[0]                                              # (S, A, n)
        cold = (pair.start_offsets(w) - pair.mean_offset(w)[..., None, :])[0]       # (S, n)
    out = [_Candidate(k, "warm", warm[k].clone()) for k in range(len(pair.experts))]
    out += [_Candidate(k, "cold", cold[k].expand_as(warm[k]).clone())
            for k in range(len(pair.experts)) if pair.refitted[k] > 0.5]
    return _Candidate(int(gate), "threshold", warm[int(gate)].clone(), fit_table=False), out


class _Stale(Exception):
    """A newer request came (``stale()`` said so) during a rollout."""


class _Watched:
    """A scheduler that asks ``stale()`` at every step, so a rollout stops within a step of a newer
    request (the dashboard's job thread does not finish a refinement nobody waits for)."""

    def __init__(self, scheduler, stale: Callable[[], bool]):
        self.scheduler, self.stale, self.dim = scheduler, stale, scheduler.dim

    def transmit_prob(self, e, t=None, aoi=None):
        if self.stale():
            raise _Stale
        return self.scheduler.transmit_prob(e, t, aoi)


def _run(pair: ConditionedPair, scenario, lam: torch.Tensor, w: torch.Tensor, cands: list[_Candidate],
         shifts: torch.Tensor, episodes: int, seed: int, stale: Callable[[], bool]):
    """Every candidate at every log-tau shift of ``shifts`` (beyond its own), on common episodes, in one
    rollout: (the record, J (C, P))."""
    C, P, E = len(cands), len(shifts), episodes
    N = C * P * E
    draws = draw(scenario, E, EVAL_HORIZON, seed).repeat(C * P)
    per = lambda v: v.repeat_interleave(P * E, dim=0)  # noqa: E731
    expert = per(torch.tensor([c.expert for c in cands]))
    shift = (torch.tensor([c.shift for c in cands])[:, None] + shifts[None, :]).reshape(-1).repeat_interleave(E)
    with torch.inference_mode():
        batch = Batch(pair, lam.expand(N).clone(), w.expand(N, -1).clone(), expert, shift,
                      per(torch.stack([c.table for c in cands])))
        record = simulate(scenario, _Watched(batch.scheduler, stale), batch.estimator, draws)
        costs = Costs.of(record, C * P)
    return record, torch.as_tensor(costs.error + float(lam) * costs.sent).mean(1).reshape(C, P)


def _probe(pair: ConditionedPair, scenario, lam: torch.Tensor, w: torch.Tensor, cands: list[_Candidate],
           episodes: int, seed: int, spread: float, stale: Callable[[], bool]) -> None:
    """One round for candidates: each threshold to its probes' vertex, each table one least-squares
    step (with the estimator's network), ``c.J`` its best probe's J."""
    probes = torch.tensor(TAU_PROBES, dtype=torch.float32) * spread
    P, E, centre = len(TAU_PROBES), episodes, TAU_PROBES.index(0.0)
    record, J = _run(pair, scenario, lam, w, cands, probes, episodes, seed, stale)
    vertex = _vertex(J.double(), probes.double())
    for i, c in enumerate(cands):
        if c.fit_table and pair.refitted[c.expert] > 0.5:
            start = (i * P + centre) * E
            c.table = _least_squares_step(record, slice(start, start + E), c.table)
        c.shift += float(vertex[i])
        c.J = float(J[i].min())


def _least_squares_step(record, episodes: slice, table: torch.Tensor) -> torch.Tensor:
    """Per age k: ``table[k]`` plus the mean of ``x_{t+1} - xhat_prior_{t+1}`` over the steps of
    ``episodes`` where that prediction was used (silence at t + 1) and the age was k; an age with fewer
    than MIN_COUNT such steps takes the previous age's new value (as :func:`calm_viz.baselines.refit`)."""
    x, prior = record.x[:, episodes].double(), record.xhat_prior[:, episodes].double()
    used = (record.delta[1:, episodes] < 0.5).double()
    age = record.aoi[:-1, episodes].clamp(max=AOI_CAP).reshape(-1)
    n = table.shape[-1]
    count = torch.zeros(AOI_CAP + 1, dtype=torch.float64).index_add_(0, age, used.reshape(-1))
    total = torch.zeros(AOI_CAP + 1, n, dtype=torch.float64).index_add_(
        0, age, ((x[1:] - prior[1:]) * used[..., None]).reshape(-1, n))
    out = table.clone()
    for k in range(AOI_CAP + 1):
        if count[k] >= MIN_COUNT:
            out[k] = table[k] + (total[k] / count[k]).float()
        else:
            out[k] = out[k - 1] if k > 0 else table[k]
    return out


def refined_at(pair: ConditionedPair, lam: float, weights, *, episodes: int = REFINE_EPISODES,
               rounds: int = REFINE_ROUNDS, keep: int = REFINE_KEEP, select_episodes: int = SELECT_EPISODES,
               seed: int = REFINE_SEED, name: str | None = None,
               stale: Callable[[], bool] | None = None) -> Pair | None:
    """The pair at one setting, refined there (see the module docstring): the best, on
    ``select_episodes`` other episodes, of the plain binding (:meth:`ConditionedPair.at`, its scenario
    named ``name``) and the refined candidates. ``meta['refined']`` says which was kept (``refined`` or
    ``plain``), the comparison J and the seeds. ``stale()`` is asked at every step of every rollout:
    None as soon as it says so (the dashboard's job thread stays responsive)."""
    stale = stale or (lambda: False)
    w = [float(v) for v in weights]
    plain = pair.at(lam, w, name=name)
    s = plain.scenario
    lam_t, w_t = torch.tensor([float(lam)], dtype=torch.float64), torch.tensor([w], dtype=torch.float64)
    moved, others = _candidates(pair, lam_t, w_t)
    as_plain = _Candidate(moved.expert, "plain", moved.table.clone(), fit_table=False)
    alive = [moved] + others
    try:
        for r in range(rounds):
            _probe(pair, s, lam_t, w_t, alive, episodes, seed + r, FIRST_SPREAD if r == 0 else 1.0, stale)
            if r == 0:
                alive = [moved] + sorted(others, key=lambda c: c.J)[:keep]
        _, J = _run(pair, s, lam_t, w_t, [as_plain] + alive, torch.zeros(1), select_episodes, seed + SELECT_OFFSET,
                    stale)
    except _Stale:
        return None
    J = J[:, 0].tolist()
    mean = pair.mean_offset(w_t)[0]
    tuned = [pair.at(lam, w, name=name, expert=c.expert, tau_shift=c.shift, table=c.table + mean) for c in alive]
    i = min(range(len(J)), key=J.__getitem__)
    best = ([plain] + tuned)[i]
    best.meta["refined"] = {"kept": "plain" if i == 0 else "refined", "J_plain": J[0], "J_refined": min(J[1:]),
                            "candidates": [{"expert": pair.experts[c.expert], "start": c.start, "tau_shift": c.shift,
                                            "J_select": j} for c, j in zip(alive, J[1:])],
                            "episodes": episodes, "rounds": rounds, "select_episodes": select_episodes, "seed": seed}
    if i > 0:
        c = alive[i - 1]
        best.meta["expert"] = pair.experts[c.expert]
        best.meta["refined"].update(expert=pair.experts[c.expert], start=c.start, tau_shift=c.shift)
    return best
