"""The dashboard's figure builders: pure functions, asserted on the data they put in the figure."""

import time

import numpy as np
import plotly.graph_objects as go
import pytest
import torch

from calm_viz import figures


def valid(fig: go.Figure) -> go.Figure:
    """Re-validate a figure built without validation (raises on any invalid property); return it."""
    go.Figure(fig.to_dict())
    return fig


def traces(fig, type_=None, name=None):
    return [t for t in fig.data if (type_ is None or t.type == type_) and (name is None or t.name == name)]


@pytest.fixture
def episode():
    rng = np.random.default_rng(0)
    T, n = 50, 2
    x = rng.normal(size=(T, n)).astype(np.float32)
    delta = (rng.random(T) < 0.3).astype(np.float32)
    xhat = np.where(delta[:, None] > 0, x, x + 0.5).astype(np.float32)
    return x, xhat, delta


def test_trajectory_figure_plots_each_coordinate_the_transmissions_and_the_error_norm(episode):
    x, xhat, delta = episode
    fig = valid(figures.trajectory_figure(x, xhat, delta, labels=("theta", "theta_dot"), title="ep"))
    assert fig.layout.title.text == "ep"
    assert "sendChartToCloud" in fig.layout.modebar.remove  # no upload button in the toolbar (PNG stays)
    true = traces(fig, name="true state")
    est = traces(fig, name="estimate")
    tx = traces(fig, name="transmission")
    assert len(true) == len(est) == len(tx) == 2
    for i in range(2):
        np.testing.assert_allclose(true[i].y, x[:, i])
        np.testing.assert_allclose(est[i].y, xhat[:, i])
        np.testing.assert_array_equal(tx[i].x, np.flatnonzero(delta > 0.5))
        np.testing.assert_allclose(tx[i].y, x[delta > 0.5, i])
    (err,) = traces(fig, name="error norm")
    np.testing.assert_allclose(err.y, np.linalg.norm(x - xhat, axis=1), rtol=1e-6)
    # every large series is WebGL; the error panel is its own subplot below the coordinates
    assert {t.type for t in fig.data} == {"scatter"}  # SVG: a hidden tab's WebGL plot cost 70-200 ms per redraw
    assert err.yaxis == "y3" and true[0].yaxis == "y" and true[1].yaxis == "y2"
    titles = [a.text for a in fig.layout.annotations]
    assert titles[:2] == ["theta", "theta_dot"] and "error norm" in titles[2]


def test_trajectory_figure_accepts_tensors_and_rejects_bad_shapes(episode):
    x, xhat, delta = episode
    fig = figures.trajectory_figure(torch.tensor(x), torch.tensor(xhat), torch.tensor(delta))
    assert f"{int(delta.sum())} transmissions in 50 steps" in fig.layout.title.text
    with pytest.raises(ValueError, match="trajectory_figure"):
        figures.trajectory_figure(x, xhat[:-1], delta)
    with pytest.raises(ValueError, match="trajectory_figure"):
        figures.trajectory_figure(x, xhat, delta[:-1])


@pytest.fixture
def land_and_visited():
    e1 = np.linspace(-2, 2, 41)
    e2 = np.linspace(-1, 1, 21)
    g1, g2 = np.meshgrid(e1, e2)
    prob = (g1 < -0.5).astype(np.float32)  # transmit on the left only
    visited = {"e": np.array([[-1.5, 0.0], [-1.0, 0.5], [1.0, 0.2], [1.5, -0.5], [5.0, 0.0]]),
               "mode": np.array([0, 0, 1, 1, 1]), "delta": np.array([1.0, 1.0, 0.0, 1.0, 1.0])}
    return {"e1": e1, "e2": e2, "prob": prob, "dims": (0, 1)}, visited


