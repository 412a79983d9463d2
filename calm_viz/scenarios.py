"""A scenario is a system, its noise and the communication price lambda, built from one of the
paper's presets or from a user's scenario file.

The presets' data (and the paper's numbers, ``PAPER_RESULTS``) live in :mod:`calm_viz.presets`,
following ``docs/paper-notes.md`` (section "Noise"). A user's own system and noise come as a scenario
file (JSON, or TOML on Python >= 3.11), see ``docs/scenario-files.md`` and :func:`load_scenario_file`;
``examples/`` has one per paper system.
"""

from __future__ import annotations

import json
import warnings
from dataclasses import dataclass, replace
from pathlib import Path
from typing import Any, Callable

from .caches import BoundedCache
from .config import LAM, check_type, from_array_library, show_value
from .noise import GaussianMixture, check_noise
from .presets import PRESET_NAMES, PRESETS
from .systems import System, SystemError_, get_system, system_from_spec


X0_RANGE = 1.0
"""x0 ~ U[-X0_RANGE, X0_RANGE]^n and xhat_0 = E[x0] = 0 (paper, Algorithm 1)."""
KEY_DIGITS = 12
"""Significant digits of the mixture's numbers and lambda in :meth:`Scenario.key` (so the weights
0.69 and 0.6899999999999999 a slider's rebalancing leaves are one scenario)."""


def _rounded(value):
    """Nested lists of numbers with every number rounded to KEY_DIGITS significant digits."""
    if isinstance(value, list):
        return [_rounded(v) for v in value]
    return float(f"{value:.{KEY_DIGITS}g}") + 0.0  # + 0.0: -0.0 and 0.0 are one number


@dataclass(frozen=True, eq=False)
class Scenario:
    """System + noise + lambda (the price of one transmission)."""

    name: str
    system: System
    noise: GaussianMixture
    lam: float
    description: str = ""
    system_name: str = ""

    def __post_init__(self):
        object.__setattr__(self, "lam", LAM.check("lam", self.lam))
        check_type("Scenario: name", self.name, str)
        check_type("Scenario: system", self.system, System)
        check_noise("Scenario", self.noise, self.system)
        if not self.system_name:
            object.__setattr__(self, "system_name", self.system.name)
        object.__setattr__(self, "_keys", {})

    def key(self, *, lam: bool = False) -> str:
        """The scenario's identity: one canonical JSON string, equal for two scenarios exactly when they
        define the same rollouts (and, with ``lam=True``, the same price).

        It holds the system (its name and full definition, :attr:`System.spec`) and the mixture
        (weights, means, covariances); with ``lam=True`` also lambda. Numbers are rounded to
        KEY_DIGITS significant digits. The scenario's own name and description are not part of it
        (two scenario files that differ only there are one scenario). The string is the same in every
        process, so it can key caches, files and indexes. Every cache of results computed from a
        scenario is keyed by it: lambda-free rollouts by ``key()``, anything that depends on lambda by
        ``key(lam=True)``; :meth:`matches` compares ``key(lam=True)``.
        """
        if lam not in self._keys:
            noise = self.noise.to_dict()
            doc = {"system": {"name": self.system_name, "spec": self.system.spec},
                   "noise": {k: _rounded(noise[k]) for k in ("weights", "means", "covs")}}
            if lam:
                doc["lam"] = _rounded(self.lam)
            self._keys[lam] = json.dumps(doc, sort_keys=True)
        return self._keys[lam]

    def summary(self) -> str:
        """The system and the setting: ``pendulum, lambda 45, weights (0.30, 0.70)``."""
        weights = ", ".join(f"{w:.2f}" for w in self.noise.weights.tolist())
        return f"{self.system_name}, lambda {self.lam:g}, weights ({weights})"

    def with_lam(self, lam: float) -> "Scenario":
        return replace(self, lam=lam)

    def with_weights(self, weights) -> "Scenario":
        w = weights.tolist() if from_array_library(weights) else weights
        if not isinstance(w, (list, tuple)):
            raise ValueError(f"weights must be a list of {self.noise.n_modes} numbers, got {type(weights).__name__}")
        if len(w) != self.noise.n_modes:
            raise ValueError(f"weights: scenario {self.name!r} has {self.noise.n_modes} modes, got {len(w)} weights")
        return replace(self, noise=self.noise.with_weights(w))

    def to_dict(self) -> dict:
        """JSON-ready; ``system_spec`` is the full system definition (rebuilt by :meth:`from_dict`)."""
        return {"name": self.name, "system": self.system_name, "system_spec": json.loads(self.system.spec_key()),
                "lam": self.lam, "noise": self.noise.to_dict()}

    @classmethod
    def from_dict(cls, d: dict) -> "Scenario":
        """A scenario from :meth:`to_dict`'s record; records without ``system_spec`` name a built-in system.
        A nonlinear step must be trusted (:func:`calm_viz.steps.check_trusted`): a record runs no other code."""
        if not isinstance(d, dict):
            raise ValueError(f"scenario record must be an object, got {type(d).__name__}")
        for key in ("name", "system", "lam", "noise"):
            if key not in d:
                raise ValueError(f"scenario record is missing the field {key!r}")
        if not isinstance(d["system"], str):
            raise ValueError("scenario record field 'system' must be a system name")
        system = system_from_spec(d["system_spec"]) if d.get("system_spec") else get_system(d["system"])
        if not isinstance(d["noise"], dict):
            raise ValueError("scenario record field 'noise' must be an object")
        return cls(str(d["name"]), system, GaussianMixture.from_dict(d["noise"]), d["lam"], system_name=d["system"])

    def same_system(self, other: "Scenario") -> bool:
        """Same system: same name and, where both carry one, the same definition."""
        if self.system_name != other.system_name:
            return False
        a, b = self.system.spec, other.system.spec
        return not (a and b) or self.system.spec_key() == other.system.spec_key()

    def matches(self, other: "Scenario", *, lam: bool = True) -> bool:
        """The same scenario: the same :meth:`key` (with ``lam=False``: at any lambda)."""
        return self.key(lam=lam) == other.key(lam=lam)


