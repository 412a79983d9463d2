"""A sweep folder is data, not code, and stays inside itself (issue 21).

Someone may send you a sweep folder: ``serve --sweep DIR`` and ``reproduce --sweep DIR`` import no
step function a row names unless it is trusted (:mod:`calm_viz.steps`), a row that cannot be read is
named and skipped, nothing is followed through a symbolic link (lock, table, checkpoints, manifest),
the manifest is written only under the lock, resume reruns a finished row whose checkpoint is
missing or fails its checksum, and a local worker ends when its sweep is killed.
"""

from __future__ import annotations

import json
import os
import shutil
import signal
import subprocess
import sys
import time
import uuid
import warnings
from pathlib import Path

import pytest

from calm_viz import sweep, tasks
from calm_viz.cli import main
from calm_viz.scenarios import get_scenario

TESTS = Path(__file__).resolve().parent
sys.path.insert(0, str(TESTS))
from sweep_tasks import echo_or_crash  # noqa: E402
from test_sweep import EVAL, _four_runs, local_sweep, pool  # noqa: E402,F401 - the module's fixtures


def rows_file(directory: Path, rows: list) -> Path:
    directory.mkdir(parents=True, exist_ok=True)
    path = directory / sweep.RESULTS_FILE
    path.write_bytes(b"".join(r if isinstance(r, bytes) else (json.dumps(r) + "\n").encode() for r in rows))
    return path


@pytest.fixture
def finished_copy(local_sweep, tmp_path):
    """A copy of the module's finished 4-run sweep (its rows and checkpoints)."""
    directory = tmp_path / "copy"
    shutil.copytree(local_sweep[0], directory, ignore=shutil.ignore_patterns(".lock"))
    return directory, local_sweep[1]


def test_a_lock_link_is_refused_and_its_target_kept(tmp_path):
    """Issue 21: a ``.lock`` symlink truncated its target to 0 bytes. Fails if the lock is opened
    following links (mutant: ``open(directory / ".lock", "w")``)."""
    target = tmp_path / "precious.txt"
    target.write_text("keep me")
    work = tmp_path / "sweep"
    work.mkdir()
    (work / ".lock").symlink_to(target)
    with pytest.raises(ValueError, match=r"\.lock' is a symbolic link"):
        tasks.run_tasks(echo_or_crash, [("a", {"value": 1}, {})], work / sweep.RESULTS_FILE, quiet=True)
    assert target.read_text() == "keep me"


def test_a_table_link_is_refused_and_its_target_kept(tmp_path):
    """Issue 21: a ``results.jsonl`` symlink got rows appended to its target. Fails if the table is
    read or appended through a link (mutant: ``open(path, "a")`` in ``_append`` and a plain ``open``
    in ``read_rows``)."""
    target = tmp_path / "elsewhere.jsonl"
    target.write_text("")
    work = tmp_path / "sweep"
    work.mkdir()
    (work / sweep.RESULTS_FILE).symlink_to(target)
    with pytest.raises(ValueError, match=r"results.jsonl' is a symbolic link"):
        tasks.run_tasks(echo_or_crash, [("a", {"value": 1}, {})], work / sweep.RESULTS_FILE, quiet=True)
    assert target.read_text() == ""
    assert main(["sweep", "--out", str(work), "--scenario", "pendulum-2mode", "--dry-run"]) == 2


def test_a_checkpoints_link_is_refused_before_any_run(tmp_path):
    """Issue 21: a ``checkpoints/`` symlink wrote outside the folder. Fails if the sweep writes
    through it (mutant: ``_checkpoint_dir`` without its link check)."""
    outside = tmp_path / "outside"
    outside.mkdir()
    work = tmp_path / "sweep"
    work.mkdir()
    (work / sweep.CHECKPOINT_DIR).symlink_to(outside, target_is_directory=True)
    with pytest.raises(ValueError, match=r"checkpoints' is a symbolic link or not a directory"):
        sweep.run_sweep(_four_runs()[:1], work, quiet=True)
    assert list(outside.iterdir()) == [] and not (work / sweep.RESULTS_FILE).exists()


