"""The shipped pretrained pairs: what they are, how to find and load them, how to rebuild them.

``pretrained/index.json`` lists every pair: the nine paper scenarios, lambda grids of
``pendulum-2mode`` and of the tracking mixture (CALM's own Pareto fronts), and, per paper scenario, the
paper's stage-one baseline (a PPO scheduler trained against the fixed linear estimator, ``kind`` =
``ppo-linear``; its estimator half is the untrained residual, i.e. exactly the linear estimator).
``calm-viz train --all`` rebuilds them all from scratch, deterministically, one process per core.

The folder is the top-level ``pretrained/`` of the source (an editable install reads it there); a wheel
carries a copy inside the package (``calm_viz/data/pretrained``, found through importlib.resources);
``CALM_VIZ_PRETRAINED`` names another folder (:func:`pretrained_dir`). An entry's ``checkpoint`` is a
file name in that folder (or an absolute path).
"""

from __future__ import annotations

import json
import math
import os
import time
from dataclasses import dataclass, field
from importlib import resources
from pathlib import Path
from typing import TYPE_CHECKING

from .caches import BoundedCache
from .config import CONDITIONED_TRAIN
from .presets import PRESET_NAMES

if TYPE_CHECKING:  # torch-free at import: ``calm-viz scenarios`` lists the shipped pairs
    from .scenarios import Scenario

ENV_VAR = "CALM_VIZ_PRETRAINED"
"""A folder of pairs (an index.json beside its checkpoints) to use instead of the shipped one."""
SHIPPED_DIR = ("data", "pretrained")
"""Where an installed wheel carries the pairs, inside the package (setup.py copies them there)."""
SOURCE_DIR = Path(__file__).resolve().parent.parent / "pretrained"
"""The top-level folder of a source checkout (an editable install reads it in place)."""


def pretrained_dir() -> Path:
    """Where the pairs live: $CALM_VIZ_PRETRAINED if set, else the copy inside the installed package,
    else the top-level ``pretrained/`` of the source checkout (read at each call)."""
    override = os.environ.get(ENV_VAR)
    if override:
        return Path(override)
    shipped = resources.files(__package__).joinpath(*SHIPPED_DIR)
    return Path(str(shipped)) if shipped.is_dir() else SOURCE_DIR


SEED = 0
"""Every pretrained pair is trained with this seed."""
EVAL_EPISODES = 200
"""Episodes (seed 0, 500 steps) behind each entry's recorded metrics."""

PENDULUM_LAMS = (0.5, 1.0, 2.0, 3.0, 5.0, 10.0, 20.0, 45.0, 70.0, 150.0, 300.0)
"""lambda grid of pendulum-2mode: at 0.5 it transmits at nearly every step, at 300 rarely."""
WEIGHT_GRID = (0.1, 0.2, 0.3, 0.4, 0.5, 0.6, 0.7, 0.8, 0.9)
"""First-mode weights of the pairs shipped for every 2-mode preset (the dashboard's Flip and weight
sliders load one at once)."""
WEIGHT_PRESETS = ("pendulum-2mode", "vdp-2mode", "boeing747-2mode")
"""The 2-mode presets with a weight grid (vdp-2mode-flipped is vdp-2mode at w1 = 0.7)."""
WEIGHT_SKIP = {"vdp-2mode": (0.1, 0.8, 0.9)}
"""Grid points left out: there the mixture's mean drives the Van der Pol state away within 500 steps in
most episodes, whatever the scheduler (always-transmit's J is not finite without clamping)."""
TRACKING_LAMS = (5.0, 10.0, 15.0, 30.0, 40.0, 70.0, 150.0, 300.0)
"""lambda grid of the tracking mixture (15, 30, 40 and 70 are the paper's presets)."""
CONDITIONED = {
    "pendulum-2mode": {"lam": (0.5, 450.0)},
    "pendulum-3mode": {"lam": (0.5, 450.0), "overrides": {"anchor_steps": 8}},
    "vdp-2mode": {"lam": (0.05, 10.0), "weight_lo": (0.15, 0.25), "weight_hi": (0.75, 0.85)},
    "boeing747-2mode": {"lam": (0.5, 450.0)},
    "tracking-4mode-lam15": {"lam": (1.0, 700.0), "overrides": {"anchor_steps": 5}},
}
"""The box of each shipped conditioned pair (one per preset system and mixture): lambda over the
dashboard slider's useful part (0.1 to 10 x the preset's, 0.5 to 450 where the slider starts at 0),
the weights over the whole simplex except where Van der Pol's state diverges whatever the scheduler
(w1 < 0.15 or > 0.75: divergent episodes within 500 steps at w1 = 0.12 and 0.8); ``overrides`` of
:class:`calm_viz.train_conditioned.ConditionedConfig` (coarser anchor lattices for more modes). The
CALM stage runs CONDITIONED_TRAIN on the ``fast`` budget."""


