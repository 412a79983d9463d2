"""``calm-viz sweep``: a study over lambda, mixture weights (and their flips), seeds and budgets.

A study is a list of runs (each: a full scenario record, a budget and config overrides, a seed, the
evaluation episodes), from a grid on the command line or a sweep file (JSON or TOML, the same keys;
see :func:`runs_from_doc`). Every run trains a CALM pair with :func:`calm_viz.train.train_and_save`.

Output: one directory ::

    DIR/results.jsonl          one JSON object per finished (or failed) run, appended as runs finish:
                               name, status, scenario (full record), budget, overrides, config, seed,
                               metrics (J_500 on eval_episodes episodes, seed 0), train_status,
                               validation_J, checkpoint, wall_s, finished_at, worker (or error, traceback)
    DIR/checkpoints/NAME.safetensors
    DIR/sweep.json             the study's runs as last submitted

* **Resumable**: a run whose name already has a finished row, and whose checkpoint is there and passes
  its checksum, is skipped (a missing or corrupt one is named and run again); the name ends in a
  digest of everything that defines the run, so a changed run is a new run. Failed runs are retried.
* **Only its own folder**: the lock, the table, ``checkpoints/`` and the manifest are never followed
  through a symbolic link (one is refused, with its name); the manifest is written once the lock is
  held. A row that cannot be read (not UTF-8, not JSON, nested too deep, a checkpoint that is not
  ``checkpoints/NAME.safetensors``) is named and skipped. A local worker ends itself once the sweep
  that started it is gone (even SIGKILLed).
* **Isolated failures**: an exception in a run is recorded (status ``failed``, error, traceback); the
  other runs go on. Exit status 1 if any run failed.
* **Ctrl-C** or SIGTERM, in any phase (the runs being built, the workers starting, runs in flight, a run
  being recorded), stops the sweep the same way: exit status 130, every finished row kept (rows are
  appended and fsynced one by one; a half-written last line from a killed process is named and skipped
  by :func:`load_results`), and the next call runs the rest.
* **Backends**: ``local`` (default; a process pool, spawn context, no extra dependency) and ``ray``
  (extra ``[ray]``; ``--address`` joins a cluster, default a local instance), both through
  :func:`calm_viz.tasks.run_tasks`, the same submit loop ``calm-viz train --all`` uses.

For the dashboard and ``calm-viz reproduce --sweep DIR``: :func:`load_results` and
:func:`front_entries` (the finished runs on one system and mixture at any lambda, as index-like entries
with absolute checkpoint paths; ``pretrained.load_entry`` loads them).

This module imports neither torch nor the extras at import time.
"""

from __future__ import annotations

import hashlib
import itertools
import json
import os
import tempfile
import warnings
from pathlib import Path

from .config import SEED, Bound
from .tasks import BACKENDS, Summary, read_rows, run_tasks

RESULTS_FILE = "results.jsonl"
"""The results table inside a sweep directory (JSON lines)."""
CHECKPOINT_DIR = "checkpoints"
"""Where each run's pair is saved, as NAME.safetensors."""
MANIFEST_FILE = "sweep.json"
"""The study's runs as last submitted."""
DOC_KEYS = ("scenario", "lam", "weights", "flip", "seed", "budget", "overrides", "system", "eval_episodes", "runs")
"""Keys of a sweep file (and of each entry of its ``runs`` list, except ``runs``)."""
DEFAULT_EVAL_EPISODES = 200
NAMED_ROWS = 10
"""A warning about skipped rows names at most this many."""


# ---------------------------------------------------------------------------------------------- runs
def _digest(obj) -> str:
    return hashlib.sha1(json.dumps(obj, sort_keys=True).encode()).hexdigest()[:8]