def test_the_manifest_is_written_only_under_the_lock(tmp_path):
    """Issue 21: a second sweep overwrote ``sweep.json`` before it failed on the lock. Fails if the
    manifest is written before the lock is taken (mutant: ``_prepare`` called before ``run_tasks``)."""
    work = tmp_path / "sweep"
    work.mkdir()
    (work / sweep.MANIFEST_FILE).write_text('{"runs": ["the first sweep\'s"]}\n')
    held = tasks._lock(work)
    try:
        with pytest.raises(ValueError, match="another sweep is writing to"):
            sweep.run_sweep(_four_runs()[:1], work, quiet=True)
    finally:
        held.close()
    assert json.loads((work / sweep.MANIFEST_FILE).read_text()) == {"runs": ["the first sweep's"]}


def test_resume_reruns_a_missing_or_corrupt_checkpoint(finished_copy, pool, capsys):
    """Issue 21: resume trusted its table (a deleted checkpoint was "already done"). Fails if a
    finished row counts as done without its checkpoint verified (mutant: ``verify`` not passed to
    ``run_tasks``)."""
    directory, runs = finished_copy
    rows = {r["name"]: r for r in sweep.load_results(directory)}
    deleted, corrupt = (directory / rows[runs[0]["name"]]["checkpoint"]), (directory / rows[runs[2]["name"]]["checkpoint"])
    deleted.unlink()
    data = bytearray(corrupt.read_bytes())
    data[-5] ^= 0x40
    corrupt.write_bytes(bytes(data))
    assert main(["sweep", "--out", str(directory), "--scenario", "pendulum-2mode", "--lam", "5", "45",
                 "--weights", "0.3,0.7", "--flip", "--eval-episodes", str(EVAL), "--dry-run",
                 *[a for k, v in __import__("test_sweep").SMALL.items() for a in ("--set", f"{k}={v}")]]) == 0
    listed = capsys.readouterr().out
    assert f"todo  {runs[0]['name']}" in listed and f"todo  {runs[2]['name']}" in listed and "2 done" in listed
    with pytest.warns(UserWarning) as caught:
        again = sweep.run_sweep(runs, directory, backend=pool, quiet=True)
    said = " ".join(str(w.message) for w in caught)
    assert "is missing; running it again" in said and "fails its checksum" in said
    assert sorted(r["name"] for r in again.finished) == sorted([runs[0]["name"], runs[2]["name"]])
    assert len(again.skipped) == 2 and deleted.is_file() and sweep.checkpoint_problem(directory, {
        "checkpoint": rows[runs[2]["name"]]["checkpoint"]}) is None


