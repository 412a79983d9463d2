"""calm-viz sweep: grids and sweep files, the local and Ray backends on the same 4 tiny runs, an
isolated failure, resume (after a failure, a cut line and Ctrl-C), the front of a sweep."""

import json
import os
import signal
import subprocess
import sys
import threading
import time
from dataclasses import fields
from pathlib import Path

import pytest
import sweep_tasks  # tests/ is on sys.path (pytest's rootdir conftest), and so on the spawned workers'

from calm_viz import sweep, tasks
from calm_viz.train import TrainConfig
from calm_viz.scenarios import get_scenario

SMALL = {"pretrain_iters": 2, "ppo_iters": 2, "est_iters": 2, "n_envs": 16, "est_batch": 16, "horizon": 20,
         "val_episodes": 16, "val_horizon": 80, "hidden": 8}
"""Overrides of the tiny budget that keep a run near a second."""
if "starts" in {f.name for f in fields(TrainConfig)}:
    SMALL["starts"] = "paper"  # Algorithm 1's start only (no baseline fits)
EVAL = 8
REPO = Path(__file__).resolve().parent.parent


def _four_runs():
    return sweep.expand_grid("pendulum-2mode", lam=[5.0, 45.0], weights=[[0.3, 0.7]], flip=True, seed=0,
                             budget="tiny", overrides=SMALL, eval_episodes=EVAL)


def test_grid_names_flips_and_sweep_files(tmp_path):
    runs = _four_runs()
    assert len(runs) == 4
    assert sorted((r["lam"], tuple(r["weights"])) for r in runs) == [
        (5.0, (0.3, 0.7)), (5.0, (0.7, 0.3)), (45.0, (0.3, 0.7)), (45.0, (0.7, 0.3))]
    assert all(r["config"]["pretrain_iters"] == 2 and r["config"]["budget"] == "tiny" for r in runs)
    assert all(r["scenario"]["noise"]["weights"] == r["weights"] and r["scenario"]["lam"] == r["lam"] for r in runs)
    assert len({r["name"] for r in runs}) == 4
    # the name carries a digest of the run: a changed run is a new run
    other = sweep.expand_grid("pendulum-2mode", lam=[5.0], weights=[[0.3, 0.7]], overrides={**SMALL, "hidden": 16},
                              eval_episodes=EVAL)
    assert other[0]["name"] not in {r["name"] for r in runs}

    toml = tmp_path / "study.toml"
    toml.write_text('scenario = "pendulum-2mode"\nlam = [5.0, 45.0]\nweights = [[0.3, 0.7]]\nflip = true\n'
                    f'budget = "tiny"\neval_episodes = {EVAL}\n[overrides]\n'
                    + "".join(f"{k} = {json.dumps(v)}\n" for k, v in SMALL.items()))
    from_toml = sweep.runs_from_doc(sweep.read_sweep_file(toml))
    jsn = tmp_path / "study.json"
    jsn.write_text(json.dumps({"runs": [{"scenario": "pendulum-2mode", "lam": lam, "weights": [[0.3, 0.7]],
                                         "flip": True} for lam in (5.0, 45.0)],
                               "budget": "tiny", "eval_episodes": EVAL, "overrides": SMALL}))
    from_json = sweep.runs_from_doc(sweep.read_sweep_file(jsn))
    assert sorted(r["name"] for r in from_toml) == sorted(r["name"] for r in from_json) == sorted(r["name"] for r in runs)

    scenario_file = Path(__file__).resolve().parent.parent / "examples" / "vdp-2mode.toml"
    if scenario_file.is_file():
        r = sweep.expand_grid(str(scenario_file), seed=[0, 1], eval_episodes=EVAL)
        assert len(r) == 2 and r[0]["scenario"]["system_spec"]

    for bad, msg in (({"scenario": "pendulum-2mode", "lamda": 3}, "unknown key"),
                     ({"scenario": "no-such"}, "unknown scenario"),
                     ({"scenario": "pendulum-2mode", "overrides": {"no_such_field": 1}}, "override"),
                     ({"scenario": "pendulum-2mode", "seed": -1}, "seed"),
                     ({"scenario": "pendulum-2mode", "weights": [[1, 1, 1]]}, "weights")):
        with pytest.raises(ValueError, match=msg):
            sweep.runs_from_doc(bad)
    pend = get_scenario("pendulum-2mode")  # make_run: a budget error is not labelled as an override's
    with pytest.raises(ValueError, match=r"^unknown budget 'huge'"):
        sweep.make_run(pend, budget="huge", overrides={"hidden": 8})
    with pytest.raises(ValueError, match=r"^bad config override \(TrainConfig.hidden must be an integer in 1..4096"):
        sweep.make_run(pend, overrides={"hidden": 0})


