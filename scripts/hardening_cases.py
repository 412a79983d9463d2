"""Issue 21's findings as cases, each run in a fresh process, counted per surface.

    python scripts/hardening_cases.py                    # this checkout
    python scripts/hardening_cases.py --code OTHER_TREE  # another checkout (e.g. main before the fix)

Every case sets up its input with the code under test (a checkpoint, a scenario file, a sweep
folder), then does what the finding did (``calm-viz evaluate --scenario-file``, ``load_pair``,
``calm-viz sweep``, ``front_entries``, ``serve``) and reports what happened. It counts as

* **clean error**: refused with one line (``calm-viz ... error: ...``, a ValueError), nothing changed;
* **silent accept**: bad input taken (or a file outside the folder changed, a code path run, a worker
  left alive, a corrupt run not rebuilt);
* **traceback**: an uncaught exception, or an exit status calm-viz does not give (sys.exit(7));
* **hang**: no answer within ``--timeout`` seconds (60 by default; a blocking step module is given
  up after 30 s);

and a case of valid input (``expect accept``) counts as accepted when it works. The table lists
cases, clean errors, accepts, silent accepts, tracebacks and hangs per surface.
"""

from __future__ import annotations

import argparse
import os
import subprocess
import sys
import tempfile
import textwrap
from collections import Counter
from pathlib import Path

PRELUDE = r'''
import json, os, sys, warnings
from pathlib import Path
T = Path(sys.argv[1])
NOISE = {"weights": [1.0], "means": [[0.0]], "covs": [[[1.0]]]}
NOISE2 = {"weights": [1.0], "means": [[0.0, 0.0]], "covs": [[[1.0, 0.0], [0.0, 1.0]]]}
def verdict(kind, text=""):
    print("VERDICT", kind, str(text).splitlines()[0][:160] if str(text) else "", flush=True)
def cli(argv):
    from calm_viz.cli import main
    rc = main(argv)
    verdict("accept" if rc == 0 else "refuse" if rc == 2 else f"exit{rc}")
def scenario_file(system, lam=1.0, noise=NOISE, name="user"):
    p = T / f"{name}.json"
    p.write_text(json.dumps({"name": "user", "lam": lam, "system": system, "noise": noise}))
    return str(p)
def module(name, body):
    (T / f"{name}.py").write_text(body)
    sys.path.insert(0, str(T))
def evaluate_file(path):
    cli(["evaluate", "--scenario-file", path, "--scheduler", "always", "--estimator", "linear",
         "--episodes", "2", "--horizon", "5"])
def saved_pair():
    from calm_viz.checkpoint import new_pair, save_pair
    from calm_viz.scenarios import get_scenario
    return save_pair(new_pair(get_scenario("pendulum-2mode"), hidden=8, layers=1), T / "pair.safetensors")
def edited(path, edit, keep_checksum=True):
    from safetensors.torch import load_file, save_file
    from calm_viz.checkpoint import read_meta
    doc = read_meta(path)
    edit(doc)
    out = T / "edited.safetensors"
    save_file(load_file(str(path)), str(out), metadata={"calm_viz": json.dumps(doc)})
    return out
def load(path):
    from calm_viz.checkpoint import load_pair
    try:
        load_pair(path)
    except ValueError as exc:
        return verdict("refuse", exc)
    verdict("accept")
def sweep_dir():
    d = T / "sweep"
    (d / "checkpoints").mkdir(parents=True, exist_ok=True)
    return d
def tiny_runs(n=1):
    from calm_viz import sweep
    small = {"pretrain_iters": 1, "ppo_iters": 1, "est_iters": 1, "n_envs": 8, "est_batch": 8, "horizon": 10,
             "val_episodes": 8, "val_horizon": 40, "hidden": 4, "outer_iters": 0}
    return sweep.expand_grid("pendulum-2mode", lam=[float(v) for v in range(1, n + 1)], overrides=small, eval_episodes=2)
def finished_sweep(n=2):
    from calm_viz import sweep
    d = sweep_dir()
    sweep.run_sweep(tiny_runs(n), d, jobs=1, quiet=True)
    return d, sweep.load_results(d)
'''

