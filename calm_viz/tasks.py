"""Many independent tasks run on a process pool or on Ray, resumable through a JSON-lines table.

:func:`run_tasks` runs ``fn(payload)`` for each task not already finished in the table, on a backend
(``local``: a spawn-context process pool, no extra dependency; ``ray``: the ``[ray]`` extra, a local
instance or a cluster), and appends one row per task as it ends (fsynced, so Ctrl-C or a killed
process keeps every finished row; :func:`read_rows` ignores a line cut short). Ctrl-C and SIGTERM stop
it the same way whenever they come (:class:`calm_viz.signals.StopOnSignals`). A failed task never
stops the others; a worker that dies is retried (see :func:`run_tasks`). ``calm-viz sweep``
(:mod:`calm_viz.sweep`) and ``calm-viz train --all`` (:func:`calm_viz.pretrained.rebuild_all`) are
both run by it.

This module imports neither torch nor the extras at import time.
"""

from __future__ import annotations

import concurrent.futures as cf
import concurrent.futures.process  # noqa: F401  (cf.process: LockedWakeup subclasses its wakeup pipe)
import errno
import json
import os
import socket
import stat
import threading
import time
import traceback
import warnings
from dataclasses import dataclass, field
from datetime import datetime, timezone
from pathlib import Path
from typing import Any, Callable

from .signals import StopOnSignals

BACKENDS = ("local", "ray")


def _call(fn: Callable[[Any], dict], payload) -> dict:
    """Run one task in a worker; an exception becomes a ``failed`` result (never raised)."""
    t0 = time.perf_counter()
    try:
        out = fn(payload)
        status, extra = "finished", dict(out or {})
    except Exception as exc:  # noqa: BLE001 - a failed run is recorded, the others go on
        status = "failed"
        extra = {"error": f"{type(exc).__name__}: {exc}", "traceback": traceback.format_exc(limit=20)}
    return {"status": status, **extra, "wall_s": round(time.perf_counter() - t0, 3),
            "finished_at": datetime.now(timezone.utc).isoformat(timespec="seconds"),
            "worker": f"{socket.gethostname()}:{os.getpid()}"}


PARENT_POLL_S = 0.5
"""A local worker checks this often that the process that started it is still alive."""


def _worker_init() -> None:
    """A worker's first act: Ctrl-C is the parent's to handle (it ends the workers). The worker was
    born with SIGINT blocked (:meth:`LocalBackend.submit`), so one sent while it started waits, and is
    discarded here. Then it watches its parent and ends itself once the parent is gone (a SIGKILLed
    sweep must not leave a worker training for minutes)."""
    import signal

    signal.signal(signal.SIGINT, signal.SIG_IGN)
    signal.pthread_sigmask(signal.SIG_UNBLOCK, {signal.SIGINT})
    parent = os.getppid()

    def watch() -> None:
        while os.getppid() == parent:
            time.sleep(PARENT_POLL_S)
        os._exit(1)
    threading.Thread(target=watch, name="calm-viz-parent-watch", daemon=True).start()


class LockedWakeup(cf.process._ThreadWakeup):
    """concurrent.futures' wakeup pipe of a process pool, its ``wakeup`` and ``close`` under one lock.

    In Python 3.11 the interpreter's exit (``concurrent.futures.process._python_exit``) writes to
    every pool's wakeup pipe without a lock, while the pool's manager thread may be closing it: after
    a Ctrl-C or SIGTERM that race printed an ignored ``OSError: Bad file descriptor`` traceback (twice
    in CI, SIGTERM while a worker was starting, once after the manager thread was already joined).
    Later versions take a lock of their own (``_lock``) in both; this one is separate and taken first
    in both methods, so the two nest in one order and cannot deadlock each other."""

    def __init__(self):
        super().__init__()
        self._calm_lock = threading.Lock()

    def close(self):
        with self._calm_lock:
            super().close()

    def wakeup(self):
        with self._calm_lock:
            super().wakeup()