@pytest.fixture(scope="module")
def pool():
    """One local pool for the module: its spawned workers import torch once."""
    backend = tasks.LocalBackend(2)
    yield backend
    backend.shutdown(cancel=True)


@pytest.fixture(scope="module")
def local_sweep(tmp_path_factory, pool):
    """The 4 runs on the local pool, one of them failing (its checkpoint path is a non-empty folder)."""
    directory = tmp_path_factory.mktemp("sweep-local")
    runs = _four_runs()
    blocked = directory / sweep.CHECKPOINT_DIR / f"{runs[1]['name']}.safetensors"
    (blocked / "in-the-way").mkdir(parents=True)
    t0 = time.perf_counter()
    first = sweep.run_sweep(runs, directory, backend=pool, quiet=True)
    seconds = time.perf_counter() - t0
    rows_first = sweep.load_results(directory)
    import shutil
    shutil.rmtree(blocked)
    second = sweep.run_sweep(runs, directory, backend=pool, quiet=True)  # resume: only the failed run again
    return directory, runs, (first, rows_first), second, seconds


def test_local_sweep_isolates_a_failure_and_resumes(local_sweep):
    directory, runs, (first, rows), second, _ = local_sweep
    assert len(first.finished) == 3 and len(first.failed) == 1 and first.exit_code == 1
    failed = first.failed[0]
    assert failed["name"] == runs[1]["name"] and failed["error"] and "Traceback" in failed["traceback"]
    assert len(rows) == 4
    for row in rows:
        for key in ("scenario", "config", "seed", "budget", "wall_s", "finished_at"):
            assert key in row
    done = [r for r in rows if r["status"] == "finished"]
    assert len(done) == 3
    assert all((directory / r["checkpoint"]).is_file() and r["metrics"]["episodes"] == EVAL for r in done)

    assert len(second.skipped) == 3 and [r["name"] for r in second.finished] == [runs[1]["name"]]
    rows = sweep.load_results(directory)
    assert len(rows) == 4 and all(r["status"] == "finished" for r in rows)
    assert len((directory / sweep.RESULTS_FILE).read_text().splitlines()) == 5  # appended, never rewritten


def test_front_entries_load_and_reproduce_the_metrics(local_sweep):
    from calm_viz.metrics import evaluate
    from calm_viz.pretrained import load_entry

    directory = local_sweep[0]
    s = get_scenario("pendulum-2mode")  # weights (0.3, 0.7), lambda 45
    front = sweep.front_entries(directory, s)
    assert [e["lam"] for e in front] == [5.0, 45.0]
    assert all(e["weights"] == [0.3, 0.7] and Path(e["checkpoint"]).is_absolute() for e in front)
    flipped = sweep.front_entries(directory, s.with_weights([0.7, 0.3]).with_lam(1.0))
    assert [e["lam"] for e in flipped] == [5.0, 45.0] and all(e["weights"] == [0.7, 0.3] for e in flipped)
    assert sweep.front_entries(directory, get_scenario("vdp-2mode")) == []
    entry = front[1]
    pair = load_entry(entry)
    again = evaluate(s, pair.scheduler, pair.estimator, episodes=EVAL, seed=0)
    assert again["cost_mean"] == pytest.approx(entry["metrics"]["cost_mean"], rel=1e-9)


def test_cut_last_line_is_ignored(tmp_path):
    rows = [{"name": "a", "status": "finished"}, {"name": "b", "status": "failed"}, {"name": "b", "status": "finished"}]
    (tmp_path / sweep.RESULTS_FILE).write_text("".join(json.dumps(r) + "\n" for r in rows) + '{"name": "c", "sta')
    with pytest.warns(UserWarning, match=r"skipped line 4 \(cut short\)"):
        got = sweep.load_results(tmp_path)
    assert [(r["name"], r["status"]) for r in got] == [("a", "finished"), ("b", "finished")]


