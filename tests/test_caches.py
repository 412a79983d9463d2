"""Caches bounded in bytes (calm_viz.caches) and the dashboard's use of them (issue 21: memory grew
without a plateau, the rollout cache being bounded by entry count, not by bytes)."""

from __future__ import annotations

import sys
from dataclasses import dataclass
from pathlib import Path

import numpy as np
import pytest
import torch

from calm_viz.caches import BoundedCache, nbytes
from calm_viz.scenarios import ScenarioCache, get_scenario

MB = 1 << 20


def test_nbytes_counts_each_storage_once():
    """Fails if a view is counted apart from the storage it keeps alive, or a module's weights are missed."""
    big = torch.zeros(MB // 4)  # 1 MB of float32
    assert MB <= nbytes(big) < MB + 1000
    assert MB <= nbytes((big, big[:10], big.view(2, -1), {"again": big})) < MB + 5000
    assert MB <= nbytes(big[:10]) < MB + 1000  # a small view keeps the whole storage
    arr = np.zeros(MB // 8)
    assert MB <= nbytes([arr, arr[5:], arr.reshape(2, -1)]) < MB + 5000

    @dataclass
    class Holder:
        module: torch.nn.Module
        table: np.ndarray
    lin = torch.nn.Linear(256, 1024)  # (256 * 1024 + 1024) float32
    assert nbytes(Holder(lin, np.zeros(1000))) >= 4 * (256 * 1024 + 1024) + 8000


def test_a_bounded_cache_keeps_its_byte_budget_least_recently_used_first():
    """Fails if the cache is bounded by count rather than bytes, or drops the wrong entry (mutants:
    the eviction loop removed; ``move_to_end`` on a hit removed)."""
    cache = BoundedCache(5 * MB + MB // 2)
    computed = []

    def tensor(i):
        computed.append(i)
        return torch.full((MB // 4,), float(i))
    for i in range(5):
        cache.get(i, lambda i=i: tensor(i))
    assert cache.get(0, lambda: tensor(-1))[0] == 0  # a hit: 0 is now the newest
    for i in range(5, 20):
        cache.get(i, lambda i=i: tensor(i))
        assert cache.bytes <= cache.max_bytes
    assert len(cache) == 5 and 0 not in cache and 19 in cache and computed.count(-1) == 0
    cache = BoundedCache(5 * MB + MB // 2)
    for i in range(5):
        cache.get(i, lambda i=i: tensor(i))
    cache.get(0, lambda: tensor(-1))
    cache.get(5, lambda: tensor(5))
    assert 0 in cache and 1 not in cache  # the least recently used went first
    huge = cache.get("huge", lambda: torch.zeros(2 * MB))
    assert huge.numel() == 2 * MB and "huge" not in cache and cache.bytes <= cache.max_bytes


def test_the_rollout_cache_is_bounded_in_bytes_at_real_sizes(monkeypatch):
    """The dashboard's rollout cache holds what its budget says, measured independently of
    :func:`nbytes` (the tensors of the records and costs kept). Fails if the bound is by count (mutant:
    ``ScenarioCache`` ignoring ``max_bytes``)."""
    from calm_viz.app.evaluation import Evaluator
    from calm_viz.policies import LinearEstimator, ThresholdScheduler
    s = get_scenario("pendulum-2mode")
    budget = 3 * MB
    ev = Evaluator(ScenarioCache(budget))
    est = LinearEstimator(s.system, s.noise)
    for seed in range(12):
        ev.pair(s, ThresholdScheduler(10.0), est, seed, 32)
    kept = [value for value, _ in ev.cache.store._items.values()]
    tensors = {t.untyped_storage().data_ptr(): t.untyped_storage().nbytes() for costs, record in kept
               for t in [*vars(record).values(), *vars(costs).values()] if isinstance(t, torch.Tensor)}
    assert 1 <= len(kept) < 12 and sum(tensors.values()) <= budget and ev.cache.bytes <= budget
    assert ev.cache.misses == 12


def test_every_dashboard_cache_is_bounded():
    """The caches and logs a dashboard session keeps are bounded (docs/architecture.md lists them).
    Fails if one goes back to an unbounded dict or list."""
    from collections import deque

    from calm_viz import baselines, pretrained
    from calm_viz.app import evaluation, session, worker
    from calm_viz.app.session import Session
    s = Session(view=None)
    assert isinstance(s.evaluator.cache, ScenarioCache) and s.evaluator.cache.store.max_bytes == evaluation.ROLLOUT_CACHE_BYTES
    assert isinstance(s._pairs, BoundedCache) and s._pairs.max_bytes == session.PAIR_CACHE_BYTES
    assert isinstance(s.timings, deque) and s.timings.maxlen == session.TIMINGS_KEPT
    assert baselines._FITS.store.max_bytes == baselines.FIT_CACHE_BYTES
    assert isinstance(pretrained._PARSED, BoundedCache)
    w = worker.Worker(lambda task: None)
    try:
        assert w.handled.maxlen == worker.HANDLED_KEPT
    finally:
        w.close()


SOAK = Path(__file__).resolve().parent.parent / "benchmarks" / "memory_soak.py"


@pytest.mark.slow
def test_dashboard_memory_is_flat_over_a_soak():
    """Issue 21's soak at a third of its scale (python benchmarks/memory_soak.py runs it in full):
    rounds of control updates and connections, resident memory within 100 MB of round 1 after it.
    Fails with the rollout cache bounded by count (it grew 411 MB over 4 rounds of 300 updates)."""
    import importlib.util
    spec = importlib.util.spec_from_file_location("memory_soak", SOAK)
    soak = importlib.util.module_from_spec(spec)
    sys.modules["memory_soak"] = soak
    spec.loader.exec_module(soak)
    rss = soak.soak(rounds=4, updates=300, connections=20, quiet=True)
    assert max(rss) - rss[0] <= soak.GOAL_MB, rss