class LocalBackend:
    """A process pool (spawn context: a clean interpreter per worker, no inherited torch state)."""

    name = "local"

    def __init__(self, jobs: int):
        self.jobs = jobs
        self.pool = self._new_pool()
        self.started: set = set()  # futures seen running: the suspects when a worker dies

    def _new_pool(self):
        import multiprocessing as mp

        cf.process._ThreadWakeup = LockedWakeup  # the pool's __init__ looks the class up in its module
        return cf.ProcessPoolExecutor(max_workers=self.jobs, mp_context=mp.get_context("spawn"),
                                      initializer=_worker_init)

    def submit(self, fn, payload):
        """Submit (a worker may start here: with SIGINT blocked, which it inherits, so that a Ctrl-C to
        the process group cannot kill it, with a traceback, before it ignores SIGINT)."""
        import signal

        mask = signal.pthread_sigmask(signal.SIG_BLOCK, {signal.SIGINT})
        try:
            return self.pool.submit(_call, fn, payload)
        except cf.process.BrokenProcessPool:  # a worker died earlier: start a new pool
            self.pool.shutdown(wait=False, cancel_futures=True)
            self.pool = self._new_pool()
            return self.pool.submit(_call, fn, payload)
        finally:
            signal.pthread_sigmask(signal.SIG_SETMASK, mask)

    def wait(self, handles, timeout: float):
        done, _ = cf.wait(handles, timeout=timeout, return_when=cf.FIRST_COMPLETED)
        self.started.update(h for h in handles if h.running())
        return done

    def result(self, handle) -> dict:
        suspect = handle in self.started
        self.started.discard(handle)
        try:
            return handle.result()
        except cf.process.BrokenProcessPool as exc:  # a worker process died (killed, out of memory, crashed)
            return {"status": "failed", "error": f"worker died: {exc}", "worker_died": "suspect" if suspect else "queued"}
        except Exception as exc:  # noqa: BLE001
            return {"status": "failed", "error": f"{type(exc).__name__}: {exc}"}

    def shutdown(self, cancel: bool = False) -> None:
        if cancel:
            procs = list(getattr(self.pool, "_processes", {}).values())
            self.pool.shutdown(wait=False, cancel_futures=True)
            for p in procs:
                if p.is_alive():
                    p.terminate()
            for p in procs:
                p.join(timeout=5)
            # and the pool's manager thread (bounded: the interpreter's exit joins it without a bound).
            # Its close of the wakeup pipe racing the exit's write is what LockedWakeup serialises; this
            # join alone made that race rarer, not impossible
            manager = getattr(self.pool, "_executor_manager_thread", None)
            if manager is not None:
                manager.join(timeout=5)
        else:
            self.pool.shutdown(wait=True)


class RayBackend:
    """Ray tasks (one CPU each): a local instance with ``jobs`` CPUs, or the cluster at ``address``."""

    name = "ray"

    def __init__(self, jobs: int, address: str | None = None):
        try:
            import ray
        except ModuleNotFoundError:
            raise ValueError("the ray backend needs the [ray] extra: pip install 'calm_viz[ray]'") from None
        self.ray = ray
        self.started = False
        if not ray.is_initialized():
            kw = {"num_cpus": jobs} if address is None else {"address": address}
            ray.init(include_dashboard=False, log_to_driver=False, configure_logging=False, **kw)
            self.started = True
        self.remote = ray.remote(num_cpus=1, max_retries=0)(_call)

    def submit(self, fn, payload):
        return self.remote.remote(fn, payload)

    def wait(self, handles, timeout: float):
        done, _ = self.ray.wait(list(handles), num_returns=1, timeout=timeout)
        return done

    def result(self, handle) -> dict:
        try:
            return self.ray.get(handle)
        except Exception as exc:  # noqa: BLE001 - the worker died or the task was lost
            return {"status": "failed", "error": f"ray task failed: {type(exc).__name__}: {exc}"}

    def shutdown(self, cancel: bool = False, handles=()) -> None:
        if cancel:
            for h in handles:
                self.ray.cancel(h, force=True)
        if self.started:
            self.ray.shutdown()


