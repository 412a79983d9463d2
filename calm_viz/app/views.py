"""Text and figures the dashboard shows, and the parsing of what a user types: pure functions, no GUI.

* :func:`format_status`, :func:`format_progress`, :func:`format_runs`: markdown for the status line,
  the progress line and the list of this session's runs.
* :func:`landscape_title`: the landscape's title with each mode's transmit share, wrapped so that it
  fits any number of modes.
* :func:`pareto_figure`, :func:`landscape_figure`, :func:`trajectory_figure`, :func:`training_baselines`:
  what each plot shows of an evaluation (the server only sends them).
* :func:`parse_lambda`, :func:`parse_seed`: typed text (scientific notation included) to a value, or
  a ValueError that says what is accepted (:data:`calm_viz.config.SEED`: the range every seed has; a
  lambda within the slider's range, at most :data:`calm_viz.config.LAM_MAX`); nothing is rounded,
  clamped or changed silently.
"""

from __future__ import annotations

import math
from pathlib import Path

import numpy as np

from .. import figures
from ..config import LAM_MAX, SEED, Bound
from .evaluation import Evaluation, Progress, Status
from .runs import SOURCE_CONDITIONED, SOURCE_NONE, SOURCE_PRETRAINED

VIEW_ERROR, VIEW_COST = "error vs transmissions (no lambda)", "J_500 at lambda"
"""The two Pareto views."""
TITLE_MODES_PER_LINE = 2
"""Landscape title: this many modes' transmit shares per line."""


def weights_label(scenario) -> str:
    return "(" + ", ".join(f"{w:.2f}" for w in scenario.noise.weights.tolist()) + ")"


def landscape_title(what: str, scenario, visited: dict, note: str = "") -> str:
    """``Landscape: CALM (x) · transmits on`` then, two modes a line, ``33% of mode-1 errors (w 0.30)``."""
    share = figures.transmit_share_by_mode(visited)
    w = scenario.noise.weights.tolist()
    parts = [f"{100 * share[k]:.0f}% of mode {k + 1} (w {w[k]:.2f})" for k in sorted(share) if k < len(w)]
    rows = [", ".join(parts[i:i + TITLE_MODES_PER_LINE]) for i in range(0, len(parts), TITLE_MODES_PER_LINE)]
    head = f"Landscape: {what} · transmits on"
    # each line break follows a space, so the title's text (plotly puts each line in its own tspan) reads
    # "transmits on 50% of mode 1", not "transmits on50% ..."
    return head + " <br>" + ", <br>".join(rows) + (f" <br><i>{note}</i>" if note else "")


def parse_lambda(text: str, maximum: float = LAM_MAX) -> float:
    """A lambda typed as text (``0.001``, ``1e-3``, ``4.5E2``), a finite number in 0..maximum (the
    dashboard's: the slider's range; never beyond :data:`calm_viz.config.LAM_MAX`)."""
    return Bound(float, 0.0, min(float(maximum), LAM_MAX)).parse("lambda", text)


def parse_seed(text: str) -> int:
    """A seed typed as text (``42``, or ``1e6`` for an integer in scientific notation), checked by
    :data:`calm_viz.config.SEED`; ``1.5`` or ``2**64`` are refused."""
    raw = str(text).strip()
    try:
        return SEED.parse("seed", raw)
    except ValueError:
        try:
            f = float(raw)
        except ValueError:
            raise SEED.fail("seed", repr(raw[:40])) from None
        if not (math.isfinite(f) and f.is_integer()):
            raise SEED.fail("seed", repr(raw[:40])) from None
        return SEED.check("seed", int(f))


def format_status(status: Status) -> str:
    """The status line (markdown)."""
    lines = []
    if status.J is not None and not math.isfinite(status.J):
        lines.append("⚠️ **J_500** is not finite: the estimate ran away in some episodes")
    elif status.J is not None:
        lines.append(f"**J_500** {figures.format_interval(status.J, status.J_ci95)} · **transmissions** "
                     f"{status.transmissions:.1f}/500 (rate {status.transmission_rate:.3f}) · {status.episodes} episodes")
    if status.source == SOURCE_NONE:
        lines.append("**pair**: none yet — showing **offset + threshold** (the closed form, fitted at these "
                     "settings); press Train (budget `conditioned`: one pair for every setting nearby)")
    elif status.box is not None:
        who = f"conditioned `{status.name}`" if status.source == SOURCE_CONDITIONED else \
            f"conditioned, trained now ({status.name})"
        how = ("bound at these settings" if not status.refined else
               "polished at these settings" if status.fast else
               "quick-refined at these settings" if status.quick else "refined at these settings")
        lines.append(f"**pair**: {who}, {how} (box: {status.box})")
    else:
        who = f"pretrained `{status.name}`" if status.source == SOURCE_PRETRAINED else f"trained now ({status.name})"
        if status.trained_for_settings:
            lines.append(f"**pair**: {who}, trained for these settings")
        else:
            near = "**nearest pair**" if status.nearest else "**pair**"
            lines.append(f"{near}: {who}, **not trained for these settings** "
                         f"(trained for {status.trained_for}; press Train)")
    lines.append(f"settings: {status.scenario}")
    if status.diverged:
        lines.append(f"⚠️ {status.diverged} episodes diverged (states clamped)")
    if status.state == "training":
        lines.append("_training ..._")
    elif status.state == "evaluating":
        lines.append("_refining ..._")
    return "  \n".join(lines)