@dataclass(frozen=True)
class Recipe:
    """How one pretrained pair is built: a preset, optionally at another lambda or weights, and its budget."""

    name: str
    preset: str
    lam: float | None = None
    kind: str = "calm"
    budget: str = "fast"
    overrides: dict = field(default_factory=dict)
    weights: tuple | None = None

    def scenario(self) -> Scenario:
        from .scenarios import get_scenario

        return get_scenario(self.preset, lam=self.lam, weights=self.weights)


def _lam_name(preset_base: str, lam: float) -> str:
    return f"{preset_base}-lam{lam:g}"


def recipes() -> list[Recipe]:
    from .scenarios import get_scenario

    out = [Recipe(name, name) for name in PRESET_NAMES]
    out += [Recipe(_lam_name("pendulum-2mode", lam), "pendulum-2mode", lam) for lam in PENDULUM_LAMS if lam != 45.0]
    tracking_presets = {15.0, 30.0, 40.0, 70.0}
    out += [Recipe(f"tracking-4mode-lam{lam:g}", "tracking-4mode-lam15", lam) for lam in TRACKING_LAMS
            if lam not in tracking_presets]
    for preset in WEIGHT_PRESETS:
        taken = {round(float(get_scenario(n).noise.weights[0]), 6) for n in PRESET_NAMES
                 if get_scenario(n).with_lam(get_scenario(preset).lam).same_system(get_scenario(preset))
                 and get_scenario(n).noise.n_modes == 2}
        out += [Recipe(f"{preset}-w{w:g}", preset, weights=(w, round(1.0 - w, 6))) for w in WEIGHT_GRID
                if round(w, 6) not in taken and w not in WEIGHT_SKIP.get(preset, ())]
    # one conditioned pair per preset system and mixture (calm_viz.conditioned)
    out += [Recipe(conditioned_name(preset), preset, kind="conditioned", overrides=dict(box.get("overrides", {})))
            for preset, box in CONDITIONED.items()]
    # the paper's stage-one baseline: PPO against the fixed linear estimator, no estimator training
    out += [Recipe(f"{name}-ppo-linear", name, kind="ppo-linear",
                 overrides={"outer_iters": 0, "pretrain_iters": 60, "starts": "paper"}) for name in PRESET_NAMES]
    return out


def conditioned_name(preset: str) -> str:
    """``pendulum-2mode-conditioned``; the tracking presets share one (``tracking-4mode-conditioned``)."""
    return ("tracking-4mode" if preset.startswith("tracking-4mode") else preset) + "-conditioned"


def conditioned_box(preset: str):
    """The :class:`~calm_viz.conditioned.Box` of a preset's shipped conditioned pair."""
    from .conditioned import Box
    from .scenarios import get_scenario

    spec = CONDITIONED[preset]
    modes = get_scenario(preset).noise.n_modes
    return Box(spec["lam"], spec.get("weight_lo", (0.0,) * modes), spec.get("weight_hi", (1.0,) * modes))