def test_landscape_figure_has_the_probability_grid_and_visited_errors_by_mode(land_and_visited):
    land, visited = land_and_visited
    fig = valid(figures.landscape_figure(land, visited, labels=("x1", "x2"), mode_weights=(0.3, 0.7)))
    (heat,) = traces(fig, "heatmap")
    np.testing.assert_allclose(heat.z, land["prob"])
    np.testing.assert_allclose(heat.x, land["e1"], rtol=1e-6)
    np.testing.assert_allclose(heat.y, land["e2"], rtol=1e-6)
    assert (heat.zmin, heat.zmax) == (0.0, 1.0)
    m1, m2 = traces(fig, "scattergl")
    assert m1.name == "mode 1 (w=0.30)" and m2.name == "mode 2 (w=0.70)"
    np.testing.assert_allclose(m1.x, [-1.5, -1.0])
    np.testing.assert_allclose(m2.x, [1.0, 1.5])  # the point at e1 = 5 lies outside the grid: dropped
    assert fig.layout.xaxis.title.text == "e[x1]" and tuple(fig.layout.xaxis.range) == (-2.0, 2.0)


def test_landscape_figure_slices_use_their_dims():
    land = {"e1": np.linspace(-1, 1, 5), "e2": np.linspace(-1, 1, 5), "prob": np.zeros((5, 5)), "dims": (1, 3)}
    visited = {"e": np.array([[9.0, 0.5, 9.0, -0.5]]), "mode": np.array([1]), "delta": np.array([0.0])}
    fig = figures.landscape_figure(land, visited, labels=("u", "w", "q", "theta"))
    assert fig.layout.xaxis.title.text == "e[w]" and fig.layout.yaxis.title.text == "e[theta]"
    (pts,) = traces(fig, "scattergl")
    assert list(pts.x) == [0.5] and list(pts.y) == [-0.5] and pts.name == "mode 2"
    with pytest.raises(ValueError, match="prob must be"):
        figures.landscape_figure({**land, "prob": np.zeros((4, 5))})


def test_landscape_lookup_and_transmit_share(land_and_visited):
    land, visited = land_and_visited
    np.testing.assert_array_equal(figures.landscape_at(land, visited["e"][:4]), [1, 1, 0, 0])
    assert figures.transmit_share_by_mode(visited) == {0: 1.0, 1: pytest.approx(2 / 3)}


def test_pareto_figure_sorts_families_and_marks_points():
    curves = [{"name": "threshold", "transmissions": np.array([300.0, 10.0, 100.0]), "cost": np.array([3.0, 1.0, 2.0]),
               "cost_ci95": np.array([0.3, 0.1, 0.2]), "labels": ["a", "b", "c"], "dash": "dash", "color": "#123456"}]
    points = [{"name": "CALM", "transmissions": 150.0, "cost": 1.5, "cost_ci95": 0.05, "transmissions_ci95": 2.0},
              {"name": "no ci", "transmissions": 1, "cost": 2, "cost_ci95": float("nan")}]
    fig = valid(figures.pareto_figure(curves, points, title="Pareto at lambda = 45"))
    fam, calm, plain = fig.data
    np.testing.assert_allclose(fam.x, [10, 100, 300])
    np.testing.assert_allclose(fam.y, [1, 2, 3])
    np.testing.assert_allclose(fam.error_y.array, [0.1, 0.2, 0.3])
    assert list(fam.text) == ["b", "c", "a"] and fam.line.dash == "dash"
    assert list(calm.x) == [150.0] and list(calm.error_x.array) == [2.0] and list(calm.error_y.array) == [0.05]
    assert plain.error_y.array is None  # a NaN interval is left out
    assert fig.layout.title.text == "Pareto at lambda = 45" and fig.layout.yaxis.type == "log"
    assert figures.pareto_figure(curves, log_y=False).layout.yaxis.type == "linear"