def format_progress(p: Progress) -> str:
    """The progress line: live numbers while running, and what a run ended as once it has."""
    J = "-" if p.J is None else f"{p.J:.4g}"
    if p.state == "running":
        eta = "-" if p.eta_s is None else f"{p.eta_s:.0f} s"
        return (f"**{p.phase}** (outer {p.outer}), {p.done}/{p.total} iterations, ETA {eta}, "
                f"validation J {J}, {p.steps_per_s:.0f} steps/s")
    ended = {"finished": "finished", "stopped": "**stopped**", "failed": "**failed**"}.get(p.state, p.state)
    return f"{ended} after {p.done}/{p.total} iterations, validation J {J}"


AUTO_RUNS_LISTED = 3
"""Auto-train runs listed (and offered in the Run menu) beyond those in use: the newest ones; the
others are counted (an exploring user can start dozens)."""


def listed_runs(runs: list, current_name: str = "") -> tuple[list, int]:
    """(runs to list, newest first; auto-train runs left out): every Train run, the newest
    AUTO_RUNS_LISTED auto-train runs, and any auto-train run adopted or on display."""
    newest = list(reversed(runs))
    autos = [r for r in newest if r.auto]
    keep = {id(r) for r in autos[:AUTO_RUNS_LISTED]} | {id(r) for r in autos if f"run #{r.id}" == current_name}
    shown = [r for r in newest if not r.auto or id(r) in keep]
    return shown, len(newest) - len(shown)


def format_runs(runs: list, current_name: str = "") -> str:
    """This session's runs as a markdown list (newest first; auto-train runs capped, :func:`listed_runs`).
    "validation J" is each run's best J on its own validation episodes (500 steps, another seed than
    the evaluation's), not the J_500 of the status line."""
    if not runs:
        return "_no runs yet: Train (or auto-train) adds one here_"
    shown, hidden = listed_runs(runs, current_name)
    lines = []
    for run in shown:
        saved = f" · saved `{run.saved_to}`" if run.saved_to else ""
        auto = " · auto" if run.auto else ""
        lines.append(f"- {run.label} · {run.done}/{run.total} iterations{auto}{saved}")
    if hidden:
        lines.append(f"- _and {hidden} older auto-train runs (kept, not listed)_")
    lines.append("\n_validation J: the run's best J on its own validation episodes (not the status line's J_500)_")
    return "\n".join(lines)


def save_command(path, system_spec: dict | None = None) -> str:
    """The command that evaluates a saved run as it was trained (its own scenario, lambda and weights),
    runnable as printed: the path absolute and quoted for a shell."""
    import shlex

    from ..steps import spec_is_trusted
    arg = shlex.quote(f"checkpoint:{Path(path).resolve()}")
    command = f"calm-viz evaluate --scheduler {arg} --estimator {arg}"
    if system_spec and not spec_is_trusted(system_spec):
        command += " --scenario-file YOUR_SCENARIO_FILE"  # its step function is not a trusted one
    return command


def pareto_figure(ev: Evaluation, view: str = VIEW_ERROR):
    """The Pareto plot of an evaluation: the error against transmissions with the iso-cost line
    (VIEW_ERROR), or J_500 at lambda (VIEW_COST)."""
    s = ev.scenario
    what = f"lambda = {s.lam:g}, weights {weights_label(s)}<br>{ev.stage} stage: {ev.status.episodes} episodes, " \
           f"seed {ev.settings.seed}"
    if view == VIEW_COST:
        return figures.pareto_figure(ev.curves, ev.points, title=f"Pareto: J_500 at lambda<br>{what}")
    return figures.pareto_figure(ev.curves, ev.points, y="error", lines=[ev.iso] if ev.iso else [],
                                 yaxis_title="discounted error sum (J_500 without lambda)",
                                 title=f"Pareto: error vs transmissions, iso-cost line<br>{what}")


def landscape_figure(ev: Evaluation, what: str):
    """The scheduling landscape of an evaluation (a slice, with the visited errors projected, for n > 2)."""
    s = ev.scenario
    note = ""
    if s.system.dim > 2:
        through = ev.landscape.get("through", -1)
        w = s.noise.weights.tolist()
        likely = ", the likely mode" if through == int(np.argmax(w)) else ", not the likely mode"
        note = ("slice with the other coordinates at 0" if through < 0 else
                f"slice through mode {through + 1}'s mean visited error (w {w[through]:.2f}{likely})") + \
            "; dots: visited errors projected (filled = sent, open = silent)"
    elif s.system.dim == 1:
        note = "below: each mode's errors met (filled = sent, open = silent)"
    return figures.landscape_figure(ev.landscape, ev.visited, labels=s.system.state_labels,
                                    mode_weights=s.noise.weights.tolist(), projected=s.system.dim > 2,
                                    title=landscape_title(what, s, ev.visited, note))


def trajectory_figure(ep: dict):
    """One episode's states, estimates and transmissions."""
    # nothing here depends on lambda, so a lambda move does not resend (and redraw) this figure
    title = (f"Trajectory: episode {ep['index']} of seed {ep['seed']}, {int(np.sum(ep['delta']))} transmissions "
             f"in {len(ep['delta'])} steps")
    return figures.trajectory_figure(ep["x"], ep["xhat"], ep["delta"], labels=ep["labels"], title=title)


def training_baselines(ev: Evaluation | None) -> dict:
    """The baselines' J_500 of the last evaluation, as reference lines on the Training plot."""
    if ev is None:
        return {}
    return {f"{r['method']} (evaluation)": r["J_500"] for r in ev.table[1:]
            if r["method"].startswith(("best threshold", "PPO"))}
