"""Seconds to refine a shipped conditioned pair at one setting (``calm_viz.refine.refined_at``), with each
episode's threshold computed once per rollout (the code as it is, in inference mode) and, as the baseline in
the same run, recomputed at every step (as before: ``conditioned.THRESHOLDS_ONCE`` off).

    python benchmarks/refine.py                 # pendulum-3mode and tracking, 3 held-out settings each
    python benchmarks/refine.py --only vdp-2mode --settings 2

One torch thread. Prints each setting's seconds both ways and the ratio of the medians; the refined pairs
are the same both ways (checked).
"""

from __future__ import annotations

import argparse
import statistics
import time
from unittest import mock

import torch

from calm_viz import conditioned, pretrained
from calm_viz.heldout import heldout_settings
from calm_viz.refine import refined_at


def timed(pair, lam, w, per_step: bool):
    with mock.patch.object(conditioned, "THRESHOLDS_ONCE", not per_step):
        t0 = time.perf_counter()
        out = refined_at(pair, lam, w)
        return time.perf_counter() - t0, out


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--only", nargs="+", default=["pendulum-3mode", "tracking-4mode-lam15"], metavar="PRESET")
    ap.add_argument("--settings", type=int, default=3)
    args = ap.parse_args()
    torch.set_num_threads(1)
    print("| system | setting | once per rollout s | every step s | ratio |")
    print("|---|---|---|---|---|")
    for preset in args.only:
        pair = pretrained.load_conditioned_entry(pretrained.entry_named(pretrained.conditioned_name(preset)))
        fast, slow = [], []
        for lam, w in heldout_settings(pair.box, args.settings):
            a, pa = timed(pair, lam, w, per_step=False)
            b, pb = timed(pair, lam, w, per_step=True)
            assert pa.meta["refined"]["candidates"] == pb.meta["refined"]["candidates"]  # the same answer
            fast.append(a)
            slow.append(b)
            print(f"| {preset} | λ {lam:.3g}, w ({', '.join(f'{v:.2f}' for v in w)}) | {a:.2f} | {b:.2f} | {a / b:.2f} |", flush=True)
        print(f"| {preset} | median | {statistics.median(fast):.2f} | {statistics.median(slow):.2f} | "
              f"{statistics.median(fast) / statistics.median(slow):.2f} |")


if __name__ == "__main__":
    main()
