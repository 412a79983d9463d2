"""Ray's overhead per run against the local process pool, on the same 4 tiny runs.

    pip install -e ".[ray]" && python benchmarks/sweep_backends.py

The 4 runs of tests/test_sweep.py: pendulum-2mode, lambda 5 and 45, weights (0.3, 0.7) and flipped,
budget tiny with the tests' small overrides (8 eval episodes), 2 workers. *Cold*: a new pool / a new
local Ray instance (``ray.init(num_cpus=2)`` included), so worker start-up (spawn, import torch) is in
the time. *Warm*: 4 more runs (seeds 1, 2, 3) on the pool / Ray instance that ran the first 4,
alternating. Overhead per run = (Ray - local) / 4.
"""

from __future__ import annotations

import statistics
import tempfile
import time
from dataclasses import fields
from pathlib import Path

from calm_viz import sweep, tasks
from calm_viz.train import TrainConfig


SMALL = {"pretrain_iters": 2, "ppo_iters": 2, "est_iters": 2, "n_envs": 16, "est_batch": 16, "horizon": 20,
         "val_episodes": 16, "val_horizon": 80, "hidden": 8, "starts": "paper"}
"""The test suite's overrides of the tiny budget (tests/test_sweep.py): about a second per run."""


def runs(seed: int):
    over = {k: v for k, v in SMALL.items() if k in {f.name for f in fields(TrainConfig)}}
    return sweep.expand_grid("pendulum-2mode", lam=[5.0, 45.0], weights=[[0.3, 0.7]], flip=True, seed=seed,
                             budget="tiny", overrides=over, eval_episodes=8)


def timed(fn) -> float:
    t0 = time.perf_counter()
    summary = fn()
    assert len(summary.finished) == 4 and not summary.failed, summary.failed
    return time.perf_counter() - t0


def main():
    import ray

    rounds = 3
    with tempfile.TemporaryDirectory() as tmp:
        d = Path(tmp)
        pool = tasks.LocalBackend(2)
        local_cold = timed(lambda: sweep.run_sweep(runs(0), d / "l0", backend=pool, quiet=True))
        t0 = time.perf_counter()
        ray.init(num_cpus=2, include_dashboard=False, log_to_driver=False, configure_logging=False)
        init = time.perf_counter() - t0
        ray_cold = init + timed(lambda: sweep.run_sweep(runs(0), d / "r0", backend="ray", quiet=True))
        local_warm, ray_warm = [], []
        for k in range(1, rounds + 1):  # alternate, so drifts in the machine's load hit both alike
            local_warm.append(timed(lambda: sweep.run_sweep(runs(k), d / f"l{k}", backend=pool, quiet=True)))
            ray_warm.append(timed(lambda: sweep.run_sweep(runs(k), d / f"r{k}", backend="ray", quiet=True)))
        pool.shutdown()
        ray.shutdown()
        inside = [r["wall_s"] for k in range(1, rounds + 1) for r in sweep.load_results(d / f"l{k}")]
    lw, rw = statistics.median(local_warm), statistics.median(ray_warm)
    print(f"4 tiny runs, 2 workers; one run inside a warm worker: {statistics.median(inside):.2f} s (median)")
    print(f"cold: local {local_cold:.1f} s, ray {ray_cold:.1f} s (ray.init {init:.1f} s): "
          f"overhead {(ray_cold - local_cold) / 4:+.2f} s per run")
    print(f"warm (median of {rounds}): local {lw:.2f} s, ray {rw:.2f} s: overhead {(rw - lw) / 4:+.3f} s per run "
          f"(local {', '.join(f'{v:.2f}' for v in local_warm)}; ray {', '.join(f'{v:.2f}' for v in ray_warm)})")


if __name__ == "__main__":
    main()
