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

* **Resumable**: a run whose name already has a finished row is skipped; the name ends in a digest of
  everything that defines the run, so a changed run is a new run. Failed runs are retried.
* **Isolated failures**: an exception in a run is recorded (status ``failed``, error, traceback); the
  other runs go on. Exit status 1 if any run failed.
* **Ctrl-C** (or SIGTERM) stops the workers and keeps every finished row (rows are appended and fsynced one by one;
  a half-written last line from a killed process is ignored by :func:`load_results`).
* **Backends**: ``local`` (default; a process pool, spawn context, no extra dependency) and ``ray``
  (extra ``[ray]``; ``--address`` joins a cluster, default a local instance). Both go through
  :func:`run_tasks`, the same submit loop; ``calm-viz train --all`` (pretrained.rebuild_all) uses it too.

For the dashboard and ``calm-viz reproduce --sweep DIR``: :func:`load_results` and
:func:`front_entries` (the finished runs on one system and mixture at any lambda, as index-like entries
with absolute checkpoint paths; ``pretrained.load_entry`` loads them).

This module imports neither torch nor the extras at import time.
"""

from __future__ import annotations

import concurrent.futures as cf
import hashlib
import itertools
import json
import os
import socket
import sys
import time
import traceback
from dataclasses import dataclass, field
from datetime import datetime, timezone
from pathlib import Path
from typing import Any, Callable

RESULTS_FILE = "results.jsonl"
"""The results table inside a sweep directory (JSON lines)."""
CHECKPOINT_DIR = "checkpoints"
"""Where each run's pair is saved, as NAME.safetensors."""
MANIFEST_FILE = "sweep.json"
"""The study's runs as last submitted."""
BACKENDS = ("local", "ray")
DOC_KEYS = ("scenario", "lam", "weights", "flip", "seed", "budget", "overrides", "system", "eval_episodes", "runs")
"""Keys of a sweep file (and of each entry of its ``runs`` list, except ``runs``)."""
DEFAULT_EVAL_EPISODES = 200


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

    from .config import NONNEG_INT, Bound, get_budget

    overrides = dict(overrides or {})
    get_budget(budget)  # an unknown budget is reported as itself, not as an override
    try:
        cfg = get_budget(budget, **overrides)
    except ValueError as exc:  # the field's error, named
        raise ValueError(f"bad config override ({exc})") from None
    NONNEG_INT.check("seed", seed)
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
    from .train import get_budget, train_and_save

    torch.set_num_threads(1)
    run = payload["run"]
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
        path = directory / record["checkpoint"]
        tmp = path.with_name(f".{path.name}.{os.getpid()}.tmp")
        try:
            tmp.write_bytes(data)
            os.replace(tmp, path)
        finally:
            if tmp.exists():
                tmp.unlink()
    return record


# ------------------------------------------------------------------------------------------- runner
def _call(fn: Callable[[Any], dict], payload) -> dict:
    """Run one task in a worker; an exception becomes a ``failed`` result (never raised)."""
    t0 = time.perf_counter()
    try:
        out = fn(payload)
        status, extra = "finished", dict(out or {})
    except Exception as exc:  # noqa: BLE001 - a failed run is recorded, the others go on
        status = "failed"
        extra = {"error": f"{type(exc).__name__}: {exc}", "traceback": traceback.format_exc(limit=20)}
    return {"status": status, **extra, "wall_s": round(time.perf_counter() - t0, 3),
            "finished_at": datetime.now(timezone.utc).isoformat(timespec="seconds"),
            "worker": f"{socket.gethostname()}:{os.getpid()}"}


def _ignore_sigint() -> None:
    import signal

    signal.signal(signal.SIGINT, signal.SIG_IGN)  # the parent handles Ctrl-C and ends the workers