def make_backend(backend: str, jobs: int, address: str | None = None):
    if backend == "local":
        if address is not None:
            raise ValueError("--address is for the ray backend")
        return LocalBackend(jobs)
    if backend == "ray":
        return RayBackend(jobs, address)
    raise ValueError(f"unknown backend {backend!r}; valid: {', '.join(BACKENDS)}")


@dataclass
class Summary:
    """What a call of :func:`run_tasks` did."""

    finished: list = field(default_factory=list)
    failed: list = field(default_factory=list)
    skipped: list = field(default_factory=list)
    """Names of the tasks already finished in the results table."""
    interrupted: bool = False
    seconds: float = 0.0

    @property
    def exit_code(self) -> int:
        return 130 if self.interrupted else (1 if self.failed else 0)


def open_regular(path: Path, flags: int, mode: str):
    """``path`` opened without following a symbolic link (``O_NOFOLLOW``, never truncated), as a file
    object in ``mode``; ValueError if it is a symbolic link or not a regular file."""
    try:
        fd = os.open(path, flags | os.O_NOFOLLOW | getattr(os, "O_CLOEXEC", 0), 0o644)
    except OSError as exc:
        if exc.errno == errno.ELOOP:
            raise ValueError(f"{str(path)!r} is a symbolic link; a sweep directory's files are never followed") from None
        raise
    if not stat.S_ISREG(os.fstat(fd).st_mode):
        os.close(fd)
        raise ValueError(f"{str(path)!r} is not a regular file")
    return os.fdopen(fd, mode, **({} if "b" in mode else {"encoding": "utf-8"}))


def _append(path: Path, row: dict) -> None:
    with open_regular(path, os.O_WRONLY | os.O_APPEND | os.O_CREAT, "a") as f:
        f.write(json.dumps(row, default=str) + "\n")
        f.flush()
        os.fsync(f.fileno())


def _lock(directory: Path):
    import fcntl

    f = open_regular(directory / ".lock", os.O_RDWR | os.O_CREAT, "r+")
    try:
        fcntl.flock(f, fcntl.LOCK_EX | fcntl.LOCK_NB)
    except OSError:
        f.close()
        raise ValueError(f"another sweep is writing to {str(directory)!r}") from None
    return f


