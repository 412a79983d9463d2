"""The command line starts fast: what each command imports (timings: benchmarks/cli_start.py).

These run in a fresh interpreter, since the test process has long imported torch and viser."""

import json
import subprocess
import sys

HEAVY = ("torch", "numpy", "scipy", "viser", "plotly", "calm_viz.app.server", "calm_viz.figures")

PROBE = r"""
import contextlib, io, json, sys
from calm_viz.cli import main
argv = json.loads(sys.argv[1])
out = io.StringIO()
with contextlib.redirect_stdout(out), contextlib.redirect_stderr(io.StringIO()):
    try:
        rc = main(argv)
    except SystemExit as exc:
        rc = exc.code
heavy = [m for m in json.loads(sys.argv[2]) if m in sys.modules]
print(json.dumps({"rc": rc, "loaded": heavy, "out": out.getvalue()}))
"""


def probe(*argv):
    res = subprocess.run([sys.executable, "-c", PROBE, json.dumps(list(argv)), json.dumps(HEAVY)],
                         capture_output=True, text=True, timeout=120)
    assert res.returncode == 0, res.stderr
    return json.loads(res.stdout)


def test_every_help_loads_no_numerics_and_no_dashboard():
    for argv in ([], ["scenarios"], ["evaluate"], ["train"], ["reproduce"], ["serve"], ["sweep"]):
        r = probe(*argv, "--help")
        assert r["rc"] == 0 and "usage: calm-viz" in r["out"], argv
        assert r["loaded"] == [], f"calm-viz {' '.join(argv)} --help imported {r['loaded']}"


def test_scenarios_lists_presets_without_torch():
    r = probe("scenarios")
    assert r["rc"] == 0 and "pendulum-2mode" in r["out"] and "tracking-4mode-lam70" in r["out"]
    assert r["loaded"] == []


def test_a_bad_flag_is_reported_before_anything_heavy_loads():
    r = probe("train", "--scenario", "vdp-2mode", "--out", "x", "--hidden", "0")
    assert r["rc"] == 2 and r["loaded"] == []


def test_evaluate_runs_without_the_dashboard_or_plotly():
    r = probe("evaluate", "--scenario", "vdp-2mode", "--scheduler", "periodic:3", "--estimator", "linear",
              "--episodes", "4", "--horizon", "20", "--json")
    assert r["rc"] == 0 and json.loads(r["out"])["episodes"] == 4
    assert "torch" in r["loaded"]  # it does simulate
    assert not {"viser", "plotly", "calm_viz.app.server", "calm_viz.figures"} & set(r["loaded"]), r["loaded"]
