"""Wall time for CALM on pendulum-2mode to come within 2% of its final J_500, on one torch thread.

    python benchmarks/train.py            # fast and paper budgets (the paper budget takes minutes)
    python benchmarks/train.py --fast-only

The J curve is the validation J_500 of the best pair so far over every start of the multi-start
training (128 or 256 held-out episodes, 500 steps), which is what training returns; the time includes
the offset fit and validation. The final pair is also evaluated on
200 episodes with seed 0. Prints the ratio paper / fast for both times.
"""

from __future__ import annotations

import argparse
import time

import torch

from calm_viz.metrics import evaluate
from calm_viz.presets import PAPER_RESULTS
from calm_viz.scenarios import get_scenario
from calm_viz.train import get_budget, train

SCENARIO = "pendulum-2mode"


def run(budget: str, seed: int = 0):
    s = get_scenario(SCENARIO)
    curve = []
    t0 = time.perf_counter()

    def cb(p):
        if p["best_J"] is not None:
            best = min(p["best_J"], curve[-1][1]) if curve else p["best_J"]
            curve.append((time.perf_counter() - t0, best))

    res = train(s, get_budget(budget), seed=seed, callback=cb)
    total = time.perf_counter() - t0
    final = curve[-1][1]
    t_2pct = next(t for t, J in curve if J <= 1.02 * final)
    ev = evaluate(s, res.pair.scheduler, res.pair.estimator, episodes=200, seed=0)
    print(f"{budget:>6}: within 2% of final after {t_2pct:7.1f} s (total {total:7.1f} s); "
          f"validation J_500 {final:.1f}; eval J_500 {ev['cost_mean']:.1f} +- {ev['cost_ci95']:.1f}, "
          f"transmissions {ev['transmissions_mean']:.1f} (200 episodes, seed 0)", flush=True)
    return t_2pct, total, ev


def main():
    ap = argparse.ArgumentParser()
    ap.add_argument("--fast-only", action="store_true")
    ap.add_argument("--seed", type=int, default=0)
    args = ap.parse_args()
    torch.set_num_threads(1)
    paper_tx, paper_J = PAPER_RESULTS[SCENARIO]["calm"]
    print(f"{SCENARIO}, torch {torch.__version__}, {torch.get_num_threads()} thread; paper: {paper_tx} tx, J_500 {paper_J}")
    fast = run("fast", args.seed)
    print(f"  fast J_500 / paper = {fast[2]['cost_mean'] / paper_J:.3f}; goal: <= 20 s to within 2%")
    if not args.fast_only:
        paper = run("paper", args.seed)
        print(f"  ratio paper/fast: time to within 2% {paper[0] / fast[0]:.1f}x, total {paper[1] / fast[1]:.1f}x")


if __name__ == "__main__":
    main()