class LocalBackend:
    """A process pool (spawn context: a clean interpreter per worker, no inherited torch state)."""

    name = "local"

    def __init__(self, jobs: int):
        self.jobs = jobs
        self.pool = self._new_pool()
        self.started: set = set()  # futures seen running: the suspects when a worker dies

    def _new_pool(self):
        import multiprocessing as mp

        return cf.ProcessPoolExecutor(max_workers=self.jobs, mp_context=mp.get_context("spawn"),
                                      initializer=_ignore_sigint)

    def submit(self, fn, payload):
        try:
            return self.pool.submit(_call, fn, payload)
        except cf.process.BrokenProcessPool:  # a worker died earlier: start a new pool
            self.pool.shutdown(wait=False, cancel_futures=True)
            self.pool = self._new_pool()
            return self.pool.submit(_call, fn, payload)

    def wait(self, handles, timeout: float):
        done, _ = cf.wait(handles, timeout=timeout, return_when=cf.FIRST_COMPLETED)
        self.started.update(h for h in handles if h.running())
        return done

    def result(self, handle) -> dict:
        suspect = handle in self.started
        self.started.discard(handle)
        try:
            return handle.result()
        except cf.process.BrokenProcessPool as exc:  # a worker process died (killed, out of memory, crashed)
            return {"status": "failed", "error": f"worker died: {exc}", "worker_died": "suspect" if suspect else "queued"}
        except Exception as exc:  # noqa: BLE001
            return {"status": "failed", "error": f"{type(exc).__name__}: {exc}"}

    def shutdown(self, cancel: bool = False) -> None:
        if cancel:
            procs = list(getattr(self.pool, "_processes", {}).values())
            self.pool.shutdown(wait=False, cancel_futures=True)
            for p in procs:
                if p.is_alive():
                    p.terminate()
            for p in procs:
                p.join(timeout=5)
        else:
            self.pool.shutdown(wait=True)


class RayBackend:
    """Ray tasks (one CPU each): a local instance with ``jobs`` CPUs, or the cluster at ``address``."""

    name = "ray"

    def __init__(self, jobs: int, address: str | None = None):
        try:
            import ray
        except ModuleNotFoundError:
            raise ValueError("the ray backend needs the [ray] extra: pip install 'calm_viz[ray]'") from None
        self.ray = ray
        self.started = False
        if not ray.is_initialized():
            kw = {"num_cpus": jobs} if address is None else {"address": address}
            ray.init(include_dashboard=False, log_to_driver=False, configure_logging=False, **kw)
            self.started = True
        self.remote = ray.remote(num_cpus=1, max_retries=0)(_call)

    def submit(self, fn, payload):
        return self.remote.remote(fn, payload)

    def wait(self, handles, timeout: float):
        done, _ = self.ray.wait(list(handles), num_returns=1, timeout=timeout)
        return done

    def result(self, handle) -> dict:
        try:
            return self.ray.get(handle)
        except Exception as exc:  # noqa: BLE001 - the worker died or the task was lost
            return {"status": "failed", "error": f"ray task failed: {type(exc).__name__}: {exc}"}

    def shutdown(self, cancel: bool = False, handles=()) -> None:
        if cancel:
            for h in handles:
                self.ray.cancel(h, force=True)
        if self.started:
            self.ray.shutdown()


def make_backend(backend: str, jobs: int, address: str | None = None):
    if backend == "local":
        if address is not None:
            raise ValueError("--address is for the ray backend")
        return LocalBackend(jobs)
    if backend == "ray":
        return RayBackend(jobs, address)
    raise ValueError(f"unknown backend {backend!r}; valid: {', '.join(BACKENDS)}")


@dataclass
class Summary:
    """What a call of :func:`run_tasks` did."""

    finished: list = field(default_factory=list)
    failed: list = field(default_factory=list)
    skipped: list = field(default_factory=list)
    """Names of the tasks already finished in the results table."""
    interrupted: bool = False
    seconds: float = 0.0

    @property
    def exit_code(self) -> int:
        return 130 if self.interrupted else (1 if self.failed else 0)


def _append(path: Path, row: dict) -> None:
    with open(path, "a", encoding="utf-8") as f:
        f.write(json.dumps(row, default=str) + "\n")
        f.flush()
        os.fsync(f.fileno())