def test_training_figure_skips_missing_values_and_shows_ppo_diagnostics_only_where_measured():
    history = [{"phase": "start", "done_iterations": 0, "J": None},
               {"phase": "pretrain", "done_iterations": 1, "J": 100.0, "transmission_rate": 0.5, "approx_kl": 0.01,
                "clip_frac": 0.1, "entropy": 0.6, "explained_var": 0.2, "total_iterations": 4},
               {"phase": "estimator", "done_iterations": 2, "J": 90.0, "transmission_rate": 0.4,
                "approx_kl": 0.01, "clip_frac": 0.1, "entropy": 0.6, "explained_var": 0.2,  # repeated, not measured
                "total_iterations": 4},
               {"phase": "estimator", "done_iterations": 3, "J": 80.0, "total_iterations": 4}]
    fig = valid(figures.training_figure(history, baselines={"best threshold": 95.0, "none": None}))
    by_name = {t.name: t for t in fig.data}
    assert set(by_name) == {key for key, _ in figures.TRAINING_PANELS} | {"best threshold"}
    np.testing.assert_allclose(by_name["J"].x, [1, 2, 3])
    np.testing.assert_allclose(by_name["J"].y, [100, 90, 80])
    np.testing.assert_allclose(by_name["approx_kl"].x, [1])  # not in the estimator phase
    assert list(by_name["J"].text) == ["pretrain", "estimator", "estimator"]
    np.testing.assert_allclose(by_name["best threshold"].y, [95, 95])
    shaded = {(sh.x0, sh.x1) for sh in fig.layout.shapes}
    assert shaded == {(1.0, 3.0)} and len(fig.layout.shapes) == 6  # the estimator phase, on every panel
    assert fig.layout.title.text.startswith("Training: 3/4 iterations, phase estimator")
    assert figures.training_figure([]).layout.title.text == "Training: no run yet"


def test_intervals_keep_their_real_precision_and_the_table_exports():
    assert figures.format_interval(90.6, 0.6) == "90.60 ± 0.60"
    assert figures.format_interval(7559.5, 53.7) == "7560 ± 54"
    assert figures.format_interval(1.23456, 0.0012) == "1.2346 ± 0.0012"
    assert figures.format_interval(21947.829177791, 1e-12) == "21947.8 ± 0"
    assert figures.format_interval(3.0, float("nan")) == "3" and figures.format_interval(float("inf"), 1) == "not finite"
    rows = [{"method": "CALM", "J_500": 90.6, "J_500_ci95": 0.6, "diff_vs_pair": None, "transmissions": 70.1,
             "transmissions_ci95": 0.8, "error_per_step": 0.087, "episodes": 200, "seed": 0, "lam": 0.7},
            {"method": "always + linear", "J_500": 340.0, "J_500_ci95": 0.01, "diff_vs_pair": 249.4,
             "diff_vs_pair_ci95": 0.5, "transmissions": 500.0, "transmissions_ci95": 0.0, "error_per_step": 0.0,
             "episodes": 200, "seed": 0, "lam": 0.7}]
    md = figures.results_markdown(rows, title="t")
    assert "| CALM | 90.60 ± 0.60 | — | 70.10 ± 0.80 | 0.087 |" in md
    assert "| always + linear | 340.000 ± 0.010 | 249.40 ± 0.50 | 500 ± 0 | 0 |" in md
    lines = figures.results_csv(rows).splitlines()
    assert lines[0] == ",".join(figures.RESULT_COLUMNS) and lines[1].startswith("CALM,90.6,0.6,,")
    html = figures.standalone_html({"a": figures.message_figure("x")}, table_md=md)
    assert html.count("<h2>") == 1 and "plotly" in html.lower() and "always + linear" in html


def test_error_view_and_iso_cost_line():
    curves = [{"name": "thr", "transmissions": np.array([10.0, 100.0]), "cost": np.array([5.0, 4.0]),
               "error": np.array([3.0, 1.0]), "error_ci95": np.array([0.1, 0.2])}]
    points = [{"name": "pair", "transmissions": 50.0, "cost": 9.0, "error": 2.0, "error_ci95": 0.3}]
    iso = figures.iso_cost_line(0.02, 3.0, 0.9, (0.0, 200.0))
    fig = valid(figures.pareto_figure(curves, points, y="error", lines=[iso], log_y=False))
    thr, pair, line = fig.data
    np.testing.assert_allclose(thr.y, [3.0, 1.0]) and np.testing.assert_allclose(thr.error_y.array, [0.1, 0.2])
    assert pair.y == (2.0,) and pair.error_y.array == (0.3,)
    np.testing.assert_allclose(line.y, 3.0 - 0.02 * 0.9 * np.asarray(line.x))
    assert (np.asarray(line.y) > 0).all() and max(line.x) < 3.0 / (0.02 * 0.9) + 1e-6


