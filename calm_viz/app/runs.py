"""The pair a dashboard session shows (:class:`Current`), and every pair trained in it, kept: listed,
re-selectable and savable.

A :class:`Run` records what it was trained for (the scenario, so the system, lambda and mixture), the
budget and seed, how far it got (iterations done of total, finished / stopped / failed) and its best
validation J. :class:`RunLibrary` keeps them all for the whole session (switching scenario or system
never drops one) and saves one as a checkpoint (:func:`calm_viz.checkpoint.save_pair`) that
``calm-viz evaluate --scheduler checkpoint:PATH --estimator checkpoint:PATH`` loads.
"""

from __future__ import annotations

import math
import os
import re
import threading
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

from ..checkpoint import save_pair
from ..conditioned import save_conditioned
from ..pretrained import scenario_distance
from ..scenarios import Scenario

RUNS_DIR = Path(os.environ.get("CALM_VIZ_RUNS", "runs"))
"""Where saved runs go (override with the CALM_VIZ_RUNS environment variable)."""


SOURCE_PRETRAINED, SOURCE_CONDITIONED, SOURCE_TRAINED, SOURCE_NONE = "pretrained", "conditioned", "trained now", "none"
"""Where the shown pair came from (a conditioned run of this session is ``trained now`` with a ``box``)."""


@dataclass
class Current:
    """The pair the session shows (None: the offset + threshold baseline stands in)."""

    pair: Any = None
    source: str = SOURCE_NONE
    name: str = ""
    """The pretrained entry, or ``run #k``."""
    nearest: bool = False
    """Chosen as the nearest pair: trained for other settings."""
    box: str | None = None
    """For a conditioned pair bound at the settings: its box (:meth:`calm_viz.conditioned.Box.describe`)."""


@dataclass
class Run:
    """One training run of this session and the pair it left."""

    id: int
    pair: Any
    scenario: Scenario
    """What it was trained for."""
    budget: str
    seed: int
    done: int
    total: int
    status: str
    """``finished``, ``stopped`` or ``failed``."""
    J: float | None
    """Best validation J (on the validation episodes of the scenario it was trained for)."""
    auto: bool = False
    """Started by auto-train (from the nearest pair) rather than by Train."""
    saved_to: Path | None = None
    adopted: bool = True
    """False for an auto-train run that did not beat the pair it started from: listed, but never chosen
    on its own."""
    history: list = field(default_factory=list)
    """Its progress reports (the Training plot of the pair on display)."""
    conditioned: Any = None
    """A conditioned run's networks (:class:`calm_viz.conditioned.ConditionedPair`; ``pair`` is them
    bound at ``scenario``); its ``J`` is the validation score (a ratio to offset + threshold)."""

    @property
    def label(self) -> str:
        J = "-" if self.J is None or not math.isfinite(self.J) else f"{self.J:.4g}"
        if self.conditioned is not None:
            return (f"#{self.id} conditioned on {self.conditioned.scenario.system_name} "
                    f"({self.conditioned.box.describe()}) · seed {self.seed} · {self.status} · "
                    f"validation J / offset + threshold {J}")
        return (f"#{self.id} {self.scenario.summary()} · {self.budget} seed {self.seed} · {self.status} · "
                f"validation J {J}")

    def covers(self, scenario: Scenario) -> bool:
        """A conditioned run whose box holds the scenario's setting, on its system and mixture modes."""
        cond = self.conditioned
        return (cond is not None and math.isfinite(scenario_distance(scenario, cond.scenario))
                and cond.box.contains(scenario.lam, scenario.noise.weights.tolist()))

    def file_name(self) -> str:
        s = self.scenario
        weights = "-".join(f"{w:.2f}" for w in s.noise.weights.tolist())
        stem = (f"run{self.id}-{s.system_name}-conditioned" if self.conditioned is not None
                else f"run{self.id}-{s.system_name}-lam{s.lam:g}-w{weights}")
        return safe_file_name(f"{stem}.safetensors")


def safe_file_name(text: str) -> str:
    """``text`` with every character but letters, digits and ``_.=-`` replaced by ``_`` (a system
    name from a scenario file may hold ``/``, ``<``, ``>``); never hidden (no leading dot)."""
    return re.sub(r"[^A-Za-z0-9_.=-]", "_", text).lstrip(".") or "_"


class RunLibrary:
    """The session's runs in order; safe to read from GUI threads while the worker adds."""

    def __init__(self, runs_dir: str | os.PathLike | None = None):
        self.runs_dir = Path(runs_dir) if runs_dir is not None else RUNS_DIR
        self._runs: list[Run] = []
        self._lock = threading.Lock()

    def add(self, pair, scenario: Scenario, *, budget: str, seed: int, done: int, total: int, status: str,
            J: float | None, auto: bool = False, conditioned=None, history: list | None = None) -> Run:
        with self._lock:
            run = Run(len(self._runs) + 1, pair, scenario, budget, seed, done, total, status, J, auto,
                      history=list(history or []), conditioned=conditioned)
            self._runs.append(run)
        return run

    def all(self) -> list[Run]:
        with self._lock:
            return list(self._runs)

    def candidates(self) -> list[Run]:
        """Runs the session may choose on its own (not failed, not a rejected auto-train run)."""
        return [r for r in self.all() if r.status != "failed" and r.adopted]

    def get(self, run_id: int) -> Run:
        for run in self.all():
            if run.id == run_id:
                return run
        raise KeyError(f"no run #{run_id} in this session")

    def covering(self, scenario: Scenario) -> Run | None:
        """The newest conditioned run (not failed) whose box holds the scenario's setting."""
        fits = [r for r in self.all() if r.status != "failed" and r.covers(scenario)]
        return fits[-1] if fits else None

    def matching(self, scenario: Scenario) -> Run | None:
        """The best (lowest validation J) run trained for exactly ``scenario``; the latest on a tie."""
        fits = [r for r in self.all() if r.scenario.matches(scenario) and r.status != "failed" and r.adopted]
        key = lambda r: (r.J if r.J is not None and math.isfinite(r.J) else math.inf, -r.id)  # noqa: E731
        return min(fits, key=key) if fits else None

    def save(self, run_id: int, directory: str | os.PathLike | None = None) -> Path:
        """Write run ``run_id`` as a checkpoint in ``directory`` (default :attr:`runs_dir`)."""
        run = self.get(run_id)
        pair = run.pair if run.conditioned is None else run.conditioned
        pair.meta.update({"run": run.id, "budget": run.budget, "seed": run.seed, "iterations_done": run.done,
                          "iterations_total": run.total, "status": run.status, "validation_J": run.J,
                          "source": "dashboard"})
        path = Path(directory if directory is not None else self.runs_dir) / run.file_name()
        if run.conditioned is None:
            path = save_pair(pair, path)
        else:
            path = save_conditioned(pair, path)
        run.saved_to = path
        return path
