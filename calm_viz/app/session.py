"""The dashboard's session: its settings, the current pair, the runs trained so far, and the tasks
the job thread (:mod:`calm_viz.app.worker`) runs for it.

* Tasks: evaluate the current pair and the baselines on new settings (two stages,
  :mod:`calm_viz.app.evaluation`; the full one adds the conditioned pair's front over its box), load a
  pretrained pair, train (warm-started from the current pair; or a conditioned pair for the box around
  the settings), select an earlier run, show another episode, redraw the landscape (on axes kept across
  a Flip).
* Which pair is shown (:meth:`Session._select_pair`): the current one if it was trained for exactly
  these settings; else the best run of this session trained for them; else, inside the box of a
  conditioned pair (this session's conditioned run, else :func:`calm_viz.pretrained.find_conditioned`),
  that pair bound at the setting, unless the dedicated pretrained pair trained for exactly these
  settings is better there (:func:`calm_viz.pretrained.dedicated_is_better`); else the pretrained pair
  trained for them (:func:`calm_viz.pretrained.find_pretrained`); else the *nearest* pair (session runs
  and pretrained ones, :func:`calm_viz.pretrained.scenario_distance`), labelled as such. With
  auto-train on, a nearest pair is then warm-started for a short run that replaces it only if it does
  better on validation (a conditioned pair is never "nearest": no auto-train inside its box). Without
  any pair, offset + threshold fitted at the setting stands in (the closed form, seconds).
* Every run ends in the session's :class:`~calm_viz.app.runs.RunLibrary` (finished or stopped).

The session only calls the backend and reports to a :class:`View` (the viser GUI, or a recorder in
tests); it holds no GUI. Its state is touched only on the job thread.
"""

from __future__ import annotations

import math
import time
import traceback
from collections import deque
from dataclasses import replace
from types import SimpleNamespace
from typing import Any, Protocol

import numpy as np
import torch

from .. import metrics
from .. import pretrained as pretrained_module
from ..caches import BoundedCache
from ..scenarios import Scenario, ScenarioCache
from .evaluation import (FULL_EPISODES, QUICK_EPISODES, QUICK_TAUS, Evaluation, Evaluator, Progress, StageInput,
                         Status, landscape, offset_threshold_hook, run_stage)
from .worker import Episode, Evaluate, Jump, Landscape, Load, Request, Select, Task, Train
from .runs import SOURCE_CONDITIONED, SOURCE_PRETRAINED, SOURCE_TRAINED, Current, RunLibrary
from .settings import Settings, base_scenario, weight_steps
from .training import CONDITIONED_BUDGET, run_conditioned_training, run_training

FULL_DELAY_S = 0.4
"""The full stage starts after this long without a newer request (so a drag does not start it)."""
INDEX_TTL_S = 1.0
AUTO_BUDGET = "tiny"
"""Budget of an auto-train run from the nearest pair."""
PAIR_CACHE_BYTES = 64 << 20
"""Bytes of loaded pretrained and sweep pairs kept (a 64-wide pair holds about 100 kB)."""
TIMINGS_KEPT = 1000
"""Stage timings kept in :attr:`Session.timings` (the newest)."""
BOUND_PAIRS = 64
"""Conditioned pairs bound at a setting that the session keeps (least recently used dropped first):
each is a copy of the small networks (tens of kB)..."""
BOUND_PAIR_BYTES = 16 << 20
"""... and at most this many bytes of them."""
FRONT_LAMBDAS = 9
"""The conditioned pair's Pareto front: bound at this many lambdas, log-spaced over its box."""
EXTENT_SLACK = 0.2
"""Landscape axes are set this much wider than the visited errors need, so that a Flip's errors fit."""
EXTENTS = 64
"""Landscape axes kept (one per system, mixture modes and pair of coordinates; oldest dropped first)."""
STANDINS = 8
"""Offset + threshold fits kept as the stand-in for settings without a pair (one per setting)..."""
STANDIN_BYTES = 8 << 20
"""... and at most this many bytes of them."""


class View(Protocol):
    """What the session reports; every method is called on the job thread."""

    def show_evaluation(self, evaluation: Evaluation) -> None: ...
    def show_episode(self, episode: dict) -> None: ...
    def show_landscape(self, evaluation: Evaluation) -> None: ...
    def show_progress(self, progress: Progress, history: list[dict]) -> None: ...
    def show_status(self, status: Status) -> None: ...
    def show_message(self, text: str, level: str = "info") -> None: ...
    def show_runs(self, runs: list) -> None: ...
    def revert_settings(self, settings: Settings) -> None: ...


