"""The shipped pretrained pairs: what they are, how to find and load them, how to rebuild them.

``pretrained/index.json`` lists every pair: the nine paper scenarios, lambda sweeps of
``pendulum-2mode`` and of the tracking mixture (CALM's own Pareto fronts), and, per paper scenario, the
paper's stage-one baseline (a PPO scheduler trained against the fixed linear estimator, ``kind`` =
``ppo-linear``; its estimator half is the untrained residual, i.e. exactly the linear estimator).
``calm-viz train --all`` rebuilds them all from scratch, deterministically, one process per core.
"""

from __future__ import annotations

import json
import os
import time
from dataclasses import dataclass, field
from pathlib import Path

from .scenarios import PRESET_NAMES, Scenario, get_scenario

ROOT = Path(__file__).resolve().parent.parent
PRETRAINED_DIR = Path(os.environ.get("CALM_VIZ_PRETRAINED", ROOT / "pretrained"))
"""Where the pairs live (override with the CALM_VIZ_PRETRAINED environment variable)."""
SEED = 0
"""Every pretrained pair is trained with this seed."""
EVAL_EPISODES = 200
"""Episodes (seed 0, 500 steps) behind each entry's recorded metrics."""

PENDULUM_LAMS = (0.5, 2.0, 5.0, 10.0, 20.0, 45.0, 70.0, 150.0, 300.0)
"""lambda sweep of pendulum-2mode: below ~1 silence never pays (always transmit), at 300 it rarely transmits."""
TRACKING_LAMS = (5.0, 10.0, 15.0, 30.0, 40.0, 70.0, 150.0, 300.0)
"""lambda sweep of the tracking mixture (15, 30, 40 and 70 are the paper's presets)."""


@dataclass(frozen=True)
class Spec:
    """One pretrained pair to build: a preset, optionally at another lambda, and its budget."""

    name: str
    preset: str
    lam: float | None = None
    kind: str = "calm"
    budget: str = "fast"
    overrides: dict = field(default_factory=dict)

    def scenario(self) -> Scenario:
        return get_scenario(self.preset, lam=self.lam)


def _lam_name(preset_base: str, lam: float) -> str:
    return f"{preset_base}-lam{lam:g}"


def specs() -> list[Spec]:
    out = [Spec(name, name) for name in PRESET_NAMES]
    out += [Spec(_lam_name("pendulum-2mode", lam), "pendulum-2mode", lam) for lam in PENDULUM_LAMS if lam != 45.0]
    tracking_presets = {15.0, 30.0, 40.0, 70.0}
    out += [Spec(f"tracking-4mode-lam{lam:g}", "tracking-4mode-lam15", lam) for lam in TRACKING_LAMS
            if lam not in tracking_presets]
    # the paper's stage-one baseline: PPO against the fixed linear estimator, no estimator training
    out += [Spec(f"{name}-ppo-linear", name, kind="ppo-linear", overrides={"outer_iters": 0, "pretrain_iters": 60})
            for name in PRESET_NAMES]
    return out


def index_path() -> Path:
    return PRETRAINED_DIR / "index.json"


def load_index() -> list[dict]:
    """The entries of pretrained/index.json ([] when there is none)."""
    path = index_path()
    if not path.is_file():
        return []
    with open(path) as f:
        entries = json.load(f)
    if not isinstance(entries, list):
        raise ValueError(f"{path} must hold a JSON list")
    return entries


def checkpoint_path(entry: dict) -> Path:
    p = Path(entry["checkpoint"])
    return p if p.is_absolute() else ROOT / p


def find_pretrained(scenario: Scenario, kind: str = "calm", entries: list[dict] | None = None) -> dict | None:
    """The entry trained on exactly this system, lambda and mixture, if any."""
    for entry in load_index() if entries is None else entries:
        if entry.get("kind", "calm") != kind:
            continue
        try:
            if Scenario.from_dict(entry["scenario_record"]).matches(scenario):
                return entry
        except (KeyError, ValueError):
            continue
    return None


