"""Tasks for tests/test_sweep.py's runner tests, importable by spawned workers (no torch)."""

import os


def echo_or_crash(payload: dict) -> dict:
    """``{"crash": True}`` kills the worker process (as the OOM killer would); ``{"raise": msg}`` raises."""
    if payload.get("crash"):
        os._exit(3)
    if "raise" in payload:
        raise RuntimeError(payload["raise"])
    return {"value": payload["value"] * 2}
