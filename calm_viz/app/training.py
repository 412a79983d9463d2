"""A training run inside the dashboard session: progress at a bounded rate, every result kept.

:func:`run_training` trains on the current settings, warm-started from the current pair when it is for
the same system, reports progress to the view at most ``PROGRESS_HZ`` times a second, and files the
result in the session's run library (finished, stopped or failed, with its iterations and validation
J). A Train press makes the new pair current; an auto-train run (from the nearest pair) replaces the
nearest pair only if its validation J is lower than the nearest pair's on the same validation episodes
(the first validation of the run, before any update).

:func:`run_conditioned_training` (the ``conditioned`` budget) trains one conditioned pair
(:mod:`calm_viz.train_conditioned`) for every setting in a box around the current one
(:func:`conditioned_box`: lambda from 0.1x to 10x, any weights) with a small configuration
(:data:`CONDITIONED_CONFIG`, :data:`CONDITIONED_TRAIN`: a few minutes on two cores). The run is kept
like any other and answers every setting in its box from then on.
"""

from __future__ import annotations

import math
import time
from typing import TYPE_CHECKING

from ..scenarios import Scenario
from .evaluation import Progress
from .worker import Task
from .runs import SOURCE_TRAINED, Current

if TYPE_CHECKING:  # the session runs training; training only reports to it
    from .session import Session

PROGRESS_HZ = 4.0
"""Training progress reaches the view at most this often."""
CONDITIONED_BUDGET = "conditioned"
"""The Train budget that trains a conditioned pair for the box around the settings."""
CONDITIONED_LAM_RANGE = 10.0
"""A conditioned run's box: lambda from 1/CONDITIONED_LAM_RANGE to CONDITIONED_LAM_RANGE x the settings'."""
CONDITIONED_CONFIG = dict(refine_rounds=20, val_settings=8, head_hidden=32, refit_rounds=5, refit_settings=32,
                          gate_rounds=4, gate_settings=64, gate_hidden=64, gate_layers=2, gate_steps=2000,
                          table_settings=0)
"""The closed-form stages of a dashboard conditioned run (:class:`~calm_viz.train_conditioned.ConditionedConfig`
fields; ``anchor_steps`` follows the number of modes: :data:`CONDITIONED_ANCHOR_STEPS`). Its gate's fit sees
about 300 settings, too few for the shipped pairs' 128 x 3 gate: 64 x 2, 2000 steps. No table refit: its
1200 settings' polish takes longer than the whole run (refining at the setting, about 6 s, does that
work where the user looks)."""
CONDITIONED_ANCHOR_STEPS = {1: 1, 2: 6, 3: 4, 4: 3}
"""Simplex lattice steps per number of modes (7, 15, 20 anchors); 2 beyond four modes."""
CONDITIONED_TRAIN = dict(outer_iters=1, ppo_iters=4, est_iters=6, n_envs=64, est_batch=64, hidden=32,
                         lr=3e-4, est_lr=3e-4)
"""The CALM stage of a dashboard conditioned run (:class:`~calm_viz.config.TrainConfig` fields over the
``tiny`` budget), at the learning rates of the shipped conditioned pairs."""


def _train_backend():
    from .. import train
    return train.train, train.get_budget


def _callback(session: Session, auto: bool):
    last_sent = [0.0]

    def callback(report: dict) -> None:
        session.history.append(dict(report))
        now = time.monotonic()
        if report.get("phase") in ("start", "done") or now - last_sent[0] >= 1.0 / PROGRESS_HZ:
            last_sent[0] = now
            session.view.show_progress(Progress.of(report, auto=auto), list(session.history))
    return callback


def _outcome(session: Session, run, result, auto: bool, start_J: float | None, superseded: bool) -> tuple[str, str]:
    """Make the run current if it should be; (level, message)."""
    trained_for = f" (pair trained for {run.scenario.summary()})"
    if result.status == "failed":
        return "error", (result.message or "training failed; kept the last good pair") + f" — listed as run #{run.id}"
    if auto:
        if run.J is not None and start_J is not None and run.J < start_J:
            session.current = Current(run.pair, SOURCE_TRAINED, f"run #{run.id}")
            return "info", f"auto-train: run #{run.id} beats the nearest pair on validation ({run.J:.4g} < {start_J:.4g}); using it"
        run.adopted = False
        return "info", f"auto-train: run #{run.id} did not beat the nearest pair on validation; kept the nearest pair"
    session.current = Current(run.pair, SOURCE_TRAINED, f"run #{run.id}")
    if result.status == "stopped":
        why = "settings changed" if superseded else "stopped"
        return "warning", f"training {why}: {result.message or 'kept the best pair so far'} — run #{run.id}{trained_for}"
    return "info", f"training finished: {result.message or 'pair ready'} — run #{run.id}{trained_for}"


