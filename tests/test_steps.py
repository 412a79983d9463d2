"""The one loader of step functions (calm_viz.steps) and what a scenario file may hold (issue 21).

A scenario file vouches for its own step: it runs, and says so once. Its module failing to import,
blocking or calling sys.exit is one error line and exit status 2, never a traceback, a hang or
another exit status. Every other source (checkpoints, sweep rows, the pretrained index) names only
the registered step functions.
"""

from __future__ import annotations

import json
import re
import sys
import threading
import types
import uuid
import warnings

import pytest

import calm_viz.steps as steps
from calm_viz.cli import main
from calm_viz.scenarios import load_scenario_file

NOISE_1D = {"weights": [1.0], "means": [[0.0]], "covs": [[[1.0]]]}


def scenario_file(tmp_path, system: dict, lam=1.0, noise=NOISE_1D):
    path = tmp_path / f"s-{uuid.uuid4().hex[:8]}.json"
    path.write_text(json.dumps({"name": "user", "lam": lam, "system": system, "noise": noise}))
    return path


def step_module(tmp_path, monkeypatch, body: str) -> str:
    """A module named uniquely (no import of an earlier test's copy), importable from ``tmp_path``."""
    name = f"user_step_{uuid.uuid4().hex[:10]}"
    (tmp_path / f"{name}.py").write_text(body)
    monkeypatch.syspath_prepend(str(tmp_path))
    return name


def evaluate_file(path, capsys) -> tuple[int, str]:
    rc = main(["evaluate", "--scenario-file", str(path), "--scheduler", "always", "--estimator", "linear",
               "--episodes", "2", "--horizon", "5"])
    return rc, capsys.readouterr().err


@pytest.fixture
def gate(monkeypatch):
    """A module ``calm_viz_test_gate`` whose ``wait()`` blocks until the test ends (then the thread the
    loader left behind finishes)."""
    event = threading.Event()
    monkeypatch.setitem(sys.modules, "calm_viz_test_gate", types.SimpleNamespace(wait=event.wait))
    monkeypatch.setattr(steps, "STEP_LOAD_TIMEOUT_S", 0.5)
    yield event
    event.set()


@pytest.mark.parametrize("body, message", [
    ("1/0\n", "failed while importing its module: ZeroDivisionError: division by zero"),
    ("def step(x, w:\n", "failed while importing its module: SyntaxError"),
    ("raise ImportError('no such thing')\n", r"cannot be imported \(no such thing\)"),
    ("import sys\nsys.exit(7)\n", r"called sys.exit\(7\) while importing its module"),
    ("def step(x, w):\n    raise SystemExit(3)\n", r"called sys.exit\(3\) while making its first call"),
    ("def step(x, w):\n    return x[:, :0]\n", r"must return a \(N, 1\) tensor, got \(3, 0\)"),
    ("import calm_viz_test_gate\ncalm_viz_test_gate.wait()\n", "did not finish importing its module within 0.5 s"),
    ("import calm_viz_test_gate\ndef step(x, w):\n    calm_viz_test_gate.wait()\n",
     "did not finish making its first call within 0.5 s"),
], ids=["raises", "syntax", "import-error", "exit-on-import", "exit-on-call", "bad-shape", "blocks-on-import",
        "blocks-on-call"])
def test_a_scenario_files_step_module_fails_in_one_line(tmp_path, monkeypatch, capsys, gate, body, message):
    """Issue 21: modules that fail to import showed tracebacks, one that blocks hung calm-viz, and
    sys.exit(7) in it exited calm-viz with 7. Fails if the loader lets any of these through (mutants:
    :func:`calm_viz.steps.load_step` importing in the calling thread, or catching only ImportError)."""
    name = step_module(tmp_path, monkeypatch, body)
    path = scenario_file(tmp_path, {"kind": "nonlinear", "dim": 1, "function": f"{name}:step"})
    rc, err = evaluate_file(path, capsys)
    lines = [line for line in err.splitlines() if line.strip()]
    assert rc == 2 and lines[-1].startswith(f"calm-viz evaluate: error: scenario file {str(path)!r}: system.function")
    assert len([line for line in lines if "error" in line]) == 1 and "Traceback" not in err
    assert re.search(message, lines[-1]), lines[-1]


def test_a_scenario_file_that_runs_code_says_so_once(tmp_path, monkeypatch, capsys):
    """Issue 21: loading a scenario file that runs code says so, once per step function; a shipped
    step runs silently. Fails if the notice is dropped or repeated (mutant: the ``_ANNOUNCED`` check)."""
    name = step_module(tmp_path, monkeypatch, "def step(x, w):\n    return 0.5 * x + w\n")
    path = scenario_file(tmp_path, {"kind": "nonlinear", "dim": 1, "function": f"{name}:step"})
    with warnings.catch_warnings(record=True) as caught:
        warnings.simplefilter("always")
        load_scenario_file(path)
        load_scenario_file(path)
        load_scenario_file("examples/vdp-2mode.toml")
    notes = [str(w.message) for w in caught]
    assert notes == [f"scenario file {str(path)!r}: runs code: its system imports {name!r} and calls "
                     f"'{name}:step' (give only scenario files you trust)"]
    other = step_module(tmp_path, monkeypatch, "def step(x, w):\n    return x + w\n")
    rc, err = evaluate_file(scenario_file(tmp_path, {"kind": "nonlinear", "dim": 1, "function": f"{other}:step"}), capsys)
    assert rc == 0 and err.count("runs code") == 1 and "warning: scenario file" in err


