"""Plotly figures for the dashboard: pure functions, data in, ``plotly.graph_objects.Figure`` out.

Every builder takes plain data (numpy arrays, dicts as returned by :mod:`calm_viz.metrics`, or
tensors, converted on the way in) and computes nothing scientific: no rollouts, no costs. Large
series use ``Scattergl`` and ``Heatmap`` with numpy arrays, which serialise and draw fast (a browser
draws 2k SVG points in about 0.4 s, as Scattergl in 0.2 s, a 200x200 heatmap in 0.17 s). Titles name what changed (scenario, lambda, iteration), so a client can tell
that a figure was redrawn by reading its title.

Speed: plotly's property validation costs 20-50 ms per figure, more than the dashboard's whole
redraw budget, so the figures are assembled as plain trace and layout dicts (subplot grids laid out
by :func:`grid`) and wrapped without validation (``FAST``). The tests re-validate every figure.

* :func:`trajectory_figure`: each state coordinate and its estimate over time, transmissions, error norm.
* :func:`landscape_figure`: P(transmit) over the error plane, visited errors coloured by noise mode.
* :func:`pareto_figure`: cost against transmissions for scheduler families and single pairs.
* :func:`training_figure`: validation J (with baselines as lines), transmission rate and PPO
  diagnostics where measured (estimator phases shaded).
* :func:`message_figure`: an empty figure that says why there is nothing to show.
* :func:`results_markdown`, :func:`results_csv`, :func:`standalone_html`: the results table and exports.
* :data:`STYLES`: one colour and marker per method, shared by every figure and the table.
"""

from __future__ import annotations

from typing import Mapping, Sequence

import numpy as np
import plotly.graph_objects as go

MODE_COLORS = ("#4b2991", "#7a6a00", "#00602b", "#111111", "#543005", "#4d4d4d")
"""One colour per noise mode (visited errors): purple, olive, green, black, brown, grey; dark, so they
read on both landscape colours, and none of them a red or a cyan (the transmit and silent colours)."""
TRUE_COLOR = "#222222"
ESTIMATE_COLOR = "#ff7f0e"
TRANSMIT_COLOR = "#d62728"
SILENT_RGB, TRANSMIT_RGB = "rgb(178, 235, 242)", "rgb(244, 150, 140)"
LANDSCAPE_COLORSCALE = [[0.0, SILENT_RGB], [0.5, "rgb(250, 250, 250)"], [1.0, TRANSMIT_RGB]]
"""P(transmit): silent (cyan) below 0.5, transmit (red) above, as in the paper's landscapes."""
TRAINING_PANELS = (("J", "validation J_500"), ("transmission_rate", "transmission rate"),
                   ("approx_kl", "approx KL"), ("clip_frac", "clip fraction"),
                   ("entropy", "entropy"), ("explained_var", "explained variance"))
"""(history key, panel title) of the training figure."""
PPO_PHASES = ("pretrain", "scheduler")
"""Training phases that run PPO: the PPO diagnostics are measured only there."""
ESTIMATOR_SHADE = "rgba(255, 165, 0, 0.12)"
"""Background of the estimator phases in the training figure."""
STYLES = {
    "pair": dict(color="#d62728", symbol="star", size=14),
    "threshold": dict(color="#1f77b4"),
    "periodic": dict(color="#2ca02c"),
    "best threshold": dict(color="#1f77b4", symbol="diamond-open", size=15),
    "offset threshold": dict(color="#17becf", symbol="cross-thin-open", size=15),
    "ppo": dict(color="#9467bd", symbol="square-open", size=11),
    "always": dict(color="#7f7f7f", symbol="triangle-up-open", size=11),
    "never": dict(color="#7f7f7f", symbol="triangle-down-open", size=11),
    "sweep": dict(color="#d62728", dash="dot"),
    "conditioned": dict(color="#8b0000", dash="solid"),
    "iso": dict(color="#d62728", dash="dash"),
}
"""Colour, marker symbol and size (points) or dash (curves) of each method, everywhere. Only the pair's
star is filled and it is drawn first: every other point is an outline of its own size on top, so two
points at the same place never hide each other (the best threshold's diamond around PPO's square)."""