def _load_scenario(ref: str, system: str | None = None):
    """A preset name or a scenario file (.toml / .json)."""
    from .scenarios import PRESET_NAMES, get_scenario, load_scenario_file

    if ref in PRESET_NAMES:
        return get_scenario(ref, system=system)
    if ref.lower().endswith((".toml", ".json")):
        if system is not None:
            raise ValueError("system overrides apply to presets only (a scenario file defines its system)")
        return load_scenario_file(ref)
    raise ValueError(f"unknown scenario {ref!r}: give a preset ({', '.join(PRESET_NAMES)}) or a .toml/.json file")


def make_run(scenario, *, budget: str = "tiny", overrides: dict | None = None, seed: int = 0,
             eval_episodes: int = DEFAULT_EVAL_EPISODES, source: str | None = None) -> dict:
    """One run as a JSON-ready dict (validated here, before anything is submitted)."""
    from dataclasses import asdict

    from .config import get_budget

    overrides = dict(overrides or {})
    get_budget(budget)  # an unknown budget is reported as itself, not as an override
    try:
        cfg = get_budget(budget, **overrides)
    except ValueError as exc:  # the field's error, named
        raise ValueError(f"bad config override ({exc})") from None
    SEED.check("seed", seed)
    Bound(int, 2).check("eval_episodes", eval_episodes)
    record = scenario.to_dict()
    body = {"scenario": record, "budget": budget, "overrides": overrides, "seed": seed, "eval_episodes": eval_episodes}
    weights = "_".join(f"{w:.4g}" for w in scenario.noise.weights.tolist())
    name = f"{scenario.name}-lam{scenario.lam:g}-w{weights}-seed{seed}-{budget}-{_digest(body)}"
    return {"name": name, "source": source or scenario.name, **body, "config": asdict(cfg),
            "lam": scenario.lam, "weights": scenario.noise.weights.tolist(), "system": scenario.system_name}


def _listify(v):
    return v if isinstance(v, list) else [v]


def _weight_lists(weights, flip: bool, scenario) -> list[list[float]]:
    base = [list(scenario.noise.weights.tolist())] if weights in (None, []) else [list(map(float, w)) for w in weights]
    out = []
    for w in base + ([w[::-1] for w in base] if flip else []):
        if w not in out:
            out.append(w)
    return out


def expand_grid(scenario, *, lam=None, weights=None, flip: bool = False, seed=0, budget="tiny",
                overrides: dict | None = None, system: str | None = None,
                eval_episodes: int = DEFAULT_EVAL_EPISODES) -> list[dict]:
    """The product scenario x lambda x weights (plus their reversals with ``flip``) x seed x budget.

    ``scenario``: preset names or scenario files; ``lam``/``weights`` None keep each scenario's own."""
    runs: list[dict] = []
    for ref in _listify(scenario):
        base = _load_scenario(str(ref), system)
        lams = [base.lam] if lam in (None, []) else [float(v) for v in _listify(lam)]
        wl = _weight_lists(None if weights is None else _as_weight_vectors(weights), flip, base)
        for lam_v, w, s, b in itertools.product(lams, wl, _listify(seed), _listify(budget)):
            sc = base.with_weights(w).with_lam(lam_v)
            run = make_run(sc, budget=str(b), overrides=overrides, seed=s, eval_episodes=eval_episodes, source=str(ref))
            if run["name"] not in {r["name"] for r in runs}:
                runs.append(run)
    return runs


def _as_weight_vectors(weights) -> list[list[float]]:
    if weights and not isinstance(weights[0], (list, tuple)):
        return [list(weights)]  # one vector given flat
    return [list(w) for w in weights]


