"""The dashboard's backend: one worker thread, and the session whose tasks it runs.

* :class:`Worker` runs one request at a time on one thread. It holds at most one pending request:
  posting a new one replaces the pending one (latest value wins, no pile-up) and asks the running
  task to end early (its ``cancel`` event is set). :meth:`Worker.stop` ends the running task only.
* :class:`Session` is the dashboard's state (settings, current pair, training history) and its tasks:
  evaluate the current pair and the baselines on new settings, load a pretrained pair, train
  (warm-started from the current pair), show another episode, redraw the landscape. It only calls
  the backend (:mod:`calm_viz.metrics`, :mod:`calm_viz.train`, :mod:`calm_viz.pretrained`) and reports
  to a :class:`View` (the viser GUI, or a recorder in tests); it holds no GUI.

An evaluation runs in two stages: a *quick* one (the current pair on ``QUICK_EPISODES`` episodes
and the baseline fronts with the linear estimator on ``QUICK_FRONT_EPISODES``, meant to reach the
browser within half a second of a slider move) and, unless a newer request arrived, a *full* one
(the pair on ``FULL_EPISODES`` episodes for its J_500 interval, the fronts on
``FULL_FRONT_EPISODES``, the families with the pair's own estimator, and CALM's lambda sweep from
the pretrained pairs). All stages use the same seed, so every method sees the same episodes.
"""

from __future__ import annotations

import functools
import json
import math
import threading
import time
import traceback
from collections import OrderedDict
from dataclasses import dataclass, field, replace
from typing import Any, Callable, Protocol

import numpy as np
import torch

from .. import metrics
from ..rollout import draw, simulate
from ..policies import LinearEstimator, PeriodicScheduler, ThresholdScheduler
from ..noise import GaussianMixture
from ..scenarios import Scenario, get_scenario
from ..systems import get_system

QUICK_EPISODES = 64
"""Episodes of the current pair in the interactive (quick) stage."""
QUICK_FRONT_EPISODES = 32
"""Episodes per point of the baseline fronts in the quick stage."""
FULL_EPISODES = 256
"""Episodes of the current pair's J_500 estimate in the full stage."""
FULL_FRONT_EPISODES = 128
"""Episodes per point of the fronts in the full stage."""
QUICK_TAUS = 14
"""Thresholds tau of the event-triggered family in the Pareto plot."""
PERIODS = tuple(range(1, 11))
"""Periods k of the periodic family in the Pareto plot."""
LANDSCAPE_RESOLUTION = 81
"""Grid points per axis of the scheduling landscape."""
LANDSCAPE_MARGIN = 1.3
"""The landscape spans +-LANDSCAPE_MARGIN times the 99th percentile of the visited |e_i|."""
VISITED_POINTS = 2000
"""Visited errors drawn on the landscape (subsampled)."""
FULL_DELAY_S = 0.4
"""The full stage starts after this long without a newer request (so a drag does not start it)."""
PROGRESS_HZ = 4.0
"""Training progress reaches the view at most this often."""
LIGHT_KINDS = ("episode", "landscape")
"""Requests that redraw one view and never interrupt training or an evaluation."""

SOURCE_PRETRAINED, SOURCE_TRAINED, SOURCE_NONE = "pretrained", "trained now", "none"


# ---------------------------------------------------------------------------------------- requests
@functools.lru_cache(maxsize=32)
def _base_scenario(name: str, system: str | None) -> Scenario:
    """A preset with its system built once (building a system solves its LQR)."""
    return get_scenario(name, system=system)


@dataclass(frozen=True)
class Settings:
    """Everything the controls say; :meth:`scenario` validates it (ValueError naming the field)."""

    scenario_name: str
    system: str | None = None
    lam: float | None = None
    weights: tuple[float, ...] | None = None
    seed: int = 0
    budget: str = "fast"
    dims: tuple[int, int] = (0, 1)

    def scenario(self) -> Scenario:
        lam = self.lam
        if lam is not None and not (isinstance(lam, (int, float)) and math.isfinite(lam) and lam >= 0):
            raise ValueError(f"lambda must be a finite number >= 0, got {lam!r}")
        if not isinstance(self.seed, int) or isinstance(self.seed, bool) or self.seed < 0:
            raise ValueError(f"seed must be an integer >= 0, got {self.seed!r}")
        base = _base_scenario(self.scenario_name, self.system)
        scenario = base if lam is None else base.with_lam(lam)
        return scenario if self.weights is None else scenario.with_weights(self.weights)

    @classmethod
    def preset(cls, name: str, **kw) -> "Settings":
        """The settings of a named preset (its system, lambda and weights)."""
        s = get_scenario(name)
        return cls(name, s.system_name, s.lam, tuple(s.noise.weights.tolist()), **kw)


@dataclass(frozen=True)
class Request:
    """``kind``: ``evaluate`` | ``load`` | ``train`` | ``episode`` | ``landscape``."""

    kind: str
    settings: Settings
    posted_at: float = field(default_factory=time.perf_counter)