class _TaskLoop:
    """The submit loop of one :func:`run_tasks` call: the handles in flight, the retries of runs whose
    worker died, and what each finished handle becomes (a row appended to ``results``, a summary entry,
    a progress-bar update)."""

    def __init__(self, fn: Callable[[Any], dict], pool, todo: list[tuple[str, Any, dict]], results: Path,
                 summary: Summary, bar, *, desc: str, postfix: Callable[[dict], str] | None,
                 on_result: Callable[[dict], dict] | None, stop):
        self.fn, self.pool, self.todo, self.results, self.summary, self.bar = fn, pool, todo, results, summary, bar
        self.desc, self.postfix, self.on_result = desc, postfix, on_result
        self.stop = stop
        """An event: set (by a signal), the loop ends at its next turn, every ended run recorded."""
        self.handles: dict = {}
        """Each submitted handle: (name, row)."""
        self.payloads = {name: payload for name, payload, _ in todo}
        self.tries = dict.fromkeys(self.payloads, 1)
        self.alone: list = []
        """Runs that were running when a worker died: retried one at a time."""
        self.solo: set = set()
        """Runs submitted alone: a worker that dies now is theirs."""

    def _submit(self, name: str, row: dict) -> None:
        self.handles[self.pool.submit(self.fn, self.payloads[name])] = (name, row)

    def run(self) -> None:
        """Submit every task, then record each one as it ends, until all have or ``stop`` is set."""
        for name, _, row in self.todo:  # one submit path for every backend
            if self.stop.is_set():
                return
            self._submit(name, row)
        while (self.handles or self.alone) and not self.stop.is_set():
            if self.alone and not self.handles:
                name, row = self.alone.pop(0)
                self.solo.add(name)
                self._submit(name, row)
            for h in self.pool.wait(list(self.handles), timeout=0.5):
                self.finish(h)

    def finish(self, handle) -> None:
        """One handle has ended: retry its run if its worker died (see :func:`run_tasks`), else record it."""
        name, row = self.handles.pop(handle)
        out = self.pool.result(handle)
        if self._retried(name, row, out.pop("worker_died", None)):
            return
        record = self._record(name, row, out)
        _append(self.results, record)
        (self.summary.finished if record["status"] == "finished" else self.summary.failed).append(record)
        if record["status"] == "failed":
            self.bar.write(f"{self.desc}: {name} failed: {record.get('error')}")
        elif self.postfix is not None:
            self.bar.set_postfix_str(self.postfix(record), refresh=False)
        self.bar.update()

    def _retried(self, name: str, row: dict, died: str | None) -> bool:
        """A run whose worker died ("suspect": it was running; "queued": it was not) is tried again,
        three times in all: a queued one at once (its second try), a suspect one (or a third try) alone.
        A run that was alone when its worker died is not retried."""
        if not died or name in self.solo or self.tries[name] >= 3:
            return False
        self.tries[name] += 1
        if died == "suspect" or self.tries[name] > 2:
            self.alone.append((name, row))
        else:
            self._submit(name, row)
        return True

    def _record(self, name: str, row: dict, out: dict) -> dict:
        record = {"name": name, "status": out.pop("status"), **row, **out}
        if self.on_result is not None and record["status"] == "finished":
            try:
                record = self.on_result(record)
            except Exception as exc:  # noqa: BLE001 - e.g. the checkpoint cannot be written
                record.pop("checkpoint_bytes", None)
                record.update(status="failed", error=f"{type(exc).__name__}: {exc}",
                              traceback=traceback.format_exc(limit=20))
        return record

    def interrupt(self) -> None:
        """Ctrl-C or SIGTERM: end the workers; every finished row is already in ``results``."""
        self.summary.interrupted = True
        if isinstance(self.pool, RayBackend):
            self.pool.shutdown(cancel=True, handles=list(self.handles))
        else:
            self.pool.shutdown(cancel=True)
        done = self.summary.finished
        self.bar.write(f"{self.desc}: interrupted; {len(done)} finished now "
                       f"({len(done) + len(self.summary.skipped)} in all) kept in {self.results}")


def _todo(tasks: list[tuple[str, Any, dict]], results: Path, summary: Summary,
          verify: Callable[[dict], str | None] | None = None) -> list[tuple[str, Any, dict]]:
    """The tasks not finished in ``results`` yet; the others are listed in ``summary.skipped``. With
    ``verify``, a finished row counts only if ``verify(row)`` finds nothing wrong (else it says what,
    and the task runs again)."""
    latest = {r["name"]: r for r in read_rows(results) if r.get("status") == "finished"}
    wanted = {name for name, _, _ in tasks}
    done_names = set()
    for name, row in latest.items():
        problem = verify(row) if verify is not None and name in wanted else None
        if problem is None:
            done_names.add(name)
        else:
            warnings.warn(f"{name}: {problem}; running it again", stacklevel=2)
    todo = []
    for name, payload, row in tasks:
        if name in done_names:
            summary.skipped.append(name)
        else:
            todo.append((name, payload, row))
    return todo