def style(kind: str, **extra) -> dict:
    """A copy of ``STYLES[kind]`` updated with ``extra``."""
    return {**STYLES[kind], **extra}


GRID_COLOR = "#e5e5e5"
LAYOUT = dict(paper_bgcolor="white", plot_bgcolor="white", font=dict(size=11),
              modebar=dict(remove=["sendChartToCloud"]),  # the camera (PNG) stays; no upload button
              margin=dict(l=55, r=20, t=85, b=45),
              legend=dict(orientation="h", yanchor="bottom", y=1.03, x=0, font=dict(size=10)))
TITLE = dict(x=0.01, xanchor="left", y=0.99, yanchor="top", font=dict(size=13))
LEGEND_BELOW = dict(orientation="h", yanchor="top", y=-0.14, x=0, font=dict(size=10))
"""For figures with many legend entries: below the x axis title."""
AXIS = dict(gridcolor=GRID_COLOR, zerolinecolor="#cccccc", linecolor="#999999", showline=True)
FAST = True
"""Skip plotly's property validation when wrapping the dicts (see the module docstring)."""
TITLE_CHARS = 80
"""A title line longer than this is wrapped (at ``, ``, ``; `` or `` · ``): it fits the 640 px panel."""
LOG_TICKS = ".3~g"
"""Tick labels of a log axis: every label with its magnitude (2000, 3000, 1e+04), not plotly's bare
minor digits (2, 3, 4)."""


def wrap_title(text: str, width: int = TITLE_CHARS) -> str:
    """``text`` with each line longer than ``width`` broken (``<br>``) after a ``, ``, ``; `` or
    `` · `` (never inside parentheses, so ``weights (0.30, 0.70)`` stays on one line)."""
    out = []
    for line in text.split("<br>"):
        while len(line) > width:
            cut, depth = -1, 0
            for i, ch in enumerate(line[:width]):
                depth += (ch == "(") - (ch == ")")
                if depth == 0 and line[i:i + 2] in (", ", "; ", "· ") and i > 0:
                    cut = i + 1
            if cut <= 0:
                break
            out.append(line[:cut].rstrip())
            line = line[cut:].lstrip()
        out.append(line)
    return "<br>".join(out)


def figure(data: list[dict], layout: dict) -> go.Figure:
    """Wrap trace and layout dicts in a Figure (unvalidated if ``FAST``); the title is wrapped
    (:func:`wrap_title`) and the top margin holds all its lines."""
    layout = {**LAYOUT, **layout}
    title = {**TITLE, **layout.get("title", {})}
    if title.get("text"):
        title["text"] = wrap_title(title["text"])
        extra = title["text"].count("<br>")
        # plotly places a multi-line title by its first line: push it down by the lines below it
        title.update(y=1.0, yanchor="top", pad=dict(t=4 + 16 * extra))
        margin = dict(layout.get("margin", LAYOUT["margin"]))
        margin["t"] = max(margin.get("t", 0), 54 + 18 * extra)
        layout["margin"] = margin
    layout["title"] = title
    return go.Figure(data=data, layout=layout, _validate=not FAST)


def _axis_id(k: int) -> str:
    return "" if k == 1 else str(k)


def grid(rows: int, cols: int, *, titles: Sequence[str] = (), vspace: float = 0.08, hspace: float = 0.08,
         shared_x: bool = False) -> tuple[dict, list[tuple[str, str]]]:
    """Layout entries for a rows x cols grid of subplots (row 1 at the top), and each cell's
    ``(xaxis, yaxis)`` trace references, in row-major order."""
    layout: dict = {}
    refs: list[tuple[str, str]] = []
    notes = []
    for r in range(rows):
        for c in range(cols):
            k = r * cols + c + 1
            a = _axis_id(k)
            x0, x1 = c / cols + hspace / 2, (c + 1) / cols - hspace / 2
            y0, y1 = 1 - (r + 1) / rows + vspace / 2, 1 - r / rows - vspace / 2
            xa = dict(AXIS, domain=[max(0.0, x0), min(1.0, x1)], anchor=f"y{a}")
            if shared_x and k > 1:
                xa["matches"] = "x"
            if shared_x and r < rows - 1:
                xa["showticklabels"] = False
            layout[f"xaxis{a}"] = xa
            layout[f"yaxis{a}"] = dict(AXIS, domain=[max(0.0, y0), min(1.0, y1)], anchor=f"x{a}")
            refs.append((f"x{a}", f"y{a}"))
            if k - 1 < len(titles):
                notes.append(dict(text=titles[k - 1], x=(x0 + x1) / 2, y=min(1.0, y1), xref="paper", yref="paper",
                                  xanchor="center", yanchor="bottom", showarrow=False, font=dict(size=11)))
    layout["annotations"] = notes
    return layout, refs