def _lock(directory: Path):
    import fcntl

    f = open(directory / ".lock", "w")
    try:
        fcntl.flock(f, fcntl.LOCK_EX | fcntl.LOCK_NB)
    except OSError:
        f.close()
        raise ValueError(f"another sweep is writing to {str(directory)!r}") from None
    return f


class _TermAsInterrupt:
    """While active (in the main thread), SIGTERM is handled like Ctrl-C: the workers are ended and
    every finished row is kept, instead of the workers outliving a killed sweep."""

    def __enter__(self):
        import signal
        import threading

        self.previous = None
        if threading.current_thread() is threading.main_thread():
            self.previous = signal.signal(signal.SIGTERM, self._raise)
        return self

    @staticmethod
    def _raise(signum, frame):
        raise KeyboardInterrupt

    def __exit__(self, *exc):
        import signal

        if self.previous is not None:
            signal.signal(signal.SIGTERM, self.previous)
        return False


class _TaskLoop:
    """The submit loop of one :func:`run_tasks` call: the handles in flight, the retries of runs whose
    worker died, and what each finished handle becomes (a row appended to ``results``, a summary entry,
    a progress-bar update)."""

    def __init__(self, fn: Callable[[Any], dict], pool, todo: list[tuple[str, Any, dict]], results: Path,
                 summary: Summary, bar, *, desc: str, postfix: Callable[[dict], str] | None,
                 on_result: Callable[[dict], dict] | None):
        self.fn, self.pool, self.todo, self.results, self.summary, self.bar = fn, pool, todo, results, summary, bar
        self.desc, self.postfix, self.on_result = desc, postfix, on_result
        self.handles: dict = {}
        """Each submitted handle: (name, row)."""
        self.payloads = {name: payload for name, payload, _ in todo}
        self.tries = dict.fromkeys(self.payloads, 1)
        self.alone: list = []
        """Runs that were running when a worker died: retried one at a time."""
        self.solo: set = set()
        """Runs submitted alone: a worker that dies now is theirs."""

    def _submit(self, name: str, row: dict) -> None:
        self.handles[self.pool.submit(self.fn, self.payloads[name])] = (name, row)

    def run(self) -> None:
        for name, _, row in self.todo:  # one submit path for every backend
            self._submit(name, row)
        while self.handles or self.alone:
            if self.alone and not self.handles:
                name, row = self.alone.pop(0)
                self.solo.add(name)
                self._submit(name, row)
            for h in self.pool.wait(list(self.handles), timeout=0.5):
                self.finish(h)

    def finish(self, handle) -> None:
        """One handle has ended: retry its run if its worker died (see :func:`run_tasks`), else record it."""
        name, row = self.handles.pop(handle)
        out = self.pool.result(handle)
        if self._retried(name, row, out.pop("worker_died", None)):
            return
        record = self._record(name, row, out)
        _append(self.results, record)
        (self.summary.finished if record["status"] == "finished" else self.summary.failed).append(record)
        if record["status"] == "failed":
            self.bar.write(f"{self.desc}: {name} failed: {record.get('error')}")
        elif self.postfix is not None:
            self.bar.set_postfix_str(self.postfix(record), refresh=False)
        self.bar.update()

    def _retried(self, name: str, row: dict, died: str | None) -> bool:
        """A run whose worker died ("suspect": it was running; "queued": it was not) is tried again,
        three times in all: a queued one at once (its second try), a suspect one (or a third try) alone.
        A run that was alone when its worker died is not retried."""
        if not died or name in self.solo or self.tries[name] >= 3:
            return False
        self.tries[name] += 1
        if died == "suspect" or self.tries[name] > 2:
            self.alone.append((name, row))
        else:
            self._submit(name, row)
        return True

    def _record(self, name: str, row: dict, out: dict) -> dict:
        record = {"name": name, "status": out.pop("status"), **row, **out}
        if self.on_result is not None and record["status"] == "finished":
            try:
                record = self.on_result(record)
            except Exception as exc:  # noqa: BLE001 - e.g. the checkpoint cannot be written
                record.pop("checkpoint_bytes", None)
                record.update(status="failed", error=f"{type(exc).__name__}: {exc}",
                              traceback=traceback.format_exc(limit=20))
        return record

    def interrupt(self) -> None:
        """Ctrl-C (or SIGTERM): end the workers; every finished row is already in ``results``."""
        self.summary.interrupted = True
        if isinstance(self.pool, RayBackend):
            self.pool.shutdown(cancel=True, handles=list(self.handles))
        else:
            self.pool.shutdown(cancel=True)
        done = self.summary.finished
        self.bar.write(f"{self.desc}: interrupted; {len(done)} finished now "
                       f"({len(done) + len(self.summary.skipped)} in all) kept in {self.results}")