def runs_from_doc(doc: dict, source: str = "sweep file") -> list[dict]:
    """Runs from a sweep document: grid keys ``scenario`` (name/file or list), ``lam``, ``weights`` (a
    list of weight vectors), ``flip``, ``seed``, ``budget``, ``overrides`` (TrainConfig fields),
    ``system``, ``eval_episodes``; and/or ``runs``: a list of tables with the same keys, each a grid
    of its own (the top-level keys are their defaults)."""
    if not isinstance(doc, dict):
        raise ValueError(f"{source}: must hold one table/object")
    unknown = sorted(set(doc) - set(DOC_KEYS))
    if unknown:
        raise ValueError(f"{source}: unknown key(s) {', '.join(unknown)}; allowed: {', '.join(DOC_KEYS)}")
    defaults = {k: v for k, v in doc.items() if k != "runs"}
    tables = doc.get("runs")
    if tables is None:
        tables = [{}]
    if not isinstance(tables, list) or not all(isinstance(t, dict) for t in tables):
        raise ValueError(f"{source}: 'runs' must be a list of tables")
    runs: list[dict] = []
    for i, table in enumerate(tables):
        bad = sorted(set(table) - set(DOC_KEYS) - {"runs"}) + (["runs"] if "runs" in table else [])
        if bad:
            raise ValueError(f"{source}: runs[{i}]: unknown key(s) {', '.join(bad)}")
        spec = {**defaults, **table}
        if "scenario" not in spec:
            raise ValueError(f"{source}: no scenario given" + (f" for runs[{i}]" if doc.get("runs") else ""))
        if "overrides" in spec and not isinstance(spec["overrides"], dict):
            raise ValueError(f"{source}: 'overrides' must be a table of TrainConfig fields")
        try:
            grid = expand_grid(spec["scenario"], lam=spec.get("lam"), weights=spec.get("weights"),
                               flip=bool(spec.get("flip", False)), seed=spec.get("seed", 0),
                               budget=spec.get("budget", "tiny"), overrides=spec.get("overrides"),
                               system=spec.get("system"), eval_episodes=spec.get("eval_episodes", DEFAULT_EVAL_EPISODES))
        except (TypeError, ValueError) as exc:
            raise ValueError(f"{source}: {exc}") from None
        runs += [r for r in grid if r["name"] not in {x["name"] for x in runs}]
    return runs


def read_sweep_file(path) -> dict:
    p = Path(path)
    if not p.is_file():
        raise ValueError(f"sweep file {str(p)!r} does not exist")
    text = p.read_text(encoding="utf-8")
    try:
        if p.suffix.lower() == ".toml":
            try:
                import tomllib
            except ModuleNotFoundError:  # Python 3.10
                raise ValueError("TOML sweep files need Python >= 3.11; use JSON (the same keys)") from None
            return tomllib.loads(text)
        return json.loads(text)
    except ValueError as exc:
        raise ValueError(f"sweep file {str(p)!r} cannot be parsed ({exc})") from None


def execute_run(payload: dict) -> dict:
    """Train, evaluate and save one run (in a worker). ``payload``: ``{"run": ...}``. The checkpoint is
    saved in the worker's scratch space and returned as bytes (``checkpoint_bytes``): the driver writes
    it into the sweep directory, so a Ray cluster needs no shared filesystem."""
    import tempfile

    import torch

    from .scenarios import Scenario
    from .steps import trust_step
    from .train import get_budget, train_and_save

    torch.set_num_threads(1)
    run = payload["run"]
    step = (run["scenario"].get("system_spec") or {}).get("function")
    if step is not None:  # the driver built this run from the scenario (file) it was given
        trust_step(step)
    scenario = Scenario.from_dict(run["scenario"])
    cfg = get_budget(run["budget"], **run["overrides"])
    rel = Path(CHECKPOINT_DIR) / f"{run['name']}.safetensors"
    with tempfile.TemporaryDirectory(prefix="calm-viz-run-") as tmp:
        out = Path(tmp) / rel.name
        result, metrics = train_and_save(scenario, cfg, out, seed=run["seed"], eval_episodes=run["eval_episodes"],
                                         meta={"kind": "calm", "source": "sweep", "sweep_run": run["name"]})
        data = out.read_bytes()
    meta = result.pair.meta
    return {"metrics": metrics, "train_status": result.status, "train_message": result.message,
            "validation_J": meta.get("validation_J"), "train_seconds": meta.get("train_seconds"),
            "checkpoint": rel.as_posix(), "checkpoint_bytes": data}