def as_numpy(value) -> np.ndarray:
    """A tensor, list or array as a numpy array (tensors are detached and moved to the CPU)."""
    if hasattr(value, "detach"):
        value = value.detach().cpu().numpy()
    return np.asarray(value)


def message_figure(text: str, *, title: str = "") -> go.Figure:
    """A figure with no data and ``text`` in the middle."""
    return figure([], dict(title=dict(text=title), xaxis=dict(visible=False), yaxis=dict(visible=False),
                           annotations=[dict(text=text, x=0.5, y=0.5, xref="paper", yref="paper", showarrow=False,
                                             font=dict(size=14, color="#666"))]))


# ------------------------------------------------------------------------------------ trajectories
def trajectory_figure(x, xhat, delta, *, labels: Sequence[str] | None = None, title: str = "",
                      dt: float = 1.0) -> go.Figure:
    """One episode: each coordinate of the true state ``x`` (T, n) and the estimate ``xhat`` (T, n),
    markers at the transmissions (``delta`` (T,) in {0, 1}), and the error norm ``||x - xhat||``.

    ``xhat`` is the estimate after each decision (it equals ``x`` where ``delta`` is 1).
    """
    x, xhat, delta = as_numpy(x).astype(np.float32), as_numpy(xhat).astype(np.float32), as_numpy(delta)
    if x.ndim != 2 or xhat.shape != x.shape or delta.shape != x.shape[:1]:
        raise ValueError(f"trajectory_figure: x and xhat must be (T, n) and delta (T,), got {x.shape}, "
                         f"{xhat.shape}, {delta.shape}")
    T, n = x.shape
    labels = list(labels) if labels else [f"x{i + 1}" for i in range(n)]
    t = np.arange(T, dtype=np.float32) * np.float32(dt)
    sent = delta > 0.5
    with np.errstate(all="ignore"):  # a diverged episode is drawn as far as it is finite
        err = np.linalg.norm(x - xhat, axis=1).astype(np.float32)
    layout, refs = grid(n + 1, 1, titles=[*labels, "error norm ||x - xhat||"], vspace=0.06, shared_x=True)
    data = []
    for i in range(n):
        xa, ya = refs[i]
        first = i == 0
        data += [
            dict(type="scatter", x=t, y=x[:, i], mode="lines", name="true state", legendgroup="true",
                 showlegend=first, line=dict(color=TRUE_COLOR, width=1.2), xaxis=xa, yaxis=ya),
            dict(type="scatter", x=t, y=xhat[:, i], mode="lines", name="estimate", legendgroup="est",
                 showlegend=first, line=dict(color=ESTIMATE_COLOR, width=1.2, dash="dot"), xaxis=xa, yaxis=ya),
            dict(type="scatter", x=t[sent], y=x[sent, i], mode="markers", name="transmission", legendgroup="tx",
                 showlegend=first, marker=dict(color=TRANSMIT_COLOR, size=4, symbol="triangle-up"), xaxis=xa, yaxis=ya),
        ]
    xa, ya = refs[n]
    data.append(dict(type="scatter", x=t, y=err, mode="lines", name="error norm", showlegend=False,
                     line=dict(color="#555555", width=1), xaxis=xa, yaxis=ya))
    layout[f"xaxis{_axis_id(n + 1)}"]["title"] = dict(text="step t")
    layout["title"] = dict(text=title or f"Trajectory: {int(sent.sum())} transmissions in {T} steps")
    return figure(data, layout)