@pytest.mark.long  # about 16 s: Ray's cluster starts; CI runs it after the default suite
def test_ray_backend_gives_the_same_runs(local_sweep, tmp_path):
    try:
        import ray
    except ModuleNotFoundError:
        if os.environ.get("CI"):
            pytest.fail("CI is set but ray (the [ray] extra) is not installed")
        pytest.skip("ray is not installed (pip install -e '.[ray]')")
    directory, runs = local_sweep[0], local_sweep[1]
    ray.init(num_cpus=2, include_dashboard=False, log_to_driver=False, configure_logging=False)
    try:
        t0 = time.perf_counter()
        result = sweep.run_sweep(runs, tmp_path, backend="ray", jobs=2, quiet=True)
        seconds = time.perf_counter() - t0
    finally:
        ray.shutdown()
    assert len(result.finished) == 4 and not result.failed
    local = {r["name"]: r for r in sweep.load_results(directory)}
    for row in sweep.load_results(tmp_path):
        assert row["metrics"]["cost_mean"] == local[row["name"]]["metrics"]["cost_mean"]  # same seeds, same pair
    print(f"ray: 4 runs in {seconds:.1f} s (local pool: {local_sweep[4]:.1f} s incl. one failure)")


class GatedSweep:
    """``calm-viz sweep`` on :func:`sweep_tasks.gated_run` (tests/sweep_cli.py) in its own process group,
    as a terminal runs a job, started with SIGINT ignored, as a script's ``&`` starts one (so the sweep
    must install its own handler), with the gates ``held`` closed; its stderr read as it comes."""

    def __init__(self, out: Path, held: list[str], cli: bool):
        self.out, self.gates = out, out.parent / "gates"
        self.gates.mkdir()
        for name in held:
            (self.gates / f"hold-{name}").touch()
        if cli:
            args = ["--out", str(out), "--scenario", "pendulum-2mode", "--lam", *map(str, SIGNAL_LAMS),
                    "--eval-episodes", "2", "--jobs", "1", "--quiet"]
        else:  # the same runs, built here: the sweep's process loads no torch and starts at once
            (out.parent / "runs.json").write_text(json.dumps(_signal_runs()))
            args = ["--runs", str(out.parent / "runs.json"), str(out)]
        cmd = ["sh", "-c", 'trap "" INT; exec "$0" "$@"', sys.executable, str(Path(__file__).with_name("sweep_cli.py")),
               *args]
        path = os.pathsep.join(filter(None, [str(REPO), os.environ.get("PYTHONPATH")]))
        from calm_viz.checkpoint import new_pair, save_pair
        self.pair = save_pair(new_pair(get_scenario("pendulum-2mode"), hidden=4, layers=1), out.parent / "pair.safetensors")
        env = {**os.environ, "PYTHONPATH": path, sweep_tasks.GATES_ENV: str(self.gates), sweep_tasks.PAIR_ENV: str(self.pair)}
        self.proc = subprocess.Popen(cmd, start_new_session=True, stdout=subprocess.DEVNULL, stderr=subprocess.PIPE,
                                     text=True, env=env)
        self.err: list[str] = []
        self.changed = threading.Condition()
        self.reader = threading.Thread(target=self._read, daemon=True)
        self.reader.start()

    def _read(self):
        for line in self.proc.stderr:
            with self.changed:
                self.err.append(line)
                self.changed.notify_all()
        with self.changed:
            self.err.append("")  # the end
            self.changed.notify_all()

    def wait_err(self, needle: str, timeout: float = 60) -> None:
        with self.changed:
            found = self.changed.wait_for(lambda: any(needle in line for line in self.err) or self.err[-1:] == [""],
                                          timeout)
            assert found and any(needle in line for line in self.err), f"no {needle!r} in: {''.join(self.err)}"

    def wait(self, what: str, condition, timeout: float = 60) -> None:
        """Until ``condition()`` (a file the sweep writes), while the sweep runs."""
        deadline = time.monotonic() + timeout
        while not condition():
            assert self.proc.poll() is None, f"the sweep ended before {what}: {''.join(self.err)}"
            assert time.monotonic() < deadline, f"no {what} in {timeout} s: {''.join(self.err)}"
            time.sleep(0.01)

    def at(self, gate: str) -> None:
        self.wait(f"gate {gate}", (self.gates / f"at-{gate}").exists)

    def release(self, gate: str) -> None:
        (self.gates / f"hold-{gate}").unlink()

    def finish(self, timeout: float = 60) -> tuple[int, str]:
        rc = self.proc.wait(timeout=timeout)
        self.reader.join(timeout)
        return rc, "".join(self.err)

    def close(self) -> None:
        for hold in self.gates.glob("hold-*"):
            hold.unlink()
        if self.proc.poll() is None:
            os.killpg(self.proc.pid, signal.SIGKILL)
            self.proc.wait()


