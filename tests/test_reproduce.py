"""The paper's results, re-checked on the shipped pairs with the same seeded episodes."""

import json

import pytest

from calm_viz.metrics import best_of, default_taus, evaluate, threshold_front
from calm_viz.policies import LinearEstimator
from calm_viz.pretrained import find_pretrained, load_entry, load_index
from calm_viz.reproduce import markdown, run
from calm_viz.presets import PAPER_RESULTS, PRESET_NAMES
from calm_viz.scenarios import get_scenario

INDEX = load_index()
GOALS = {"pendulum-2mode": 0.91, "pendulum-3mode": 0.87, "tracking-4mode-lam15": 0.67,
         "tracking-4mode-lam30": 0.78, "tracking-4mode-lam40": 0.71, "tracking-4mode-lam70": 0.97}


DEFAULT_PRESETS = ("pendulum-2mode", "vdp-2mode")
"""Checked by default: a paper preset (its paper goal too) and the nonlinear system; the other presets
run with ``-m slow`` (about a second each)."""


@pytest.mark.parametrize("name", [n if n in DEFAULT_PRESETS else pytest.param(n, marks=pytest.mark.slow)
                                  for n in PRESET_NAMES])
def test_calm_beats_the_paper_and_the_best_threshold_linear_baseline(name):
    s = get_scenario(name)
    pair = load_entry(find_pretrained(s, entries=INDEX))
    calm = evaluate(s, pair.scheduler, pair.estimator, episodes=200, seed=0)
    thr = best_of(threshold_front(s, LinearEstimator(s.system, s.noise), default_taus(s, 60), episodes=200, seed=0).front(s.lam))
    assert calm["cost_mean"] + calm["cost_ci95"] < thr["cost_mean"], (calm, thr)
    if name in PAPER_RESULTS:
        paper_J = PAPER_RESULTS[name]["calm"][1]
        assert calm["cost_mean"] < paper_J
        assert calm["cost_mean"] / paper_J <= GOALS[name]


def test_reproduce_writes_json_and_markdown(tmp_path):
    results = run(["pendulum-2mode"], episodes=30, seed=0, out=tmp_path, quiet=True)
    doc = json.loads((tmp_path / "reproduce.json").read_text())
    res = doc["results"][0]
    assert doc["meta"]["episodes"] == 30 and res["scenario"] == "pendulum-2mode"
    assert set(res["rows"]) == {"calm", "offset_threshold", "threshold_linear", "periodic_linear", "ppo_linear",
                                "threshold_calm_estimator", "periodic_calm_estimator"}
    # every row carries the paired difference to CALM over the same episodes
    assert res["rows"]["calm"]["minus_calm"]["diff_mean"] == 0.0
    assert all(row["minus_calm"]["diff_ci95"] > 0 for key, row in res["rows"].items() if key != "calm")
    assert res["rows"]["threshold_linear"]["minus_calm"]["diff_mean"] > 0
    assert res["rows"]["threshold_linear"]["minus_calm"]["diff_mean"] == pytest.approx(
        res["rows"]["threshold_linear"]["cost_mean"] - res["rows"]["calm"]["cost_mean"])
    assert res["paper"]["calm"] == {"transmissions": 168, "cost": 8355.16}
    # the CALM estimator held fixed makes the threshold family better than with the linear estimator
    assert res["rows"]["threshold_calm_estimator"]["cost_mean"] < res["rows"]["threshold_linear"]["cost_mean"]
    md = (tmp_path / "reproduce.md").read_text()
    assert "| pendulum-2mode | 45 | **CALM (the pair)** |" in md and "8355.16" in md
    assert md == markdown(results, doc["meta"])


def test_reproduce_exports_standalone_figures(tmp_path):
    run(["vdp-2mode"], episodes=20, seed=0, figures_dir=tmp_path, quiet=True)
    files = sorted(p.name for p in tmp_path.iterdir())
    assert files == ["vdp-2mode-landscape.html", "vdp-2mode-pareto.html", "vdp-2mode-trajectory.html"]
    html = (tmp_path / "vdp-2mode-landscape.html").read_text()
    # plotly.js is inlined (no script fetched from a CDN): the file works offline
    assert '<script src="http' not in html and len(html) > 3_000_000 and '"heatmap"' in html