# --------------------------------------------------------------------------------------- landscape
def landscape_figure(land: Mapping, visited: Mapping | None = None, *, labels: Sequence[str] | None = None,
                     mode_weights: Sequence[float] | None = None, title: str = "", projected: bool = False) -> go.Figure:
    """The scheduling landscape and the errors actually met.

    ``land``: ``{"e1" (R1,), "e2" (R2,), "prob" (R2, R1), "dims"}`` as from
    :func:`calm_viz.metrics.landscape`; ``visited``: ``{"e" (M, n), "mode" (M,), "delta" (M,)}`` as from
    :func:`calm_viz.metrics.visited_errors` (points outside the plotted range are dropped).
    ``projected``: the visited errors are projections of higher-dimensional ones onto this slice, so
    each point shows the decision actually taken (filled = sent, open = silent) rather than the slice's.
    A 1-D landscape (``dims`` (0, 0), one row) is drawn as :func:`landscape_line`.
    """
    e1, e2 = as_numpy(land["e1"]).astype(np.float32), as_numpy(land["e2"]).astype(np.float32)
    prob = as_numpy(land["prob"]).astype(np.float32)
    if prob.shape != (e2.size, e1.size):
        raise ValueError(f"landscape_figure: prob must be ({e2.size}, {e1.size}), got {prob.shape}")
    if tuple(land.get("dims", (0, 1))) == (0, 0):
        return landscape_line(land, visited, label=(list(labels) if labels else ["x1"])[0], mode_weights=mode_weights,
                              title=title)
    i, j = land.get("dims", (0, 1))
    labels = list(labels) if labels else None
    name_i = f"e[{labels[i]}]" if labels else f"e{i + 1}"
    name_j = f"e[{labels[j]}]" if labels else f"e{j + 1}"
    data = [dict(type="heatmap", x=e1, y=e2, z=prob, zmin=0.0, zmax=1.0, colorscale=LANDSCAPE_COLORSCALE,
                 name="P(transmit)", colorbar=dict(title=dict(text="P(transmit)"), len=0.8, thickness=12),
                 hovertemplate=f"{name_i}=%{{x:.2f}}<br>{name_j}=%{{y:.2f}}<br>P=%{{z:.2f}}<extra></extra>")]
    if visited is not None and len(as_numpy(visited["e"])):
        e = as_numpy(visited["e"]).astype(np.float32)
        mode = as_numpy(visited["mode"]).astype(int)
        inside = (e[:, i] >= e1[0]) & (e[:, i] <= e1[-1]) & (e[:, j] >= e2[0]) & (e[:, j] <= e2[-1])
        sent = as_numpy(visited["delta"]).astype(np.float64) > 0.5 if projected else None
        for k in np.unique(mode):
            sel = inside & (mode == k)
            weight = f" (w={mode_weights[k]:.2f})" if mode_weights is not None and k < len(mode_weights) else ""
            color = MODE_COLORS[k % len(MODE_COLORS)]
            if not projected:
                data.append(dict(type="scattergl", x=e[sel, i], y=e[sel, j], mode="markers", name=f"mode {k + 1}{weight}",
                                 marker=dict(size=3, opacity=0.5, color=color)))
                continue
            for was_sent, symbol, what in ((True, "circle", "sent"), (False, "circle-open", "silent")):
                part = sel & (sent == was_sent)
                data.append(dict(type="scattergl", x=e[part, i], y=e[part, j], mode="markers",
                                 name=f"mode {k + 1}{weight} {what} (projected)",
                                 marker=dict(size=4, opacity=0.6, color=color, symbol=symbol)))
    layout = dict(title=dict(text=title or "Scheduling landscape"), legend=LEGEND_BELOW,
                  margin=dict(l=60, r=20, t=48, b=110),
                  xaxis=dict(AXIS, title=dict(text=name_i), range=[float(e1[0]), float(e1[-1])]),
                  yaxis=dict(AXIS, title=dict(text=name_j), range=[float(e2[0]), float(e2[-1])]))
    return figure(data, layout)


RUG_STEP = 0.12
"""1-D landscape: each mode's visited errors on their own row this far below P = 0 (mode k at -(k+1) x)."""