def run_training(session: Session, task: Task, scenario: Scenario, budget: str, *, auto: bool = False) -> None:
    """Train on ``scenario`` with ``budget``; see the module docstring."""
    if session._train_fn is None or session._get_budget is None:
        train_fn, get_budget = _train_backend()
        session._train_fn, session._get_budget = session._train_fn or train_fn, session._get_budget or get_budget
    try:
        config = session._get_budget(budget)
    except ValueError as exc:
        session.view.show_message(str(exc), "warning")
        return
    cur = session.current
    init = cur.pair if cur.pair is not None and cur.pair.scenario.system_name == scenario.system_name else None
    seed = task.request.settings.seed
    session.history = []
    session.view.show_status(session.status(scenario, None, state="training"))
    start = f"warm-started from {cur.name or cur.source}" if init is not None else "from scratch"
    what = "auto-train from the nearest pair" if auto else "training"
    session.view.show_message(f"{what} on {scenario.summary()} ({config.budget} budget, {start})", "info")
    result = session._train_fn(scenario, config, seed=seed, init=init, callback=_callback(session, auto), stop=task.cancel)
    if task.cancelled_at is not None:
        session.stop_latency_s = time.perf_counter() - task.cancelled_at
    if result.history:
        session.history = list(result.history)
    last = session.history[-1] if session.history else {"phase": "done", "fraction": 1.0}
    session.view.show_progress(Progress.of(dict(last, phase="done"), result.status, auto), list(session.history))
    start_J = next((h.get("J") for h in session.history if h.get("J") is not None), None)
    J = (result.pair.meta or {}).get("validation_J") if result.pair is not None else None
    J = J if J is not None and math.isfinite(J) else min((h["J"] for h in session.history if h.get("J") is not None),
                                                        default=None)
    superseded = task.superseded()
    if result.pair is not None:
        run = session.runs.add(result.pair, scenario, budget=config.budget, seed=seed,
                               done=int(last.get("done_iterations", 0)), total=int(last.get("total_iterations", 0)),
                               status=result.status, J=J, auto=auto, history=session.history)
        session.view.show_runs(session.runs.all())
        level, text = _outcome(session, run, result, auto, start_J, superseded)
    else:
        level, text = "error", result.message or "training failed; kept the last good pair"
    session.view.show_message(text, level)
    session.view.show_status(session.status(scenario, None))  # Train enabled at once; the J_500 follows
    if not superseded:
        session._evaluate(task, scenario, allow_cancel=False)


# -------------------------------------------------------------------------------- conditioned runs
class _Cancelled(Exception):
    """Stop pressed during the anchors stage (the trainer checks its stop event only later)."""


def conditioned_box(scenario: Scenario):
    """The box of a dashboard conditioned run: lambda from 0.1x to 10x the settings' (at least
    :data:`calm_viz.conditioned.BOX_LAM_MIN`, and two decades wide at lambda 0), any weights."""
    from ..conditioned import BOX_LAM_MIN, Box
    lo = max(scenario.lam / CONDITIONED_LAM_RANGE, BOX_LAM_MIN)
    return Box.full((lo, max(scenario.lam * CONDITIONED_LAM_RANGE, lo * CONDITIONED_LAM_RANGE ** 2)),
                    scenario.noise.n_modes)


def _train_conditioned(scenario: Scenario, box, *, seed: int, callback, stop):
    """A :class:`~calm_viz.train_conditioned.ConditionedTrainer` run with the dashboard's configuration;
    its total number of reports (for the progress bar) is ``total_reports``."""
    from ..train import get_budget
    from ..train_conditioned import ConditionedConfig, ConditionedTrainer, simplex_lattice

    steps = CONDITIONED_ANCHOR_STEPS.get(box.modes, 2)
    cconfig = ConditionedConfig(anchor_steps=steps, **CONDITIONED_CONFIG)
    config = get_budget("tiny", **CONDITIONED_TRAIN)
    total = len(simplex_lattice(box, steps)) + 1 + cconfig.refine_rounds + config.outer_iters * (
        config.ppo_iters + config.est_iters) + cconfig.refit_rounds + (cconfig.val_settings if cconfig.calibrate_episodes > 0 else 0) + cconfig.gate_rounds
    trainer = ConditionedTrainer(scenario, box, cconfig, config, seed=seed)
    return trainer.run(callback=lambda report: callback(report, total), stop=stop)