def _todo(tasks: list[tuple[str, Any, dict]], results: Path, summary: Summary) -> list[tuple[str, Any, dict]]:
    """The tasks not finished in ``results`` yet; the others are listed in ``summary.skipped``."""
    done_names = {r["name"] for r in _read_rows(results) if r.get("status") == "finished"}
    todo = []
    for name, payload, row in tasks:
        if name in done_names:
            summary.skipped.append(name)
        else:
            todo.append((name, payload, row))
    return todo


def run_tasks(fn: Callable[[Any], dict], tasks: list[tuple[str, Any, dict]], results: Path, *,
              backend: "str | LocalBackend | RayBackend" = "local", jobs: int = 2, address: str | None = None, desc: str = "sweep",
              unit: str = "run", quiet: bool = False, postfix: Callable[[dict], str] | None = None,
              on_result: Callable[[dict], dict] | None = None) -> Summary:
    """Run ``fn(payload)`` for each task ``(name, payload, row)`` not already finished in ``results``
    (a JSON-lines table), on ``backend`` (a name, with ``jobs`` workers, or a backend object the caller
    keeps and shuts down: its workers stay warm across calls); append ``{name, status, **row, **fn's
    dict, wall_s, finished_at, worker}`` as each one ends. Ctrl-C ends the workers and returns with
    ``interrupted`` set (so does SIGTERM). ``fn`` must be importable (a module-level function).
    ``on_result(record) -> record`` runs in the driver on each finished record before it is written;
    an exception there turns the record into a failure.

    A worker process that dies (killed, out of memory) breaks the local pool and every run on it: the
    runs that had not started are resubmitted to a new pool, the ones that were running are retried
    one at a time, alone, so the run that kills its worker is recorded as failed and no other."""
    from tqdm import tqdm

    results = Path(results)
    results.parent.mkdir(parents=True, exist_ok=True)
    lock = _lock(results.parent)
    t0 = time.perf_counter()
    summary = Summary()
    try:
        todo = _todo(tasks, results, summary)
        if not todo:
            return summary
        own = isinstance(backend, str)
        pool = make_backend(backend, jobs, address) if own else backend
        bar = tqdm(total=len(todo), desc=desc, unit=unit, disable=quiet, dynamic_ncols=True)
        loop = _TaskLoop(fn, pool, todo, results, summary, bar, desc=desc, postfix=postfix, on_result=on_result)
        term = _TermAsInterrupt().__enter__()
        try:
            loop.run()
            if own:
                pool.shutdown()
        except KeyboardInterrupt:
            loop.interrupt()
        finally:
            term.__exit__()
            bar.close()
    finally:
        summary.seconds = time.perf_counter() - t0
        lock.close()
    return summary


# ---------------------------------------------------------------------------------------- sweeps
def run_sweep(runs: list[dict], directory, *, backend="local", jobs: int = 2, address: str | None = None,
              quiet: bool = False) -> Summary:
    """Run a study (runs from :func:`expand_grid` / :func:`runs_from_doc`) into ``directory``; see
    :func:`run_tasks` for ``backend``."""
    directory = Path(directory).resolve()
    (directory / CHECKPOINT_DIR).mkdir(parents=True, exist_ok=True)
    names = [r["name"] for r in runs]
    if len(set(names)) != len(names):
        raise ValueError("runs must have distinct names")
    tmp = directory / (MANIFEST_FILE + ".tmp")
    tmp.write_text(json.dumps({"runs": runs}, indent=1) + "\n")
    os.replace(tmp, directory / MANIFEST_FILE)
    tasks = [(r["name"], {"run": r}, {k: v for k, v in r.items() if k != "name"}) for r in runs]

    def postfix(row):
        return f"{row['name'][:40]} J={row['metrics']['cost_mean']:.1f}"

    return run_tasks(execute_run, tasks, directory / RESULTS_FILE, backend=backend, jobs=jobs, address=address,
                     desc="sweep", quiet=quiet, postfix=postfix, on_result=lambda rec: _write_checkpoint(directory, rec))