def landscape_line(land: Mapping, visited: Mapping | None = None, *, label: str = "x1",
                   mode_weights: Sequence[float] | None = None, title: str = "") -> go.Figure:
    """A 1-D scheduling landscape: P(transmit) against the error e, the transmit side shaded, and
    below it one row per noise mode of the errors met (filled = sent, open = silent)."""
    e1, prob = as_numpy(land["e1"]).astype(np.float32), as_numpy(land["prob"]).astype(np.float32).reshape(-1)
    name = f"e[{label}]"
    data = [dict(type="scatter", x=e1, y=prob, mode="lines", name="P(transmit)", fill="tozeroy",
                 fillcolor=TRANSMIT_RGB.replace("rgb", "rgba").replace(")", ", 0.45)"),
                 line=dict(color=TRANSMIT_COLOR, width=2),
                 hovertemplate=f"{name}=%{{x:.3g}}<br>P=%{{y:.2f}}<extra></extra>")]
    modes = 0
    if visited is not None and len(as_numpy(visited["e"])):
        e = as_numpy(visited["e"]).astype(np.float32)[:, 0]
        mode = as_numpy(visited["mode"]).astype(int)
        sent = as_numpy(visited["delta"]).astype(np.float64) > 0.5
        inside = (e >= e1[0]) & (e <= e1[-1])
        modes = int(mode.max()) + 1
        for k in range(modes):
            weight = f" (w={mode_weights[k]:.2f})" if mode_weights is not None and k < len(mode_weights) else ""
            color = MODE_COLORS[k % len(MODE_COLORS)]
            for was_sent, symbol, what in ((True, "circle", "sent"), (False, "circle-open", "silent")):
                part = inside & (mode == k) & (sent == was_sent)
                data.append(dict(type="scatter", x=e[part], y=np.full(int(part.sum()), -RUG_STEP * (k + 1), np.float32),
                                 mode="markers", name=f"mode {k + 1}{weight} {what}",
                                 marker=dict(size=6, opacity=0.5, color=color, symbol=symbol)))
    bottom = -RUG_STEP * (modes + 0.5)
    rows = [-RUG_STEP * (k + 1) for k in range(modes)]
    layout = dict(title=dict(text=title or "Scheduling landscape"), legend=LEGEND_BELOW,
                  margin=dict(l=70, r=20, t=48, b=110),
                  shapes=[dict(type="line", xref="paper", x0=0, x1=1, y0=0.5, y1=0.5,
                               line=dict(color="#999999", width=1, dash="dot"))],
                  xaxis=dict(AXIS, title=dict(text=name), range=[float(e1[0]), float(e1[-1])]),
                  yaxis=dict(AXIS, title=dict(text="P(transmit); below: errors met"), range=[bottom, 1.05],
                             tickvals=[*rows, 0.0, 0.5, 1.0],
                             ticktext=[f"mode {k + 1}" for k in range(modes)] + ["0", "0.5", "1"]))
    return figure(data, layout)


def transmit_share_by_mode(visited: Mapping) -> dict[int, float]:
    """Fraction of the visited errors of each noise mode on which the scheduler transmitted."""
    mode, delta = as_numpy(visited["mode"]).astype(int), as_numpy(visited["delta"]).astype(np.float64)
    return {int(k): float(delta[mode == k].mean()) for k in np.unique(mode)}


def landscape_at(land: Mapping, points) -> np.ndarray:
    """P(transmit) of the landscape grid cell nearest to each of ``points`` (M, 2) (in its dims)."""
    e1, e2, prob = as_numpy(land["e1"]), as_numpy(land["e2"]), as_numpy(land["prob"])
    pts = as_numpy(points).reshape(-1, 2)
    i = np.clip(np.searchsorted(e1, pts[:, 0]), 1, len(e1) - 1)
    i -= (pts[:, 0] - e1[i - 1]) < (e1[i] - pts[:, 0])
    j = np.clip(np.searchsorted(e2, pts[:, 1]), 1, len(e2) - 1)
    j -= (pts[:, 1] - e2[j - 1]) < (e2[j] - pts[:, 1])
    return prob[j, i]