def _write_checkpoint(directory: Path, record: dict) -> dict:
    """Driver side of :func:`execute_run`: write the returned checkpoint atomically, drop the bytes."""
    data = record.pop("checkpoint_bytes", None)
    if data is not None:
        path = _checkpoint_path(directory, record.get("checkpoint"))
        _atomic_write(path, data)
    return record


def _atomic_write(path: Path, data: bytes) -> None:
    """``data`` into ``path`` through a new temporary file beside it (never through a link: the
    temporary is created exclusively, and the rename replaces a link rather than its target)."""
    fd, tmp = tempfile.mkstemp(dir=path.parent, prefix=f".{path.name}.", suffix=".tmp")
    try:
        with os.fdopen(fd, "wb") as f:
            f.write(data)
            f.flush()
            os.fsync(f.fileno())
        os.replace(tmp, path)
    finally:
        if os.path.lexists(tmp):
            os.unlink(tmp)


def _checkpoint_dir(directory: Path, create: bool = False) -> Path:
    """``DIR/checkpoints`` (created with ``create``); ValueError if it is a symbolic link or not a
    directory."""
    path = directory / CHECKPOINT_DIR
    if path.is_symlink() or (os.path.lexists(path) and not path.is_dir()):
        raise ValueError(f"{str(path)!r} is a symbolic link or not a directory; a sweep writes only inside its folder")
    if create:
        path.mkdir(exist_ok=True)
    return path


def _checkpoint_path(directory: Path, rel) -> Path:
    """The checkpoint a row names: ``checkpoints/NAME.safetensors`` inside the directory, never a link
    (ValueError naming what is wrong)."""
    rel = os.fspath(rel) if isinstance(rel, os.PathLike) else rel
    if not isinstance(rel, str) or Path(rel).parent != Path(CHECKPOINT_DIR) or not rel.endswith(".safetensors") \
            or Path(rel).name.startswith("."):
        raise ValueError(f"its checkpoint must be {CHECKPOINT_DIR}/NAME.safetensors, got {str(rel)[:80]!r}")
    folder = _checkpoint_dir(directory)
    path = folder / Path(rel).name
    if path.is_symlink():
        raise ValueError(f"its checkpoint {str(path)!r} is a symbolic link")
    return path


def checkpoint_problem(directory, row: dict) -> str | None:
    """What is wrong with a finished row's checkpoint (missing, a link, corrupt: its checksum is
    verified), or None."""
    from .checkpoint_file import read_meta, read_tensors

    try:
        path = _checkpoint_path(Path(directory), row.get("checkpoint"))
        if not path.is_file():
            return f"its checkpoint {str(path)!r} is missing"
        read_tensors(path, read_meta(path))
    except ValueError as exc:  # CheckpointError too
        return str(exc)
    return None


def _prepare(directory: Path, runs: list[dict]) -> None:
    """Under the directory's lock: the checkpoints folder, then the manifest (atomically)."""
    _checkpoint_dir(directory, create=True)
    manifest = directory / MANIFEST_FILE
    if os.path.lexists(manifest) and not manifest.is_file() or manifest.is_symlink():
        raise ValueError(f"{str(manifest)!r} is a symbolic link or not a file; a sweep writes only inside its folder")
    _atomic_write(manifest, (json.dumps({"runs": runs}, indent=1) + "\n").encode())


