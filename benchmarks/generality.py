"""CALM beyond the paper's presets, against the strongest simple baselines on the same episodes.

    python benchmarks/generality.py                 # every case below (about 10 minutes on 2 cores)
    python benchmarks/generality.py --only cases    # the scenario-file cases only
    python benchmarks/generality.py --only sweep    # the shipped pendulum-2mode lambda sweep only

Cases (``examples/cases/*.toml``): a scalar system with Gaussian noise, a scalar bimodal one, a random
walk with drifting bimodal noise (evaluated on 2000 steps, 4x the validation horizon), a 3-D and a 4-D
linear system with 2 and 3 modes; each trained here with the ``fast`` budget, seed 0. Then the shipped
``pendulum-2mode`` pairs at lambda 1 ... 300. For each: CALM, offset + threshold, threshold + linear and
always-transmit (J_500 and transmissions over 200 episodes, seed 0), the paired difference CALM minus
each baseline with its 95% interval, and the training time. A case passes when CALM is at or below
every baseline within the paired interval.
"""

from __future__ import annotations

import argparse
import time
import warnings
from pathlib import Path

import torch

from calm_viz.baselines import offset_threshold
from calm_viz.metrics import measure, threshold_front
from calm_viz.policies import AlwaysScheduler, LinearEstimator
from calm_viz.pretrained import find_pretrained, load_entry
from calm_viz.scenarios import get_scenario, load_scenario_file
from calm_viz.train import get_budget, train

CASES = Path(__file__).resolve().parent.parent / "examples" / "cases"
CASE_NAMES = ("scalar-gauss", "scalar-bimodal", "random-walk", "linear-3d", "linear-4d")
SWEEP_LAMS = (1.0, 2.0, 3.0, 5.0, 10.0, 20.0, 45.0, 70.0, 150.0, 300.0)
EPISODES = 200


def compare(s, pair, horizon: int = 500) -> dict:
    lam = s.lam
    kw = dict(episodes=EPISODES, seed=0, horizon=horizon)
    calm, rec = measure(s, pair.scheduler, pair.estimator, **kw)
    ot = offset_threshold(s)
    off, _ = measure(s, ot.scheduler, ot.estimator, **kw)
    front = threshold_front(s, LinearEstimator(s.system, s.noise), **kw)
    lin = front[front.best(lam)]
    always, _ = measure(s, AlwaysScheduler(), LinearEstimator(s.system, s.noise), **kw)
    out = {"calm": calm.summary(lam), "offset+threshold": off.summary(lam), "threshold+linear": lin.summary(lam),
           "always": always.summary(lam)}
    out["diff"] = {k: calm.paired(lam, c) for k, c in (("offset+threshold", off), ("threshold+linear", lin),
                                                        ("always", always))}
    out["ok"] = all(d["diff_mean"] - d["diff_ci95"] <= 0 for d in out["diff"].values())
    per_step = rec.cost(lam).double().mean(1)
    if horizon >= 2000:
        w = per_step[: horizon // 500 * 500].reshape(-1, 500).mean(1)
        out["windows"] = w.tolist()
    return out


def show(label: str, res: dict, seconds: float | None) -> None:
    cell = lambda m: f"{m['cost_mean']:9.1f} ({m['transmissions_mean']:5.1f} tx)"  # noqa: E731
    diffs = "  ".join(f"-{k}: {d['diff_mean']:+.1f}±{d['diff_ci95']:.1f}" for k, d in res["diff"].items())
    t = f"{seconds:6.1f}" if seconds is not None else "   -  "
    print(f"{label:<22} {cell(res['calm'])} {cell(res['offset+threshold'])} {cell(res['threshold+linear'])} "
          f"{res['always']['cost_mean']:9.1f}  {t}  {'ok ' if res['ok'] else 'NO '} {diffs}", flush=True)
    if "windows" in res:
        w = res["windows"]
        print(f"{'':<22} per-step cost by 500-step window: {', '.join(f'{v:.3f}' for v in w)}; "
              f"last / second = {w[-1] / w[1]:.3f}")


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--only", choices=("cases", "sweep"), default=None)
    ap.add_argument("--budget", default="fast")
    args = ap.parse_args()
    torch.set_num_threads(1)
    print(f"{'case':<22} {'CALM J (tx)':>21} {'offset+threshold':>21} {'threshold+linear':>21} {'always':>9}  "
          f"{'train s':>6}  at/below all? CALM minus each (paired 95%)")
    if args.only != "sweep":
        for name in CASE_NAMES:
            with warnings.catch_warnings():
                warnings.simplefilter("ignore")
                s = load_scenario_file(CASES / f"{name}.toml")
            t0 = time.perf_counter()
            pair = train(s, get_budget(args.budget), seed=0).pair
            seconds = time.perf_counter() - t0
            show(f"{name} (λ {s.lam:g})", compare(s, pair, 2000 if name == "random-walk" else 500), seconds)
    if args.only != "cases":
        for lam in SWEEP_LAMS:
            s = get_scenario("pendulum-2mode", lam=lam)
            entry = find_pretrained(s)
            if entry is None:
                print(f"pendulum-2mode λ {lam:g}: no shipped pair")
                continue
            show(f"pendulum-2mode λ {lam:g}", compare(s, load_entry(entry)), entry.get("train_seconds"))


if __name__ == "__main__":
    main()