# ------------------------------------------------------------------------------------------ Pareto
def pareto_figure(curves: Sequence[Mapping] = (), points: Sequence[Mapping] = (), *, title: str = "",
                  xaxis_title: str = "transmissions in 500 steps", yaxis_title: str = "J_500",
                  log_y: bool = True, y: str = "cost", lines: Sequence[Mapping] = ()) -> go.Figure:
    """A y quantity (``y``: ``cost`` for J_500 at one lambda, ``error`` for the discounted error
    alone) against transmissions.

    ``curves``: families swept over a parameter, each ``{"name", "transmissions" (K,), y (K,)}``
    with optional ``y + "_ci95"`` (K,), ``"labels"`` (K,) hover text, ``"dash"``, ``"color"``.
    ``points``: single pairs, each ``{"name", "transmissions", y}`` with optional
    ``y + "_ci95"``, ``"transmissions_ci95"``, ``"hover"``, ``"symbol"``, ``"color"``, ``"size"``.
    ``lines``: straight reference lines ``{"name", "x" (2,), "y" (2,)}`` (an iso-cost line), dashed.
    ``log_y``: the costs span orders of magnitude (rare transmissions cost a lot), so log by default.
    """
    data = []
    for c in curves:
        tx, val = as_numpy(c["transmissions"]).astype(np.float64), as_numpy(c[y]).astype(np.float64)
        order = np.argsort(tx, kind="stable")
        trace = dict(type="scatter", x=tx[order], y=val[order], mode="lines+markers", name=c["name"],
                     line=dict(dash=c.get("dash", "solid"), width=1.5), marker=dict(size=5))
        if c.get("color"):
            trace["line"]["color"] = trace["marker"]["color"] = c["color"]
        if c.get(y + "_ci95") is not None:
            trace["error_y"] = dict(type="data", array=as_numpy(c[y + "_ci95"]).astype(np.float64)[order],
                                    thickness=0.8, width=2)
        if c.get("labels") is not None:
            trace["text"] = [str(c["labels"][k]) for k in order]
            trace["hovertemplate"] = "%{text}<br>tx=%{x:.1f}, y=%{y:.4g}<extra>" + c["name"] + "</extra>"
        data.append(trace)
    for p in points:
        symbol = p.get("symbol", "star")
        outline = dict(width=2, color=p.get("color", "#333333")) if symbol.endswith("-open") else \
            dict(width=1, color="#333333")
        trace = dict(type="scatter", x=[float(p["transmissions"])], y=[float(p[y])], mode="markers",
                     name=p["name"], marker=dict(symbol=symbol, size=p.get("size", 14), line=outline))
        if p.get("color"):
            trace["marker"]["color"] = p["color"]
        if p.get("hover"):
            trace["text"] = [p["hover"]]
            trace["hovertemplate"] = "%{text}<extra>" + p["name"] + "</extra>"
        for key, axis in ((y + "_ci95", "error_y"), ("transmissions_ci95", "error_x")):
            v = p.get(key)
            if v is not None and np.isfinite(v):
                trace[axis] = dict(type="data", array=[float(v)])
        data.append(trace)
    for ln in lines:
        data.append(dict(type="scatter", x=as_numpy(ln["x"]).astype(np.float64), y=as_numpy(ln["y"]).astype(np.float64),
                         mode="lines", name=ln["name"], hoverinfo="skip",
                         line=dict(dash=ln.get("dash", "dash"), width=1.2, color=ln.get("color", "#555555"))))
    layout = dict(title=dict(text=title or "Pareto"), xaxis=dict(AXIS, title=dict(text=xaxis_title)),
                  yaxis=dict(AXIS, title=dict(text=yaxis_title + (" (log)" if log_y else "")),
                             type="log" if log_y else "linear", **(dict(tickformat=LOG_TICKS) if log_y else {})),
                  legend=LEGEND_BELOW, margin=dict(l=60, r=20, t=40, b=150))
    return figure(data, layout)


def iso_cost_line(lam: float, cost: float, sent_per_transmission: float, tx_range: tuple[float, float],
                  *, points: int = 60) -> dict:
    """The line ``error = cost - lam * sent`` of constant J_500 = ``cost`` in the (transmissions,
    discounted error) plane; ``sent = sent_per_transmission x transmissions`` (the discount's mean
    weight over the episode). Only its part with error > 0 is kept. For :func:`pareto_figure`'s ``lines``."""
    tx = np.linspace(max(0.0, tx_range[0]), max(tx_range[1], tx_range[0] + 1e-9), points)
    err = cost - lam * sent_per_transmission * tx
    keep = err > 0
    return {"name": f"iso-cost J = {cost:.4g} at lambda {lam:g}", "x": tx[keep], "y": err[keep], **STYLES["iso"]}