def _read_rows(path: Path) -> list[dict]:
    rows = []
    if not path.is_file():
        return rows
    with open(path, encoding="utf-8") as f:
        for line in f:
            line = line.strip()
            if not line:
                continue
            try:
                row = json.loads(line)
            except ValueError:
                continue  # a line cut short by a killed writer
            if isinstance(row, dict) and isinstance(row.get("name"), str):
                rows.append(row)
    return rows


def load_results(directory) -> list[dict]:
    """The results table of a sweep directory: one row per run (the latest, so a failed run that
    was retried shows its retry), in the order the runs first finished. [] when there is none."""
    latest: dict[str, dict] = {}
    for row in _read_rows(Path(directory) / RESULTS_FILE):
        latest[row["name"]] = row
    return list(latest.values())


def front_entries(directory, scenario) -> list[dict]:
    """Finished runs of a sweep trained on ``scenario``'s system and mixture, at any lambda, sorted by
    (lambda, seed): index-like entries (name, kind, lam, weights, system, seed, budget, metrics,
    scenario_record, and ``checkpoint``, an absolute path) that ``pretrained.load_entry`` loads."""
    from .pretrained import entry_scenario  # parses each distinct scenario record once

    directory = Path(directory).resolve()
    out = []
    for row in load_results(directory):
        if row.get("status") != "finished" or "checkpoint" not in row:
            continue
        ref = entry_scenario({"scenario_record": row.get("scenario")})
        if ref is None or not ref.matches(scenario, lam=False):
            continue
        path = directory / row["checkpoint"]
        if not path.is_file():
            continue
        out.append({"name": row["name"], "kind": "calm", "source": "sweep", "lam": ref.lam,
                    "weights": row.get("weights"), "system": ref.system_name, "seed": row.get("seed"),
                    "budget": row.get("budget"), "metrics": row.get("metrics"), "scenario_record": row["scenario"],
                    "checkpoint": str(path), "wall_s": row.get("wall_s")})
    return sorted(out, key=lambda e: (e["lam"], e["seed"] if e["seed"] is not None else -1))


# ------------------------------------------------------------------------------------------------ CLI
def _weights_arg(text: str) -> list[float]:
    import argparse

    try:
        w = [float(v) for v in text.split(",")]
    except ValueError:
        raise argparse.ArgumentTypeError(f"weights must be comma-separated numbers, e.g. 0.3,0.7; got {text!r}") from None
    if any(not v >= 0 for v in w) or not any(v > 0 for v in w):
        raise argparse.ArgumentTypeError(f"weights must be >= 0 with a positive sum, got {text!r}")
    return w


def _override_arg(text: str) -> tuple[str, Any]:
    import argparse

    key, sep, value = text.partition("=")
    if not sep or not key:
        raise argparse.ArgumentTypeError(f"--set takes KEY=VALUE (a TrainConfig field), got {text!r}")
    try:
        parsed = json.loads(value)
    except ValueError:
        parsed = value
    return key.replace("-", "_"), parsed