class ScenarioCache:
    """Values computed from scenarios, keyed by the scenario's identity (:meth:`Scenario.key`, with
    lambda when ``lam``) and ``parts`` (whatever else the value depends on: seed, episodes,
    policies), in a :class:`calm_viz.caches.BoundedCache`: the least recently used are dropped beyond
    ``max_bytes`` (what the values hold) or ``max_items`` entries."""

    def __init__(self, max_bytes: int, *, max_items: int | None = None, lam: bool = False):
        self.lam = lam
        self.store = BoundedCache(max_bytes, max_items=max_items)

    def get(self, scenario: Scenario, parts: tuple, compute: Callable[[], Any]):
        """The cached value for ``(scenario, *parts)``, computed by ``compute()`` on a miss."""
        return self.store.get((scenario.key(lam=self.lam), *parts), compute)

    def peek(self, scenario: Scenario, parts: tuple):
        """The cached value for ``(scenario, *parts)``, or None (nothing computed)."""
        key = (scenario.key(lam=self.lam), *parts)
        return self.store.get(key, lambda: None) if key in self.store else None

    def put(self, scenario: Scenario, parts: tuple, value) -> None:
        self.store.put((scenario.key(lam=self.lam), *parts), value)

    def __len__(self) -> int:
        return len(self.store)

    @property
    def bytes(self) -> int:
        return self.store.bytes

    @property
    def hits(self) -> int:
        return self.store.hits

    @property
    def misses(self) -> int:
        return self.store.misses


_USER: dict[str, Scenario] = {}
"""Scenarios registered in this process (:func:`register_scenario`), listed after the presets."""


def register_scenario(scenario: Scenario) -> None:
    """Make a user scenario (e.g. from a file) available by name to :func:`get_scenario` and the
    dashboard's scenario list. A preset's name cannot be taken."""
    if scenario.name in PRESETS:
        raise ValueError(f"scenario name {scenario.name!r} is a preset; rename the scenario file's 'name'")
    _USER[scenario.name] = scenario


def scenario_names() -> tuple[str, ...]:
    """The presets, then the registered user scenarios."""
    return PRESET_NAMES + tuple(_USER)