def test_a_local_pools_wakeup_pipe_is_not_closed_under_a_wakeup_in_flight():
    """The race behind an ignored "OSError: Bad file descriptor" traceback after Ctrl-C: the interpreter's
    exit writes to a process pool's wakeup pipe while the pool's manager thread closes it. With the
    write held for 0.3 s, a close from another thread waits for it (no error in the writing thread) and
    a wakeup after the close does nothing. The local backend's pools use it. Fails with Python 3.11's
    concurrent.futures class (mutation: ``_new_pool`` without the swap, or the lock taken in ``wakeup``
    only)."""
    backend = tasks.LocalBackend(1)
    try:
        wake = backend.pool._executor_manager_thread_wakeup
        assert isinstance(wake, tasks.LockedWakeup)
        send = wake._writer.send_bytes
        entered = threading.Event()

        def slow_send(data):
            entered.set()
            time.sleep(0.3)
            send(data)
        wake._writer.send_bytes = slow_send
        errors = []

        def writer():
            try:
                wake.wakeup()
            except OSError as exc:
                errors.append(exc)
        t = threading.Thread(target=writer)
        t.start()
        assert entered.wait(5)
        wake.close()
        t.join(5)
        assert not errors, errors
        wake.wakeup()  # closed: nothing to write to, and no error
    finally:
        backend.pool.shutdown(wait=True)


SIGNAL_LAMS = (1.0, 2.0, 3.0)
"""The gated sweep's runs, one worker: run 1, then 2, then 3."""


def _signal_runs() -> list[dict]:
    return sweep.expand_grid("pendulum-2mode", lam=list(SIGNAL_LAMS), eval_episodes=2)  # = the command line's
PHASES = {  # phase: gates held, the gate the sweep is held at when the signal comes, kept lambdas
    "building the runs": (["build"], "build", []),
    "a worker starting": (["start"], "start", []),
    "a run in flight": (["run-2"], "run-2", [1.0]),
    "recording a finished run": (["record-1", "run-2"], "record-1", [1.0]),
}


@pytest.mark.parametrize("sig", [signal.SIGINT, signal.SIGTERM], ids=lambda s: s.name)
@pytest.mark.parametrize("phase", list(PHASES))
def test_ctrl_c_keeps_finished_runs_and_resume_completes(phase, sig, tmp_path, pool, monkeypatch):
    """SIGINT to the process group (Ctrl-C in a terminal) or SIGTERM, with the sweep held in one phase:
    exit 130, no traceback (a worker that was starting included), the finished rows kept, and the next
    call runs only the rest. Where the driver itself is held (building, recording), the gate opens only
    once the signal was handled there, and what it was doing still completes (the run's row). Building
    the runs is ``calm-viz sweep``'s phase; the others run ``sweep.run_sweep`` on the same runs."""
    held, at, kept = PHASES[phase]
    out = tmp_path / "sweep"
    cli = phase == "building the runs"
    job = GatedSweep(out, held, cli)
    try:
        job.at(at)
        if phase == "a run in flight":
            job.wait("the first run's row", lambda: len(sweep.load_results(out)) == 1)
        os.killpg(job.proc.pid, sig)
        if at in ("build", "record-1"):
            job.wait_err(f"sweep: {sig.name}: stopping")
            job.release(at)
        rc, err = job.finish()
    finally:
        job.close()
    assert rc == 130, err
    assert "Traceback" not in err and ("; interrupted" in err or not cli), err
    rows = sweep.load_results(out)
    assert [r["lam"] for r in rows] == kept and all(r["status"] == "finished" for r in rows)
    assert all((out / r["checkpoint"]).read_bytes() == job.pair.read_bytes() for r in rows)  # resume verifies them
    monkeypatch.setattr(sweep, "execute_run", sweep_tasks.gated_run)
    second = sweep.run_sweep(_signal_runs(), out, backend=pool, quiet=True)
    assert sorted(second.skipped) == sorted(r["name"] for r in rows)
    assert len(second.finished) == len(SIGNAL_LAMS) - len(rows) and not second.failed
    assert sorted(r["lam"] for r in sweep.load_results(out)) == list(SIGNAL_LAMS)