def lambda_family(scenario: Scenario, entries: list[dict] | None = None, kind: str = "calm") -> list[dict]:
    """Entries trained on this system and mixture at any lambda, sorted by lambda."""
    out = []
    for entry in load_index() if entries is None else entries:
        if entry.get("kind", "calm") != kind:
            continue
        try:
            ref = Scenario.from_dict(entry["scenario_record"])
        except (KeyError, ValueError):
            continue
        if ref.with_lam(scenario.lam).matches(scenario):
            out.append(entry)
    return sorted(out, key=lambda e: e["lam"])


def load_entry(entry: dict):
    from .checkpoint import load_pair

    pair = load_pair(checkpoint_path(entry))
    pair.meta.setdefault("source", "pretrained")
    pair.meta["pretrained_name"] = entry["name"]
    return pair


# ------------------------------------------------------------------------------------------ rebuild
def build_one(spec: Spec) -> dict:
    """Train, evaluate and save one pair; returns its index entry (runs in a worker process)."""
    import torch

    from .train import get_budget, train_and_save

    torch.set_num_threads(1)
    scenario = spec.scenario()
    cfg = get_budget(spec.budget, **spec.overrides)
    t0 = time.perf_counter()
    result, metrics = train_and_save(scenario, cfg, PRETRAINED_DIR / f"{spec.name}.safetensors", seed=SEED,
                                     eval_episodes=EVAL_EPISODES,
                                     meta={"scenario_name": spec.preset, "kind": spec.kind, "source": "pretrained"})
    rel = Path("pretrained") / f"{spec.name}.safetensors"
    return {"name": spec.name, "scenario": spec.preset, "kind": spec.kind, "lam": scenario.lam,
            "weights": scenario.noise.weights.tolist(), "system": scenario.system_name,
            "checkpoint": rel.as_posix(), "metrics": metrics, "seed": SEED, "budget": spec.budget,
            "config_overrides": spec.overrides, "status": result.status,
            "train_seconds": round(time.perf_counter() - t0, 2), "scenario_record": scenario.to_dict()}


def rebuild_all(jobs: int = 2, only: list[str] | None = None) -> int:
    """Retrain every pretrained pair (or those named in ``only``) with ``jobs`` processes."""
    import multiprocessing as mp

    from tqdm import tqdm

    todo = specs()
    if only:
        unknown = set(only) - {s.name for s in todo}
        if unknown:
            raise SystemExit(f"unknown pretrained entries: {', '.join(sorted(unknown))}; "
                             f"valid: {', '.join(s.name for s in todo)}")
        todo = [s for s in todo if s.name in only]
    # the slow (full CALM) pairs first, so the two processes finish together
    todo.sort(key=lambda s: s.kind != "calm")
    PRETRAINED_DIR.mkdir(parents=True, exist_ok=True)
    keep = {e["name"]: e for e in load_index()} if only else {}
    t0 = time.perf_counter()
    ctx = mp.get_context("spawn")
    with ctx.Pool(processes=jobs) as pool, tqdm(total=len(todo), desc="pretrained", unit="pair") as bar:
        for entry in pool.imap_unordered(build_one, todo):
            keep[entry["name"]] = entry
            bar.set_postfix_str(f"{entry['name']} J={entry['metrics']['cost_mean']:.1f}")
            bar.update()
    order = [s.name for s in specs()]
    for name in set(keep) - set(order):  # entries that are no longer specified
        stale = PRETRAINED_DIR / f"{name}.safetensors"
        if stale.exists():
            stale.unlink()
        del keep[name]
    entries = sorted(keep.values(), key=lambda e: order.index(e["name"]))
    with open(index_path(), "w") as f:
        json.dump(entries, f, indent=1)
        f.write("\n")
    print(f"rebuilt {len(todo)} pairs in {time.perf_counter() - t0:.1f} s with {jobs} processes -> {index_path()}")
    return 0