# ---------------------------------------------------------------------------------------- training
def _phase_spans(steps: np.ndarray, phases: list[str], phase: str) -> list[tuple[float, float]]:
    """(first, last) iteration of each run of consecutive ``phase`` entries."""
    spans, start = [], None
    for k, ph in enumerate(phases + [""]):
        if ph == phase and start is None:
            start = k
        elif ph != phase and start is not None:
            spans.append((float(steps[max(start - 1, 0)]), float(steps[k - 1])))
            start = None
    return spans


def training_figure(history: Sequence[Mapping], *, title: str = "",
                    baselines: Mapping[str, float] | None = None) -> go.Figure:
    """Validation J, transmission rate and PPO diagnostics over the iterations of a run.

    ``history``: progress dicts (keys of :data:`TRAINING_PANELS`, ``phase``, ``done_iterations``);
    missing or None values are left out, and the PPO diagnostics are drawn only for the PPO phases
    (:data:`PPO_PHASES`; the estimator phases, shaded, do not measure them). ``baselines``: name ->
    validation-scale J drawn as horizontal lines on the J panel where they fall on its axis (which spans the
    curve), else named in a note. The x axis counts finished iterations.
    """
    layout, refs = grid(2, 3, titles=[t for _, t in TRAINING_PANELS], vspace=0.16, hspace=0.1)
    steps = np.array([h.get("done_iterations", k) for k, h in enumerate(history)], dtype=np.float64)
    phases = [str(h.get("phase", "")) for h in history]
    ppo = np.array([ph in PPO_PHASES for ph in phases], dtype=bool)
    data = []
    for idx, (key, _) in enumerate(TRAINING_PANELS):
        vals = np.array([np.nan if h.get(key) is None else float(h[key]) for h in history], dtype=np.float64)
        keep = np.isfinite(vals) & (ppo if idx >= 2 else True)
        xa, ya = refs[idx]
        data.append(dict(type="scatter", x=steps[keep], y=vals[keep], mode="lines+markers", name=key,
                         showlegend=False, text=[p for p, k in zip(phases, keep) if k],
                         marker=dict(size=3), line=dict(width=1.2), xaxis=xa, yaxis=ya))
    shapes = []
    for lo, hi in _phase_spans(steps, phases, "estimator"):
        for xa, ya in refs:
            shapes.append(dict(type="rect", xref=xa, yref=f"{ya} domain", x0=lo, x1=hi, y0=0, y1=1,
                               fillcolor=ESTIMATOR_SHADE, line=dict(width=0), layer="below"))
    Js = np.array([float(h["J"]) for h in history if h.get("J") is not None and np.isfinite(h["J"])])
    if len(Js):  # the J axis spans the curve (a flat line at the baselines' scale says nothing)
        lo, hi = float(Js.min()), float(Js.max())
        pad = max(0.08 * (hi - lo), 0.005 * max(abs(hi), 1e-9))
        layout["yaxis"]["range"] = [lo - pad, hi + pad]
    off_scale = []
    for k, (name, J) in enumerate((baselines or {}).items()):
        if J is None or not np.isfinite(J) or not len(steps):
            continue
        if len(Js) and not (layout["yaxis"]["range"][0] <= J <= layout["yaxis"]["range"][1]):
            off_scale.append(f"{name} {J:.4g} ({'above' if J > layout['yaxis']['range'][1] else 'below'})")
            continue
        color = MODE_COLORS[(k + 2) % len(MODE_COLORS)]
        data.append(dict(type="scatter", x=[float(steps.min()), float(max(steps.max(), steps.min() + 1))],
                         y=[float(J)] * 2, mode="lines", name=name, showlegend=False, hoverinfo="name+y",
                         line=dict(dash="dash", width=1, color=color), xaxis=refs[0][0], yaxis=refs[0][1]))
        layout["annotations"].append(dict(text=name, x=float(steps.max()), y=float(J), xref=refs[0][0],
                                          yref=refs[0][1], xanchor="right", yanchor="bottom", showarrow=False,
                                          font=dict(size=9, color=color)))
    if off_scale:
        layout["annotations"].append(dict(text="off this scale: " + "<br>".join(off_scale), x=0.99, y=0.99,
                                          xref=f"{refs[0][0]} domain", yref=f"{refs[0][1]} domain", xanchor="right",
                                          yanchor="top", showarrow=False, align="right", font=dict(size=9, color="#555")))
    layout["shapes"] = shapes
    for idx in range(3, 6):
        layout[f"xaxis{_axis_id(idx + 1)}"]["title"] = dict(text="iteration")
    if not title:
        last = history[-1] if history else {}
        title = (f"Training: {last.get('done_iterations', 0)}/{last.get('total_iterations', 0)} iterations, "
                 f"phase {last.get('phase', '-')} (estimator phases shaded)") if history else "Training: no run yet"
    layout["title"] = dict(text=title)
    layout["showlegend"] = False
    return figure(data, layout)


