"""Running a command as the dashboard printed it: the helper several test modules share."""

from __future__ import annotations

import os
import shutil
import subprocess
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parent.parent


def run_printed(command: str, cwd) -> str:
    """Run ``command`` through the shell from ``cwd``, on this checkout's calm_viz; its stdout (the test
    fails with stderr's tail if it does not exit 0). Skips where ``calm-viz`` is not installed (fails in CI)."""
    if shutil.which("calm-viz") is None:
        if os.environ.get("CI"):
            pytest.fail("calm-viz is not on PATH")
        pytest.skip("calm-viz is not on PATH (pip install -e .)")
    env = {**os.environ, "PYTHONPATH": str(ROOT)}
    res = subprocess.run(command, shell=True, cwd=cwd, env=env, capture_output=True, text=True, timeout=600)
    assert res.returncode == 0, f"{command!r} failed: {res.stderr[-2000:]}"
    return res.stdout
