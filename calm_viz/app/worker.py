"""The dashboard's job thread: one background thread serving the latest request.

:class:`Worker` runs one request at a time. It holds at most one pending request: posting a new one
replaces the pending one (latest value wins, no pile-up) and asks the running task to end early (its
``cancel`` event is set). A *light* request (another episode, other landscape coordinates) neither
interrupts the running task nor replaces a pending heavy one. :meth:`Worker.stop` ends the running
task only. The worker knows nothing of what a request means: a handler runs it.

Requests are typed: :class:`Evaluate`, :class:`Load`, :class:`Train`, :class:`Select` (a run of this
session), :class:`Episode` and :class:`Landscape` (the light ones), each with the settings the
controls held when it was posted.
"""

from __future__ import annotations

import threading
import time
import traceback
from collections import deque
from dataclasses import dataclass, field, replace
from typing import Any, Callable, ClassVar


IDLE_DELAY_S = 0.5
"""The job thread runs its ``on_idle`` (the dashboard: :func:`calm_viz.caches.trim_heap`) this long
after its last request, if no newer one came."""
HANDLED_KEPT = 1000
"""Kinds of requests kept in :attr:`Worker.handled` (the newest)."""


@dataclass(frozen=True)
class Request:
    """What the controls said when a request was posted; the subclasses say what to do with it."""

    settings: Any
    """:class:`calm_viz.app.settings.Settings`."""
    posted_at: float = field(default_factory=time.perf_counter, kw_only=True)
    light: ClassVar[bool] = False
    """Redraws one view and never interrupts training or an evaluation."""

    @property
    def kind(self) -> str:
        """The request's name in messages: ``evaluate``, ``train``, ..."""
        return type(self).__name__.lower()

    def timings(self, started: float, computed: float, sent: float) -> dict:
        """Where the time went from posting to ``sent`` (``time.perf_counter`` readings): in the queue
        until ``started``, computing until ``computed``, then sending."""
        return {"queued_s": started - self.posted_at, "compute_s": computed - started, "send_s": sent - computed,
                "total_s": sent - self.posted_at, "posted_at": self.posted_at, "sent_at": sent}


class Evaluate(Request):
    """Show the pair for the settings and evaluate it (quick stage, then full stage)."""


class Jump(Evaluate):
    """An :class:`Evaluate` from an input that lands on its settings at once (a typed lambda, Flip, a new
    scenario), not a slider that may still be moving: what follows the quick stage (a refinement, the full
    stage) starts without waiting for more input."""

    @property
    def kind(self) -> str:
        return "evaluate"


class Load(Request):
    """Load the pretrained pair trained for the settings."""


class Train(Request):
    """Train on the settings, warm-started from the current pair."""


@dataclass(frozen=True)
class Select(Request):
    """Show run ``run_id`` of this session."""

    run_id: int


class Episode(Request):
    """Show the next episode of the current evaluation."""

    light = True


class Landscape(Request):
    """Redraw the landscape on other coordinates or another slice."""

    light = True


class Task:
    """What a running request may ask of the worker."""

    def __init__(self, worker: "Worker", request: Request):
        self.worker, self.request = worker, request
        self.cancel = threading.Event()
        self.cancelled_at: float | None = None
        """When :meth:`Worker.stop` asked this task to end."""

    def superseded(self) -> bool:
        """A newer request is waiting."""
        return self.worker.has_pending()

    def stale(self) -> bool:
        """Asked to end (a newer request was posted, or Stop) or a newer request is waiting."""
        return self.cancel.is_set() or self.superseded()

    def settle(self, delay: float) -> bool:
        """Wait up to ``delay`` seconds (not at all if ``delay <= 0``) for a newer request or Stop:
        True if none came and none waits (the task is still wanted), else False, as soon as one comes."""
        return not (delay > 0 and self.cancel.wait(delay)) and not self.stale()