def refinement(pair) -> dict:
    """``pair.meta['refined']`` (:mod:`calm_viz.refine`: ``mode`` quick or full, ``kept`` refined or plain),
    or {} for a pair never refined (or none)."""
    return (pair.meta.get("refined") or {}) if pair is not None else {}


REFINED_SO_FAR = {"fast": 1, "quick": 2, "full": 3}
"""How far each refinement goes: one never runs where the pair shown was refined as far or further (the quick
refinement's candidates include the fast polish's, and the full answer is the better of it and the quick one)."""


def same_answer(a, b) -> bool:
    """Whether two bindings of a conditioned pair at one setting answer alike: the same pair, both the
    plain binding, or a refinement that kept the fast polish's answer (the same candidate, its threshold
    unmoved) and the fast polish itself (:func:`calm_viz.refine.fast_polished_at`)."""
    ra, rb = refinement(a), refinement(b)
    if a is b or (ra.get("kept") != "refined" and rb.get("kept") != "refined"):
        return True
    kept_fast = lambda r, q: (r.get("start") in ("fast", "runner-up") and r.get("tau_shift") == 0.0  # noqa: E731
                              and q.get("mode") == "fast" and q.get("kept") == "refined"
                              and (q.get("start"), q.get("expert")) == (r.get("start"), r.get("expert")))
    return kept_fast(ra, rb) or kept_fast(rb, ra)