@pytest.mark.parametrize("system, noise, lam, message", [
    ({"kind": "linear", "A": [[0.5]]}, NOISE_1D, int("9" * 400), r"lam must be a finite number in 0..1e\+12, got a 400-digit number"),
    ({"kind": "linear", "A": [[1.1, 0.0], [0.0, 1.0]], "B": [[1.0], [0.0]], "Q": [[1.0, 0.0], [0.0, -1.0]]}, None, 1.0,
     r"system.Q must be positive semi-definite \(eigenvalues >= 0\); its smallest eigenvalue is -1"),
    ({"kind": "linear", "A": [[1.1, 0.0], [0.0, 1.0]], "B": [[1.0], [1.0]], "Q": [[1.0, 1.0], [0.0, 1.0]]}, None, 1.0,
     "system.Q must be a symmetric matrix"),
    ({"kind": "linear", "A": [[1.1]], "B": [[1.0]], "R": [[0.0]]}, NOISE_1D, 1.0, "system.R must be positive definite"),
    ({"kind": "linear", "A": [[1.1]], "B": [[1.0]], "R": [[-2.0]]}, NOISE_1D, 1.0, "system.R must be positive definite"),
    ({"kind": "linear", "A": [[True]]}, NOISE_1D, 1.0, r"system.A must be a numeric matrix: it holds a boolean"),
    ({"kind": "linear", "A": [[0.5, False], [0.0, 0.2]]}, None, 1.0, r"system.A must be a numeric matrix: it holds a boolean"),
    ({"kind": "linear", "A": [[1.1]], "B": [[True]]}, NOISE_1D, 1.0, r"system.B must be a numeric matrix: it holds a boolean"),
], ids=["lam-400-digits", "Q-indefinite", "Q-asymmetric", "R-zero", "R-negative", "A-bool", "A-bool-2d", "B-bool"])
def test_scenario_file_numbers_are_checked(tmp_path, capsys, system, noise, lam, message):
    """Issue 21: a 400-digit lam gave OverflowError; a non-positive-definite Q, R <= 0 or a boolean in
    A was accepted. Fails if any is accepted or escapes as a traceback (mutants: ``_definite``,
    ``_has_bool`` or the OverflowError branch of ``Bound.check`` removed). A positive semi-definite Q
    (only some states priced) is a valid LQR weight and stays accepted."""
    noise = noise or {"weights": [1.0], "means": [[0.0, 0.0]], "covs": [[[1.0, 0.0], [0.0, 1.0]]]}
    rc, err = evaluate_file(scenario_file(tmp_path, system, lam, noise), capsys)
    assert rc == 2 and len(err.strip().splitlines()) == 1 and re.search(message, err), err
    psd = {"kind": "linear", "A": [[1.1, 0.0], [0.0, 0.5]], "B": [[1.0], [0.0]], "Q": [[1.0, 0.0], [0.0, 0.0]]}
    assert evaluate_file(scenario_file(tmp_path, psd, 1.0, {"weights": [1.0], "means": [[0.0, 0.0]],
                                                             "covs": [[[1.0, 0.0], [0.0, 1.0]]]}), capsys)[0] == 0


def test_trust_is_an_explicit_list_of_step_functions(monkeypatch):
    """The registry: the shipped steps, exact ``module:function`` names from the environment and
    :func:`calm_viz.steps.trust_step`; nothing by package prefix."""
    monkeypatch.setattr(steps, "_REGISTERED", set())
    monkeypatch.setenv(steps.TRUSTED_ENV, " mine.dyn:step , other:f")
    assert steps.trusted_steps() == {"calm_viz.systems:van_der_pol_step", "mine.dyn:step", "other:f"}
    for path in ("mine.dyn:other", "mine:step", "calm_viz.tasks:run_tasks", "calm_viz.systems:get_system"):
        with pytest.raises(steps.SystemError_, match="is not a trusted step function"):
            steps.check_trusted(path)
    steps.trust_step("mine:step")
    steps.check_trusted("mine:step")
    for bad in ("no-colon", "a:b:c", "os.path:", ":f", "a b:c", 5):
        with pytest.raises(steps.SystemError_, match="must be 'package.module:function'"):
            steps.check_trusted(bad)


def test_the_pretrained_index_names_only_trusted_steps(tmp_path, monkeypatch):
    """Issue 21: ``pretrained/index.json`` entries took the same path as sweep rows (their scenario
    record's step imported and called). An entry naming an untrusted step is never matched, and its
    module is never imported. Fails if ``entry_scenario`` builds the record without the trust check."""
    from calm_viz import pretrained
    from calm_viz.scenarios import get_scenario
    name = step_module(tmp_path, monkeypatch, "raise SystemExit('imported')\n")
    vdp = get_scenario("vdp-2mode")
    record = vdp.to_dict()
    record["system_spec"] = {**record["system_spec"], "function": f"{name}:van_der_pol_step"}
    entry = {"name": "sent-to-you", "kind": "calm", "checkpoint": "x.safetensors", "scenario_record": record}
    shipped = {"name": "vdp", "kind": "calm", "checkpoint": "y.safetensors", "scenario_record": vdp.to_dict()}
    assert pretrained.entry_scenario(entry) is None and pretrained.entry_scenario(shipped).matches(vdp)
    assert pretrained.nearest_pretrained(vdp, entries=[entry]) is None
    assert pretrained.find_pretrained(vdp, entries=[entry, shipped]) is shipped
    assert name not in sys.modules