# ---------------------------------------------------------------------------------------- sweeps
def run_sweep(runs: list[dict], directory, *, backend="local", jobs: int = 2, address: str | None = None,
              quiet: bool = False) -> Summary:
    """Run a study (runs from :func:`expand_grid` / :func:`runs_from_doc`) into ``directory``; see
    :func:`calm_viz.tasks.run_tasks` for ``backend``."""
    directory = Path(directory).resolve()
    names = [r["name"] for r in runs]
    if len(set(names)) != len(names):
        raise ValueError("runs must have distinct names")
    directory.mkdir(parents=True, exist_ok=True)
    tasks = [(r["name"], {"run": r}, {k: v for k, v in r.items() if k != "name"}) for r in runs]

    def postfix(row):
        return f"{row['name'][:40]} J={row['metrics']['cost_mean']:.1f}"

    return run_tasks(execute_run, tasks, directory / RESULTS_FILE, backend=backend, jobs=jobs, address=address,
                     desc="sweep", quiet=quiet, postfix=postfix, on_result=lambda rec: _write_checkpoint(directory, rec),
                     under_lock=lambda: _prepare(directory, runs), verify=lambda row: checkpoint_problem(directory, row))


def load_results(directory) -> list[dict]:
    """The results table of a sweep directory: one row per run (the latest, so a failed run that
    was retried shows its retry), in the order the runs first finished. [] when there is none."""
    latest: dict[str, dict] = {}
    for row in read_rows(Path(directory) / RESULTS_FILE):
        latest[row["name"]] = row
    return list(latest.values())


def front_entries(directory, scenario) -> list[dict]:
    """Finished runs of a sweep trained on ``scenario``'s system and mixture, at any lambda, sorted by
    (lambda, seed): index-like entries (name, kind, lam, weights, system, seed, budget, metrics,
    scenario_record, and ``checkpoint``, an absolute path) that ``pretrained.load_entry`` loads. A
    row that cannot be one (its scenario record invalid or naming an untrusted step function, its
    checkpoint missing, a link or outside ``checkpoints/``, fields of the wrong type) is skipped and
    named in one warning."""
    directory = Path(directory).resolve()
    out, bad = [], []
    for row in load_results(directory):
        if row.get("status") != "finished":
            continue
        try:
            entry = _front_entry(directory, row)
        except ValueError as exc:
            bad.append(f"{row['name'][:80]} ({exc})")
            continue
        if entry["ref"].matches(scenario, lam=False):
            out.append(entry)
    if bad:
        warnings.warn(f"sweep {str(directory)!r}: skipped the row(s) " + "; ".join(bad[:NAMED_ROWS])
                      + (f" and {len(bad) - NAMED_ROWS} more" if len(bad) > NAMED_ROWS else ""), stacklevel=2)
    for entry in out:
        del entry["ref"]
    return sorted(out, key=lambda e: (e["lam"], e["seed"] if e["seed"] is not None else -1))


def _front_entry(directory: Path, row: dict) -> dict:
    """A finished row as an index-like entry (with ``ref``, its scenario); ValueError naming what is wrong."""
    from .pretrained import entry_scenario  # parses each distinct scenario record once

    ref = entry_scenario({"scenario_record": row.get("scenario")})
    if ref is None:
        raise ValueError("its scenario record is invalid or names an untrusted step function")
    seed, metrics, weights = row.get("seed"), row.get("metrics"), row.get("weights")
    if not (seed is None or (isinstance(seed, int) and not isinstance(seed, bool))) \
            or not isinstance(metrics, (dict, type(None))) or not isinstance(weights, (list, type(None))):
        raise ValueError("its seed, metrics or weights have the wrong type")
    path = _checkpoint_path(directory, row.get("checkpoint"))
    if not path.is_file():
        raise ValueError(f"its checkpoint {str(path)!r} is missing")
    return {"name": row["name"], "kind": "calm", "source": "sweep", "lam": ref.lam, "weights": weights,
            "system": ref.system_name, "seed": seed, "budget": row.get("budget"), "metrics": metrics,
            "scenario_record": row["scenario"], "checkpoint": str(path), "wall_s": row.get("wall_s"), "ref": ref}