class Session:
    """The dashboard's state and the tasks the job thread runs; see the module docstring.

    ``pretrained``: an object with ``load_index()``, ``load_entry(entry)`` and, for conditioned entries,
    ``load_conditioned_entry(entry)`` (default :mod:`calm_viz.pretrained`); ``train_fn`` and
    ``get_budget`` as in :mod:`calm_viz.train`; ``conditioned_fn`` see :attr:`conditioned_fn`.
    """

    def __init__(self, view: View, *, pretrained=None, train_fn=None, get_budget=None, conditioned_fn=None,
                 quick_episodes: int = QUICK_EPISODES, full_episodes: int = FULL_EPISODES,
                 full_delay: float = FULL_DELAY_S, runs_dir=None, auto_budget: str = AUTO_BUDGET,
                 prefetch_step: float = 0.0, sweep_dir=None, refine: bool = False):
        self.view = view
        self.backend = pretrained if pretrained is not None else pretrained_module
        self._train_fn, self._get_budget = train_fn, get_budget
        self.conditioned_fn = conditioned_fn
        """``(scenario, box, *, seed, callback, stop) -> ConditionedResult`` (default: the dashboard's
        small :class:`~calm_viz.train_conditioned.ConditionedTrainer` run, :mod:`calm_viz.app.training`)."""
        self.quick_episodes, self.full_episodes, self.full_delay = quick_episodes, full_episodes, full_delay
        self.auto_budget, self.prefetch_step = auto_budget, prefetch_step
        self.sweep_dir = sweep_dir
        """A ``calm-viz sweep`` directory whose runs on the current mixture form an extra CALM front."""
        self.refine = refine
        """Refine a conditioned pair at the settings you stop at (quick, then full) and at the next slider
        steps (quick: :meth:`_refine`, :meth:`_settle_in`). Off for a Session made in Python; the
        dashboard (``calm-viz serve``) turns it on unless ``--no-refine``."""
        self.refining = False
        """A refinement (:meth:`_refine`) is running on the job thread (benchmarks/dashboard.py times
        inputs that arrive during one)."""
        self.settings: Settings | None = None
        """The last valid settings."""
        self.scenario: Scenario | None = None
        self.current = Current()
        self.runs = RunLibrary(runs_dir)
        self.evaluator = Evaluator()
        self._pairs = BoundedCache(PAIR_CACHE_BYTES)
        """Loaded pretrained and sweep pairs (conditioned ones unbound), by entry."""
        self._bound_pairs = ScenarioCache(BOUND_PAIR_BYTES, max_items=BOUND_PAIRS, lam=True)
        self._standins = ScenarioCache(STANDIN_BYTES, max_items=STANDINS, lam=True)
        self._refined = ScenarioCache(BOUND_PAIR_BYTES, max_items=BOUND_PAIRS, lam=True)
        """Conditioned pairs refined at a setting (:func:`calm_viz.refine.refined_at`): the
        refined binding, or the plain one where refining did not beat it (``meta['refined']`` says)."""
        self._extents: dict[tuple, tuple[float, float]] = {}
        self._index: tuple[float, list] | None = None
        self._land_key, self._land = None, None
        self._serials, self._record_serial = 0, 0
        self.history: list[dict] = []
        self.record = None
        self.costs: metrics.Costs | None = None
        self.episode_index = 0
        self.last_evaluation: Evaluation | None = None
        self._landscape_scheduler = None
        self.stop_latency_s: float | None = None
        """Seconds from the last Stop to training returning."""
        self.timings: deque[dict] = deque(maxlen=TIMINGS_KEPT)
        """Server-side timings of the latest evaluation stages (request posted -> figures sent)."""

    # ------------------------------------------------------------------------------------ dispatch
    def handle(self, task: Task) -> None:
        """Run one request: another episode as it is, any other on its settings, validated first
        (:meth:`_accept`: invalid settings are reported and run nothing)."""
        request = task.request
        if isinstance(request, Episode):
            return self.next_episode(task)
        tasks = {Evaluate: self.evaluate, Jump: self.evaluate, Load: self.load, Train: self.train, Select: self.select,
                 Landscape: self.redraw_landscape}
        if type(request) not in tasks:
            raise ValueError(f"unknown request {request!r}")
        scenario = self._accept(request.settings)
        if scenario is not None:
            tasks[type(request)](task, scenario)

    def on_error(self, request: Request, exc: BaseException) -> None:
        traceback.print_exc()
        self.view.show_message(f"{request.kind} failed: {type(exc).__name__}: {exc}; kept the last good settings", "error")
        if self.settings is not None:
            self.view.revert_settings(self.settings)

    def _accept(self, settings: Settings) -> Scenario | None:
        """Validate settings; on error say so, revert the controls and return None."""
        try:
            scenario = settings.scenario()
        except ValueError as exc:
            kept = f"; kept {self.scenario.summary()}" if self.scenario is not None else ""
            self.view.show_message(f"{exc}{kept}", "warning")
            if self.settings is not None:
                self.view.revert_settings(self.settings)
            return None
        self.settings, self.scenario = settings, scenario
        return scenario

    # ------------------------------------------------------------------------------ pair choice
    def _entries(self) -> list[dict]:
        """The pretrained index, read at most once a second (matching runs on every slider move)."""
        now = time.monotonic()
        if self._index is not None and now - self._index[0] < INDEX_TTL_S:
            return self._index[1]
        try:
            entries = self.backend.load_index()
        except (ValueError, OSError) as exc:
            self.view.show_message(f"the pretrained index could not be read: {exc}", "error")
            entries = []
        self._index = (now, entries)
        return entries

    def _load_entry(self, entry: dict):
        """The entry's pair (a conditioned entry: its networks, unbound), loaded once; CheckpointError
        (a ValueError) or OSError propagate."""
        load = self.backend.load_conditioned_entry if entry.get("kind") == "conditioned" else self.backend.load_entry
        return self._pairs.get(f"{entry.get('name')}|{entry.get('checkpoint')}", lambda: load(entry))

    def _use_entry(self, entry: dict, nearest: bool = False) -> bool:
        try:
            self.current = Current(self._load_entry(entry), SOURCE_PRETRAINED, str(entry.get("name")), nearest)
            return True
        except (ValueError, OSError) as exc:
            self.view.show_message(f"pretrained pair {entry.get('name', '?')!r} could not be loaded: {exc}; "
                                   "kept the current pair", "error")
            return False

    def _covering(self, scenario: Scenario) -> tuple[str, Any, str, str] | None:
        """(cache key, networks, name, source) of the conditioned pair whose box holds the scenario's
        setting: this session's newest conditioned run, else the pretrained one; None if there is none
        (or it does not load: said in a message)."""
        run = self.runs.covering(scenario)
        if run is not None:
            return f"run {run.id}", run.conditioned, f"run #{run.id}", SOURCE_TRAINED
        entry = pretrained_module.find_conditioned(scenario, entries=self._entries())
        if entry is None:
            return None
        try:
            cond = self._load_entry(entry)
        except (ValueError, OSError) as exc:
            self.view.show_message(f"conditioned pair {entry.get('name', '?')!r} could not be loaded: {exc}", "error")
            return None
        return f"entry {entry.get('name')}|{entry.get('checkpoint')}", cond, str(entry.get("name")), SOURCE_CONDITIONED

    def _bound(self, key: str, cond, scenario: Scenario):
        """The conditioned networks ``cond`` bound at the scenario's setting, cached (BOUND_PAIRS);
        refined there if that has been done (:meth:`_refine`)."""
        refined = self._refined.peek(scenario, (key,))
        return refined if refined is not None else self._bound_pairs.get(scenario, (key,),
                                                                          lambda: cond.at_scenario(scenario))

    def _refine(self, scenario: Scenario, mode: str, stale) -> bool:
        """Refine the conditioned pair shown at these settings, ``fast`` (:func:`calm_viz.refine.fast_polished_at`,
        a tenth of a second), ``quick`` (:func:`calm_viz.refine.quick_refined_at`, under a second) or ``full``
        (:func:`calm_viz.refine.refined_at`, about 6 s), unless it was refined so far already; each is given up
        within a rollout step once ``stale()`` says so (a slider being dragged never waits for it). Kept
        per setting (a full refinement replaces a quick one if it is better on common episodes:
        :func:`calm_viz.refine.better_of`) and shown. True if the pair shown changed."""
        cur = self.current
        if not self.refine or cur.box is None or cur.pair is None:
            return False
        done = refinement(cur.pair).get("mode")
        if REFINED_SO_FAR.get(done, 0) >= REFINED_SO_FAR[mode]:
            return False
        covering = self._covering(scenario)
        if covering is None:
            return False
        from ..refine import better_of, fast_polished_at, quick_refined_at, refined_at
        key, cond, name, source = covering
        self.refining = True
        try:
            tune = {"fast": fast_polished_at, "quick": quick_refined_at, "full": refined_at}[mode]
            pair = tune(cond, scenario.lam, scenario.noise.weights.tolist(), name=scenario.name, stale=stale)
            if pair is not None and done == "quick" and refinement(cur.pair).get("kept") == "refined" and not stale():
                pair = better_of(cur.pair, pair, scenario.lam)
        finally:
            self.refining = False
        if pair is None or stale():
            return False
        self._refined.put(scenario, (key,), pair)
        if same_answer(pair, cur.pair):
            self.current = replace(cur, pair=pair)
            return False
        self.current = Current(pair, source, name, box=cur.box)
        return True

    def _use_conditioned(self, scenario: Scenario, exact: dict | None) -> bool:
        """Show the conditioned pair whose box holds the setting, bound there, unless the dedicated
        pretrained pair ``exact`` (trained for exactly these settings) is better there
        (:func:`calm_viz.pretrained.dedicated_is_better`). True if it is shown."""
        covering = self._covering(scenario)
        if covering is None:
            return False
        key, cond, name, source = covering
        if source == SOURCE_CONDITIONED and exact is not None:
            entry = pretrained_module.find_conditioned(scenario, entries=self._entries())
            if pretrained_module.dedicated_is_better(exact, entry):
                return False
        try:
            pair = self._bound(key, cond, scenario)
        except ValueError as exc:
            self.view.show_message(f"conditioned pair {name!r} could not be bound: {exc}", "error")
            return False
        self.current = Current(pair, source, name, box=cond.box.describe())
        return True

    def _select_pair(self, scenario: Scenario) -> None:
        """See the module docstring: exact (current, session run), conditioned (unless the exact
        dedicated pretrained pair is better there), exact pretrained, else the nearest."""
        cur = self.current
        if cur.pair is not None and cur.pair.scenario.matches(scenario):
            self.current = replace(cur, nearest=False)
            return
        run = self.runs.matching(scenario)
        if run is not None and run.conditioned is None:
            self.current = Current(run.pair, SOURCE_TRAINED, f"run #{run.id}")
            return
        entries = self._entries()
        exact = pretrained_module.find_pretrained(scenario, entries=entries)
        if self._use_conditioned(scenario, exact):
            return
        if exact is not None and self._use_entry(exact):
            return
        near = pretrained_module.nearest_pretrained(scenario, entries=entries)
        d_entry = math.inf if near is None else pretrained_module.scenario_distance(
            scenario, pretrained_module.entry_scenario(near))
        d_runs = [(pretrained_module.scenario_distance(scenario, r.scenario), -r.id, r) for r in self.runs.candidates()]
        best_run = min(d_runs, key=lambda t: t[:2]) if d_runs else None
        if best_run is not None and best_run[0] < math.inf and best_run[0] <= d_entry:
            self.current = Current(best_run[2].pair, SOURCE_TRAINED, f"run #{best_run[2].id}", True)
        elif near is not None and self._use_entry(near, nearest=True):
            return
        elif cur.pair is None or cur.pair.scenario.system_name != scenario.system_name:
            self.current = Current()
        else:
            self.current = replace(cur, nearest=True)

    # ------------------------------------------------------------------------------------- tasks
    def evaluate(self, task: Task, scenario: Scenario) -> None:
        """Show the pair for the settings (see the module docstring) and evaluate it."""
        self._select_pair(scenario)
        done = self._evaluate(task, scenario)
        if done and self.current.nearest and task.request.settings.auto_train and not task.superseded():
            run_training(self, task, scenario, self.auto_budget, auto=True)
        if done:  # with the pair that is shown now (auto-train may have replaced it)
            self._settle_in(task, scenario)

    def load(self, task: Task, scenario: Scenario) -> None:
        """Load the pretrained pair matching the settings, replacing the current pair."""
        entry = pretrained_module.find_pretrained(scenario, entries=self._entries())
        if entry is None:
            self.view.show_message(f"no pretrained pair for {scenario.summary()}; press Train to train one", "warning")
        elif self._use_entry(entry):
            self.view.show_message(f"loaded pretrained pair {entry.get('name')!r}", "info")
        if self._evaluate(task, scenario):
            self._settle_in(task, scenario)

    def train(self, task: Task, scenario: Scenario) -> None:
        """Train on the settings, warm-started from the current pair if it is for this system; with the
        ``conditioned`` budget, a conditioned pair for the box around them."""
        if task.request.settings.budget == CONDITIONED_BUDGET:
            run_conditioned_training(self, task, scenario)
        else:
            run_training(self, task, scenario, task.request.settings.budget)

    def select(self, task: Task, scenario: Scenario) -> None:
        """Show run ``task.request.run_id`` (on the current settings, labelled if trained for others)."""
        try:
            run = self.runs.get(int(task.request.run_id))
        except (KeyError, TypeError, ValueError) as exc:
            self.view.show_message(str(exc).strip("'\""), "warning")
            return
        if run.covers(scenario):
            self.current = Current(self._bound(f"run {run.id}", run.conditioned, scenario), SOURCE_TRAINED,
                                   f"run #{run.id}", box=run.conditioned.box.describe())
        else:
            self.current = Current(run.pair, SOURCE_TRAINED, f"run #{run.id}", not run.scenario.matches(scenario))
        self.view.show_message(f"selected {run.label}", "info")
        if self._evaluate(task, scenario):
            self._settle_in(task, scenario)

    def next_episode(self, task: Task) -> None:
        """Show the next seeded episode of the current evaluation batch."""
        if self.record is None or self.scenario is None:
            return
        self.episode_index = (self.episode_index + 1) % self.record.episodes
        self.view.show_episode(self._episode(self.scenario))

    def redraw_landscape(self, task: Task, scenario: Scenario) -> None:
        """New landscape coordinates or slice: recompute only the landscape."""
        if self.last_evaluation is None or self.record is None:
            return
        ev = replace(self.last_evaluation, settings=self.settings)
        ev.landscape, ev.visited = self._landscape(scenario)
        self.last_evaluation = ev
        self.view.show_landscape(ev)

    # -------------------------------------------------------------------------------- evaluation
    def _episode(self, scenario: Scenario) -> dict:
        ep = self.record.episode(self.episode_index)
        return {"x": ep.x[:, 0].numpy(), "xhat": ep.xhat[:, 0].numpy(), "delta": ep.delta[:, 0].numpy(),
                "labels": scenario.system.state_labels, "system": scenario.system_name,
                "index": self.episode_index, "seed": self.settings.seed, "lam": scenario.lam,
                "cost": float(self.costs.costs(scenario.lam)[0, self.episode_index]),
                "key": (self._record_serial, self.episode_index)}

    def _landscape(self, scenario: Scenario) -> tuple[dict, dict]:
        """The landscape of the shown scheduler over its record (the same objects again when neither
        changed: a lambda move does not recompute or resend it), on :meth:`_extent`'s axes."""
        key = (self._landscape_scheduler, self.record, self.settings.dims, self.settings.slice_mode(scenario))
        if self._land_key is None or any(a is not b and a != b for a, b in zip(key[2:], self._land_key[2:])) \
                or key[0] is not self._land_key[0] or key[1] is not self._land_key[1]:
            self._land_key = key
            extent = self._extent(scenario, key[1], key[2])
            land, visited = landscape(key[0], key[1], key[2], scenario.system.dim, key[3], extent=extent)
            self._land = (dict(land, serial=self._serial()), visited)
        return self._land

    def _extent(self, scenario: Scenario, record, dims) -> tuple[float, ...]:
        """The landscape's axes: the visited errors' range made symmetric about 0 (Flip mirrors where
        the errors fall) with EXTENT_SLACK to spare, kept for the system and mixture modes at any weights
        and lambda, and grown only when a record's errors leave it: the axes stay fixed across a Flip."""
        lo1, hi1, lo2, hi2 = metrics.error_extent(record, dims)
        need = (max(-lo1, hi1), max(-lo2, hi2))
        key = (scenario.with_weights([1.0] * scenario.noise.n_modes).key(), tuple(dims))
        old = self._extents.pop(key, (0.0, 0.0))
        a, b = (o if n <= o else n * (1 + EXTENT_SLACK) for n, o in zip(need, old))
        self._extents[key] = (a, b)
        while len(self._extents) > EXTENTS:
            self._extents.pop(next(iter(self._extents)))
        return (-a, a, -b, b)

    def _serial(self) -> int:
        self._serials += 1
        return self._serials

    def shown_training(self) -> tuple[str, list]:
        """(title, progress reports) of the training of the pair on display: a run of this session has
        its reports; a pretrained pair was trained offline (its title says how; no reports stored)."""
        cur = self.current
        if cur.pair is None:
            return "Training: no pair on display (offset + threshold stands in); press Train", []
        if cur.source == SOURCE_TRAINED:
            run = self.runs.get(int(cur.name.split("#")[1]))
            what = "conditioned run" if run.conditioned is not None else "run"
            return (f"Training of the pair on display, {what} #{run.id} ({run.status}, {run.done}/{run.total} "
                    f"iterations; estimator phases shaded)", run.history)
        meta = cur.pair.meta or {}
        parts = [f"budget {(meta.get('config') or {}).get('budget', '?')}", f"seed {meta.get('seed', '?')}"]
        if meta.get("train_seconds") is not None:
            parts.append(f"{meta['train_seconds']:.0f} s")
        score = meta.get("validation_J") if cur.box is None else meta.get("validation_ratio")
        if isinstance(score, (int, float)) and math.isfinite(score):
            parts.append(("validation J " if cur.box is None else "validation J / offset + threshold ") + f"{score:.4g}")
        return (f"Training: {self.pair_label()} was trained offline ({', '.join(parts)});<br>"
                "its curve is not stored: Train to train (and watch) a pair here", [])

    def pair_label(self) -> str:
        cur = self.current
        if cur.pair is None:
            return "offset + threshold (closed form)"
        near = ", nearest" if cur.nearest else ""
        kind = " conditioned" if cur.box is not None else ""
        return f"CALM{kind} ({cur.name}{near})"

    def status(self, scenario: Scenario, summary: dict | None = None, *, state: str = "idle",
               episodes: int | None = None) -> Status:
        cur, pair = self.current, self.current.pair
        numbers = {} if summary is None else dict(
            J=summary["cost_mean"], J_ci95=summary["cost_ci95"], transmissions=summary["transmissions_mean"],
            transmission_rate=summary["transmission_rate"], diverged=summary["diverged_episodes"])
        refined = refinement(pair)
        return Status(cur.source, cur.name, state, scenario.summary(), scenario.lam,
                      trained_for_settings=pair is not None and pair.scenario.matches(scenario),
                      trained_for=pair.scenario.summary() if pair is not None else None,
                      nearest=cur.nearest, box=cur.box, episodes=episodes,
                      refined=refined.get("kept") == "refined", quick=refined.get("mode") == "quick",
                      fast=refined.get("mode") == "fast", **numbers)

    def _stage_input(self, scenario: Scenario, full: bool) -> StageInput:
        entries = self._entries()
        ppo_entry = pretrained_module.nearest_pretrained(scenario, entries=entries, kind="ppo-linear")
        ppo, ppo_label = None, "PPO + linear"
        if ppo_entry is not None:
            try:
                ppo = self._load_entry(ppo_entry).scheduler
                ref = pretrained_module.entry_scenario(ppo_entry)
                if not ref.matches(scenario):
                    weights = ", ".join(f"{w:.2f}" for w in ref.noise.weights.tolist())
                    ppo_label = f"PPO + linear (trained for lambda {ref.lam:g}, weights ({weights}))"
            except (ValueError, OSError) as exc:
                self.view.show_message(f"baseline {ppo_entry.get('name')!r} could not be loaded: {exc}", "error")
        family = self._loadable(pretrained_module.lambda_family(scenario, entries=entries),
                               lambda entry: pretrained_module.entry_scenario(entry).lam) if full else []
        sweep_runs = self._sweep_runs(scenario) if full and self.sweep_dir is not None else []
        preset = base_scenario(self.settings.scenario_name, self.settings.system)
        taus = metrics.default_taus(preset, QUICK_TAUS).astype(np.float32)  # per preset: a lambda move re-uses them
        standin = self.current.pair is None
        offset = self._standin(scenario) if standin or (full and self.settings.offset) else None
        pair = SimpleNamespace(scheduler=offset[0], estimator=offset[1]) if standin else self.current.pair
        return StageInput(scenario, self.settings.seed, taus, pair, self.pair_label(), ppo, ppo_label,
                          None if standin else offset, family, sweep_runs,
                          conditioned_front=self._conditioned_front(scenario) if full else None, standin=standin)

    def _standin(self, scenario: Scenario) -> tuple:
        """(scheduler, estimator) of offset + threshold fitted at the setting, kept per setting
        (:data:`STANDINS`): the answer that takes seconds where no pair exists, and the Offset baseline."""
        return self._standins.get(scenario, (), lambda: offset_threshold_hook(scenario))

    def _conditioned_front(self, scenario: Scenario) -> tuple | None:
        """What :class:`StageInput` needs to draw the front of the conditioned pair covering the setting
        (FRONT_LAMBDAS lambdas over its box at the current weights); None without one."""
        covering = self._covering(scenario)
        if covering is None:
            return None
        key, cond, name, _ = covering
        lams = tuple(np.geomspace(cond.box.lam[0], cond.box.lam[1], FRONT_LAMBDAS).tolist())
        return f"CALM conditioned front ({name}, lambda {cond.box.lam[0]:g}..{cond.box.lam[1]:g})", cond, key, lams

    def _sweep_runs(self, scenario: Scenario) -> list:
        """(pair, lambda) of the sweep directory's finished runs on this system and mixture."""
        from ..sweep import front_entries
        try:
            entries = front_entries(self.sweep_dir, scenario)
        except (ValueError, OSError) as exc:
            self.view.show_message(f"sweep directory {str(self.sweep_dir)!r} could not be read: {exc}", "error")
            return []
        return self._loadable(entries, lambda entry: entry["lam"])

    def _loadable(self, entries, lam) -> list:
        """(pair, ``lam(entry)``) of each entry whose pair loads; the others are left out."""
        out = []
        for entry in entries:
            try:
                out.append((self._load_entry(entry), lam(entry)))
            except (ValueError, OSError):
                continue
        return out

    def _stage(self, task: Task, scenario: Scenario, stage: str, stale) -> Evaluation | None:
        """Run one stage and send it to the view (None if it went stale)."""
        t0 = time.perf_counter()
        episodes = self.quick_episodes if stage == "quick" else self.full_episodes
        res = run_stage(self.evaluator, self._stage_input(scenario, stage == "full"), episodes,
                        full=stage == "full", stale=stale)
        if res is None:
            return None
        if stage == "quick":
            if res.record is not self.record:
                self._record_serial = self._serial()
            self.costs, self.record, self._landscape_scheduler = res.costs, res.record, res.scheduler
            self.episode_index = min(self.episode_index, episodes - 1)
            land, visited = self._landscape(scenario)
        else:
            land, visited = self.last_evaluation.landscape, self.last_evaluation.visited
        state = "evaluating" if stage == "quick" and self.full_delay >= 0 else "idle"
        status = self.status(scenario, res.costs.summary(scenario.lam), state=state, episodes=episodes)
        episode = self._episode(scenario) if stage == "quick" else self.last_evaluation.episode
        ev = Evaluation(self.settings, scenario, stage, status, episode, land, visited, res.curves, res.points,
                        res.table, res.iso)
        t1 = time.perf_counter()
        self.view.show_evaluation(ev)
        self.last_evaluation = ev
        t2 = time.perf_counter()
        ev.timings = {"stage": stage, "lam": scenario.lam, **task.request.timings(t0, t1, t2)}
        self.timings.append(ev.timings)
        return ev

    def _evaluate(self, task: Task, scenario: Scenario, *, allow_cancel: bool = True) -> bool:
        """Quick stage, sent at once (of a conditioned pair polished there then, and sent again where that
        changed it); then, after ``full_delay`` without a newer request, the full stage (of a conditioned pair
        refined at the settings first: :meth:`_refine`). True if both were sent."""
        t0 = time.monotonic()
        if self._stage(task, scenario, "quick", lambda: False) is None:
            return False
        # a conditioned pair shown plainly: polished at once (0.15 s, given up for a newer request);
        # where that changed the pair, its landscape and episode are drawn again
        if allow_cancel and self._refine(scenario, "fast", task.stale) and \
                self._stage(task, scenario, "quick", task.stale) is None:
            return False
        # full_delay without a newer input, counted from the request's quick stage (not from the polish's end)
        wait = 0.0 if isinstance(task.request, Jump) else max(self.full_delay - (time.monotonic() - t0), 0.0)
        if allow_cancel and not task.settle(wait):
            return False
        if allow_cancel:
            # a conditioned pair quick-refined first; where that changed the pair, its landscape and episode
            # are drawn again (the quick stage's were the plain binding's), then the full stage shows it
            if self._refine(scenario, "quick", task.stale) and self._stage(task, scenario, "quick", task.stale) is None:
                return False
            if task.stale():
                return False
        return self._stage(task, scenario, "full", task.stale if allow_cancel else (lambda: False)) is not None

    def _settle_in(self, task: Task, scenario: Scenario) -> None:
        """Once both stages are shown: the next slider steps prepared (:meth:`_prefetch`), then the full
        refinement here (:meth:`_refine`), both stages again where it changed the pair."""
        self._prefetch(scenario, task.stale)
        if self._refine(scenario, "full", task.stale):
            if self._stage(task, scenario, "quick", task.stale) is not None:
                self._stage(task, scenario, "full", task.stale)
        elif self.last_evaluation is not None and (self.last_evaluation.status.quick or self.last_evaluation.status.fast) \
                and not task.stale() and refinement(self.current.pair).get("mode") == "full":
            # the quick (or fast) answer was kept over the full one: the same pair, now labelled refined
            status = replace(self.last_evaluation.status, quick=False, fast=False)
            self.last_evaluation = replace(self.last_evaluation, status=status)
            self.view.show_status(self.last_evaluation.status)

    def _prefetch(self, scenario: Scenario, stale) -> None:
        """Prepare the next slider steps: for a conditioned pair (a new pair at every lambda), one
        lambda-slider step either side and the weights reversed (Flip), then one weight-slider step
        either side of each weight (:func:`~calm_viz.app.settings.weight_steps`), each quick-refined
        there (:meth:`_refine`) and its quick stage simulated into the cache, so that the next arrow-key
        step or Flip paints a refined pair and only looks its rollouts up. First, for a conditioned
        pair, the quick stage of the pair shown here, which refining may have replaced after its quick
        stage ran (a step away and back then found nothing cached: 0.2-0.3 s on the server instead of
        0.03-0.05 s). Nothing is prefetched for the offset + threshold stand-in (a fit each)."""
        shown = self.current
        if shown.pair is None:
            return
        near = [scenario] if shown.box is not None else []
        step, weights = self.settings.lam_step, scenario.noise.weights.tolist()
        if shown.box is not None and step > 0:  # lambda first: the most used slider
            near += [scenario.with_lam(lam) for lam in (scenario.lam + step, scenario.lam - step) if lam >= 0]
        if shown.box is not None and len(weights) >= 2 and weights[::-1] != weights:
            near.append(scenario.with_weights(weights[::-1]))  # Flip
        if self.prefetch_step > 0 and len(weights) >= 2:
            near += [scenario.with_weights(w) for w in weight_steps(weights, self.prefetch_step)]
        for other in near:
            if stale():
                return
            self._select_pair(other)  # the pair that step would show, quick-refined there (kept per setting)
            try:
                if other is not scenario:
                    self._refine(other, "quick", stale)
                if self.current.pair is not None:
                    run_stage(self.evaluator, self._stage_input(other, False), self.quick_episodes, full=False,
                              stale=stale)
            finally:
                self.current = shown

def set_torch_threads(n: int = 1) -> None:
    """Interactive evaluation is many small steps: one thread is fastest (and fair to the machine)."""
    torch.set_num_threads(n)