FOREIGN = '{"kind": "nonlinear", "dim": 1, "function": "%s"}'
CASES: list[tuple[str, str, str, str]] = [
    # ---------------------------------------------------------------- scenario files (the CLI)
    ("scenario files", "step module raises on import", "refuse",
     'module("m1", "1/0\\n"); evaluate_file(scenario_file(' + FOREIGN % "m1:step" + '))'),
    ("scenario files", "step module has a syntax error", "refuse",
     'module("m2", "def step(x, w:\\n"); evaluate_file(scenario_file(' + FOREIGN % "m2:step" + '))'),
    ("scenario files", "step module calls sys.exit(7)", "refuse",
     'module("m3", "import sys\\nsys.exit(7)\\n"); evaluate_file(scenario_file(' + FOREIGN % "m3:step" + '))'),
    ("scenario files", "step function calls sys.exit(3)", "refuse",
     'module("m4", "def step(x, w):\\n    raise SystemExit(3)\\n"); evaluate_file(scenario_file(' + FOREIGN % "m4:step" + '))'),
    ("scenario files", "step module blocks on import", "refuse",
     'module("m5", "import threading\\nthreading.Event().wait()\\n"); evaluate_file(scenario_file(' + FOREIGN % "m5:step" + '))'),
    ("scenario files", "step function blocks", "refuse",
     'module("m6", "import threading\\ndef step(x, w):\\n    threading.Event().wait()\\n"); evaluate_file(scenario_file('
     + FOREIGN % "m6:step" + '))'),
    ("scenario files", "400-digit lam", "refuse", 'evaluate_file(scenario_file({"kind": "linear", "A": [[0.5]]}, lam=int("9" * 400)))'),
    ("scenario files", "Q indefinite", "refuse",
     'evaluate_file(scenario_file({"kind": "linear", "A": [[1.1, 0], [0, 1]], "B": [[1], [0]], "Q": [[1, 0], [0, -1]]}, noise=NOISE2))'),
    ("scenario files", "Q asymmetric", "refuse",
     'evaluate_file(scenario_file({"kind": "linear", "A": [[1.1, 0], [0, 1]], "B": [[1], [1]], "Q": [[1, 1], [0, 1]]}, noise=NOISE2))'),
    ("scenario files", "R = 0", "refuse", 'evaluate_file(scenario_file({"kind": "linear", "A": [[1.1]], "B": [[1]], "R": [[0]]}))'),
    ("scenario files", "R < 0", "refuse", 'evaluate_file(scenario_file({"kind": "linear", "A": [[1.1]], "B": [[1]], "R": [[-2]]}))'),
    ("scenario files", "boolean in A", "refuse", 'evaluate_file(scenario_file({"kind": "linear", "A": [[True]]}))'),
    ("scenario files", "boolean in B", "refuse", 'evaluate_file(scenario_file({"kind": "linear", "A": [[1.1]], "B": [[True]]}))'),
    ("scenario files", "Q positive semi-definite (valid)", "accept",
     'evaluate_file(scenario_file({"kind": "linear", "A": [[1.1, 0], [0, 0.5]], "B": [[1], [0]], "Q": [[1, 0], [0, 0]]}, noise=NOISE2))'),
    ("scenario files", "a foreign step runs and says so once (valid)", "accept",
     'module("m7", "def step(x, w):\\n    return 0.5 * x + w\\n")\n'
     'import contextlib, io\nerr = io.StringIO()\n'
     'with contextlib.redirect_stderr(err):\n    evaluate_file(scenario_file(' + FOREIGN % "m7:step" + '))\n'
     'if err.getvalue().count("runs code") != 1: verdict("silent", "no runs-code notice")'),
    # ---------------------------------------------------------------- specs
    ("specs", "always:", "refuse", 'cli(["evaluate", "--scenario", "pendulum-2mode", "--scheduler", "always:", "--estimator", "linear", "--episodes", "2"])'),
    ("specs", "linear:", "refuse", 'cli(["evaluate", "--scenario", "pendulum-2mode", "--scheduler", "always", "--estimator", "linear:", "--episodes", "2"])'),
    ("specs", "threshold:-1e-300", "refuse",
     'cli(["evaluate", "--scenario", "pendulum-2mode", "--scheduler", "threshold:-1e-300", "--estimator", "linear", "--episodes", "2"])'),
    # ---------------------------------------------------------------- checkpoints
    ("checkpoints", "edited lambda", "refuse", 'load(edited(saved_pair(), lambda d: d["scenario"].update(lam=1.0)))'),
    ("checkpoints", "edited means", "refuse", 'load(edited(saved_pair(), lambda d: d["scenario"]["noise"]["means"][0].__setitem__(0, 9.0)))'),
    ("checkpoints", "edited A", "refuse", 'load(edited(saved_pair(), lambda d: d["scenario"]["system_spec"]["A"][0].__setitem__(0, 1.1)))'),
    ("checkpoints", '"format": true', "refuse", 'load(edited(saved_pair(), lambda d: d.update(format=True)))'),
    ("checkpoints", "a 0-d tensor", "refuse",
     'import torch\nfrom safetensors.torch import load_file, save_file\nfrom calm_viz.checkpoint import read_meta, checksum\n'
     'p = saved_pair(); t = {**load_file(str(p)), "scheduler.extra": torch.tensor(1.5)}; d = read_meta(p)\n'
     'try:\n    d["checksum"] = checksum(t, d) if d["format"] >= 3 else checksum(t)\nexcept TypeError:\n    d["checksum"] = checksum(t)\n'
     'save_file(t, str(T / "z.safetensors"), metadata={"calm_viz": json.dumps(d)}); load(T / "z.safetensors")'),
    ("checkpoints", "4096 x 16 networks declared in a small file", "refuse",
     'import resource, time\nfrom safetensors.torch import load_file, save_file\nfrom calm_viz.checkpoint import read_meta, checksum\n'
     'p = saved_pair(); t = load_file(str(p)); d = read_meta(p)\n'
     'for part in ("scheduler", "estimator"): d["networks"][part].update(hidden=4096, layers=16)\n'
     'try:\n    d["checksum"] = checksum(t, d) if d["format"] >= 3 else checksum(t)\nexcept TypeError:\n    d["checksum"] = checksum(t)\n'
     'save_file(t, str(T / "h.safetensors"), metadata={"calm_viz": json.dumps(d)})\n'
     'rss0 = resource.getrusage(resource.RUSAGE_SELF).ru_maxrss; t0 = time.time(); load(T / "h.safetensors")\n'
     'grown = (resource.getrusage(resource.RUSAGE_SELF).ru_maxrss - rss0) / 1024\n'
     'if grown > 500: verdict("silent", f"allocated {grown:.0f} MB for {time.time() - t0:.0f} s before refusing")'),
    ("checkpoints", "step calm_viz.tasks:run_tasks", "refuse",
     'p = saved_pair()\ndef e(d):\n    d["scenario"]["system"] = "x"; d["scenario"]["system_spec"] = {"kind": "nonlinear", "name": "x", "dim": 2, "function": "calm_viz.tasks:run_tasks"}\n'
     'load(edited(p, e))'),
    ("checkpoints", "step builtins:print", "refuse",
     'p = saved_pair()\ndef e(d):\n    d["scenario"]["system"] = "x"; d["scenario"]["system_spec"] = {"kind": "nonlinear", "name": "x", "dim": 2, "function": "builtins:print"}\n'
     'load(edited(p, e))'),
    ("checkpoints", "a shipped format-2 pair (valid)", "accept",
     'from calm_viz.pretrained import load_index, checkpoint_path\nload(checkpoint_path(load_index()[0]))'),
    # ---------------------------------------------------------------- sweep folders
    ("sweep folders", ".lock is a symlink", "refuse",
     'from calm_viz import sweep\nd = sweep_dir(); target = T / "precious"; target.write_text("keep"); (d / ".lock").symlink_to(target)\n'
     'try:\n    sweep.run_sweep(tiny_runs(), d, jobs=1, quiet=True)\nexcept ValueError as exc:\n    verdict("refuse" if target.read_text() == "keep" else "silent", exc)\n'
     'else:\n    verdict("silent", f"ran; target now {target.read_text()!r}")'),
    ("sweep folders", "results.jsonl is a symlink", "refuse",
     'from calm_viz import sweep\nd = sweep_dir(); target = T / "elsewhere"; target.write_text(""); (d / "results.jsonl").symlink_to(target)\n'
     'try:\n    sweep.run_sweep(tiny_runs(), d, jobs=1, quiet=True)\nexcept ValueError as exc:\n    verdict("refuse" if target.read_text() == "" else "silent", exc)\n'
     'else:\n    verdict("silent", f"ran; {len(target.read_text().splitlines())} rows appended to the target")'),
    ("sweep folders", "checkpoints/ is a symlink", "refuse",
     'from calm_viz import sweep\nd = T / "sweep"; d.mkdir(); out = T / "outside"; out.mkdir(); (d / "checkpoints").symlink_to(out, target_is_directory=True)\n'
     'try:\n    sweep.run_sweep(tiny_runs(), d, jobs=1, quiet=True)\nexcept ValueError as exc:\n    verdict("refuse" if not list(out.iterdir()) else "silent", exc)\n'
     'else:\n    verdict("silent", f"wrote {len(list(out.iterdir()))} file(s) outside the folder")'),
    ("sweep folders", "a second sweep while one holds the lock", "refuse",
     'from calm_viz import sweep, tasks\nd = sweep_dir(); (d / "sweep.json").write_text("first")\nheld = tasks._lock(d)\n'
     'try:\n    sweep.run_sweep(tiny_runs(), d, jobs=1, quiet=True)\nexcept ValueError as exc:\n'
     '    verdict("refuse" if (d / "sweep.json").read_text() == "first" else "silent", "manifest overwritten before: " + str(exc))'),
    ("sweep folders", "resume after a deleted checkpoint", "refuse",
     'from calm_viz import sweep\nd, rows = finished_sweep(); (d / rows[0]["checkpoint"]).unlink()\n'
     'again = sweep.run_sweep(tiny_runs(2), d, jobs=1, quiet=True)\n'
     'verdict("refuse" if (d / rows[0]["checkpoint"]).is_file() else "silent", f"rebuilt {len(again.finished)}, skipped {len(again.skipped)}")'),
    ("sweep folders", "resume after a corrupt checkpoint", "refuse",
     'from calm_viz import sweep\nd, rows = finished_sweep(); p = d / rows[0]["checkpoint"]; b = bytearray(p.read_bytes()); b[-5] ^= 64; p.write_bytes(bytes(b))\n'
     'again = sweep.run_sweep(tiny_runs(2), d, jobs=1, quiet=True)\n'
     'verdict("refuse" if len(again.finished) == 1 else "silent", f"rebuilt {len(again.finished)}, skipped {len(again.skipped)}")'),
    ("sweep folders", "invalid UTF-8 in the table (--dry-run)", "accept",
     'd = sweep_dir(); (d / "results.jsonl").write_bytes(b\'{"name": "a", "status": "finished", "x": "\\xff"}\\n\')\n'
     'cli(["sweep", "--out", str(d), "--scenario", "pendulum-2mode", "--dry-run"])'),
    ("sweep folders", "a 100k-deep JSON line (--dry-run)", "accept",
     'd = sweep_dir(); (d / "results.jsonl").write_bytes(b"[" * 100000 + b"\\n")\n'
     'cli(["sweep", "--out", str(d), "--scenario", "pendulum-2mode", "--dry-run"])'),
    ("sweep folders", '"checkpoint": 5 (reproduce --sweep)', "accept",
     'd, rows = finished_sweep(1)\nwith open(d / "results.jsonl", "a") as f: f.write(json.dumps({**rows[0], "name": "bad", "checkpoint": 5}) + "\\n")\n'
     'cli(["reproduce", "--scenario", "pendulum-2mode", "--episodes", "2", "--out", str(T / "r"), "--sweep", str(d)])'),
    ("sweep folders", "a row naming builtins:print (reproduce --sweep)", "accept",
     'd, rows = finished_sweep(1)\nrec = {**rows[0]["scenario"], "system": "p", "system_spec": {"kind": "nonlinear", "name": "p", "dim": 2, "function": "builtins:print"}}\n'
     'with open(d / "results.jsonl", "a") as f: f.write(json.dumps({**rows[0], "name": "evil", "scenario": rec}) + "\\n")\n'
     'import builtins\ncalls = []\nreal = builtins.print\nbuiltins.print = lambda *a, **k: (calls.append(a) if a and hasattr(a[0], "shape") else None, real(*a, **k))[1]\n'
     'cli(["reproduce", "--scenario", "pendulum-2mode", "--episodes", "2", "--out", str(T / "r"), "--sweep", str(d)])\n'
     'builtins.print = real\nif calls: verdict("silent", f"print ran {len(calls)} times")'),
    ("sweep folders", "the driver SIGKILLed: its worker", "refuse",
     'import signal, subprocess, time\n'
     'code = ("import sys, time\\nfrom pathlib import Path\\nfrom calm_viz import tasks\\n"\n'
     '        "tasks.run_tasks(time.sleep, [(\'a\', 3600, {})], Path(sys.argv[1]), jobs=1, quiet=True)\\n")\n'
     'drv = subprocess.Popen([sys.executable, "-c", code, str(T / "results.jsonl")])\n'
     'def kids():\n    out = subprocess.run(["pgrep", "-P", str(drv.pid)], capture_output=True, text=True).stdout.split()\n    return [int(p) for p in out]\n'
     'deadline = time.time() + 60\nwhile time.time() < deadline and not kids(): time.sleep(0.2)\n'
     'time.sleep(5); workers = kids(); os.kill(drv.pid, signal.SIGKILL); drv.wait(); time.sleep(5)\n'
     'def alive(p):\n    try: return open(f"/proc/{p}/stat").read().rsplit(")", 1)[1].split()[0] not in "ZX"\n    except FileNotFoundError: return False\n'
     'left = [p for p in workers if alive(p)]\n[os.kill(p, signal.SIGKILL) for p in left]\n'
     'verdict("silent" if left else "refuse", f"{len(left)} of {len(workers)} children alive 5 s after the SIGKILL")'),
    # ---------------------------------------------------------------- the dashboard
    ("dashboard", "serve --host '[::1]'", "accept",
     'import threading\nfrom calm_viz.app import server as srv\n'
     'class Stub:\n    def __init__(self, server, scenario, **kw): self.server = server\n    def close(self): pass\n'
     'srv.Dashboard = Stub\nout = {}\nth = threading.Thread(target=lambda: out.update(s=srv.serve("[::1]", 0, "vdp-2mode", block=False)), daemon=True)\n'
     'th.start(); th.join(40)\nif th.is_alive():\n    print("no answer from serve"); os._exit(124)\nout["s"][0].stop(); verdict("accept")'),
]
VERDICTS = ("clean error", "accepted", "silent accept", "traceback", "hang")