def run_tasks(fn: Callable[[Any], dict], tasks: list[tuple[str, Any, dict]], results: Path, *,
              backend: "str | LocalBackend | RayBackend" = "local", jobs: int = 2, address: str | None = None, desc: str = "sweep",
              unit: str = "run", quiet: bool = False, postfix: Callable[[dict], str] | None = None,
              on_result: Callable[[dict], dict] | None = None, under_lock: Callable[[], None] | None = None,
              verify: Callable[[dict], str | None] | None = None) -> Summary:
    """Run ``fn(payload)`` for each task ``(name, payload, row)`` not already finished in ``results``
    (a JSON-lines table), on ``backend`` (a name, with ``jobs`` workers, or a backend object the caller
    keeps and shuts down: its workers stay warm across calls); append ``{name, status, **row, **fn's
    dict, wall_s, finished_at, worker}`` as each one ends. Ctrl-C or SIGTERM, whenever it comes (while
    the workers start, while runs are in flight, while one is being recorded), lets the run being
    recorded finish its row, ends the workers and returns with ``interrupted`` set; a second one
    stops at once (:class:`calm_viz.signals.StopOnSignals`). ``fn`` must be importable (a module-level
    function).
    ``on_result(record) -> record`` runs in the driver on each finished record before it is written;
    an exception there turns the record into a failure. ``under_lock()`` runs once the directory's
    lock is held, before anything else (a sweep writes its manifest there); ``verify`` (see
    :func:`_todo`) checks each finished row before it counts as done.

    A worker process that dies (killed, out of memory) breaks the local pool and every run on it: the
    runs that had not started are resubmitted to a new pool, the ones that were running are retried
    one at a time, alone, so the run that kills its worker is recorded as failed and no other."""
    from tqdm import tqdm

    results = Path(results)
    results.parent.mkdir(parents=True, exist_ok=True)
    lock = _lock(results.parent)
    t0 = time.perf_counter()
    summary = Summary()
    try:
        with StopOnSignals(f"{desc}: {{signal}}: stopping; finished {unit}s are kept (again to stop at once)") as signals:
            if under_lock is not None:
                under_lock()
            todo = _todo(tasks, results, summary, verify)
            if not todo:
                return summary
            own = isinstance(backend, str)
            pool = make_backend(backend, jobs, address) if own else backend
            bar = tqdm(total=len(todo), desc=desc, unit=unit, disable=quiet, dynamic_ncols=True)
            loop = _TaskLoop(fn, pool, todo, results, summary, bar, desc=desc, postfix=postfix, on_result=on_result,
                             stop=signals.stop)
            try:
                loop.run()
                if signals.stop.is_set():
                    loop.interrupt()
                elif own:
                    pool.shutdown()
            except KeyboardInterrupt:  # a second signal
                loop.interrupt()
            finally:
                bar.close()
    finally:
        summary.seconds = time.perf_counter() - t0
        lock.close()
    return summary


def read_rows(path: Path) -> list[dict]:
    """The rows of a JSON-lines table ([] when there is none). A line that is not UTF-8, not JSON (a
    line cut short by a killed writer, or nested too deep), or not an object with a string ``name``
    is skipped and named, in one warning. A symbolic link is refused (ValueError)."""
    if not os.path.lexists(path):
        return []
    rows, bad = [], []
    with open_regular(path, os.O_RDONLY, "rb") as f:
        for number, raw in enumerate(f, 1):
            reason = None
            try:
                line = raw.decode("utf-8").strip()
                row = json.loads(line) if line else None
                if line and not (isinstance(row, dict) and isinstance(row.get("name"), str)):
                    reason = "not an object with a name"
            except UnicodeDecodeError:
                reason = "not UTF-8"
            except RecursionError:
                reason = "nested too deep"
            except ValueError:
                reason = "not JSON" if raw.endswith(b"\n") else "cut short"
            if reason is not None:
                bad.append(f"line {number} ({reason})")
            elif line:
                rows.append(row)
    if bad:
        shown = ", ".join(bad[:10]) + (f" and {len(bad) - 10} more" if len(bad) > 10 else "")
        warnings.warn(f"{str(path)!r}: skipped {shown}", stacklevel=2)
    return rows
