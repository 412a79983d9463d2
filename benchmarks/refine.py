"""Seconds to refine a shipped conditioned pair at one setting: the plain binding (``ConditionedPair.at``),
the fast polish (``calm_viz.refine.fast_polished_at``, the dashboard's second paint), the quick refinement
(``quick_refined_at``) and the full one (``refined_at``) in the same run; the quick one without the fast
polish's candidate (``refine.QUICK_FAST`` off), the full one without its polish's path and cold restarts
(``refine.POLISH_PATH``, ``refine.POLISH_RESTARTS`` off, as before them), and the full one with each
episode's threshold recomputed at every step (as before ``conditioned.THRESHOLDS_ONCE``).

    python benchmarks/refine.py                 # pendulum-3mode and tracking, 3 held-out settings each
    python benchmarks/refine.py --only vdp-2mode --settings 2

One torch thread. Prints each setting's seconds seven ways and the ratios of the medians (fast / plain
binding, quick / full, quick / quick without the fast candidate, full / full without the path, full / full
at every step); the full
refinement's answer is the same both ways (checked). The quick one probes its winner's threshold only
where an expert candidate wins, so its time is one of two.
"""

from __future__ import annotations

import argparse
import statistics
import time
from unittest import mock

import torch

from calm_viz import conditioned, pretrained, refine
from calm_viz.heldout import heldout_settings
from calm_viz.refine import fast_polished_at, quick_refined_at, refined_at


def timed(fn, pair, lam, w, per_step: bool = False, fast: bool = True, path: bool = True):
    with mock.patch.object(conditioned, "THRESHOLDS_ONCE", not per_step), mock.patch.object(refine, "QUICK_FAST", fast), \
            mock.patch.object(refine, "POLISH_PATH", path), mock.patch.object(refine, "POLISH_RESTARTS", path):
        t0 = time.perf_counter()
        out = fn(pair, lam, w)
        return time.perf_counter() - t0, out


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--only", nargs="+", default=["pendulum-3mode", "tracking-4mode-lam15"], metavar="PRESET")
    ap.add_argument("--settings", type=int, default=3)
    args = ap.parse_args()
    torch.set_num_threads(1)
    print("| system | setting | plain binding s | fast polish s | quick s | quick, no fast candidate s | full s | "
          "full, no path or restarts s | full, thresholds at every step s | quick / full |")
    print("|---|---|---|---|---|---|---|---|---|---|")
    for preset in args.only:
        pair = pretrained.load_conditioned_entry(pretrained.entry_named(pretrained.conditioned_name(preset)))
        plain, fast, quick, bare, full, short, slow = [], [], [], [], [], [], []
        for lam, w in heldout_settings(pair.box, args.settings):
            p, _ = timed(lambda c, a, b: c.at(a, b), pair, lam, w)
            f, _ = timed(fast_polished_at, pair, lam, w)
            q, _ = timed(quick_refined_at, pair, lam, w)
            n, _ = timed(quick_refined_at, pair, lam, w, fast=False)
            a, pa = timed(refined_at, pair, lam, w)
            c, _ = timed(refined_at, pair, lam, w, path=False)
            b, pb = timed(refined_at, pair, lam, w, per_step=True)
            assert pa.meta["refined"]["candidates"] == pb.meta["refined"]["candidates"]  # the same answer
            for v, x in zip((plain, fast, quick, bare, full, short, slow), (p, f, q, n, a, c, b)):
                v.append(x)
            print(f"| {preset} | λ {lam:.3g}, w ({', '.join(f'{v:.2f}' for v in w)}) | {p:.3f} | {f:.3f} | {q:.2f} | "
                  f"{n:.2f} | {a:.2f} | {c:.2f} | {b:.2f} | {q / a:.2f} |", flush=True)
        mp, mfa, mq, mn, mf, mc, ms = (statistics.median(v) for v in (plain, fast, quick, bare, full, short, slow))
        print(f"| {preset} | median | {mp:.3f} | {mfa:.3f} (fast / plain: {mfa / mp:.0f}) | {mq:.2f} | {mn:.2f} "
              f"(quick / this: {mq / mn:.2f}) | {mf:.2f} | {mc:.2f} (full / this: {mf / mc:.2f}) | {ms:.2f} "
              f"(full / this: {mf / ms:.2f}) | {mq / mf:.2f} |")

if __name__ == "__main__":
    main()