class Task:
    """What a running request may ask of the worker."""

    def __init__(self, worker: "Worker", request: Request):
        self.worker, self.request = worker, request
        self.cancel = threading.Event()
        self.cancelled_at: float | None = None
        """When :meth:`Worker.stop` asked this task to end."""

    def superseded(self) -> bool:
        """A newer request is waiting."""
        return self.worker.has_pending()


# ------------------------------------------------------------------------------------------ worker
class Worker:
    """One background thread serving the latest request; see the module docstring."""

    def __init__(self, handler: Callable[[Task], None], *, on_error: Callable[[Request, BaseException], None] | None = None,
                 name: str = "calm-viz-worker"):
        self._handler, self._on_error = handler, on_error
        self._cond = threading.Condition()
        self._pending: Request | None = None
        self._pending_interrupts = False
        self._task: Task | None = None
        self._closed = False
        self.handled: list[str] = []
        """Kinds of the requests run so far, in order (for tests and the benchmark)."""
        self._thread = threading.Thread(target=self._run, name=name, daemon=True)
        self._thread.start()

    def post(self, request: Request) -> None:
        """Queue ``request`` in place of any pending one and ask the running task to end.

        A light request (``LIGHT_KINDS``: another episode, other landscape coordinates) neither
        interrupts the running task nor replaces a pending heavy one (which redraws those views
        anyway); it only passes its settings on to it.
        """
        with self._cond:
            if self._closed:
                return
            pending = self._pending
            light = request.kind in LIGHT_KINDS
            if light and pending is not None and pending.kind not in LIGHT_KINDS:
                request = replace(pending, settings=request.settings)
                light = False
            self._pending = request
            self._pending_interrupts = not light
            if not light and self._task is not None:
                self._task.cancel.set()
            self._cond.notify_all()

    def stop(self) -> bool:
        """End the running task early (training keeps its best pair); True if one was running."""
        with self._cond:
            if self._pending is not None and self._pending.kind == "train":
                self._pending = None
            if self._task is None:
                return False
            self._task.cancel.set()
            self._task.cancelled_at = time.perf_counter()
            return True

    def has_pending(self) -> bool:
        """A request that interrupts the running one is waiting."""
        with self._cond:
            return self._pending is not None and self._pending_interrupts

    @property
    def running(self) -> str | None:
        """The kind of the running request, or None."""
        with self._cond:
            return None if self._task is None else self._task.request.kind

    def wait_idle(self, timeout: float = 30.0) -> bool:
        """Block until nothing runs or waits; False on timeout."""
        deadline = time.monotonic() + timeout
        with self._cond:
            while self._task is not None or self._pending is not None:
                left = deadline - time.monotonic()
                if left <= 0:
                    return False
                self._cond.wait(left)
        return True

    def close(self, timeout: float = 5.0) -> None:
        with self._cond:
            self._closed = True
            self._pending = None
            if self._task is not None:
                self._task.cancel.set()
            self._cond.notify_all()
        self._thread.join(timeout)

    def _run(self) -> None:
        while True:
            with self._cond:
                while self._pending is None and not self._closed:
                    self._cond.wait()
                if self._closed:
                    return
                task = self._task = Task(self, self._pending)
                self._pending = None
            try:
                self._handler(task)
            except Exception as exc:  # noqa: BLE001 - a failed request must not kill the worker
                if self._on_error is not None:
                    self._on_error(task.request, exc)
                else:
                    traceback.print_exc()
            finally:
                with self._cond:
                    self.handled.append(task.request.kind)
                    self._task = None
                    self._cond.notify_all()


# ----------------------------------------------------------------------------------------- session
class View(Protocol):
    """What the session reports; every method is called on the worker thread."""

    def show_evaluation(self, evaluation: "Evaluation") -> None: ...
    def show_episode(self, episode: dict) -> None: ...
    def show_landscape(self, evaluation: "Evaluation") -> None: ...
    def show_progress(self, progress: dict, history: list[dict]) -> None: ...
    def show_status(self, status: dict) -> None: ...
    def show_message(self, text: str, level: str = "info") -> None: ...
    def revert_settings(self, settings: Settings) -> None: ...


@dataclass
class Evaluation:
    """What one evaluation found: data for the status line and every figure."""

    settings: Settings
    scenario: Scenario
    stage: str
    """``quick`` or ``full``."""
    status: dict
    episode: dict
    landscape: dict
    visited: dict
    curves: list[dict]
    points: list[dict]
    timings: dict = field(default_factory=dict)


@dataclass
class _Current:
    pair: Any = None
    source: str = SOURCE_NONE
    name: str = ""
    """A name for the pair: the pretrained entry, or ``trained now``."""


def _pretrained_backend():
    """calm_viz.pretrained if it exists, else an empty index."""
    try:
        from .. import pretrained
        return pretrained
    except ImportError:
        class _Empty:
            @staticmethod
            def load_index():
                return []

            @staticmethod
            def load_entry(entry):
                raise ValueError("no pretrained pairs are installed")
        return _Empty