def test_projected_landscape_marks_each_decision():
    land = {"e1": np.linspace(-1, 1, 5), "e2": np.linspace(-1, 1, 5), "prob": np.zeros((5, 5)), "dims": (0, 1)}
    visited = {"e": np.array([[0.1, 0.1, 9, 9], [0.2, 0.2, 9, 9], [0.3, 0.3, 9, 9]]), "mode": np.array([0, 0, 1]),
               "delta": np.array([1.0, 0.0, 1.0])}
    fig = valid(figures.landscape_figure(land, visited, projected=True, title="a<br>b<br>c"))
    pts = {t.name: len(t.x) for t in fig.data if t.type == "scattergl"}
    assert pts == {"mode 1 sent (projected)": 1, "mode 1 silent (projected)": 1, "mode 2 sent (projected)": 1,
                   "mode 2 silent (projected)": 0}
    assert fig.layout.margin.t == 90  # room for a three-line title


def test_message_figure_and_grid():
    fig = valid(figures.message_figure("nothing yet", title="t"))
    assert fig.layout.annotations[0].text == "nothing yet" and not fig.data
    layout, refs = figures.grid(2, 3, titles=["a", "b"])
    assert refs[0] == ("x", "y") and refs[5] == ("x6", "y6")
    for k in ("", "2", "6"):
        for axis in ("xaxis", "yaxis"):
            lo, hi = layout[f"{axis}{k}"]["domain"]
            assert 0.0 <= lo < hi <= 1.0
    assert layout["xaxis6"]["anchor"] == "y6" and [a["text"] for a in layout["annotations"]] == ["a", "b"]


def test_figures_are_fast_to_build_and_serialise(episode):
    """The dashboard's redraw budget is half a second; the figures must take a few ms of it (CPU time of
    this thread: what other processes do to the wall clock is not the figures' cost)."""
    rng = np.random.default_rng(1)
    x = rng.normal(size=(500, 4))
    land = {"e1": np.linspace(-1, 1, 81), "e2": np.linspace(-1, 1, 81), "prob": rng.random((81, 81)), "dims": (0, 1)}
    visited = {"e": rng.normal(size=(2000, 4)), "mode": rng.integers(0, 2, 2000), "delta": np.zeros(2000)}
    figures.trajectory_figure(x, x, np.zeros(500)).to_json()  # warm up plotly's imports
    t0 = time.thread_time()
    figures.trajectory_figure(x, x + 0.1, (rng.random(500) < 0.3)).to_json()
    figures.landscape_figure(land, visited).to_json()
    figures.pareto_figure([{"name": "a", "transmissions": np.arange(14.0), "cost": np.arange(14.0)}]).to_json()
    assert time.thread_time() - t0 < 0.25


def test_titles_wrap_to_fit_and_keep_parentheses_whole():
    long = "Pareto: error vs transmissions, iso-cost line at lambda = 30, weights (0.40, 0.30, 0.20, 0.10), seed 0"
    wrapped = figures.wrap_title(long, width=60)
    lines = wrapped.split("<br>")
    assert len(lines) >= 2 and all(len(line) <= 60 for line in lines)
    assert "weights (0.40, 0.30, 0.20, 0.10)" in wrapped and wrapped.replace("<br>", " ") == long
    fig = valid(figures.pareto_figure([], [], title=long + " and more words to wrap, again and again, once more"))
    extra = fig.layout.title.text.count("<br>")
    assert extra >= 1 and fig.layout.margin.t >= 54 + 18 * extra  # the margin holds every line


