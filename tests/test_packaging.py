"""The wheel, installed outside the checkout, is the whole product: it carries every pretrained pair,
evaluates one by ``pretrained:NAME`` to the clone's number, and ``calm-viz serve`` shows it.

Marked ``packaging`` (excluded by default; CI runs ``python -m pytest -m packaging`` after the default
suite). The sdist is built from this checkout and the wheel from the sdist (as ``python -m build``
does), offline (``--no-build-isolation --no-index``); the wheel goes into a fresh venv in a temporary
directory that sees this interpreter's packages for the dependencies (``--system-site-packages``,
``--no-deps``: no torch download), and every command runs from another temporary directory with no
PYTHONPATH, so only the wheel's copy of calm_viz can answer.
"""

from __future__ import annotations

import json
import os
import queue
import re
import shutil
import signal
import subprocess
import sys
import tarfile
import threading
import urllib.request
import zipfile
from pathlib import Path

import pytest

pytestmark = pytest.mark.packaging

REPO = Path(__file__).resolve().parent.parent
PAIR = "pendulum-2mode"


def _env() -> dict:
    """This environment without what would let the checkout answer instead of the wheel."""
    return {k: v for k, v in os.environ.items() if k not in ("PYTHONPATH", "CALM_VIZ_PRETRAINED")}


def _run(cmd, cwd, timeout=300) -> str:
    res = subprocess.run([str(c) for c in cmd], cwd=cwd, env=_env(), capture_output=True, text=True, timeout=timeout)
    assert res.returncode == 0, f"{cmd}: exit {res.returncode}\n{res.stdout[-2000:]}\n{res.stderr[-4000:]}"
    return res.stdout


BUILD_LEFTOVERS = ("*.egg-info", "build", "dist", "__pycache__", ".git", ".pytest_cache", ".hypothesis", "artifacts", "runs")
"""What the copy of the checkout leaves out: what a build writes into the tree and what is not the source."""


@pytest.fixture(scope="module")
def wheel(tmp_path_factory) -> Path:
    """The sdist built from a copy of this checkout (a build writes ``calm_viz.egg-info`` and a staging
    folder into its tree: two workers building in the checkout at once deleted each other's files), and
    the wheel from the sdist."""
    src = tmp_path_factory.mktemp("src") / "calm_viz"
    shutil.copytree(REPO, src, ignore=shutil.ignore_patterns(*BUILD_LEFTOVERS))
    out = tmp_path_factory.mktemp("dist")
    sdist = _run([sys.executable, "-c", f"from setuptools import build_meta; print(build_meta.build_sdist({str(out)!r}))"],
                 cwd=src).strip().splitlines()[-1]
    _run([sys.executable, "-m", "pip", "wheel", "--no-build-isolation", "--no-deps", "--no-index", "-q", "-w", out,
          out / sdist], cwd=out)
    (found,) = out.glob("calm_viz-*.whl")
    return found


@pytest.fixture(scope="module")
def venv(wheel, tmp_path_factory) -> Path:
    root = tmp_path_factory.mktemp("venv") / "venv"
    _run([sys.executable, "-m", "venv", "--system-site-packages", root], cwd=root.parent)
    _run([root / "bin" / "python", "-m", "pip", "install", "-q", "--no-deps", "--no-index", wheel], cwd=root.parent)
    return root


@pytest.fixture
def elsewhere(tmp_path) -> Path:
    """A working directory outside the checkout."""
    assert REPO not in tmp_path.parents
    return tmp_path


def test_the_wheel_and_the_sdist_carry_every_pair_and_nothing_else(wheel):
    shipped = sorted(p.name for p in (REPO / "pretrained").iterdir() if p.suffix == ".safetensors") + ["index.json"]
    with zipfile.ZipFile(wheel) as z:
        inside = {Path(n).name: z.getinfo(n).file_size for n in z.namelist() if n.startswith("calm_viz/data/")}
        assert all(n.startswith("calm_viz/data/pretrained/") for n in z.namelist() if n.startswith("calm_viz/data/"))
    assert sorted(inside) == sorted(shipped)
    assert all(inside[n] == (REPO / "pretrained" / n).stat().st_size for n in shipped)
    (sdist,) = wheel.parent.glob("calm_viz-*.tar.gz")
    with tarfile.open(sdist) as t:
        carried = sorted(Path(n).name for n in t.getnames() if Path(n).parent.name == "pretrained")
    assert carried == sorted(shipped)
    print(f"wheel {wheel.name}: {wheel.stat().st_size / 2 ** 20:.2f} MiB, {len(shipped) - 1} pairs")