@functools.lru_cache(maxsize=None)
def _system(name: str):
    return get_system(name)


def entry_scenario(entry: dict) -> Scenario:
    """The scenario an index entry was trained on (its ``scenario_record``, else its preset fields)."""
    rec = entry.get("scenario_record")
    if rec is not None:
        for key in ("name", "system", "lam", "noise"):
            if key not in rec:
                raise ValueError(f"scenario record is missing the field {key!r}")
        return Scenario(rec["name"], _system(rec["system"]), GaussianMixture.from_dict(rec["noise"]), rec["lam"],
                        system_name=rec["system"])
    return get_scenario(entry["scenario"], lam=entry.get("lam"), weights=entry.get("weights"),
                        system=entry.get("system"))


class Catalog:
    """The pretrained index, each entry's scenario parsed once, so that matching on every slider
    move is cheap; pairs are loaded once. ``backend`` has ``load_index()`` and ``load_entry(entry)``
    (:mod:`calm_viz.pretrained`). Matching is exact (:meth:`Scenario.matches`): system, lambda, mixture.
    """

    def __init__(self, backend=None):
        self.backend = backend if backend is not None else _pretrained_backend()
        self._parsed: dict[tuple, Scenario | None] = {}
        self._pairs: dict[tuple, Any] = {}

    @staticmethod
    def _key(entry: dict) -> tuple:
        return (entry.get("name"), entry.get("checkpoint"), entry.get("kind", "calm"),
                json.dumps(entry.get("scenario_record") or [entry.get("scenario"), entry.get("lam"),
                                                             entry.get("weights"), entry.get("system")],
                           sort_keys=True))

    def entries(self, kind: str | None = "calm") -> list[tuple[dict, Scenario]]:
        """(entry, scenario) of every readable entry of ``kind`` (an unreadable index raises)."""
        out = []
        for entry in self.backend.load_index():
            if not isinstance(entry, dict) or (kind is not None and entry.get("kind", "calm") != kind):
                continue
            key = self._key(entry)
            if key not in self._parsed:
                try:
                    self._parsed[key] = entry_scenario(entry)
                except (ValueError, KeyError, TypeError):
                    self._parsed[key] = None
            if self._parsed[key] is not None:
                out.append((entry, self._parsed[key]))
        return out

    def find(self, scenario: Scenario, kind: str = "calm") -> dict | None:
        """The first entry trained on exactly ``scenario``, or None."""
        for entry, ref in self.entries(kind):
            if ref.matches(scenario):
                return entry
        return None

    def family(self, scenario: Scenario, kind: str = "calm") -> list[tuple[dict, Scenario]]:
        """Entries on the same system and mixture at any lambda, sorted by lambda."""
        return sorted(((e, ref) for e, ref in self.entries(kind) if weights_match(ref, scenario)),
                      key=lambda er: er[1].lam)

    def load(self, entry: dict):
        """The entry's pair (loaded once); CheckpointError (a ValueError) or OSError propagate."""
        key = self._key(entry)
        if key not in self._pairs:
            self._pairs[key] = self.backend.load_entry(entry)
        return self._pairs[key]


def _train_backend():
    from .. import train
    return train.train, train.get_budget


def _label_weights(weights) -> str:
    return "(" + ", ".join(f"{w:.2f}" for w in weights) + ")"


def describe_scenario(scenario: Scenario) -> str:
    """``pendulum, lambda 45, weights (0.30, 0.70)``."""
    return f"{scenario.system_name}, lambda {scenario.lam:g}, weights {_label_weights(scenario.noise.weights.tolist())}"


def weights_match(a: Scenario, b: Scenario, tol: float = 1e-6) -> bool:
    """Same system and mixture (any lambda)."""
    return a.system_name == b.system_name and a.with_lam(b.lam).matches(b, tol)


