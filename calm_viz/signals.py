"""Ctrl-C and SIGTERM as a request to stop, for the commands that keep their work: ``calm-viz train``
(the best pair so far is saved) and the sweeps and ``train --all`` (:func:`calm_viz.tasks.run_tasks`: finished rows
are kept). Torch-free."""

from __future__ import annotations

import os
import signal
import sys
import threading

SIGNALS = (signal.SIGINT, signal.SIGTERM)


class StopOnSignals:
    """While active (in the main thread), the first SIGINT or SIGTERM sets :attr:`stop` and writes
    ``message`` (``{signal}`` filled in) to stderr; a second one raises KeyboardInterrupt at once.

    Both handlers are installed whatever was there before, an inherited SIG_IGN included: a job that a
    script starts with ``&`` inherits SIGINT ignored, Python then installs no KeyboardInterrupt handler,
    and Ctrl-C to its process group would do nothing. Entered while another one is active (a command
    around a sweep), it returns that one, so that a signal in either phase is the same request. The
    previous handlers come back on exit."""

    def __init__(self, message: str):
        self.message = message
        self.stop = threading.Event()
        self.previous: dict = {}

    def _handle(self, signum, frame):
        if self.stop.is_set():
            raise KeyboardInterrupt
        self.stop.set()
        text = "\n" + self.message.format(signal=signal.Signals(signum).name)
        try:
            print(text, file=sys.stderr, flush=True)
        except RuntimeError:  # the signal came inside a write to sys.stderr ("reentrant call"): around it
            os.write(2, (text + "\n").encode())

    def __enter__(self) -> StopOnSignals:
        if threading.current_thread() is not threading.main_thread():
            return self
        active = getattr(signal.getsignal(signal.SIGINT), "__self__", None)
        if isinstance(active, StopOnSignals):
            return active
        for sig in SIGNALS:
            self.previous[sig] = signal.signal(sig, self._handle)
        return self

    def __exit__(self, *exc) -> bool:
        for sig, handler in self.previous.items():
            signal.signal(sig, signal.SIG_DFL if handler is None else handler)  # None: set outside Python
        self.previous.clear()
        return False