def _conditioned_callback(session: Session, stop):
    """Conditioned reports (phase, iteration of its stage) as the progress bar's overall iterations."""
    done, t0 = [0], time.monotonic()
    forward = _callback(session, False)

    def callback(report: dict, total: int) -> None:
        if stop.is_set() and report.get("phase") == "anchors":
            raise _Cancelled()
        if report.get("phase") not in ("start", "done"):
            done[0] += 1
        elapsed = time.monotonic() - t0
        eta = elapsed / done[0] * (total - done[0]) if done[0] else None
        forward({"phase": report.get("phase"), "outer": report.get("outer", 0), "done_iterations": done[0],
                 "total_iterations": total, "fraction": done[0] / total, "eta_s": eta,
                 "J": report.get("score"), "transmission_rate": report.get("transmission_rate")})
    return callback


def stoppable(train, scenario: Scenario, box, *, seed: int, callback, stop):
    """``train(scenario, box, seed=, callback=, stop=)`` (a conditioned run) as the dashboard runs it: a
    Stop ends it within a step anywhere (:func:`calm_viz.rollout.interruptible`; the dashboard keeps no
    pair from before its first validation, so nothing is lost). None where it ended before returning."""
    from .. import train as train_module
    from ..rollout import Interrupted, interruptible
    try:
        with interruptible(stop.is_set if train_module.STOP_WITHIN_STEP else None):
            return train(scenario, box, seed=seed, callback=callback, stop=stop)
    except (_Cancelled, Interrupted):
        return None


def run_conditioned_training(session: Session, task: Task, scenario: Scenario) -> None:
    """Train a conditioned pair for :func:`conditioned_box` of ``scenario``; see the module docstring."""
    box = conditioned_box(scenario)
    seed = task.request.settings.seed
    session.history = []
    session.view.show_status(session.status(scenario, None, state="training"))
    session.view.show_message(f"training a conditioned pair on {scenario.system_name} for {box.describe()} "
                              "(closed form first, then CALM; a few minutes)", "info")
    result = stoppable(session.conditioned_fn or _train_conditioned, scenario, box, seed=seed,
                       callback=_conditioned_callback(session, task.cancel), stop=task.cancel)
    if task.cancelled_at is not None:
        session.stop_latency_s = time.perf_counter() - task.cancelled_at
    last = session.history[-1] if session.history else {"done_iterations": 0, "total_iterations": 0}
    state = "stopped" if result is None else result.status
    session.view.show_progress(Progress.of(dict(last, phase="done"), state), list(session.history))
    superseded = task.superseded()
    if result is not None and result.pair.meta.get("validation_score") is not None:  # validated at least once
        score = result.pair.meta["validation_score"]
        run = session.runs.add(result.pair.at_scenario(scenario), scenario, budget=CONDITIONED_BUDGET, seed=seed,
                               done=int(last.get("done_iterations", 0)), total=int(last.get("total_iterations", 0)),
                               status=result.status, J=score, conditioned=result.pair, history=session.history)
        session.view.show_runs(session.runs.all())
        session.current = Current()  # chosen anew: the run covers its box
        level = {"finished": "info", "stopped": "warning"}.get(result.status, "error")
        uses = "" if result.status == "failed" else f"; it answers every setting in {box.describe()}"
        session.view.show_message(f"conditioned run #{run.id} {result.status}{': ' + result.message if result.message else ''}"
                                  f" (validation J {score:.4g} x offset + threshold's){uses}", level)
    else:
        why = "stopped before its closed-form stage ended" if result is None or result.status == "stopped" else \
            (result.message or "failed")
        session.view.show_message(f"conditioned training {why}; no pair kept", "warning")
    if not superseded:
        session._select_pair(scenario)
        session._evaluate(task, scenario, allow_cancel=False)
    else:
        session.view.show_status(session.status(scenario, None))