def index_path() -> Path:
    return pretrained_dir() / "index.json"


def load_index() -> list[dict]:
    """The entries of the pairs' index.json (:func:`pretrained_dir`; [] when there is none)."""
    path = index_path()
    if not path.is_file():
        return []
    with open(path) as f:
        entries = json.load(f)
    if not isinstance(entries, list):
        raise ValueError(f"{path} must hold a JSON list")
    return entries


def write_index(entries: list[dict]) -> None:
    """Write ``entries`` as the index (:func:`index_path`)."""
    with open(index_path(), "w") as f:
        json.dump(entries, f, indent=1)
        f.write("\n")


def update_index(changed: list[dict]) -> None:
    """Replace the index's entries of the same names by ``changed`` (the index read again first, so
    only these entries change)."""
    done = {e["name"]: e for e in changed}
    write_index([done.get(e["name"], e) for e in load_index()])


def checkpoint_path(entry: dict) -> Path:
    """An entry's checkpoint: an absolute path as it is, a relative one in :func:`pretrained_dir` (an
    index written before the pairs were package data names them ``pretrained/NAME.safetensors``)."""
    p = Path(entry["checkpoint"])
    if p.is_absolute():
        return p
    if p.parts[:1] == ("pretrained",):
        p = Path(*p.parts[1:])
    return pretrained_dir() / p


def entry_named(name: str, entries: list[dict] | None = None) -> dict:
    """The entry called ``name``; ValueError naming the valid names if there is none."""
    entries = load_index() if entries is None else entries
    for entry in entries:
        if isinstance(entry, dict) and entry.get("name") == name:
            return entry
    names = [e["name"] for e in entries if isinstance(e, dict) and isinstance(e.get("name"), str)]
    raise ValueError(f"no pretrained pair {name!r} in {pretrained_dir()}; valid: {', '.join(names) or 'none'}")


_PARSED = BoundedCache(16 << 20, max_items=4096)
"""Each distinct ``scenario_record`` parsed once (building a system solves its LQR): matching runs on
every slider move."""


def entry_scenario(entry: dict) -> Scenario | None:
    """The scenario an index entry was trained on (its ``scenario_record``), None if unreadable (or
    its step function is not trusted: :mod:`calm_viz.steps`)."""
    rec = entry.get("scenario_record") if isinstance(entry, dict) else None
    if not isinstance(rec, dict):
        return None
    return _PARSED.get(json.dumps(rec, sort_keys=True), lambda: _parsed(rec))


def _parsed(rec: dict) -> Scenario | None:
    from .scenarios import Scenario

    try:
        return Scenario.from_dict(rec)
    except (KeyError, TypeError, ValueError, RecursionError):
        return None


def _of_kind(entries: list[dict] | None, kind: str) -> list[tuple[dict, Scenario]]:
    out = []
    for entry in load_index() if entries is None else entries:
        if isinstance(entry, dict) and entry.get("kind", "calm") == kind:
            ref = entry_scenario(entry)
            if ref is not None:
                out.append((entry, ref))
    return out


def find_conditioned(scenario: Scenario, entries: list[dict] | None = None) -> dict | None:
    """The conditioned entry on this system and mixture modes whose box holds the scenario's lambda and
    weights, if any."""
    from .conditioned import Box

    for entry, ref in _of_kind(entries, "conditioned"):
        if scenario_distance(scenario, ref) == math.inf:
            continue
        try:
            box = Box.from_dict(entry.get("box"))
        except (TypeError, ValueError):
            continue
        if box.contains(scenario.lam, scenario.noise.weights.tolist()):
            return entry
    return None


DEDICATED_MARGIN = 0.005
"""A dedicated pair (trained for exactly its setting) is shown there unless the conditioned pair's J is
lower by more than this share: on the same 200 episodes the two differ by a few tenths of a percent at
most settings (after the threshold calibration the conditioned pair came out 0.06% below the
pendulum-2mode pair at its own setting, and 0.35% below at lambda 3), which says nothing either way."""