def test_reproduce_adds_the_sweep_front(local_sweep, tmp_path):
    from calm_viz import reproduce

    directory = local_sweep[0]
    res = reproduce.run(["pendulum-2mode"], episodes=8, seed=0, out=tmp_path, quiet=True, sweep=directory)[0]
    front = res["fronts"]["calm_sweep"]
    assert front["value"] == [5.0, 45.0] and len(front["cost_mean"]) == 2
    assert res["rows"]["calm_sweep"]["cost_mean"] == min(front["cost_mean"])
    assert len(res["sweep"]["pairs"]) == 2
    assert "CALM sweep" in (tmp_path / "reproduce.md").read_text()
    from calm_viz.cli import main
    assert main(["reproduce", "--scenario", "pendulum-2mode", "--sweep", str(tmp_path / "nothing")]) == 2


@pytest.mark.slow
def test_train_all_is_a_sweep_and_keeps_the_index_format(tmp_path):
    """``calm-viz train --all --only NAME`` into an empty pretrained folder: the entry is build_one's,
    and an existing entry of another name is kept."""
    other = {"name": "vdp-2mode", "kind": "calm", "checkpoint": "pretrained/vdp-2mode.safetensors"}
    (tmp_path / "index.json").write_text(json.dumps([other]))
    env = {**os.environ, "CALM_VIZ_PRETRAINED": str(tmp_path)}
    name = "vdp-2mode-ppo-linear"
    code = f"from calm_viz.pretrained import rebuild_all; raise SystemExit(rebuild_all(1, [{name!r}]))"
    subprocess.run([sys.executable, "-c", code], check=True, env=env, timeout=600)
    entries = json.loads((tmp_path / "index.json").read_text())
    assert [e["name"] for e in entries] == ["vdp-2mode", name]
    entry = entries[1]
    for key in ("scenario", "kind", "lam", "weights", "system", "checkpoint", "metrics", "seed", "budget",
                "config_overrides", "status", "train_seconds", "scenario_record"):
        assert key in entry, key
    assert entry["kind"] == "ppo-linear" and entry["checkpoint"] == f"{name}.safetensors"  # in the folder
    assert (tmp_path / entry["checkpoint"]).is_file()


def test_runner_survives_a_dying_worker(tmp_path):
    """A run that kills its worker process is recorded as failed; the runs in flight with it are
    resubmitted to a new pool and finish; an exception is recorded with its message."""
    sys.path.insert(0, str(Path(__file__).resolve().parent))
    from sweep_tasks import echo_or_crash

    todo = [("crash", {"crash": True}, {})] + [(f"ok{i}", {"value": i}, {"i": i}) for i in range(4)]
    todo.append(("raises", {"raise": "boom"}, {}))
    summary = tasks.run_tasks(echo_or_crash, todo, tmp_path / "results.jsonl", jobs=2, quiet=True)
    by_name = {r["name"]: r for r in sweep.load_results(tmp_path)}
    assert by_name["crash"]["status"] == "failed" and "worker died" in by_name["crash"]["error"]
    assert by_name["raises"]["status"] == "failed" and "boom" in by_name["raises"]["error"]
    assert all(by_name[f"ok{i}"]["status"] == "finished" and by_name[f"ok{i}"]["value"] == 2 * i for i in range(4))
    assert by_name["ok3"]["i"] == 3
    assert len(summary.finished) == 4 and len(summary.failed) == 2
    assert len((tmp_path / "results.jsonl").read_text().splitlines()) == 6  # one row per task