class Worker:
    """One background thread serving the latest request; see the module docstring. ``on_idle`` runs
    on the thread once it has been idle for IDLE_DELAY_S after a request (a request that comes first
    is served at once)."""

    def __init__(self, handler: Callable[[Task], None], *, on_error: Callable[[Request, BaseException], None] | None = None,
                 on_idle: Callable[[], None] | None = None, name: str = "calm-viz-worker"):
        self._handler, self._on_error, self._on_idle = handler, on_error, on_idle
        self.idle_done = False
        """``on_idle`` has run since the latest request ended."""
        self._cond = threading.Condition()
        self._pending: Request | None = None
        self._pending_interrupts = False
        self._task: Task | None = None
        self._closed = False
        self.handled: deque[str] = deque(maxlen=HANDLED_KEPT)
        """Kinds of the latest requests run, in order (for tests and the benchmark)."""
        self._thread = threading.Thread(target=self._run, name=name, daemon=True)
        self._thread.start()

    def post(self, request: Request) -> None:
        """Queue ``request`` in place of any pending one and ask the running task to end.

        A light request (:class:`Episode`, :class:`Landscape`) neither
        interrupts the running task nor replaces a pending heavy one (which redraws those views
        anyway); it only passes its settings on to it.
        """
        with self._cond:
            if self._closed:
                return
            pending = self._pending
            light = request.light
            if light and pending is not None and not pending.light:
                request = replace(pending, settings=request.settings)
                light = False
            self._pending = request
            self._pending_interrupts = not light
            if not light and self._task is not None:
                self._task.cancel.set()
            self._cond.notify_all()

    def stop(self) -> bool:
        """End the running task early (training keeps its best pair); True if one was running."""
        with self._cond:
            if isinstance(self._pending, Train):
                self._pending = None
            if self._task is None:
                return False
            self._task.cancel.set()
            self._task.cancelled_at = time.perf_counter()
            return True

    def has_pending(self) -> bool:
        """A request that interrupts the running one is waiting."""
        with self._cond:
            return self._pending is not None and self._pending_interrupts

    @property
    def running(self) -> str | None:
        """The kind of the running request, or None."""
        with self._cond:
            return None if self._task is None else self._task.request.kind

    def wait_idle(self, timeout: float = 30.0) -> bool:
        """Block until nothing runs or waits; False on timeout."""
        deadline = time.monotonic() + timeout
        with self._cond:
            while self._task is not None or self._pending is not None:
                left = deadline - time.monotonic()
                if left <= 0:
                    return False
                self._cond.wait(left)
        return True

    def close(self, timeout: float = 5.0) -> None:
        with self._cond:
            self._closed = True
            self._pending = None
            if self._task is not None:
                self._task.cancel.set()
            self._cond.notify_all()
        self._thread.join(timeout)

    def _run(self) -> None:
        idle_due = None  # when on_idle runs, if no request comes first
        while True:
            with self._cond:
                while self._pending is None and not self._closed:
                    left = None if idle_due is None else idle_due - time.monotonic()
                    if left is not None and left <= 0:
                        break
                    self._cond.wait(left)
                if self._closed:
                    return
                task = None
                if self._pending is not None:
                    task = self._task = Task(self, self._pending)
                    self._pending = None
            if task is None:
                idle_due = None
                self._on_idle()
                with self._cond:
                    self.idle_done = self._pending is None
                    self._cond.notify_all()
                continue
            self._serve(task)
            idle_due = None if self._on_idle is None else time.monotonic() + IDLE_DELAY_S

    def _serve(self, task: Task) -> None:
        try:
            self._handler(task)
        except Exception as exc:  # noqa: BLE001 - a failed request must not kill the worker
            if self._on_error is not None:
                self._on_error(task.request, exc)
            else:
                traceback.print_exc()
        finally:
            with self._cond:
                self.handled.append(task.request.kind)
                self._task = None
                self.idle_done = False
                self._cond.notify_all()
