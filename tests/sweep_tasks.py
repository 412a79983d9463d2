"""Tasks for tests/test_sweep.py's runner tests, importable by spawned workers (no torch), and the gates
its signal tests hold a sweep at (tests/sweep_cli.py)."""

import os
import time
from pathlib import Path

GATES_ENV = "SWEEP_TEST_GATES"
"""A folder: a file ``hold-NAME`` in it holds gate NAME closed."""
PAIR_ENV = "SWEEP_TEST_PAIR"
"""A checkpoint whose bytes :func:`gated_run` returns (a resumed sweep verifies them); else ``b"pair"``."""


def echo_or_crash(payload: dict) -> dict:
    """``{"crash": True}`` kills the worker process (as the OOM killer would); ``{"raise": msg}`` raises."""
    if payload.get("crash"):
        os._exit(3)
    if "raise" in payload:
        raise RuntimeError(payload["raise"])
    return {"value": payload["value"] * 2}


def pass_gate(name: str) -> None:
    """Return at once unless the test holds gate ``name``; if it does, say so (a file ``at-NAME``) and
    wait until the test lets go (removes ``hold-NAME``) or ends this process."""
    folder = os.environ.get(GATES_ENV)
    hold = Path(folder or ".") / f"hold-{name}"
    if not folder or not hold.exists():
        return
    (hold.parent / f"at-{name}").touch()
    while hold.exists():
        time.sleep(0.005)


class GatedPath:
    """A relative path that passes gate ``gate`` when the sweep's driver resolves it (``os.fspath``):
    the moment it is recording a finished run (writing its checkpoint, then its row)."""

    def __init__(self, path: str, gate: str):
        self.path, self.gate = path, gate

    def __fspath__(self) -> str:
        pass_gate(self.gate)
        return self.path

    def __str__(self) -> str:
        return self.path


def gated_run(payload: dict) -> dict:
    """A stand-in for ``calm_viz.sweep.execute_run`` (no training): passes gate ``run-LAM`` in the worker,
    then returns a result whose checkpoint passes gate ``record-LAM`` in the driver."""
    run = payload["run"]
    lam = f"{run['lam']:g}"
    pass_gate(f"run-{lam}")
    pair = os.environ.get(PAIR_ENV)
    return {"metrics": {"cost_mean": run["lam"]}, "checkpoint_bytes": Path(pair).read_bytes() if pair else b"pair",
            "checkpoint": GatedPath(f"checkpoints/{run['name']}.safetensors", f"record-{lam}")}


def block(payload: dict) -> dict:
    """Write this worker's pid to ``payload["pidfile"]``, then block until the process ends."""
    import threading

    tmp = payload["pidfile"] + ".tmp"
    with open(tmp, "w") as f:
        f.write(str(os.getpid()))
    os.replace(tmp, payload["pidfile"])
    threading.Event().wait()
    return {}