def run_case(code_root: Path, case: tuple, timeout: float) -> tuple[str, str]:
    surface, name, expect, body = case
    with tempfile.TemporaryDirectory(prefix="calm-viz-case-") as tmp:
        script = Path(tmp) / "case.py"
        # the case under a main guard: a sweep's pool workers are spawned, and re-import the script
        script.write_text(PRELUDE + "\nif __name__ == '__main__':\n" + textwrap.indent(textwrap.dedent(body), "    ") + "\n")
        env = {**os.environ, "PYTHONPATH": str(code_root)}
        try:
            proc = subprocess.run([sys.executable, str(script), tmp], capture_output=True, text=True, timeout=timeout,
                                  env=env, cwd=tmp)
        except subprocess.TimeoutExpired:
            return "hang", f"no answer in {timeout:g} s"
    lines = [line for line in proc.stdout.splitlines() if line.startswith("VERDICT ")]
    last_err = (proc.stderr.strip().splitlines() or [""])[-1][:160]
    if "Traceback" in proc.stderr or proc.returncode not in (0,) or not lines:
        if proc.returncode == 124:
            return "hang", "serve did not return"
        return "traceback", last_err or f"exit status {proc.returncode}"
    kinds = [line.split()[1] for line in lines]
    detail = " ".join(lines[-1].split()[2:]) or last_err
    if "silent" in kinds:
        return "silent accept", " ".join(next(line for line in lines if " silent" in line).split()[2:])
    kind = kinds[-1]
    if kind.startswith("exit"):
        return "traceback", f"exit status {kind[4:]}"
    if expect == "refuse":
        return ("clean error", last_err if kind == "refuse" and last_err else detail) if kind == "refuse" else ("silent accept", detail)
    return ("accepted", detail) if kind == "accept" else ("clean error", last_err or detail)


def main(argv=None) -> int:
    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    p.add_argument("--code", type=Path, default=Path(__file__).resolve().parent.parent,
                   help="the checkout whose calm_viz runs the cases (default: this one)")
    p.add_argument("--timeout", type=float, default=60.0)
    p.add_argument("--only", default=None, help="only the surface whose name contains this")
    args = p.parse_args(argv)
    counts: dict[str, Counter] = {}
    for case in CASES:
        if args.only and args.only not in case[0]:
            continue
        verdict, detail = run_case(args.code.resolve(), case, args.timeout)
        counts.setdefault(case[0], Counter())[verdict] += 1
        print(f"{case[0]:15} {case[1]:48} expect {case[2]:7} -> {verdict:13} {detail}", flush=True)
    print(f"\n| surface | cases | {' | '.join(VERDICTS)} |\n|---|---|" + "---|" * len(VERDICTS))
    for surface, c in counts.items():
        print(f"| {surface} | {sum(c.values())} | " + " | ".join(str(c[v]) for v in VERDICTS) + " |")
    bad = sum(c[v] for c in counts.values() for v in ("silent accept", "traceback", "hang"))
    return 1 if bad else 0


if __name__ == "__main__":
    raise SystemExit(main())