# ------------------------------------------------------------------------------ table and exports
def format_interval(mean: float, half: float | None, *, digits: int = 2) -> str:
    """``mean +- half`` with the half-width to ``digits`` significant digits and the mean to the
    same decimal place (90.6 +- 0.57, 7560 +- 54); the mean alone (4 significant digits) without
    a finite half-width; ``+- 0`` where the episodes do not differ at all."""
    if mean is None or not np.isfinite(mean):
        return "not finite"
    if half is None or not np.isfinite(half):
        return f"{mean:.4g}"
    if half <= 1e-9 * max(1.0, abs(mean)):  # no spread at all (always transmitting): rounding noise
        return f"{mean:.6g} ± 0"
    decimals = max(0, digits - 1 - int(np.floor(np.log10(half))))
    return f"{mean:.{decimals}f} ± {half:.{decimals}f}"


RESULT_COLUMNS = ("method", "J_500", "J_500_ci95", "diff_vs_pair", "diff_vs_pair_ci95", "transmissions",
                  "transmissions_ci95", "error_per_step", "episodes", "seed", "lam")
"""Columns of :func:`results_csv` (the keys of a result row)."""


def results_markdown(rows: Sequence[Mapping], *, title: str = "") -> str:
    """The results table as markdown: J_500 with its interval, the paired difference to the pair
    (the first row), transmissions and error per step. ``rows`` have the keys of RESULT_COLUMNS."""
    head = "| method | J_500 | J − J(pair), paired | transmissions | error/step |\n|---|---|---|---|---|"
    lines = [f"**{title}**\n" if title else "", head]
    for r in rows:
        diff = "—" if r.get("diff_vs_pair") is None else format_interval(r["diff_vs_pair"], r.get("diff_vs_pair_ci95"))
        lines.append(f"| {r['method']} | {format_interval(r['J_500'], r.get('J_500_ci95'))} | {diff} | "
                     f"{format_interval(r['transmissions'], r.get('transmissions_ci95'))} | "
                     f"{r['error_per_step']:.4g} |")
    return "\n".join(line for line in lines if line)


def results_csv(rows: Sequence[Mapping]) -> str:
    """The results table as CSV (full precision), one row per method."""
    import csv
    import io
    out = io.StringIO()
    w = csv.DictWriter(out, fieldnames=RESULT_COLUMNS, extrasaction="ignore", lineterminator="\n")
    w.writeheader()
    for r in rows:
        w.writerow({k: ("" if r.get(k) is None else r.get(k)) for k in RESULT_COLUMNS})
    return out.getvalue()


def standalone_html(figs: Mapping[str, go.Figure], *, title: str = "calm-viz", table_md: str = "") -> str:
    """One self-contained HTML page (plotly.js inlined, works offline) with every figure in ``figs``
    and, if given, the results table (as preformatted markdown)."""
    import html
    parts = [f"<!doctype html><html><head><meta charset='utf-8'><title>{html.escape(title)}</title></head><body>",
             f"<h1>{html.escape(title)}</h1>"]
    if table_md:
        parts.append(f"<pre>{html.escape(table_md)}</pre>")
    first = True
    for name, fig in figs.items():
        parts.append(f"<h2>{html.escape(name)}</h2>")
        parts.append(fig.to_html(include_plotlyjs=first, full_html=False))
        first = False
    parts.append("</body></html>")
    return "\n".join(parts)
