"""Seconds from Stop to a training run returning: stopped within a rollout step or a PPO minibatch
(``calm_viz.train.STOP_WITHIN_STEP``, the default) against at the end of the iteration, in the same run.

    python benchmarks/stop.py                        # pendulum-2mode, paper budget, 10 stops each way
    python benchmarks/stop.py --scenario vdp-2mode --stops 6 --budget fast
    python benchmarks/stop.py --conditioned --stops 6   # the dashboard's conditioned run (Train, conditioned)

Each stop comes at a random moment (seeded) 0.5-2 s after the run's first iteration is reported
(``--conditioned``: 1-60 s after the run starts, through its closed form and beyond), as the
dashboard's Stop button does (``threading.Event``; for ``--conditioned`` as the dashboard runs it:
``calm_viz.app.training``); the two ways alternate. One torch thread. Prints each stop, then median
and 90th percentile per way and the ratio of the medians.
"""

from __future__ import annotations

import argparse
import random
import statistics
import threading
import time
from unittest import mock

import torch

from calm_viz import train as train_module
from calm_viz.config import get_budget
from calm_viz.scenarios import get_scenario


def one_stop(scenario, config, delay: float, within_step: bool) -> float:
    stop, started, out = threading.Event(), threading.Event(), {}

    def callback(progress):
        if progress.get("phase") not in ("start", "done"):
            started.set()

    def work():
        with mock.patch.object(train_module, "STOP_WITHIN_STEP", within_step):
            out["result"] = train_module.train(scenario, config, seed=0, callback=callback, stop=stop)
        out["returned"] = time.perf_counter()

    thread = threading.Thread(target=work)
    thread.start()
    if not started.wait(120):
        raise RuntimeError("training reported no iteration within 120 s")
    time.sleep(delay)
    t_stop = time.perf_counter()
    stop.set()
    thread.join()
    if out["result"].status != "stopped":
        raise RuntimeError(f"the run {out['result'].status} before the stop: use a larger budget")
    return out["returned"] - t_stop


def one_conditioned_stop(scenario, delay: float, within_step: bool) -> float:
    """The dashboard's conditioned run, as ``run_conditioned_training`` starts it, stopped ``delay`` s in."""
    from calm_viz.app import training

    stop, out = threading.Event(), {}

    def callback(report, total):  # the dashboard's own check: a Stop during the anchors ends the run
        if stop.is_set() and report.get("phase") == "anchors":
            raise training._Cancelled()

    def work():
        with mock.patch.object(train_module, "STOP_WITHIN_STEP", within_step):
            out["result"] = training.stoppable(training._train_conditioned, scenario, training.conditioned_box(scenario),
                                               seed=0, callback=callback, stop=stop)
        out["returned"] = time.perf_counter()

    thread = threading.Thread(target=work)
    thread.start()
    time.sleep(delay)
    t_stop = time.perf_counter()
    stop.set()
    thread.join()
    if out["result"] is not None and out["result"].status == "finished":
        raise RuntimeError("the conditioned run finished before the stop: use shorter delays")
    return out["returned"] - t_stop


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--scenario", default="pendulum-2mode")
    ap.add_argument("--budget", default="paper")
    ap.add_argument("--stops", type=int, default=10, help="stops each way")
    ap.add_argument("--seed", type=int, default=0, help="seed of the stops' moments")
    ap.add_argument("--conditioned", action="store_true", help="the dashboard's conditioned run instead")
    args = ap.parse_args()
    torch.set_num_threads(1)
    scenario, config = get_scenario(args.scenario), get_budget(args.budget)
    rng = random.Random(args.seed)
    times: dict[bool, list[float]] = {True: [], False: []}
    for i in range(args.stops):
        delay = rng.uniform(1.0, 60.0) if args.conditioned else rng.uniform(0.5, 2.0)
        for within in (True, False):
            s = (one_conditioned_stop(scenario, delay, within) if args.conditioned
                 else one_stop(scenario, config, delay, within))
            times[within].append(s)
            print(f"stop {i + 1:2d} at +{delay:.2f} s: {'within a step' if within else 'end of iteration'} {s:.3f} s",
                  flush=True)
    what = "the dashboard's conditioned run" if args.conditioned else f"{args.budget} budget"
    print(f"\n{args.scenario}, {what}, {args.stops} stops each way, one torch thread")
    for within, label in ((True, "within a step (default)"), (False, "at the end of the iteration")):
        t = sorted(times[within])
        p90 = t[min(len(t) - 1, round(0.9 * (len(t) - 1)))]
        print(f"  {label:28s} median {statistics.median(t):.3f} s  p90 {p90:.3f} s  max {t[-1]:.3f} s")
    print(f"  ratio of the medians (within / end): "
          f"{statistics.median(times[True]) / statistics.median(times[False]):.3f}")


if __name__ == "__main__":
    main()