def test_bad_rows_are_named_and_skipped(finished_copy, tmp_path, monkeypatch, capsys):
    """Issue 21: one invalid UTF-8 byte made the folder unreadable even for ``--dry-run``, a
    100k-deep JSON line gave RecursionError, ``"checkpoint": 5`` a TypeError, and a row's step
    function was imported and run (``builtins:print``). Fails if any of these escapes, or a bad row
    is dropped without its name (mutants: ``read_rows`` decoding the file as a whole; ``_front_entry``
    without ``_checkpoint_path``)."""
    directory, runs = finished_copy
    good = sweep.load_results(directory)
    module = f"sweep_step_{uuid.uuid4().hex[:8]}"
    (tmp_path / f"{module}.py").write_text("import os\nos.environ['CALM_VIZ_SWEEP_STEP_RAN'] = '1'\n"
                                           "def step(x, w):\n    return x + w\n")
    monkeypatch.syspath_prepend(str(tmp_path))
    base = dict(good[0])

    def row(name, **changes):
        return {**base, "name": name, **changes}
    evil_scenario = {**base["scenario"], "system": "evil",
                     "system_spec": {"kind": "nonlinear", "name": "evil", "dim": 2, "function": f"{module}:step"}}
    printing = {**base["scenario"], "system": "p",
                "system_spec": {"kind": "nonlinear", "name": "p", "dim": 2, "function": "builtins:print"}}
    table = [json.dumps(r).encode() + b"\n" for r in good]
    table += [b'{"name": "bad-utf8", "status": "finished", "x": "\xff\xfe"}\n', b"[" * 100_000 + b"\n",
              (json.dumps(row("int-checkpoint", checkpoint=5)) + "\n").encode(),
              (json.dumps(row("escapes", checkpoint="../../elsewhere.safetensors")) + "\n").encode(),
              (json.dumps(row("absolute", checkpoint="/etc/passwd")) + "\n").encode(),
              (json.dumps(row("foreign-step", scenario=evil_scenario)) + "\n").encode(),
              (json.dumps(row("print-step", scenario=printing)) + "\n").encode(),
              (json.dumps(row("str-seed", seed="zero")) + "\n").encode(), b'"just a string"\n']
    (directory / sweep.RESULTS_FILE).write_bytes(b"".join(table))
    s = get_scenario("pendulum-2mode")
    monkeypatch.delenv("CALM_VIZ_SWEEP_STEP_RAN", raising=False)
    with warnings.catch_warnings(record=True) as caught:
        warnings.simplefilter("always")
        front = sweep.front_entries(directory, s)
        rows = sweep.load_results(directory)
    said = "\n".join(str(w.message) for w in caught)
    assert [e["lam"] for e in front] == [5.0, 45.0]
    assert "line 5 (not UTF-8)" in said and "line 6 (nested too deep)" in said and "line 13 (not an object" in said
    for name in ("int-checkpoint", "escapes", "absolute", "foreign-step", "print-step", "str-seed"):
        assert f"{name} (" in said, name
    assert "int-checkpoint (its checkpoint must be checkpoints/NAME.safetensors, got '5')" in said
    assert module not in sys.modules and "CALM_VIZ_SWEEP_STEP_RAN" not in os.environ
    assert {r["name"] for r in rows} >= {r["name"] for r in good}
    capsys.readouterr()
    assert main(["sweep", "--out", str(directory), "--scenario", "pendulum-2mode", "--dry-run"]) == 0
    assert main(["reproduce", "--scenario", "pendulum-2mode", "--episodes", "4", "--out", str(tmp_path / "r"),
                 "--sweep", str(directory)]) == 0
    assert "Traceback" not in capsys.readouterr().err


def alive(pid: int) -> bool:
    try:
        with open(f"/proc/{pid}/stat") as f:
            return f.read().rsplit(")", 1)[1].split()[0] not in ("Z", "X")
    except FileNotFoundError:
        return False


def test_a_local_worker_dies_with_its_killed_sweep(tmp_path):
    """Issue 21: a SIGKILLed sweep left its worker running (alive 63 s later, once 10 min). Fails if a
    worker does not watch its parent (mutant: ``_worker_init`` without the watch thread)."""
    pidfile = tmp_path / "worker.pid"
    code = ("import sys; from pathlib import Path; sys.path.insert(0, sys.argv[1]); from sweep_tasks import block; "
            "from calm_viz.tasks import run_tasks; "
            "run_tasks(block, [('a', {'pidfile': sys.argv[2]}, {})], Path(sys.argv[3]), jobs=1, quiet=True)")
    driver = subprocess.Popen([sys.executable, "-c", code, str(TESTS), str(pidfile), str(tmp_path / "results.jsonl")])
    try:
        deadline = time.monotonic() + 120
        while not pidfile.is_file():
            assert driver.poll() is None and time.monotonic() < deadline, "the worker did not start"
            time.sleep(0.05)
        worker = int(pidfile.read_text())
        assert alive(worker)
        os.kill(driver.pid, signal.SIGKILL)
        driver.wait(30)
        deadline = time.monotonic() + 30
        while alive(worker) and time.monotonic() < deadline:
            time.sleep(0.05)
        assert not alive(worker), f"worker {worker} outlived its killed sweep by 30 s"
    finally:
        driver.kill()
        if pidfile.is_file() and alive(int(pidfile.read_text())):
            os.kill(int(pidfile.read_text()), signal.SIGKILL)
