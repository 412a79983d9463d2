"""Refining a conditioned pair at one setting: offset + threshold's own fit, in a window around the
pair's threshold there, started from the pair's answers.

A conditioned pair bound at a setting (:meth:`calm_viz.conditioned.ConditionedPair.at`) is exact and
instant, but its heads are one regression over the whole box, so at a few settings the threshold or
the per-age offsets are off by some percent. :func:`refined_at` repairs that at one setting, the way
offset + threshold is fitted (:mod:`calm_viz.baselines`):

1. **Candidates.** Every expert twice: *warm*, with the table head's offsets and the pair's networks,
   and *cold*, with the expert's starting offset at every age and the networks off (the closed
   form's structure and start; the linear expert's offsets stay fixed, as in the closed form).
   CALM's estimator network, trained over the whole box, can be wrong at a setting in a way no per-age
   offset undoes; the cold candidates do without it. Besides them, *threshold*: the plain binding
   with only its threshold moved. Where CALM's networks shaped the answer (a dedicated pair distilled
   into it), a least-squares step on the offsets undoes what they learned through whole rollouts.
2. **Rounds** (``REFINE_ROUNDS``). Each candidate runs at 13 thresholds, log tau moved by -1.2 ... 1.2
   from the threshold head's in steps of 0.2 (``PROBES``), each threshold with its own offsets, on
   common episodes. Every round, each threshold's offsets take one least-squares step: per age, the
   mean prediction error over the silent steps, with the estimator's network in place where it is
   on. This is the closed form's fixed point at each threshold. Which basin it lands in depends on
   the threshold and the start, so the search keeps them all. After ``PRUNE_AFTER`` rounds the
   threshold candidate and the best ``REFINE_KEEP`` others go on. Each candidate's best threshold in
   the last round is its answer (the threshold candidate's: the vertex of the parabola through its
   best probes, since its offsets do not depend on the threshold).
3. **Polish** (``POLISH_ROUNDS`` steps on ``POLISH_EPISODES`` episodes). Each answer's offsets take a
   few more least-squares steps at its own threshold on many more episodes: at a high lambda the
   search's 32 episodes per threshold leave them noisy. Each cold answer is also polished from its
   start again (``POLISH_RESTARTS``): the search's noisy steps can carry a cold table where the polish's
   steps do not bring it back.
4. **Selection.** The plain binding and the candidates' answers are compared on other episodes
   (``SELECT_EPISODES``, in one rollout: the plain binding is the gate's expert with the heads'
   threshold and offsets); the best is kept, so refining never makes a setting worse on them. Every
   table the polish passes through is an answer (``POLISH_PATH``, early stopping): the least-squares
   fixed point is not where J is least, and at a high lambda the steps drift away from that.

About 6 s on these 2 cores (rollouts of up to CHUNK candidates, and of up to 2 x CHUNK for the selection;
``stale()`` is asked at every step of each, so a newer request stops it at once). Deterministic in its
seed; the probe seeds are REFINE_SEED + round, the polish's REFINE_SEED + POLISH_OFFSET + step, the
selection's REFINE_SEED + SELECT_OFFSET, none an evaluation seed
(``calm-viz evaluate`` and the held-out check use 0).
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Callable

import torch

from .baselines import refit
from .conditioned import Batch, ConditionedPair, vertex
from .metrics import EVAL_HORIZON, Costs, measure
from .policies import Pair, forward_linears
from .rollout import Interrupted, draw, interruptible, simulate

REFINE_EPISODES = 32
"""Episodes per candidate and threshold probe."""
REFINE_ROUNDS = 4
"""Rounds of probes and least-squares steps."""
REFINE_KEEP = 3
"""Warm and cold candidates that go on after PRUNE_AFTER rounds (besides the threshold one)."""
PROBES = tuple(round(-1.2 + 0.2 * k, 1) for k in range(13))
"""The thresholds of every candidate: log tau moved by -1.2 ... 1.2 from the threshold head's, in steps
of 0.2 (offset + threshold's own grid has steps of about 0.3: the fixed point's basin depends on the
threshold, so the search is at least as dense as the closed form's)."""
PRUNE_AFTER = 2
"""Rounds before the warm and cold candidates are cut to the best REFINE_KEEP (a cold table needs a few
least-squares steps before its J means much)."""
CHUNK = 4
"""Candidates per rollout. One rollout of a whole first round (11 candidates x 13 thresholds x 32
episodes on tracking) raised the process's peak memory by about 740 MB; four at a time, by 130 MB,
at the same speed and with the same numbers (each candidate's episodes are computed alike)."""
POLISH_EPISODES = 512
"""Episodes of each least-squares step of the polish (every candidate's answer at its own threshold)."""
POLISH_ROUNDS = 3
"""Least-squares steps of the polish. The search's steps use REFINE_EPISODES episodes per threshold, which
at a high lambda (few transmissions, so few silent samples at the long ages) leave the offsets as noisy
as offset + threshold's own 32-episode fit: at tracking lambda 624 that fit's J moved by 1% between fit
seeds. A few steps on many episodes at one threshold per candidate cost about a tenth of a search round."""
POLISH_PATH = True
"""The selection sees every table the polish passes through (:func:`_polish_path`), not only its last (False)."""
POLISH_RESTARTS = True
"""The polish also runs each cold answer from its start again, at its threshold (False: not)."""
SELECT_EPISODES = 128
"""Episodes on which the plain binding and the refined candidates are compared."""
REFINE_SEED = 5_000_011
SELECT_OFFSET = 1_000
"""The selection's seed is REFINE_SEED + SELECT_OFFSET (the probes use REFINE_SEED + round)."""
POLISH_OFFSET = 2_000
"""The polish's seed is REFINE_SEED + POLISH_OFFSET + step."""
COMPARE_OFFSET = 3_000
""":func:`better_of`'s episodes are REFINE_SEED + COMPARE_OFFSET."""
QUICK_EPISODES = 64
"""Episodes of :func:`quick_refined_at`'s one least-squares step per candidate, and of its selection."""
QUICK_PROBE_EPISODES = 32
"""Episodes per threshold probe of :func:`quick_refined_at`'s threshold candidate."""
QUICK_PROBES = (-0.4, -0.2, 0.0, 0.2, 0.4)
"""The threshold candidate's log-tau shifts in :func:`quick_refined_at`."""
QUICK_WINNER_PROBES = True
"""The quick refinement probes its winning expert candidate's threshold too (False: as before;
``benchmarks/refine.py`` times both)."""
FAST_RUNNER_UP = True
""":func:`fast_polished_at` also compares the gate's runner-up (bound plainly), and polishes it where the gate's
expert keeps its offsets (the linear estimator's); False: the gate's expert alone."""
QUICK_FAST = True
"""The quick refinement's candidates include :func:`fast_polished_at`'s offsets (False: not)."""
QUICK_SEED = 5_500_009
""":func:`quick_refined_at`'s probes use QUICK_SEED, its step + 1, its selection + 2, its winner's probes + 3 (none an
evaluation seed)."""
FAST_HORIZON = 100
"""Steps of :func:`fast_polished_at`'s episodes (a fifth of the evaluation's: a rollout's time is mostly its
steps, so many short episodes give a least-squares step as many silent samples at a fifth of the time)."""
FAST_EPISODES = 320
"""Episodes of each of :func:`fast_polished_at`'s least-squares steps."""
FAST_STEPS = 2
"""Least-squares steps of :func:`fast_polished_at`."""
FAST_GUARD_EPISODES = 64
"""Episodes of 500 steps on which :func:`fast_polished_at` compares its candidates (in one rollout). Not short
ones: at corners of the weights, 320 episodes of 100 steps preferred the runner-up or polished offsets
where they were up to 1.5% worse over 500 steps (a long silence's end is what they get wrong)."""
FAST_SEED = 5_800_019
""":func:`fast_polished_at`'s steps use FAST_SEED + step, its comparison FAST_SEED + FAST_STEPS (none an
evaluation seed)."""
CALIBRATE_EPISODES = 128
"""Episodes per threshold probe of :func:`threshold_shift` (the calibration's)."""
CALIBRATE_SEED = 6_000_007
"""The calibration's episodes (none an evaluation seed)."""


@dataclass
class _Candidate:
    expert: int
    start: str
    """``warm`` (the table head's offsets, the networks on), ``cold`` (the expert's starting offset at
    every age, the networks off), ``threshold`` (the plain binding: the gate's expert with the head's
    offsets, kept as they are), ``fast`` (:func:`fast_polished_at`'s polished offsets), ``runner-up`` (the
    gate's second choice, bound plainly) or ``plain`` (the plain binding itself, in the selection)."""
    tables: torch.Tensor
    """(P, AOI_CAP + 1, n) offsets beyond ``G E_c[w]``, one table per threshold probe."""
    fit_table: bool = True
    """Its offsets take the least-squares steps (not the threshold candidate's: only its threshold moves)."""
    nets: bool = True
    """The networks are on (a cold candidate has them off: the closed form's structure)."""
    J: torch.Tensor | None = None
    """(P,) each probe's J in the last round it ran."""
    steps: int | None = None
    """Least-squares steps of the polish its table has taken (:func:`_polish_path`; None outside it)."""

    def best(self) -> int:
        return int(self.J.argmin())


def _fitted(pair: ConditionedPair, c: _Candidate) -> bool:
    """``c``'s offsets take the least-squares steps (it fits its table, and its expert's offsets are refitted)."""
    return c.fit_table and pair.refitted[c.expert] > 0.5


def _candidates(pair: ConditionedPair, lam: torch.Tensor, w: torch.Tensor, probes: int
                ) -> tuple[_Candidate, list[_Candidate]]:
    """(the threshold candidate, the warm and cold ones), each with ``probes`` copies of its table."""
    with torch.no_grad():
        ctx, gate = pair.context(lam, w)
        warm = pair.tables(ctx, w)[0]                                              # (S, A, n)
        cold = (pair.start_offsets(w) - pair.mean_offset(w)[..., None, :])[0]       # (S, n)
    copies = lambda t: t.expand(probes, *warm.shape[1:]).clone()  # noqa: E731
    out = [_Candidate(k, "warm", copies(warm[k])) for k in range(len(pair.experts))]
    out += [_Candidate(k, "cold", copies(cold[k][None, :]), nets=False) for k in range(len(pair.experts))]
    return _Candidate(int(gate), "threshold", copies(warm[int(gate)]), fit_table=False), out


def _run(pair: ConditionedPair, scenario, lam: torch.Tensor, w: torch.Tensor, cands: list[_Candidate],
         shifts: torch.Tensor, episodes: int, seed: int, stale: Callable[[], bool]):
    """Candidate i at the log-tau shifts ``shifts[i]`` (C, P) from the threshold head's, each with its
    table for that shift, on common episodes, in one rollout: (the record, J (C, P))."""
    (C, P), E = shifts.shape, episodes
    N = C * P * E
    draws = draw(scenario, E, EVAL_HORIZON, seed).repeat(C * P)
    per = lambda v: v.repeat_interleave(P * E, dim=0)  # noqa: E731
    expert = per(torch.tensor([c.expert for c in cands]))
    shift = shifts.reshape(-1).repeat_interleave(E)
    tables = torch.cat([c.tables for c in cands]).repeat_interleave(E, dim=0)
    with torch.inference_mode():
        batch = Batch(pair, lam.expand(N).clone(), w.expand(N, -1).clone(), expert, shift, tables,
                      per(torch.tensor([float(c.nets) for c in cands])))
        with interruptible(stale):
            record = simulate(scenario, batch.scheduler, batch.estimator, draws)
        costs = Costs.of(record, C * P)
    return record, torch.as_tensor(costs.block_means(float(lam))).reshape(C, P)


def _compare(pair: ConditionedPair, scenario, lam: torch.Tensor, w: torch.Tensor, cands: list[_Candidate],
             shifts: torch.Tensor, episodes: int, seed: int, stale: Callable[[], bool]) -> torch.Tensor:
    """:func:`_run`'s J (C, 1) of candidates at one log-tau shift each, 2 x CHUNK to a rollout (a selection
    of the polish's whole path has some twenty candidates; each one's episodes are computed alike)."""
    n = 2 * CHUNK
    return torch.cat([_run(pair, scenario, lam, w, cands[i:i + n], shifts[i:i + n], episodes, seed, stale)[1]
                      for i in range(0, len(cands), n)])


def _step(pair: ConditionedPair, scenario, lam: torch.Tensor, w: torch.Tensor, cands: list[_Candidate],
          shifts: torch.Tensor, episodes: int, seed: int, stale: Callable[[], bool]) -> torch.Tensor:
    """Candidate i at the log-tau shifts ``shifts[i]`` (C, P), CHUNK candidates to a rollout; each table
    of a candidate whose offsets are fitted takes one least-squares step (:func:`calm_viz.baselines.refit`
    on the predictions made, with the estimator's network where it is on). Returns J (C, P)."""
    P = shifts.shape[1]
    out = []
    for start in range(0, len(cands), CHUNK):
        part = cands[start:start + CHUNK]
        record, J = _run(pair, scenario, lam, w, part, shifts[start:start + CHUNK], episodes, seed, stale)
        fitted = refit(scenario.system, record, torch.cat([c.tables for c in part]), len(part) * P, from_prior=True)
        del record  # before the next chunk's rollout: one chunk's record at a time
        for i, c in enumerate(part):
            if _fitted(pair, c):
                c.tables = fitted[i * P:(i + 1) * P]
        out.append(J)
    return torch.cat(out)


def _probe(pair: ConditionedPair, scenario, lam: torch.Tensor, w: torch.Tensor, cands: list[_Candidate],
           shifts: torch.Tensor, episodes: int, seed: int, stale: Callable[[], bool]) -> None:
    """One round: every candidate at every threshold probe, each probe's table one least-squares step
    (:func:`_step`); ``c.J`` the probes' J."""
    J = _step(pair, scenario, lam, w, cands, shifts.expand(len(cands), len(shifts)), episodes, seed, stale)
    for c, j in zip(cands, J):
        c.J = j


def _polish(pair: ConditionedPair, scenario, lam: torch.Tensor, w: torch.Tensor, chosen: list[_Candidate],
            at: torch.Tensor, episodes: int, rounds: int, seed: int, stale: Callable[[], bool]) -> None:
    """``rounds`` least-squares steps (:func:`_step`) of each chosen candidate's one table (those whose
    offsets are fitted) at its own threshold ``at`` (C, 1), on ``episodes`` common episodes a step."""
    idx = [i for i, c in enumerate(chosen) if _fitted(pair, c)]
    for r in range(rounds if idx else 0):
        _step(pair, scenario, lam, w, [chosen[i] for i in idx], at[idx], episodes, seed + r, stale)


def _polish_path(pair: ConditionedPair, scenario, lam: torch.Tensor, w: torch.Tensor, chosen: list[_Candidate],
                 at: list[float], episodes: int, rounds: int, seed: int, stale: Callable[[], bool]
                 ) -> tuple[list[_Candidate], list[float]]:
    """:func:`_polish` of the chosen candidates, keeping every table it passes through (early stopping: the
    least-squares fixed point is not where J is least, and the steps drift away from it). Returns (the
    candidates for the selection, their log-tau shifts): each chosen one as it came (``steps`` 0) unless
    it is a restart, then each fitted one after every step. A restart (``start`` ``cold restart``) is a cold
    candidate's start again, so its path begins at the start and not at the search's noisy steps. (Each
    step binds new tables, :func:`_step`, so a copy may share its tensor with the candidate.)"""
    snap = lambda c, k: _Candidate(c.expert, c.start, c.tables, c.fit_table, nets=c.nets, steps=k)  # noqa: E731
    out = [(snap(c, 0), a) for c, a in zip(chosen, at) if c.start != "cold restart"]
    at_t = torch.tensor([[a] for a in at])
    for r in range(rounds):  # one step of _polish at a time (it steps only the fitted candidates)
        _polish(pair, scenario, lam, w, chosen, at_t, episodes, 1, seed + r, stale)
        out += [(snap(c, r + 1), a) for c, a in zip(chosen, at) if _fitted(pair, c)]
    return [c for c, _ in out], [a for _, a in out]


def _setting(pair: ConditionedPair, lam: float, weights, name: str | None):
    """(weights as floats, the plain binding, its scenario, lambda (1,) and weights (1, M) as tensors)."""
    w = [float(v) for v in weights]
    plain = pair.at(lam, w, name=name)
    lam_t, w_t = torch.tensor([float(lam)], dtype=torch.float64), torch.tensor([w], dtype=torch.float64)
    return w, plain, plain.scenario, lam_t, w_t


def refined_at(pair: ConditionedPair, lam: float, weights, *, episodes: int = REFINE_EPISODES,
               rounds: int = REFINE_ROUNDS, keep: int = REFINE_KEEP, select_episodes: int = SELECT_EPISODES,
               polish_episodes: int = POLISH_EPISODES, polish_rounds: int = POLISH_ROUNDS,
               seed: int = REFINE_SEED, name: str | None = None,
               stale: Callable[[], bool] | None = None) -> Pair | None:
    """The pair at one setting, refined there (see the module docstring): the best, on
    ``select_episodes`` other episodes, of the plain binding (:meth:`ConditionedPair.at`, its scenario
    named ``name``) and the refined candidates. ``meta['refined']`` says which was kept (``refined`` or
    ``plain``), the comparison J and the seeds. ``stale()`` is asked at every step of every rollout:
    None as soon as it says so (the dashboard's job thread stays responsive)."""
    stale = stale or (lambda: False)
    w, plain, s, lam_t, w_t = _setting(pair, lam, weights, name)
    shifts = torch.tensor(PROBES, dtype=torch.float32)
    moved, others = _candidates(pair, lam_t, w_t, len(shifts))
    as_plain = _Candidate(moved.expert, "plain", moved.tables[:1].clone(), fit_table=False)
    starts = {c.expert: c.tables[:1].clone() for c in others if c.start == "cold"}
    alive = [moved] + others
    try:
        for r in range(rounds):
            _probe(pair, s, lam_t, w_t, alive, shifts, episodes, seed + r, stale)
            if r == PRUNE_AFTER - 1:
                alive = [moved] + sorted(others, key=lambda c: float(c.J.min()))[:keep]
        picks = [c.best() for c in alive]
        at = [float(vertex(c.J.double(), shifts.double())) if not c.fit_table else float(shifts[k])
              for c, k in zip(alive, picks)]
        chosen = [_Candidate(c.expert, c.start, c.tables[k][None], c.fit_table, nets=c.nets) for c, k in zip(alive, picks)]
        if POLISH_RESTARTS:  # each cold answer's start again, at its threshold
            restarts = [(_Candidate(c.expert, "cold restart", starts[c.expert].clone(), nets=False), v)
                        for c, v in zip(chosen, at) if c.start == "cold" and _fitted(pair, c)]
            chosen, at = chosen + [c for c, _ in restarts], at + [v for _, v in restarts]
        if POLISH_PATH:
            chosen, at = _polish_path(pair, s, lam_t, w_t, chosen, at, polish_episodes, polish_rounds,
                                      seed + POLISH_OFFSET, stale)
        else:
            _polish(pair, s, lam_t, w_t, chosen, torch.tensor([[v] for v in at]), polish_episodes, polish_rounds,
                    seed + POLISH_OFFSET, stale)
        J = _compare(pair, s, lam_t, w_t, [as_plain] + chosen, torch.tensor([[0.0]] + [[v] for v in at]),
                     select_episodes, seed + SELECT_OFFSET, stale)
    except Interrupted:
        return None
    return _kept(pair, plain, lam, w, w_t, chosen, at, J[:, 0].tolist(),
                 {"mode": "full", "episodes": episodes, "rounds": rounds, "select_episodes": select_episodes,
                  "polish_episodes": polish_episodes, "polish_rounds": polish_rounds, "seed": seed}, name)


def _kept(pair: ConditionedPair, plain: Pair, lam: float, w: list, w_t: torch.Tensor, chosen: list[_Candidate],
          at: list[float], J: list[float], record: dict, name: str | None) -> Pair:
    """The selection's winner: ``J[0]`` is the plain binding's J, ``J[i]`` that of ``chosen[i - 1]`` at its
    log-tau shift ``at[i - 1]``; the binding, with ``meta['refined']`` (``record`` and what was kept)."""
    i = min(range(len(J)), key=J.__getitem__)
    if i == 0:
        best = plain
    else:
        c = chosen[i - 1]
        best = pair.at(lam, w, name=name, expert=c.expert, tau_shift=at[i - 1],
                       table=c.tables[0] + pair.mean_offset(w_t)[0], nets=c.nets)
    describe = [{"expert": pair.experts[c.expert], "start": c.start, "tau_shift": v, "nets": c.nets, "J_select": j,
                 **({} if c.steps is None else {"polish_steps": c.steps})} for c, v, j in zip(chosen, at, J[1:])]
    best.meta["refined"] = {"kept": "plain" if i == 0 else "refined", "J_plain": J[0], "J_refined": min(J[1:]),
                            "candidates": describe, **record}
    if i > 0:
        best.meta["expert"] = describe[i - 1]["expert"]
        best.meta["refined"].update({k: describe[i - 1][k] for k in ("expert", "start", "tau_shift", "nets", "polish_steps")
                                     if k in describe[i - 1]})
    return best


def _gate_order(pair: ConditionedPair, lam: float, w: list) -> list[int]:
    """The experts from the gate's lowest predicted cost at the setting to its highest."""
    with torch.no_grad():
        cost = forward_linears(pair.gate, pair.box.features(torch.tensor(float(lam)), torch.tensor(w)))
    return cost.argsort().tolist()


def _fast_experts(pair: ConditionedPair, lam: float, w: list) -> tuple[int, int | None]:
    """(the gate's runner-up, the expert whose offsets the fast polish moves: the gate's, or where that one
    keeps its offsets, the runner-up if refitted, else None)."""
    first, second = _gate_order(pair, lam, w)[:2]
    if pair.refitted[first] > 0.5:
        return second, first
    return second, second if FAST_RUNNER_UP and pair.refitted[second] > 0.5 else None


def _fast_table(pair: ConditionedPair, s, lam: float, w: list, w_t: torch.Tensor, expert: int, head: torch.Tensor,
                *, episodes: int, horizon: int, steps: int, seed: int) -> torch.Tensor:
    """``expert``'s (a refitted one: :func:`_fast_experts`) per-age offsets beyond ``G E_c[w]`` at the setting,
    from the table head's ``head`` (AOI_CAP + 1, n), taken ``steps`` least-squares steps there
    (:func:`calm_viz.baselines.refit` on the predictions made, the networks on, the heads' threshold), each
    on ``episodes`` fresh episodes of ``horizon`` steps. Interruptible
    (:func:`calm_viz.rollout.check_interrupt`) at every rollout step."""
    mean = pair.mean_offset(w_t)[0]
    table = head + mean
    bound = pair.at(lam, w, name=s.name, expert=expert)
    for k in range(steps):
        with torch.inference_mode():
            record = simulate(s, bound.scheduler, bound.estimator, draw(s, episodes, horizon, seed + k))
        table = refit(s.system, record, table[None], 1, from_prior=True)[0]
        bound = pair.at(lam, w, name=s.name, expert=expert, table=table)
    return table - mean


def fast_polished_at(pair: ConditionedPair, lam: float, weights, *, episodes: int = FAST_EPISODES,
                     horizon: int = FAST_HORIZON, steps: int = FAST_STEPS, guard_episodes: int = FAST_GUARD_EPISODES,
                     seed: int = FAST_SEED, name: str | None = None,
                     stale: Callable[[], bool] | None = None) -> Pair | None:
    """The plain binding with its per-age offsets polished at the setting, in about 0.15 s, for the
    dashboard's second paint (right after the plain binding's): ``steps`` least-squares steps of the offsets of the gate's expert (where that
    one keeps its offsets, the linear estimator's: of its runner-up, if refitted), its threshold and the
    networks as bound, each on ``episodes`` episodes of ``horizon`` steps. That answer, the plain binding
    and (FAST_RUNNER_UP) the gate's runner-up bound plainly are compared on ``guard_episodes`` other
    episodes of 500 steps (common to all, in one rollout) and the best is kept. Why: the table head is one regression over the box, and
    at a few percent of the settings its offsets are off the least-squares fixed point by a percent of J;
    two steps bring them back, and where CALM's own offsets are better (more often at a high lambda) the
    comparison keeps them; where the gate is wrong, its second choice is often right. ``meta['refined']``
    has mode ``fast``, what was kept (``refined`` or ``plain``), the candidates' J and the seeds. None as
    soon as ``stale()`` says so."""
    stale = stale or (lambda: False)
    w, plain, s, lam_t, w_t = _setting(pair, lam, weights, name)
    second, polish = _fast_experts(pair, lam, w)
    record = {"mode": "fast", "episodes": episodes, "horizon": horizon, "steps": steps,
              "guard_episodes": guard_episodes, "seed": seed}
    first = pair.experts.index(plain.meta["expert"])
    _, heads = _candidates(pair, lam_t, w_t, 1)  # warm: each expert with the table head's offsets
    cands = [_Candidate(first, "plain", heads[first].tables, fit_table=False)]
    if FAST_RUNNER_UP:
        cands.append(_Candidate(second, "runner-up", heads[second].tables, fit_table=False))
    try:
        if polish is not None:
            with interruptible(stale):
                table = _fast_table(pair, s, lam, w, w_t, polish, heads[polish].tables[0], episodes=episodes,
                                    horizon=horizon, steps=steps, seed=seed)
            cands.append(_Candidate(polish, "fast", table[None], fit_table=False))
        J = [None] if len(cands) == 1 else \
            _run(pair, s, lam_t, w_t, cands, torch.zeros(len(cands), 1), guard_episodes, seed + steps, stale)[1][:, 0].tolist()
    except Interrupted:
        return None
    i = 0 if len(cands) == 1 else min(range(len(cands)), key=J.__getitem__)
    won = cands[i]
    best = plain if i == 0 else pair.at(lam, w, name=name, expert=won.expert,
                                        table=won.tables[0] + pair.mean_offset(w_t)[0])
    best.meta["refined"] = {**record, "kept": "plain" if i == 0 else "refined", "J_plain": J[0],
                            "J_refined": min(J[1:]) if len(J) > 1 else None,
                            "candidates": [{"start": c.start, "expert": pair.experts[c.expert], "J_select": j}
                                           for c, j in zip(cands, J)]}
    if i > 0:
        best.meta["refined"].update({"expert": best.meta["expert"], "start": won.start, "tau_shift": 0.0})
    return best


def quick_refined_at(pair: ConditionedPair, lam: float, weights, *, episodes: int = QUICK_EPISODES,
                     probe_episodes: int = QUICK_PROBE_EPISODES, seed: int = QUICK_SEED, name: str | None = None,
                     stale: Callable[[], bool] | None = None) -> Pair | None:
    """A tenth of :func:`refined_at`'s work, for an answer within a second: the threshold candidate at
    QUICK_PROBES (``probe_episodes`` common episodes, the parabola's vertex); every expert warm and cold
    with one least-squares step of its offsets at the heads' threshold (``episodes`` episodes);
    :func:`fast_polished_at`'s candidates (QUICK_FAST: its polished offsets and the gate's runner-up); the
    best of those and the plain binding on ``episodes`` other episodes. Where an expert candidate wins, its own
    threshold is probed too (QUICK_PROBES, the vertex) and it is kept at the vertex if that is better on
    the same selection episodes: where the heads are worst (a corner of the weights at a high lambda) the
    winner is a cold start whose threshold is off by 0.2-0.6 in log tau. ``meta['refined']['mode']`` is
    ``quick``. None as soon as ``stale()`` says so."""
    stale = stale or (lambda: False)
    w, plain, s, lam_t, w_t = _setting(pair, lam, weights, name)
    probes = torch.tensor(QUICK_PROBES, dtype=torch.float32)
    moved, others = _candidates(pair, lam_t, w_t, 1)
    moved.tables = moved.tables.expand(len(probes), *moved.tables.shape[1:])
    try:
        _probe(pair, s, lam_t, w_t, [moved], probes, probe_episodes, seed, stale)
        shift = float(vertex(moved.J.double(), probes.double()))
        second, polish = _fast_experts(pair, lam, w)
        runner_up = _Candidate(second, "runner-up", others[second].tables.clone(), fit_table=False)  # warm: the head's
        head = None if polish is None else others[polish].tables[0].clone()  # before the step below moves it
        _polish(pair, s, lam_t, w_t, others, torch.zeros(len(others), 1), episodes, 1, seed + 1, stale)
        chosen = [_Candidate(moved.expert, "threshold", moved.tables[:1], fit_table=False)] + others
        if QUICK_FAST:  # the dashboard's second paint's candidates (fast_polished_at), so that this never does worse
            chosen += [runner_up] if FAST_RUNNER_UP else []
            if polish is not None:
                with interruptible(stale):
                    fast = _fast_table(pair, s, lam, w, w_t, polish, head, episodes=FAST_EPISODES,
                                       horizon=FAST_HORIZON, steps=FAST_STEPS, seed=FAST_SEED)
                chosen.append(_Candidate(polish, "fast", fast[None], fit_table=False))
        at = [shift] + [0.0] * (len(chosen) - 1)
        as_plain = _Candidate(moved.expert, "plain", moved.tables[:1], fit_table=False)
        _, J = _run(pair, s, lam_t, w_t, [as_plain] + chosen, torch.tensor([[0.0]] + [[v] for v in at]), episodes,
                    seed + 2, stale)
        J = J[:, 0].tolist()
        won = min(range(len(J)), key=J.__getitem__)
        if QUICK_WINNER_PROBES and won > 1:  # an expert or fast candidate (0 is the plain binding, 1 the threshold candidate)
            moved = _winner_threshold(pair, s, lam_t, w_t, chosen[won - 1], probes, probe_episodes, episodes, seed,
                                      stale)
            if moved is not None:
                again, moved_at, J_moved = moved
                chosen, at, J = chosen + [again], at + [moved_at], J + [J_moved]
    except Interrupted:
        return None
    return _kept(pair, plain, lam, w, w_t, chosen, at, J,
                 {"mode": "quick", "episodes": episodes, "probe_episodes": probe_episodes, "seed": seed}, name)


def _winner_threshold(pair: ConditionedPair, s, lam_t, w_t, c: _Candidate, probes: torch.Tensor, probe_episodes: int,
                      episodes: int, seed: int, stale) -> tuple[_Candidate, float, float] | None:
    """The quick selection's winner ``c`` at ``probes`` (its offsets fixed, ``probe_episodes`` episodes): (the
    winner as a candidate to select at the parabola's vertex, the vertex, J there on the selection's
    episodes), or None where the vertex is the winner's own threshold."""
    probe = _Candidate(c.expert, c.start, c.tables.expand(len(probes), *c.tables.shape[1:]), fit_table=False,
                       nets=c.nets)
    _probe(pair, s, lam_t, w_t, [probe], probes, probe_episodes, seed + 3, stale)
    moved_at = float(vertex(probe.J.double(), probes.double()))
    if moved_at == 0.0:
        return None
    again = _Candidate(c.expert, c.start, c.tables, fit_table=False, nets=c.nets)
    _, J = _run(pair, s, lam_t, w_t, [again], torch.tensor([[moved_at]]), episodes, seed + 2, stale)
    return again, moved_at, float(J[0, 0])


def better_of(quick: Pair, full: Pair, lam: float, *, episodes: int = SELECT_EPISODES,
              seed: int = REFINE_SEED + COMPARE_OFFSET) -> Pair:
    """The better, on ``episodes`` common episodes, of a quick refinement's answer (:func:`quick_refined_at`)
    and a full one's (:func:`refined_at`) at the same setting: the full refinement's selection does not
    see the quick one's answer. The winner's ``meta['refined']`` has mode ``full`` and both J (``compared``)."""
    s = quick.scenario
    draws = draw(s, episodes, EVAL_HORIZON, seed)
    J = [measure(s, p.scheduler, p.estimator, draws=draws)[0].summary(lam)["cost_mean"] for p in (quick, full)]
    compared = {"J_quick": J[0], "J_full": J[1], "episodes": episodes, "seed": seed}
    if J[0] < J[1]:
        quick.meta["refined"] = {**quick.meta["refined"], "mode": "full", "full": full.meta["refined"], "compared": compared}
        return quick
    full.meta["refined"]["compared"] = compared
    return full


def settled_at(pair: ConditionedPair, lam: float, weights, *, name: str | None = None,
               stale: Callable[[], bool] | None = None) -> Pair | None:
    """What the dashboard ends on at a setting once it holds still: the quick refinement
    (:func:`quick_refined_at`), then the full one (:func:`refined_at`), and where the quick one beat the
    plain binding, the better of the two (:func:`better_of`). About 6 s; None once ``stale()`` says so."""
    quick = quick_refined_at(pair, lam, weights, name=name, stale=stale)
    full = None if quick is None else refined_at(pair, lam, weights, name=name, stale=stale)
    if full is None:
        return None
    return better_of(quick, full, lam) if quick.meta["refined"]["kept"] == "refined" else full


# ------------------------------------------------------------------------------------ calibration
def threshold_shift(pair: ConditionedPair, lam: float, weights, *, episodes: int = CALIBRATE_EPISODES,
                    seed: int = CALIBRATE_SEED) -> float:
    """The log-tau shift that makes the plain binding at one setting best: the plain binding at every
    threshold probe (PROBES, nothing else moved) on common episodes, the vertex of the parabola
    through the best probe and its neighbours (refining's *threshold* candidate, in one rollout)."""
    w = [float(v) for v in weights]
    s = pair.scenario_at(lam, w)
    lam_t, w_t = torch.tensor([float(lam)], dtype=torch.float64), torch.tensor([w], dtype=torch.float64)
    shifts = torch.tensor(PROBES, dtype=torch.float32)
    moved, _ = _candidates(pair, lam_t, w_t, len(shifts))
    _, J = _run(pair, s, lam_t, w_t, [moved], shifts[None], episodes, seed, lambda: False)
    return float(vertex(J[0].double(), shifts.double()))


def calibrate_threshold(pair: ConditionedPair, lams, weights, *, episodes: int = CALIBRATE_EPISODES,
                        seed: int = CALIBRATE_SEED, progress: Callable[[int, int], None] | None = None) -> dict:
    """Move the threshold head of ``pair`` by the median of :func:`threshold_shift` over the settings
    (``lams[i]``, ``weights[i]``: a conditioned run's validation settings) and return the record (also
    ``pair.meta['threshold_calibration']``).

    Why: the head's threshold can be off by one amount over the whole box. On the shipped
    pendulum-2mode pair every one of its 31 validation settings wanted a lower threshold (log tau
    -0.08 to -0.32), and the same shift helped at the held-out settings. The shift is added to the
    bias of the head's log-tau outputs (every expert's), so a bound pair, refining and further training
    all see it, and the checkpoint's format does not change."""
    lams, weights = [float(v) for v in lams], [[float(v) for v in w] for w in weights]
    found = []
    for i, (lam, w) in enumerate(zip(lams, weights)):
        found.append(threshold_shift(pair, lam, w, episodes=episodes, seed=seed))
        if progress is not None:
            progress(i + 1, len(lams))
    shift = float(torch.tensor(found).median()) if found else 0.0
    with torch.no_grad():
        pair.quad_head.linears[-1].bias[0::2] += shift  # (S, 2) outputs: log tau, b per expert
    before = (getattr(pair, "meta", {}).get("threshold_calibration") or {}).get("shift", 0.0)
    record = {"shift": before + shift, "step": shift, "shifts": found, "settings": {"lam": lams, "weights": weights},
              "episodes": episodes, "seed": seed}
    pair.meta = {**getattr(pair, "meta", {}), "threshold_calibration": record}
    return record
