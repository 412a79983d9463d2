"""Seconds to refine a shipped conditioned pair at one setting: the quick refinement
(``calm_viz.refine.quick_refined_at``) against the full one (``refined_at``) in the same run, the quick one
without its winner's threshold probes (``refine.QUICK_WINNER_PROBES`` off), and the full one with each
episode's threshold recomputed at every step (as before ``conditioned.THRESHOLDS_ONCE``).

    python benchmarks/refine.py                 # pendulum-3mode and tracking, 3 held-out settings each
    python benchmarks/refine.py --only vdp-2mode --settings 2

One torch thread. Prints each setting's seconds four ways and the ratios of the medians (quick / full,
quick / quick without the winner's probes, full / full at every step); the full refinement's answer is
the same both ways (checked). The quick one probes its winner's threshold only where an expert
candidate wins, so its time is one of two.
"""

from __future__ import annotations

import argparse
import statistics
import time
from unittest import mock

import torch

from calm_viz import conditioned, pretrained, refine
from calm_viz.heldout import heldout_settings
from calm_viz.refine import quick_refined_at, refined_at


def timed(fn, pair, lam, w, per_step: bool = False, winner_probes: bool = True):
    with mock.patch.object(conditioned, "THRESHOLDS_ONCE", not per_step), \
            mock.patch.object(refine, "QUICK_WINNER_PROBES", winner_probes):
        t0 = time.perf_counter()
        out = fn(pair, lam, w)
        return time.perf_counter() - t0, out


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--only", nargs="+", default=["pendulum-3mode", "tracking-4mode-lam15"], metavar="PRESET")
    ap.add_argument("--settings", type=int, default=3)
    args = ap.parse_args()
    torch.set_num_threads(1)
    print("| system | setting | quick s | quick, no winner probes s | full s | full, thresholds at every step s | "
          "quick / full |")
    print("|---|---|---|---|---|---|---|")
    for preset in args.only:
        pair = pretrained.load_conditioned_entry(pretrained.entry_named(pretrained.conditioned_name(preset)))
        quick, bare, full, slow = [], [], [], []
        for lam, w in heldout_settings(pair.box, args.settings):
            q, _ = timed(quick_refined_at, pair, lam, w)
            n, _ = timed(quick_refined_at, pair, lam, w, winner_probes=False)
            a, pa = timed(refined_at, pair, lam, w)
            b, pb = timed(refined_at, pair, lam, w, per_step=True)
            assert pa.meta["refined"]["candidates"] == pb.meta["refined"]["candidates"]  # the same answer
            quick.append(q)
            bare.append(n)
            full.append(a)
            slow.append(b)
            print(f"| {preset} | λ {lam:.3g}, w ({', '.join(f'{v:.2f}' for v in w)}) | {q:.2f} | {n:.2f} | {a:.2f} | "
                  f"{b:.2f} | {q / a:.2f} |", flush=True)
        mq, mn, mf, ms = (statistics.median(v) for v in (quick, bare, full, slow))
        print(f"| {preset} | median | {mq:.2f} | {mn:.2f} (quick / this: {mq / mn:.2f}) | {mf:.2f} | {ms:.2f} "
              f"(full / this: {mf / ms:.2f}) | {mq / mf:.2f} |")


if __name__ == "__main__":
    main()