def dedicated_is_better(dedicated: dict, conditioned: dict) -> bool:
    """At a dedicated entry's own setting, whether it is shown rather than the conditioned entry there:
    unless the conditioned pair's J_500 at that setting (``metrics.at_dedicated[name]``, the same 200
    episodes) is below the dedicated pair's recorded J_500 (``metrics.cost_mean``) by more than
    :data:`DEDICATED_MARGIN`. Where either is not recorded, the dedicated pair is taken."""
    own = (dedicated.get("metrics") or {}).get("cost_mean")
    cond = ((conditioned.get("metrics") or {}).get("at_dedicated") or {}).get(dedicated.get("name"))
    if not all(isinstance(v, (int, float)) and math.isfinite(v) for v in (own, cond)):
        return True
    return cond >= own * (1 - DEDICATED_MARGIN)


def dedicated_in(box, scenario: Scenario, entries: list[dict] | None = None) -> list[tuple[dict, Scenario]]:
    """(entry, its scenario) of the dedicated CALM pairs on this system and mixture modes whose setting
    lies inside ``box`` (a :class:`~calm_viz.conditioned.Box`)."""
    return [(entry, ref) for entry, ref in _of_kind(entries, "calm")
            if scenario_distance(scenario, ref) < math.inf and box.contains(ref.lam, ref.noise.weights.tolist())]


def find_pretrained(scenario: Scenario, kind: str = "calm", entries: list[dict] | None = None) -> dict | None:
    """The entry trained on exactly this scenario (the same :meth:`Scenario.key` with lambda), if any."""
    for entry, ref in _of_kind(entries, kind):
        if ref.matches(scenario):
            return entry
    return None


LAMBDA_DISTANCE_WEIGHT = 0.25
"""In :func:`scenario_distance`, a factor e in (1 + lambda) counts as much as 0.25 of weight moved."""


def scenario_distance(a: Scenario, b: Scenario) -> float:
    """How far a pair trained on ``b`` is from ``a``: the weight moved (L1 over modes) plus
    LAMBDA_DISTANCE_WEIGHT x the log-ratio of (1 + lambda); inf unless the system, the number of modes
    and the mode shapes (means, covariances) agree."""
    na, nb = a.noise, b.noise
    if not a.same_system(b) or na.n_modes != nb.n_modes or na.dim != nb.dim:
        return math.inf
    if (na.means - nb.means).abs().max() > 1e-6 or (na.covs - nb.covs).abs().max() > 1e-6:
        return math.inf
    moved = float((na.weights - nb.weights).abs().sum())
    return moved + LAMBDA_DISTANCE_WEIGHT * abs(math.log1p(a.lam) - math.log1p(b.lam))


def nearest_pretrained(scenario: Scenario, entries: list[dict] | None = None, kind: str = "calm") -> dict | None:
    """The entry nearest to ``scenario`` (:func:`scenario_distance`: same system and modes, nearest
    mixture weights and lambda); an exact match if there is one; None if no entry is comparable.
    The caller labels it: it was trained for other settings unless :func:`find_pretrained` agrees."""
    best, best_d = None, math.inf
    for entry, ref in _of_kind(entries, kind):
        d = scenario_distance(scenario, ref)
        if d < best_d:
            best, best_d = entry, d
    return best


def lambda_family(scenario: Scenario, entries: list[dict] | None = None, kind: str = "calm") -> list[dict]:
    """Entries trained on this system and mixture at any lambda, sorted by lambda."""
    out = [(ref.lam, entry) for entry, ref in _of_kind(entries, kind) if ref.matches(scenario, lam=False)]
    return [entry for _, entry in sorted(out, key=lambda le: le[0])]


def load_conditioned_entry(entry: dict):
    """A conditioned entry's networks (:class:`calm_viz.conditioned.ConditionedPair`), unbound."""
    from .checkpoint import load_conditioned

    pair = load_conditioned(checkpoint_path(entry))
    pair.meta["source"] = "pretrained"
    pair.meta["pretrained_name"] = entry["name"]
    return pair


