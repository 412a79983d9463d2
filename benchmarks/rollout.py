"""Env-steps per second of the batched rollout core, on one torch thread.

    python benchmarks/rollout.py

(a) threshold scheduler + linear estimator; (b) 2x64 ReLU MLP scheduler and residual estimator.
T = 500, N in {256, 1024, 4096}; the full record is kept. Prints the ratio (b)/(a) per N.
(c) the shipped pendulum-3mode conditioned pair batched over N episodes (a setting per 8), with gradients
off (``no_grad``: every step computes each episode's threshold from its setting) and in inference mode
(the finishing stages, refining: each threshold computed once); prints the ratio inference / no_grad, which
also holds inference mode's own saving (``benchmarks/refine.py`` times the threshold alone).
"""

from __future__ import annotations

import time

import torch

from calm_viz.policies import LearnedScheduler, LinearEstimator, ResidualEstimator, ThresholdScheduler
from calm_viz.rollout import draw, simulate
from calm_viz.scenarios import get_scenario

HORIZON = 500
GOAL_B_1024 = 2e6


def steps_per_second(scenario, scheduler, estimator, n, repeats=3):
    draws = draw(scenario, n, HORIZON, seed=0)
    simulate(scenario, scheduler, estimator, draws)  # warm-up
    best = float("inf")
    for _ in range(repeats):
        t0 = time.perf_counter()
        simulate(scenario, scheduler, estimator, draws)
        best = min(best, time.perf_counter() - t0)
    return n * HORIZON / best


def main():
    torch.set_num_threads(1)
    torch.manual_seed(0)
    s = get_scenario("pendulum-2mode")
    pairs = {
        "a: threshold + linear": (ThresholdScheduler(15.0), LinearEstimator(s.system, s.noise)),
        "b: MLP 2x64 + residual MLP 2x64": (LearnedScheduler(2, 64, 2), ResidualEstimator(s.system, s.noise, 64, 2)),
    }
    print(f"torch {torch.__version__}, threads {torch.get_num_threads()}, T = {HORIZON}")
    print(f"{'N':>6} {'pair':<34} {'env-steps/s':>14}")
    for n in (256, 1024, 4096):
        rates = {}
        for name, (sched, est) in pairs.items():
            rates[name] = steps_per_second(s, sched, est, n)
            print(f"{n:>6} {name:<34} {rates[name]:>14,.0f}")
        a, b = rates.values()
        print(f"{n:>6} {'ratio b/a':<34} {b / a:>14.2f}")
    print(f"goal for (b) at N=1024: {GOAL_B_1024:,.0f} env-steps/s")
    conditioned_rates()


def conditioned_rates():
    from calm_viz import pretrained
    from calm_viz.rollout import make_generator
    entry = pretrained.entry_named(pretrained.conditioned_name("pendulum-3mode"))
    pair = pretrained.load_conditioned_entry(entry)
    for n in (1024, 4096):
        lam, w = pair.box.sample(n // 8, make_generator(0))
        lam, w = lam.repeat_interleave(8), w.repeat_interleave(8, dim=0)
        rates = {}
        for mode, ctx in (("no_grad", torch.no_grad), ("inference", torch.inference_mode)):
            with ctx():
                batch = pair.batch(lam, w)
                rates[mode] = steps_per_second(pair.scenario, batch.scheduler, batch.estimator, n)
            print(f"{n:>6} {'c: conditioned, ' + mode:<34} {rates[mode]:>14,.0f}")
        print(f"{n:>6} {'ratio inference/no_grad':<34} {rates['inference'] / rates['no_grad']:>14.2f}")


if __name__ == "__main__":
    main()