def get_scenario(name: str, *, lam: float | None = None, weights=None, system: str | None = None) -> Scenario:
    """A named preset (or registered user scenario), optionally with lambda, weights or system (e.g.
    ``vdp-literal``, presets only) overridden."""
    if isinstance(name, str) and name in _USER:
        if system is not None and system != _USER[name].system_name:
            raise ValueError(f"scenario {name!r} defines its own system; it cannot be replaced by {system!r}")
        scenario = _USER[name] if lam is None else _USER[name].with_lam(lam)
        return scenario if weights is None else scenario.with_weights(weights)
    if not isinstance(name, str) or name not in PRESETS:
        raise ValueError(f"unknown scenario {show_value(name)}; valid: {', '.join(scenario_names())} (or a scenario file)")
    p = PRESETS[name]
    sys_name = p.system if system is None else check_type("system", system, str)
    scenario = Scenario(name, get_system(sys_name), GaussianMixture(p.weights, p.means, p.covs),
                        p.lam if lam is None else lam, p.description, system_name=sys_name)
    return scenario if weights is None else scenario.with_weights(weights)


SCENARIO_FILE_MAX_BYTES = 1 << 20
"""Scenario files larger than this are refused before parsing."""


def read_scenario_doc(path) -> dict:
    """The raw document of a scenario file (``.json``, or ``.toml`` on Python >= 3.11)."""
    p = Path(path)
    if not p.is_file():
        raise ValueError(f"scenario file {str(p)!r} does not exist or is not a regular file")
    if p.stat().st_size > SCENARIO_FILE_MAX_BYTES:
        raise ValueError(f"scenario file {str(p)!r} is larger than {SCENARIO_FILE_MAX_BYTES} bytes")
    text = p.read_text(encoding="utf-8", errors="replace")
    try:
        if p.suffix.lower() == ".toml":
            import tomllib
            doc = tomllib.loads(text)
        else:
            doc = json.loads(text)
    except (ValueError, RecursionError) as exc:
        raise ValueError(f"scenario file {str(p)!r} cannot be parsed ({str(exc).splitlines()[0][:200]})") from None
    if not isinstance(doc, dict):
        raise ValueError(f"scenario file {str(p)!r} must hold one table/object")
    return doc


NAME_MAX = 64
"""A scenario file's name, or a registered environment's, has at most this many characters."""


def check_name(field: str, name) -> str:
    """``name`` if it is 1..NAME_MAX letters, digits, '-', '_' or '.'; else ValueError naming ``field``."""
    if not isinstance(name, str) or not 1 <= len(name) <= NAME_MAX or not all(c.isalnum() or c in "-_." for c in name):
        raise ValueError(f"{field} must be 1..{NAME_MAX} letters, digits, '-', '_' or '.', got {repr(name)[:80]}")
    return name


SCENARIO_FIELDS = ("name", "lam", "description", "system", "noise", "conditioned")
"""``conditioned``: the box of the scenario's conditioned pair (read by ``calm-viz train --conditioned``)."""


def scenario_from_doc(doc: dict, source: str = "scenario") -> Scenario:
    """A scenario from a document with ``name``, ``lam``, ``system`` (a built-in name or a definition)
    and ``noise`` (``weights``, ``means``, ``covs``); errors name the field. The document vouches for
    its own step function (:mod:`calm_viz.steps`: it runs, and says so once)."""
    unknown = sorted(set(doc) - set(SCENARIO_FIELDS))
    if unknown:
        raise ValueError(f"{source}: unknown field(s) {', '.join(unknown)}; allowed: {', '.join(SCENARIO_FIELDS)}")
    for key in ("name", "lam", "system", "noise"):
        if key not in doc:
            raise ValueError(f"{source}: missing field {key!r}")
    name = check_name(f"{source}: name", doc["name"])
    try:
        with warnings.catch_warnings(record=True) as caught:
            warnings.simplefilter("always")
            if isinstance(doc["system"], str):
                system = get_system(doc["system"])
            else:
                system = system_from_spec({"name": name, **doc["system"]} if isinstance(doc["system"], dict)
                                          else doc["system"], vouched_by=source)
    except SystemError_ as exc:
        raise ValueError(f"{source}: {exc}") from None
    for w in caught:
        warnings.warn(f"{source}: {w.message}", stacklevel=2)
    if not isinstance(doc["noise"], dict):
        raise ValueError(f"{source}: noise must be a table/object with weights, means, covs")
    try:
        noise = GaussianMixture.from_dict(doc["noise"])
        return Scenario(name, system, noise, doc["lam"], str(doc.get("description", "")), system_name=system.name)
    except ValueError as exc:
        raise ValueError(f"{source}: {exc}") from None


def load_scenario_file(path) -> Scenario:
    """Read and validate a scenario file (see docs/scenario-files.md)."""
    return scenario_from_doc(read_scenario_doc(path), f"scenario file {str(path)!r}")