def load_entry(entry: dict):
    from .checkpoint import load_pair

    pair = load_pair(checkpoint_path(entry))
    pair.meta.setdefault("source", "pretrained")
    pair.meta["pretrained_name"] = entry["name"]
    return pair


# ------------------------------------------------------------------------------------------ rebuild
def build_one(recipe: Recipe, directory: Path | None = None) -> dict:
    """Train, evaluate and save one pair into ``directory`` (default :func:`pretrained_dir`); returns its
    index entry (runs in a worker process), whose checkpoint is relative to that folder."""
    import torch

    from .train import get_budget, train_and_save

    torch.set_num_threads(1)
    if recipe.kind == "conditioned":
        return build_conditioned(recipe, directory)
    scenario = recipe.scenario()
    cfg = get_budget(recipe.budget, **recipe.overrides)
    t0 = time.perf_counter()
    out = Path(directory or pretrained_dir()) / f"{recipe.name}.safetensors"
    result, metrics = train_and_save(scenario, cfg, out, seed=SEED,
                                     eval_episodes=EVAL_EPISODES,
                                     meta={"scenario_name": recipe.preset, "kind": recipe.kind, "source": "pretrained"})
    return {"name": recipe.name, "scenario": recipe.preset, "kind": recipe.kind, "lam": scenario.lam,
            "weights": scenario.noise.weights.tolist(), "system": scenario.system_name,
            "checkpoint": out.name, "metrics": metrics, "seed": SEED, "budget": recipe.budget,
            "config_overrides": recipe.overrides, "status": result.status,
            "train_seconds": round(time.perf_counter() - t0, 2), "scenario_record": scenario.to_dict()}


def build_conditioned(recipe: Recipe, directory: Path | None = None) -> dict:
    """Train, check and save one conditioned pair; its entry records the box, the validation ratio
    and its J at every dedicated pair's setting inside the box (the dashboard uses the better one)."""
    from .conditioned import save_conditioned
    from .train import get_budget
    from .config import ConditionedConfig
    from .train_conditioned import ConditionedTrainer

    scenario, box = recipe.scenario(), conditioned_box(recipe.preset)
    t0 = time.perf_counter()
    teachers = teachers_of(box, scenario)
    result = ConditionedTrainer(scenario, box, ConditionedConfig(**recipe.overrides),
                                get_budget(recipe.budget, **CONDITIONED_TRAIN), seed=SEED, teachers=teachers).run()
    result.pair.meta.update({"scenario_name": recipe.preset, "kind": "conditioned", "source": "pretrained",
                             "at_dedicated": at_dedicated(result.pair, teachers),
                             "build_seconds": round(time.perf_counter() - t0, 2)})
    save_conditioned(result.pair, Path(directory or pretrained_dir()) / f"{recipe.name}.safetensors")
    return conditioned_entry(recipe, result.pair.meta)


def at_dedicated(pair, dedicated: list[tuple[str, object]]) -> dict[str, float]:
    """A conditioned pair's J at each (name, dedicated pair)'s setting, on the dedicated pair's own
    evaluation episodes (EVAL_EPISODES, seed 0): the dashboard shows the better one there."""
    from .metrics import evaluate

    out = {}
    for name, ded in dedicated:
        ref = ded.scenario
        bound = pair.at(ref.lam, ref.noise.weights.tolist())
        out[name] = evaluate(ref, bound.scheduler, bound.estimator, episodes=EVAL_EPISODES, seed=0)["cost_mean"]
    return out


def teachers_of(box, scenario) -> list[tuple[str, object]]:
    """(name, pair) of every shipped dedicated pair inside ``box`` (a conditioned run's teachers)."""
    return [(entry["name"], load_entry(entry)) for entry, _ in dedicated_in(box, scenario)]


