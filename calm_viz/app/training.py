"""A training run inside the dashboard session: progress at a bounded rate, every result kept.

:func:`run_training` trains on the current settings, warm-started from the current pair when it is for
the same system, reports progress to the view at most ``PROGRESS_HZ`` times a second, and files the
result in the session's run library (finished, stopped or failed, with its iterations and validation
J). A Train press makes the new pair current; an auto-train run (from the nearest pair) replaces the
nearest pair only if its validation J is lower than the nearest pair's on the same validation episodes
(the first validation of the run, before any update).
"""

from __future__ import annotations

import math
import time
from typing import TYPE_CHECKING

from ..scenarios import Scenario
from .evaluation import Progress
from .worker import Task
from .runs import SOURCE_TRAINED, Current, describe

if TYPE_CHECKING:  # the session runs training; training only reports to it
    from .session import Session

PROGRESS_HZ = 4.0
"""Training progress reaches the view at most this often."""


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
    trained_for = f" (pair trained for {describe(run.scenario)})"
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
    if session._train_fn is None:
        session._train_fn, session._get_budget = _train_backend()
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
    session.view.show_message(f"{what} on {describe(scenario)} ({config.budget} budget, {start})", "info")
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
                               status=result.status, J=J, auto=auto)
        session.view.show_runs(session.runs.all())
        level, text = _outcome(session, run, result, auto, start_J, superseded)
    else:
        level, text = "error", result.message or "training failed; kept the last good pair"
    session.view.show_message(text, level)
    if not superseded:
        session._evaluate(task, scenario, allow_cancel=False)
    else:
        session.view.show_status(session.status(scenario, None))
