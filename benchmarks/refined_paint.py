"""Seconds from a new setting to the dashboard's session painting a refined pair there: the quick
refinement's landscape (``Session._evaluate``) against the full refinement's (``Session._settle_in``),
in the same run, and the next slider step's first paint (prepared while idle: ``Session._prefetch``).

    python benchmarks/refined_paint.py                          # pendulum-3mode and tracking, 3 held-out settings each
    python benchmarks/refined_paint.py --only vdp-2mode --settings 2
    python benchmarks/refined_paint.py --jump                   # the setting typed in (a Jump: no wait for more input)

The session runs headless as ``calm-viz serve`` sets it up (refine on, full delay 0.4 s, weight steps 0.01,
one torch thread), with a view that records when each stage is handed to it (the figures' transfer
to a browser is not included: ``benchmarks/dashboard.py`` times that). Per setting: the first quick
stage (the plain binding), the fast polish's paint (``refine.fast_polished_at``, right after it, where it
beat the plain binding), the quick refinement's paint (where it changed the pair), the full refinement's
paint, and the ratio of the two last refined paints' medians. By default the
new setting arrives as a slider's does (an Evaluate: the refinement waits 0.4 s for more input);
``--jump``, as a typed lambda, Flip or a new scenario's does (a Jump: it does not wait).
"""

from __future__ import annotations

import argparse
import statistics
import time
from types import SimpleNamespace

import torch

from calm_viz import pretrained
from calm_viz.app.session import Session
from calm_viz.app.settings import Settings, lambda_range
from calm_viz.app.worker import Evaluate, Jump, Task
from calm_viz.heldout import heldout_settings


class Clock:
    """A View that records (seconds since ``t0``, stage, refined mode) of each evaluation."""

    def __init__(self):
        self.t0, self.shown = time.perf_counter(), []

    def show_evaluation(self, ev):
        mode = (self.session.current.pair.meta.get("refined") or {}) if self.session.current.pair is not None else {}
        self.shown.append((time.perf_counter() - self.t0, ev.stage, ev.status.refined, mode.get("mode")))

    def __getattr__(self, name):  # the other reports are not timed
        return lambda *a, **k: None


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--only", nargs="+", default=["pendulum-3mode", "tracking-4mode-lam15"], metavar="PRESET")
    ap.add_argument("--settings", type=int, default=3)
    ap.add_argument("--jump", action="store_true", help="the new setting as a typed value (a Jump), not a slider's")
    args = ap.parse_args()
    arrive = Jump if args.jump else Evaluate
    torch.set_num_threads(1)
    idle = SimpleNamespace(has_pending=lambda: False)
    print("| system | setting | plain painted s | polished painted s | quick-refined painted s | fully refined painted s | "
          "next step painted s (refined) |")
    print("|---|---|---|---|---|---|---|")
    for preset in args.only:
        cond = pretrained.load_conditioned_entry(pretrained.entry_named(pretrained.conditioned_name(preset)))
        view = Clock()
        session = Session(view, full_delay=0.4, refine=True, prefetch_step=0.01)
        view.session = session
        base = pretrained.entry_scenario(pretrained.entry_named(pretrained.conditioned_name(preset)))
        step = lambda_range(base.lam)[1]
        quick, full, fast, first = [], [], [], []
        for lam, w in heldout_settings(cond.box, args.settings):
            lam = round(lam / step) * step  # on the slider's grid, as the dashboard's steps are
            here = Settings(preset, None, lam, tuple(w), lam_step=step)
            view.t0, view.shown = time.perf_counter(), []
            session.handle(Task(idle, arrive(here)))
            plain = view.shown[0][0]
            fp = next((t for t, stage, refined, mode in view.shown if refined and mode == "fast"), None)
            q = next((t for t, stage, refined, mode in view.shown if refined and mode == "quick"), None)
            f = next((t for t, stage, refined, mode in view.shown if refined and mode == "full"), None)
            view.t0, view.shown = time.perf_counter(), []
            session.handle(Task(SimpleNamespace(has_pending=lambda: len(view.shown) > 0), Evaluate(
                Settings(preset, None, lam + step, tuple(w), lam_step=step))))
            nxt = view.shown[0]
            first.append(plain)
            fast += [fp] if fp is not None else []
            quick += [q] if q is not None else []
            full += [f] if f is not None else []
            cell = lambda v: "- (plain kept)" if v is None else f"{v:.2f}"  # noqa: E731
            print(f"| {preset} | λ {lam:.4g}, w ({', '.join(f'{v:.2f}' for v in w)}) | {plain:.2f} | {cell(fp)} | "
                  f"{cell(q)} | {cell(f)} | {nxt[0]:.2f} ({'refined' if nxt[2] else 'plain'}) |", flush=True)
        med = lambda v: f"{statistics.median(v):.2f}" if v else "-"  # noqa: E731
        print(f"| {preset} | median | {med(first)} | {med(fast)} | {med(quick)} | {med(full)} | "
              + (f"quick / full: {statistics.median(quick) / statistics.median(full):.2f} |" if quick and full else "|"))


if __name__ == "__main__":
    main()