def conditioned_entry(recipe: Recipe, meta: dict) -> dict:
    """The index entry of a conditioned pair, from its recipe and its checkpoint's metadata."""
    scenario = recipe.scenario()
    return {"name": recipe.name, "scenario": recipe.preset, "kind": "conditioned", "lam": scenario.lam,
            "weights": scenario.noise.weights.tolist(), "system": scenario.system_name,
            "checkpoint": f"{recipe.name}.safetensors", "box": meta["box"],
            "metrics": {"validation_ratio": meta["validation_ratio"], "validation_score": meta["validation_score"],
                        "at_dedicated": meta["at_dedicated"]},
            "seed": meta["seed"], "budget": recipe.budget, "config_overrides": recipe.overrides,
            "status": meta["status"], "train_seconds": meta.get("build_seconds", round(meta["train_seconds"], 2)),
            "scenario_record": scenario.to_dict()}


def headline(entry: dict) -> str:
    """An entry's result in a few characters (progress bars)."""
    metrics = entry.get("metrics", {})
    if entry.get("kind") == "conditioned":
        return f"J/offset+threshold={metrics.get('validation_ratio', float('nan')):.4f}"
    return f"J={metrics.get('cost_mean', float('nan')):.1f}"


def _build_entry(recipe: Recipe) -> dict:
    """:func:`build_one` as a task of :func:`calm_viz.tasks.run_tasks`: its index entry under ``entry``."""
    return {"entry": build_one(recipe)}


def rebuild_all(jobs: int = 2, only: list[str] | None = None) -> int:
    """Retrain every pretrained pair (or those named in ``only``) with ``jobs`` processes.

    Tasks (:func:`calm_viz.tasks.run_tasks`, local process pool) of :func:`build_one` over
    :func:`recipes`: a failed pair is reported and keeps its old entry, the others are still rebuilt;
    Ctrl-C keeps the pairs finished so far. The index is written in :func:`recipes` order either way."""
    import tempfile

    from .tasks import run_tasks

    todo = recipes()
    if only:
        unknown = set(only) - {s.name for s in todo}
        if unknown:
            raise ValueError(f"unknown pretrained entries: {', '.join(sorted(unknown))}; "
                             f"valid: {', '.join(s.name for s in todo)}")
        todo = [s for s in todo if s.name in only]
    # the slow (conditioned, then full CALM) pairs first, so the two processes finish together
    todo.sort(key=lambda s: {"conditioned": 0, "calm": 1}.get(s.kind, 2))
    folder = pretrained_dir()
    folder.mkdir(parents=True, exist_ok=True)
    old = {e["name"]: e for e in load_index()}
    keep = dict(old) if only else {}
    t0 = time.perf_counter()
    with tempfile.TemporaryDirectory(prefix="calm-viz-rebuild-") as tmp:
        summary = run_tasks(_build_entry, [(s.name, s, {}) for s in todo], Path(tmp) / "results.jsonl", jobs=jobs,
                            desc="pretrained", unit="pair",
                            postfix=lambda row: f"{row['name']} {headline(row['entry'])}")
    for row in summary.finished:
        keep[row["name"]] = row["entry"]
    incomplete = summary.failed or summary.interrupted
    if incomplete:  # unbuilt pairs keep their old entries
        for name in {s.name for s in todo} - {row["name"] for row in summary.finished}:
            if name in old:
                keep[name] = old[name]
    order = [s.name for s in recipes()]
    for name in set(keep) - set(order):  # entries that are no longer specified
        stale = folder / f"{name}.safetensors"
        if stale.exists():
            stale.unlink()
        del keep[name]
    write_index(sorted(keep.values(), key=lambda e: order.index(e["name"])))
    for row in summary.failed:
        print(f"failed: {row['name']}: {row.get('error')}")
    print(f"rebuilt {len(summary.finished)} of {len(todo)} pairs in {time.perf_counter() - t0:.1f} s with {jobs} "
          f"processes -> {index_path()}" + ("; interrupted" if summary.interrupted else ""))
    return summary.exit_code