def test_pareto_points_never_hide_each_other_and_log_ticks_carry_their_magnitude():
    pts = [dict(name=name, transmissions=100.0, cost=5000.0, **figures.style(kind))
           for name, kind in (("pair", "pair"), ("best threshold", "best threshold"), ("PPO", "ppo"),
                              ("offset", "offset threshold"), ("always", "always"), ("never", "never"))]
    fig = valid(figures.pareto_figure([], pts))
    markers = [t.marker for t in fig.data]
    assert markers[0].symbol == "star"  # the pair, drawn first, under every other point
    assert all(m.symbol.endswith("-open") for m in markers[1:])  # outlines: what lies below shows through
    assert figures.style("best threshold")["size"] > figures.style("ppo")["size"]  # the diamond around the square
    assert fig.layout.yaxis.type == "log" and fig.layout.yaxis.tickformat == figures.LOG_TICKS
    lin = valid(figures.pareto_figure([], pts, log_y=False))
    assert lin.layout.yaxis.tickformat is None


def test_mode_colours_stand_apart_from_the_transmit_and_silent_colours():
    def rgb(c):
        c = c.strip()
        if c.startswith("#"):
            return np.array([int(c[k:k + 2], 16) for k in (1, 3, 5)], float)
        return np.array([float(v) for v in c[c.index("(") + 1:-1].split(",")])
    landscape = [rgb(figures.SILENT_RGB), rgb(figures.TRANSMIT_RGB), rgb(figures.TRANSMIT_COLOR)]
    for mode in figures.MODE_COLORS:
        m = rgb(mode)
        assert min(np.linalg.norm(m - c) for c in landscape) > 120, mode
        r, g, b = m
        red = r > 1.4 * max(g, b) + 30
        cyan = min(g, b) > 1.5 * r + 40 and 0.7 < b / max(g, 1.0) < 1.4
        assert not red and not cyan, f"{mode} is a red or a cyan"


def test_a_1d_landscape_is_p_transmit_against_e_with_each_modes_errors():
    e1 = np.linspace(-4, 4, 41, dtype=np.float32)
    land = {"e1": e1, "e2": np.zeros(1, np.float32), "prob": (np.abs(e1) > 2).astype(np.float32)[None], "dims": (0, 0)}
    visited = {"e": np.array([[-3.0], [0.5], [1.0], [3.5], [9.0]], np.float32), "mode": np.array([0, 1, 1, 0, 0]),
               "delta": np.array([1, 0, 0, 1, 1])}
    fig = valid(figures.landscape_figure(land, visited, labels=["x"], mode_weights=[0.3, 0.7], title="1-D"))
    assert not traces(fig, "heatmap")  # no fake second axis
    (line,) = traces(fig, name="P(transmit)")
    np.testing.assert_array_equal(line.x, e1)
    np.testing.assert_array_equal(line.y, land["prob"][0])
    assert fig.layout.xaxis.title.text == "e[x]" and "P(transmit)" in fig.layout.yaxis.title.text
    sent1 = traces(fig, name="mode 1 (w=0.30) sent")[0]
    np.testing.assert_allclose(sent1.x, [-3.0, 3.5])  # 9.0 is off the axis
    np.testing.assert_allclose(sent1.y, [-figures.RUG_STEP] * 2, rtol=1e-6)
    silent2 = traces(fig, name="mode 2 (w=0.70) silent")[0]
    np.testing.assert_allclose(silent2.x, [0.5, 1.0])
    np.testing.assert_allclose(silent2.y, [-2 * figures.RUG_STEP] * 2, rtol=1e-6)
    assert "mode 2" in list(fig.layout.yaxis.ticktext) and fig.layout.yaxis.range[0] < -2 * figures.RUG_STEP


def test_the_training_axis_spans_the_curve_and_names_baselines_off_its_scale():
    history = [{"done_iterations": k, "phase": "scheduler", "J": 7500.0 - 10 * k} for k in range(1, 6)]
    fig = valid(figures.training_figure(history, baselines={"best threshold": 12211.0, "near": 7470.0}))
    lo, hi = fig.layout.yaxis.range
    assert lo < 7450 and 7500 < hi < 7600  # the curve fills its panel, not 7450..12211
    names = [t.name for t in fig.data]
    assert "near" in names and "best threshold" not in names
    assert any("best threshold 1.221e+04 (above)" in a.text for a in fig.layout.annotations)