def test_the_installed_package_is_the_wheels_and_lists_its_pairs(venv, elsewhere):
    where = _run([venv / "bin" / "python", "-c", "import calm_viz, calm_viz.pretrained as p; "
                  "print(calm_viz.__file__); print(p.pretrained_dir())"], cwd=elsewhere).splitlines()
    assert all(Path(w).is_relative_to(venv) for w in where), where  # not the checkout, not an editable install
    assert where[1].endswith("calm_viz/data/pretrained")
    from calm_viz import __version__
    assert _run([venv / "bin" / "calm-viz", "--version"], cwd=elsewhere) == f"calm-viz {__version__}\n"
    assert _run([venv / "bin" / "python", "-m", "calm_viz", "--version"], cwd=elsewhere) == f"calm-viz {__version__}\n"
    text = _run([venv / "bin" / "calm-viz", "scenarios"], cwd=elsewhere)
    entries = json.loads((REPO / "pretrained" / "index.json").read_text())
    assert f"pretrained pairs ({len(entries)}, in {where[1]}; a spec: pretrained:NAME):" in text
    assert all(e["name"] in text for e in entries)


def test_a_pretrained_pair_evaluates_to_the_clones_number(venv, elsewhere, capsys):
    from calm_viz.cli import main

    args = ["evaluate", "--scheduler", f"pretrained:{PAIR}", "--estimator", f"pretrained:{PAIR}", "--json"]
    installed = json.loads(_run([venv / "bin" / "calm-viz", *args], cwd=elsewhere))
    assert main(args) == 0
    clone = json.loads(capsys.readouterr().out)
    assert installed["scenario"] == PAIR and installed["episodes"] == 200
    assert installed["cost_mean"] == clone["cost_mean"], (installed["cost_mean"], clone["cost_mean"])
    assert installed["transmissions_mean"] == clone["transmissions_mean"]


def _lines(stream) -> queue.Queue:
    """The stream's lines, read by a thread (so that waiting for one has a timeout)."""
    lines: queue.Queue = queue.Queue()

    def read():
        for line in stream:
            lines.put(line)
        lines.put(None)

    threading.Thread(target=read, daemon=True).start()
    return lines


def test_serve_shows_the_pretrained_pair(venv, elsewhere):
    from viser_client import Client

    proc = subprocess.Popen([str(venv / "bin" / "calm-viz"), "serve", "--port", "0"], cwd=elsewhere, env=_env(),
                            stdout=subprocess.PIPE, stderr=subprocess.STDOUT, text=True)
    try:
        lines, seen = _lines(proc.stdout), []
        while not (seen and seen[-1].startswith("calm-viz dashboard: ")):
            line = lines.get(timeout=120)
            assert line is not None, f"calm-viz serve ended (exit {proc.wait()}): {''.join(seen)}"
            seen.append(line)
        url = seen[-1].split(": ", 1)[1].strip()
        port = int(re.fullmatch(r"http://127\.0\.0\.1:(\d+)/?", url).group(1))
        with urllib.request.urlopen(url, timeout=30) as page:
            assert page.status == 200 and "<html" in page.read().decode().lower()
        client = Client(port)
        try:
            status = client.wait_text(f"pretrained `{PAIR}`, trained for these settings", timeout=120)
        finally:
            client.close()
        assert "**J_500**" in status and "settings: pendulum, lambda 45" in status
    finally:
        proc.send_signal(signal.SIGTERM)
        rc = proc.wait(timeout=60)
    assert rc == 0
