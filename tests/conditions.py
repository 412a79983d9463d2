"""Waiting for conditions, never for a length of time: the helpers several test modules share."""

from __future__ import annotations

import asyncio
import threading
import time


def wait_for(pred, timeout: float = 30.0, what: str = "condition") -> None:
    """Return once ``pred()`` holds; AssertionError naming ``what`` after ``timeout`` seconds."""
    end = time.monotonic() + timeout
    while not pred():
        if time.monotonic() > end:
            raise AssertionError(f"timed out after {timeout:g} s waiting for {what}")
        time.sleep(0.01)


def drain_callbacks(server, timeout: float = 60.0) -> None:
    """Return once every GUI callback viser has queued so far has run.

    viser reads a client's message on its event loop, sets the control's value and queues the control's
    callbacks on a thread pool, with no await in between (``viser/_gui_api.py``, ``_handle_gui_updates``).
    So once a test has seen the new value, a coroutine it schedules on that loop runs after those
    callbacks were queued; it queues one blocker per pool thread, and when every thread holds one, every
    callback queued before them has finished."""
    gui = server.gui
    workers = gui._thread_executor._max_workers
    barrier = threading.Barrier(workers + 1, timeout=timeout)

    async def block_every_thread():
        for _ in range(workers):
            gui._thread_executor.submit(barrier.wait)

    asyncio.run_coroutine_threadsafe(block_every_thread(), gui._event_loop).result(timeout)
    barrier.wait()


def calibration_shift_off(cond):
    """A shipped conditioned pair with its recorded threshold calibration shift taken off the threshold
    head's log-tau biases (a pair that misses at the tests' settings). Not the pair as trained: the head
    refit re-distilled that head before the calibration, so this is the refitted pair, its thresholds
    moved by minus the shift."""
    import torch
    record = cond.meta.pop("threshold_calibration", None)
    if record is not None:
        with torch.no_grad():
            cond.quad_head.linears[-1].bias[0::2] -= record["shift"]
    return cond