# --------------------------------------------------------------------------- lambda-free evaluation
@dataclass
class Priced:
    """The parts of J_500 that do not depend on lambda, per episode, for K policies on common draws.

    The cost of step t is ``||x_t - xhat_t||^2 + lam * delta_t`` (rollout step 3) and, for a fixed
    scheduler and estimator, neither the states nor the decisions depend on lambda. So
    ``J_500(lam) = error + lam * sent`` with ``error`` the discounted squared-error sum and ``sent``
    the discounted transmission count of each episode: moving the lambda slider re-prices cached
    rollouts instead of simulating again (:meth:`summary` equals :func:`metrics.evaluate` at any lambda).
    """

    error: np.ndarray
    """(K, N) discounted squared-error sums."""
    sent: np.ndarray
    """(K, N) discounted transmission counts."""
    transmissions: np.ndarray
    """(K, N) transmissions per episode."""
    fixed: list[dict]
    """Per policy, the lambda-free summary entries (error per step, transmission rate, diverged)."""
    values: np.ndarray | None = None
    """(K,) the family's parameter (tau or k), or None for a single pair."""
    record: Any = None
    """The record (single policies only), for episodes and the landscape."""

    @classmethod
    def from_record(cls, record, k: int = 1, values=None, keep: bool = False) -> "Priced":
        n = record.episodes // k
        sent = metrics.discounted_cost(replace(record, cost=record.delta)).numpy().reshape(k, n)
        total = metrics.discounted_cost(record).numpy().reshape(k, n)
        tx = record.delta.sum(0).double().numpy().reshape(k, n)
        err = ((record.x - record.xhat) ** 2).sum(-1).reshape(record.horizon, k, n)
        rate = record.delta.reshape(record.horizon, k, n)
        div = record.diverged.reshape(k, n)
        fixed = [{"error_per_step": err[:, i].mean().item(), "transmission_rate": rate[:, i].mean().item(),
                  "diverged_episodes": int(div[i].sum().item())} for i in range(k)]
        return cls(total - record.lam * sent, sent, tx, fixed, None if values is None else np.asarray(values),
                   record if keep else None)

    def costs(self, lam: float) -> np.ndarray:
        """(K, N) J_500 of each episode at ``lam``."""
        return self.error + lam * self.sent

    def summary(self, lam: float, i: int = 0) -> dict:
        """As :func:`metrics.summarize` for policy ``i`` at ``lam``."""
        cost_mean, cost_ci = metrics.mean_ci(torch.from_numpy(self.costs(lam)[i]))
        tx_mean, tx_ci = metrics.mean_ci(torch.from_numpy(self.transmissions[i]))
        return {"cost_mean": cost_mean, "cost_ci95": cost_ci, "transmissions_mean": tx_mean,
                "transmissions_ci95": tx_ci, **self.fixed[i], "episodes": self.error.shape[1]}

    def front(self, lam: float) -> dict:
        """As :func:`metrics.sweep` at ``lam``: arrays over the K parameter values."""
        rows = [self.summary(lam, i) for i in range(len(self.fixed))]
        col = lambda key: np.array([r[key] for r in rows])  # noqa: E731
        return {"value": self.values, "transmissions": col("transmissions_mean"),
                "transmissions_ci95": col("transmissions_ci95"), "cost": col("cost_mean"),
                "cost_ci95": col("cost_ci95")}


class _Blocks:
    """Several schedulers side by side on consecutive slices of one batch (one rollout for all)."""

    def __init__(self, parts: list[tuple[Any, int]]):
        self.parts = parts

    def transmit_prob(self, e, t, aoi):
        out, a = [], 0
        for scheduler, n in self.parts:
            out.append(scheduler.transmit_prob(e[a:a + n], t, aoi[a:a + n]))
            a += n
        return torch.cat(out)


def simulate_families(scenario: Scenario, families: list[tuple[Any, Any]], estimator, episodes: int,
                      seed: int) -> list[Priced]:
    """Scheduler families ``[(make_scheduler, values), ...]`` with one estimator on common random
    numbers, all in one batched rollout (as :func:`metrics.sweep` does for one family), kept per
    episode so that they can be re-priced at any lambda."""
    sizes = [len(values) for _, values in families]
    draws = draw(scenario, episodes, metrics.EVAL_HORIZON, seed).repeat(sum(sizes))
    parts = [(make(torch.as_tensor(np.asarray(values)).repeat_interleave(episodes)), len(values) * episodes)
             for make, values in families]
    with torch.inference_mode():
        whole = Priced.from_record(simulate(scenario, _Blocks(parts), estimator, draws), sum(sizes))
    out, a = [], 0
    for (_, values), k in zip(families, sizes):
        out.append(Priced(whole.error[a:a + k], whole.sent[a:a + k], whole.transmissions[a:a + k],
                          whole.fixed[a:a + k], np.asarray(values)))
        a += k
    return out


def simulate_pair(scenario: Scenario, scheduler, estimator, episodes: int, seed: int, keep: bool = False) -> Priced:
    draws = draw(scenario, episodes, metrics.EVAL_HORIZON, seed)
    with torch.inference_mode():
        return Priced.from_record(simulate(scenario, scheduler, estimator, draws), keep=keep)


class RolloutCache:
    """Least-recently-used :class:`Priced` results, keyed by what the rollouts depend on (the
    policies, the mixture, the seed, the episode count) and never by lambda."""

    def __init__(self, size: int = 96):
        self.size = size
        self._items: OrderedDict = OrderedDict()
        self.hits = self.misses = 0

    def get(self, key, compute: Callable[[], Priced]) -> Priced:
        if key in self._items:
            self.hits += 1
            self._items.move_to_end(key)
            return self._items[key][0]
        self.misses += 1
        value = compute()
        self._items[key] = (value, key)
        while len(self._items) > self.size:
            self._items.popitem(last=False)
        return value