def register_cli(sub) -> None:
    from .cli import _nonneg_float, _nonneg_int, _positive_int

    p = sub.add_parser("sweep", help="train a study (lambda x weights x seeds x budgets) into one directory",
                       description=__doc__.split("\n\n")[0])
    p.add_argument("file", nargs="?", metavar="SWEEP_FILE", help="a sweep file (.json or .toml); flags override its keys")
    p.add_argument("--out", required=True, metavar="DIR", help="the sweep directory (created; resumed if it exists)")
    p.add_argument("--scenario", nargs="+", metavar="NAME|FILE", help="presets or scenario files")
    p.add_argument("--lam", nargs="+", type=_nonneg_float("--lam"), metavar="LAM", help="lambdas (default: each scenario's)")
    p.add_argument("--weights", nargs="+", type=_weights_arg, metavar="W1,W2,..",
                   help="mixture weight vectors, e.g. 0.3,0.7 0.5,0.5 (default: each scenario's)")
    p.add_argument("--flip", action="store_true", help="also run each weight vector reversed")
    p.add_argument("--seed", nargs="+", type=_nonneg_int("--seed"), metavar="S", help="training seeds (default 0)")
    p.add_argument("--budget", nargs="+", metavar="NAME", help="budgets: tiny, fast, paper (default tiny)")
    p.add_argument("--system", default=None, help="system override for presets (e.g. vdp-literal)")
    p.add_argument("--set", dest="overrides", action="append", type=_override_arg, default=[], metavar="KEY=VALUE",
                   help="a TrainConfig override, e.g. --set outer_iters=0 (repeatable)")
    p.add_argument("--eval-episodes", type=_positive_int("--eval-episodes"), default=None,
                   help=f"episodes (seed 0) behind each run's metrics (default {DEFAULT_EVAL_EPISODES})")
    p.add_argument("--backend", choices=BACKENDS, default="local", help="local process pool (default) or ray")
    p.add_argument("--address", default=None, help="with --backend ray: the cluster to join (default: a local instance)")
    p.add_argument("--jobs", type=_positive_int("--jobs"), default=2, help="workers (local) / CPUs of a local ray instance")
    p.add_argument("--dry-run", action="store_true", help="list the runs (and which are done) and exit")
    p.add_argument("--quiet", action="store_true", help="no progress bar")
    p.set_defaults(func=_cmd)


def _cmd(args) -> int:
    from .cli import CliError

    try:
        doc = read_sweep_file(args.file) if args.file else {}
        for key, value in (("scenario", args.scenario), ("lam", args.lam), ("weights", args.weights),
                           ("seed", args.seed), ("budget", args.budget), ("system", args.system),
                           ("eval_episodes", args.eval_episodes)):
            if value is not None:
                doc[key] = value
        if args.flip:
            doc["flip"] = True
        if args.overrides:
            doc["overrides"] = {**doc.get("overrides", {}), **dict(args.overrides)}
        if "scenario" not in doc and not doc.get("runs"):
            raise ValueError("give --scenario NAME|FILE or a sweep file")
        runs = runs_from_doc(doc, f"sweep file {args.file!r}" if args.file else "sweep")
        if args.dry_run:
            done = {r["name"] for r in load_results(args.out) if r.get("status") == "finished"}
            for r in runs:
                print(f"{'done ' if r['name'] in done else 'todo '} {r['name']}")
            print(f"{len(runs)} runs, {sum(r['name'] in done for r in runs)} done")
            return 0
        summary = run_sweep(runs, args.out, backend=args.backend, jobs=args.jobs, address=args.address,
                            quiet=args.quiet)
    except ValueError as exc:
        raise CliError(str(exc)) from None
    print(f"sweep {args.out}: {len(summary.finished)} finished, {len(summary.failed)} failed, "
          f"{len(summary.skipped)} already done, in {summary.seconds:.1f} s ({args.backend})"
          + ("; interrupted" if summary.interrupted else ""), file=sys.stderr)
    return summary.exit_code


def main(argv=None) -> int:
    """``python -m calm_viz.sweep ...``: the same as ``calm-viz sweep ...``."""
    import argparse

    from .cli import CliError

    parser = argparse.ArgumentParser(prog="calm-viz")
    register_cli(parser.add_subparsers(dest="command", required=True))
    args = parser.parse_args(["sweep", *(sys.argv[1:] if argv is None else argv)])
    try:
        return args.func(args)
    except CliError as exc:
        print(f"calm-viz sweep: error: {exc}", file=sys.stderr)
        return 2


if __name__ == "__main__":
    sys.exit(main())