class Session:
    """The dashboard's state and the tasks the worker runs; see the module docstring.

    ``pretrained``: an object with ``load_index()`` and ``load_entry(entry)`` (default
    :mod:`calm_viz.pretrained`), wrapped in a :class:`Catalog`; ``train_fn`` and ``get_budget`` as in
    :mod:`calm_viz.train` (defaults from there). The state is touched only on the worker thread.
    """

    def __init__(self, view: View, *, pretrained=None, train_fn=None, get_budget=None,
                 quick_episodes: int = QUICK_EPISODES, full_episodes: int = FULL_EPISODES,
                 quick_front_episodes: int = QUICK_FRONT_EPISODES, full_front_episodes: int = FULL_FRONT_EPISODES,
                 full_delay: float = FULL_DELAY_S):
        self.view = view
        self.catalog = Catalog(pretrained)
        self._train_fn, self._get_budget = train_fn, get_budget
        self.quick_episodes, self.full_episodes = quick_episodes, full_episodes
        self.quick_front_episodes, self.full_front_episodes = quick_front_episodes, full_front_episodes
        self.full_delay = full_delay
        self.settings: Settings | None = None
        """The last valid settings."""
        self.scenario: Scenario | None = None
        self.current = _Current()
        self.by_system: dict[str, _Current] = {}
        """The last pair used on each system, so a system switch and back keeps it."""
        self.history: list[dict] = []
        self.record = None
        """The current pair's quick-stage record (episodes shown on demand)."""
        self.rollout: Priced | None = None
        self.cache = RolloutCache()
        self.episode_index = 0
        self.last_evaluation: Evaluation | None = None
        self._baseline_scheduler = None
        self.stop_latency_s: float | None = None
        """Seconds from the last Stop to training returning."""
        self.timings: list[dict] = []
        """Server-side timings of each evaluation stage (request posted -> figures sent)."""

    # ------------------------------------------------------------------------------------ dispatch
    def handle(self, task: Task) -> None:
        kind = task.request.kind
        if kind == "evaluate":
            self.evaluate(task)
        elif kind == "load":
            self.load(task)
        elif kind == "train":
            self.train(task)
        elif kind == "episode":
            self.next_episode(task)
        elif kind == "landscape":
            self.redraw_landscape(task)
        else:
            raise ValueError(f"unknown request kind {kind!r}")

    def on_error(self, request: Request, exc: BaseException) -> None:
        traceback.print_exc()
        self.view.show_message(f"{request.kind} failed: {type(exc).__name__}: {exc}", "error")

    # ---------------------------------------------------------------------------------- settings
    def _accept(self, settings: Settings) -> Scenario | None:
        """Validate settings; on error say so, revert the controls and return None."""
        try:
            scenario = settings.scenario()
            if len(settings.dims) != 2 or settings.dims[0] == settings.dims[1] or \
                    not all(0 <= d < scenario.system.dim for d in settings.dims):
                raise ValueError(f"landscape coordinates must be two different ones in 0..{scenario.system.dim - 1}, "
                                 f"got {settings.dims}")
        except ValueError as exc:
            kept = f"; kept {describe_scenario(self.scenario)}" if self.scenario is not None else ""
            self.view.show_message(f"{exc}{kept}", "warning")
            if self.settings is not None:
                self.view.revert_settings(self.settings)
            return None
        self.settings, self.scenario = settings, scenario
        return scenario

    def _set_current(self, pair, source: str, name: str) -> None:
        self.current = _Current(pair, source, name)
        if pair is not None:
            self.by_system[pair.scenario.system_name] = self.current

    def _load_entry(self, entry: dict):
        """(name, pair) of a pretrained entry; a CheckpointError (a ValueError) propagates."""
        return str(entry.get("name") or entry.get("checkpoint")), self.catalog.load(entry)

    def _select_pair(self, scenario: Scenario) -> None:
        """Keep an exactly matching pair; else load the matching pretrained one; else keep the
        current pair if it is for this system; else the last pair used on this system."""
        cur = self.current
        if cur.pair is not None and cur.pair.scenario.matches(scenario):
            return
        entry = self._find(scenario)
        if entry is not None:
            try:
                name, pair = self._load_entry(entry)
                self._set_current(pair, SOURCE_PRETRAINED, name)
                return
            except (ValueError, OSError) as exc:
                self.view.show_message(f"pretrained pair {entry.get('name', '?')!r} could not be loaded: {exc}; "
                                       "kept the current pair", "error")
        if cur.pair is not None and cur.pair.scenario.system_name == scenario.system_name:
            return
        self.current = self.by_system.get(scenario.system_name, _Current())

    def _find(self, scenario: Scenario, kind: str = "calm"):
        try:
            return self.catalog.find(scenario, kind)
        except (ValueError, OSError) as exc:
            self.view.show_message(f"the pretrained index could not be read: {exc}", "error")
            return None

    # ------------------------------------------------------------------------------------- tasks
    def evaluate(self, task: Task) -> None:
        scenario = self._accept(task.request.settings)
        if scenario is None:
            return
        self._select_pair(scenario)
        self._evaluate(task, scenario)

    def load(self, task: Task) -> None:
        """Load the pretrained pair matching the settings, replacing the current pair."""
        scenario = self._accept(task.request.settings)
        if scenario is None:
            return
        entry = self._find(scenario)
        if entry is None:
            self.view.show_message(f"no pretrained pair for {describe_scenario(scenario)}; press Train to train one",
                                   "warning")
        else:
            try:
                name, pair = self._load_entry(entry)
                self._set_current(pair, SOURCE_PRETRAINED, name)
                self.view.show_message(f"loaded pretrained pair {name!r}", "info")
            except (ValueError, OSError) as exc:
                self.view.show_message(f"pretrained pair {entry.get('name', '?')!r} could not be loaded: {exc}; "
                                       "kept the current pair", "error")
        self._evaluate(task, scenario)

    def train(self, task: Task) -> None:
        """Train on the settings, warm-started from the current pair if it is for this system."""
        scenario = self._accept(task.request.settings)
        if scenario is None:
            return
        if self._train_fn is None:
            self._train_fn, self._get_budget = _train_backend()
        try:
            config = self._get_budget(task.request.settings.budget)
        except ValueError as exc:
            self.view.show_message(str(exc), "warning")
            return
        cur = self.current
        init = cur.pair if cur.pair is not None and cur.pair.scenario.system_name == scenario.system_name else None
        self.history = []
        last_sent = [0.0]

        def callback(progress: dict) -> None:
            self.history.append(dict(progress))
            now = time.monotonic()
            if progress.get("phase") in ("start", "done") or now - last_sent[0] >= 1.0 / PROGRESS_HZ:
                last_sent[0] = now
                self.view.show_progress(dict(progress), list(self.history))

        self.view.show_status(self._status(scenario, None, state="training"))
        start = "warm-started from " + (cur.name or cur.source) if init is not None else "from scratch"
        self.view.show_message(f"training on {describe_scenario(scenario)} ({config.budget} budget, {start})", "info")
        result = self._train_fn(scenario, config, seed=task.request.settings.seed, init=init,
                                callback=callback, stop=task.cancel)
        if task.cancelled_at is not None:
            self.stop_latency_s = time.perf_counter() - task.cancelled_at
        if result.history:
            self.history = list(result.history)
        last = self.history[-1] if self.history else {"phase": "done", "fraction": 1.0}
        self.view.show_progress(dict(last, phase="done"), list(self.history))
        superseded = task.superseded()
        if result.status == "failed":
            level, text = "error", result.message or "training failed; kept the last good pair"
        elif result.status == "stopped":
            why = "settings changed" if superseded else "stopped"
            level, text = "warning", f"training {why}: {result.message or 'kept the best pair so far'}"
        else:
            level, text = "info", f"training finished: {result.message or 'pair ready'}"
        if result.pair is not None:
            self._set_current(result.pair, SOURCE_TRAINED, "trained now")
            text += f" (pair trained for {describe_scenario(result.pair.scenario)})"
        self.view.show_message(text, level)
        if not superseded:
            self._evaluate(task, scenario, allow_cancel=False)
        else:
            self.view.show_status(self._status(scenario, None))

    def next_episode(self, task: Task) -> None:
        """Show the next seeded episode of the current evaluation batch."""
        if self.record is None or self.scenario is None:
            return
        self.episode_index = (self.episode_index + 1) % self.record.episodes
        self.view.show_episode(self._episode(self.scenario))

    def redraw_landscape(self, task: Task) -> None:
        """New landscape coordinates (Boeing): recompute only the landscape."""
        scenario = self._accept(task.request.settings)
        if scenario is None or self.last_evaluation is None or self.record is None:
            return
        scheduler = self._scheduler_for_landscape()
        ev = replace(self.last_evaluation, settings=self.settings)
        ev.landscape, ev.visited = self._landscape(scheduler, scenario)
        self.last_evaluation = ev
        self.view.show_landscape(ev)

    # -------------------------------------------------------------------------------- evaluation
    def _scheduler_for_landscape(self):
        return self.current.pair.scheduler if self.current.pair is not None else self._baseline_scheduler

    def _episode(self, scenario: Scenario) -> dict:
        ep = self.record.episode(self.episode_index)
        return {"x": ep.x[:, 0].numpy(), "xhat": ep.xhat[:, 0].numpy(), "delta": ep.delta[:, 0].numpy(),
                "labels": scenario.system.state_labels, "system": scenario.system_name,
                "index": self.episode_index, "seed": self.settings.seed, "lam": scenario.lam,
                "cost": float(self.rollout.costs(scenario.lam)[0, self.episode_index]),
                "key": (id(self.record), self.episode_index)}

    def _landscape(self, scheduler, scenario: Scenario) -> tuple[dict, dict]:
        visited = metrics.visited_errors(self.record, max_points=VISITED_POINTS)
        i, j = self.settings.dims
        e = visited["e"]
        reach = np.quantile(np.abs(e), 0.99, axis=0) * LANDSCAPE_MARGIN if len(e) else np.ones(scenario.system.dim)
        reach = np.where(np.isfinite(reach) & (reach > 1e-3), reach, 1.0)
        extent = (-float(reach[i]), float(reach[i]), -float(reach[j]), float(reach[j]))
        land = metrics.landscape(scheduler, extent=extent, resolution=LANDSCAPE_RESOLUTION, dims=(i, j),
                                 dim=scenario.system.dim)
        return land, visited

    def _status(self, scenario: Scenario, summary: dict | None, *, state: str = "idle",
                episodes: int | None = None) -> dict:
        cur = self.current
        pair = cur.pair
        return {
            "source": cur.source, "name": cur.name, "state": state,
            "trained_for_settings": pair is not None and pair.scenario.matches(scenario),
            "trained_for": describe_scenario(pair.scenario) if pair is not None else None,
            "scenario": describe_scenario(scenario), "lam": scenario.lam,
            "J": None if summary is None else summary["cost_mean"],
            "J_ci95": None if summary is None else summary["cost_ci95"],
            "transmissions": None if summary is None else summary["transmissions_mean"],
            "transmission_rate": None if summary is None else summary["transmission_rate"],
            "diverged": 0 if summary is None else summary.get("diverged_episodes", 0),
            "episodes": episodes,
        }

    # ------------------------------------------------------------------- cached, lambda-free rollouts
    def _key(self, scenario: Scenario, *parts) -> tuple:
        return (scenario.system_name, tuple(round(w, 12) for w in scenario.noise.weights.tolist()),
                self.settings.seed, *parts)

    def _pair_rollout(self, scenario: Scenario, scheduler, estimator, skey, ekey, episodes: int, keep=False) -> Priced:
        key = self._key(scenario, "pair", skey, ekey, episodes, keep)
        return self.cache.get(key, lambda: simulate_pair(scenario, scheduler, estimator, episodes, self.settings.seed,
                                                         keep))

    def _families(self, scenario: Scenario, taus, estimator, ekey, episodes: int) -> tuple[Priced, Priced]:
        """The threshold family over ``taus`` and the periodic family over ``PERIODS``, in one rollout."""
        key = self._key(scenario, "families", tuple(np.asarray(taus).tolist()), PERIODS, ekey, episodes)
        return self.cache.get(key, lambda: tuple(simulate_families(
            scenario, [(ThresholdScheduler, taus), (PeriodicScheduler, PERIODS)], estimator, episodes,
            self.settings.seed)))

    def _taus(self, scenario: Scenario) -> np.ndarray:
        """The thresholds swept: fixed per preset (not per lambda), so a lambda move re-uses them."""
        preset = _base_scenario(self.settings.scenario_name, self.settings.system)
        return metrics.default_taus(preset, QUICK_TAUS).astype(np.float32)

    def _evaluate(self, task: Task, scenario: Scenario, *, allow_cancel: bool = True) -> None:
        """Quick stage, sent at once; then, after ``FULL_DELAY_S`` without a newer request, the full stage.

        Rollouts are cached without lambda (:class:`Priced`), so a lambda move only re-prices them.
        """
        t0 = time.perf_counter()
        settings, lam = self.settings, scenario.lam
        q, qf = self.quick_episodes, self.quick_front_episodes
        linear = LinearEstimator(scenario.system, scenario.noise)
        pair = self.current.pair
        taus = self._taus(scenario)
        thr, per = self._families(scenario, taus, linear, "linear", qf)
        thr_lin, per_lin = thr.front(lam), per.front(lam)
        best = metrics.best_of(thr_lin)
        self._baseline_scheduler = ThresholdScheduler(float(best["value"]))
        if pair is not None:
            rollout = self._pair_rollout(scenario, pair.scheduler, pair.estimator, pair.scheduler, pair.estimator, q,
                                         keep=True)
        else:
            rollout = self._pair_rollout(scenario, self._baseline_scheduler, linear, ("tau", float(best["value"])),
                                         "linear", q, keep=True)
        self.rollout, self.record = rollout, rollout.record
        summary = rollout.summary(lam)
        self.episode_index = min(self.episode_index, q - 1)
        land, visited = self._landscape(self._scheduler_for_landscape(), scenario)
        curves = [_curve("threshold + linear", thr_lin, "tau", color="#1f77b4"),
                  _curve("periodic + linear", per_lin, "k", color="#2ca02c")]
        points = [_point("best threshold + linear", best, symbol="diamond", color="#1f77b4", size=11)]
        if pair is not None:
            points.append(_point(self._pair_label(), summary, symbol="star", color="#d62728"))
        t_compute = time.perf_counter() - t0
        status = self._status(scenario, summary, state="evaluating", episodes=q)
        status["front_episodes"] = qf
        ev = Evaluation(settings, scenario, "quick", status, self._episode(scenario), land, visited, curves, points)
        self.view.show_evaluation(ev)
        self.last_evaluation = ev
        t1 = time.perf_counter()
        ev.timings = {"stage": "quick", "lam": lam, "queued_s": t0 - task.request.posted_at,
                      "compute_s": t_compute, "send_s": t1 - t0 - t_compute, "total_s": t1 - task.request.posted_at,
                      "posted_at": task.request.posted_at, "sent_at": t1}
        self.timings.append(ev.timings)

        def stale() -> bool:
            return allow_cancel and (task.cancel.is_set() or task.superseded())

        # ---- full stage, after a pause (a slider being dragged sends a request every ~50 ms)
        if (allow_cancel and self.full_delay > 0 and task.cancel.wait(self.full_delay)) or stale():
            return
        t2 = time.perf_counter()
        ff = self.full_front_episodes
        thr, per = self._families(scenario, taus, linear, "linear", ff)
        thr_lin, per_lin = thr.front(lam), per.front(lam)
        best = metrics.best_of(thr_lin)
        full_curves = [_curve("threshold + linear", thr_lin, "tau", color="#1f77b4"),
                       _curve("periodic + linear", per_lin, "k", color="#2ca02c")]
        full_points = [_point("best threshold + linear", best, symbol="diamond", color="#1f77b4", size=11)]
        if stale():
            return
        if pair is None:
            summary = self._pair_rollout(scenario, self._baseline_scheduler, linear,
                                         ("tau", float(self._baseline_scheduler.tau)), "linear",
                                         self.full_episodes).summary(lam)
        else:
            summary = self._pair_rollout(scenario, pair.scheduler, pair.estimator, pair.scheduler, pair.estimator,
                                         self.full_episodes).summary(lam)
            full_points.append(_point(self._pair_label(), summary, symbol="star", color="#d62728"))
            if stale():
                return
            thr, per = self._families(scenario, taus, pair.estimator, pair.estimator, q)
            full_curves += [_curve("threshold + CALM estimator", thr.front(lam), "tau", dash="dash", color="#1f77b4"),
                            _curve("periodic + CALM estimator", per.front(lam), "k", dash="dash", color="#2ca02c")]
            if stale():
                return
        sweep = self._sweep(scenario, stale)
        if sweep is None:
            return
        if sweep["transmissions"]:
            full_curves.append({"name": "CALM lambda sweep (pretrained)", "transmissions": np.array(sweep["transmissions"]),
                                "cost": np.array(sweep["cost"]), "labels": sweep["labels"], "color": "#d62728",
                                "dash": "dot"})
        baseline = self._find(scenario, "ppo-linear")
        if baseline is not None:
            try:
                _, p = self._load_entry(baseline)
                s = self._pair_rollout(scenario, p.scheduler, linear, p.scheduler, "linear", q).summary(lam)
                full_points.append(_point("PPO + linear", s, symbol="square", color="#9467bd", size=11))
            except (ValueError, OSError) as exc:
                self.view.show_message(f"baseline {baseline.get('name', '?')!r} could not be loaded: {exc}", "error")
        status = self._status(scenario, summary, state="idle", episodes=self.full_episodes)
        status["front_episodes"] = ff
        full = Evaluation(settings, scenario, "full", status, ev.episode, land, visited, full_curves, full_points)
        t3 = time.perf_counter()
        self.view.show_evaluation(full)
        self.last_evaluation = full
        t4 = time.perf_counter()
        full.timings = {"stage": "full", "lam": lam, "compute_s": t3 - t2, "send_s": t4 - t3,
                        "total_s": t4 - task.request.posted_at, "posted_at": task.request.posted_at, "sent_at": t4}
        self.timings.append(full.timings)

    def _pair_label(self) -> str:
        cur = self.current
        return f"CALM ({cur.name})" if cur.source == SOURCE_PRETRAINED else f"CALM ({cur.source})"

    def _sweep(self, scenario: Scenario, stale) -> dict | None:
        """Every pretrained CALM pair on this system and mixture, evaluated at the current lambda."""
        out = {"transmissions": [], "cost": [], "labels": []}
        try:
            family = self.catalog.family(scenario)
        except (ValueError, OSError):
            return out
        for entry, ref in family:
            try:
                _, pair = self._load_entry(entry)
            except (ValueError, OSError):
                continue
            s = self._pair_rollout(scenario, pair.scheduler, pair.estimator, pair.scheduler, pair.estimator,
                                   self.quick_episodes).summary(scenario.lam)
            out["transmissions"].append(s["transmissions_mean"])
            out["cost"].append(s["cost_mean"])
            out["labels"].append(f"trained at lambda {ref.lam:g}")
            if stale():
                return None
        return out


def _curve(name: str, front: dict, key: str, **style) -> dict:
    values = np.asarray(front["value"])
    return {"name": name, "transmissions": np.asarray(front["transmissions"]), "cost": np.asarray(front["cost"]),
            "cost_ci95": np.asarray(front["cost_ci95"]), "labels": [f"{key}={v:.3g}" for v in values], **style}


def _point(name: str, summary: dict, **style) -> dict:
    tx = summary.get("transmissions_mean", summary.get("transmissions"))
    cost = summary.get("cost_mean", summary.get("cost"))
    return {"name": name, "transmissions": float(tx), "cost": float(cost),
            "cost_ci95": summary.get("cost_ci95"), "transmissions_ci95": summary.get("transmissions_ci95"), **style}


def set_torch_threads(n: int = 1) -> None:
    """Interactive evaluation is many small steps: one thread is fastest (and fair to the machine)."""
    torch.set_num_threads(n)
