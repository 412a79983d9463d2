import json
import re

import pytest

from calm_viz.cli import main
from calm_viz.presets import PRESETS

REQUIRED = {"scenario", "scheduler", "estimator", "episodes", "seed", "horizon", "discount", "cost_mean",
            "cost_ci95", "transmissions_mean", "transmissions_ci95"}


def test_evaluate_json_contract(capsys):
    rc = main(["evaluate", "--scenario", "pendulum-2mode", "--scheduler", "threshold:15", "--estimator", "linear",
               "--episodes", "20", "--seed", "3", "--horizon", "100", "--json"])
    assert rc == 0
    out = json.loads(capsys.readouterr().out)
    assert REQUIRED <= out.keys()
    assert out["episodes"] == 20 and out["seed"] == 3 and out["horizon"] == 100 and out["discount"] == 0.9999
    assert 0 < out["transmissions_mean"] < 100 and out["cost_mean"] > 0


def test_evaluate_table_and_overrides(capsys):
    assert main(["evaluate", "--scenario", "vdp-2mode", "--lam", "2", "--weights", "1", "1",
                 "--scheduler", "periodic:2", "--estimator", "zero-mean", "--episodes", "5"]) == 0
    text = capsys.readouterr().out
    assert "lambda 2" in text and "J_500" in text and "transmissions 249.00" in text


@pytest.mark.parametrize("argv, message", [
    (["--scenario", "nope", "--scheduler", "always", "--estimator", "linear"], "valid: pendulum-2mode"),
    (["--scenario", "pendulum-2mode", "--scheduler", "periodic:x", "--estimator", "linear"], "Valid forms: always, never"),
    (["--scenario", "pendulum-2mode", "--scheduler", "threshold:-2", "--estimator", "linear"], "tau must be"),
    (["--scenario", "pendulum-2mode", "--scheduler", "threshold:-1e-300", "--estimator", "linear"], "tau must be"),
    (["--scenario", "pendulum-2mode", "--scheduler", "always:", "--estimator", "linear"], "Valid forms: always, never"),
    (["--scenario", "pendulum-2mode", "--scheduler", "never:", "--estimator", "linear"], "Valid forms: always, never"),
    (["--scenario", "pendulum-2mode", "--scheduler", "always", "--estimator", "linear:"], "Valid forms: linear"),
    (["--scenario", "pendulum-2mode", "--scheduler", "always", "--estimator", "zero-mean:"], "Valid forms: linear"),
    (["--scenario", "pendulum-2mode", "--scheduler", "always", "--estimator", "kalman"], "Valid forms: linear, zero-mean"),
    (["--scenario", "pendulum-2mode", "--scheduler", "always", "--estimator", "linear", "--lam", "-1"], "--lam must be"),
    (["--scenario", "pendulum-2mode", "--scheduler", "always", "--estimator", "linear", "--episodes", "0"], "--episodes must be"),
    (["--scenario", "pendulum-2mode", "--scheduler", "always", "--estimator", "linear", "--weights", "1"], "has 2 modes"),
])
def test_bad_arguments_exit_nonzero_with_valid_forms(argv, message, capsys):
    try:
        rc = main(["evaluate", *argv])
    except SystemExit as exc:  # argparse's own errors
        rc = exc.code
    assert rc != 0
    assert message in capsys.readouterr().err


def test_noise_override_replaces_the_mixture(capsys):
    noise = '{"weights": [1.0], "means": [[0, 0]], "covs": [[[0.5, 0], [0, 0.5]]]}'
    assert main(["evaluate", "--scenario", "pendulum-2mode", "--noise", noise, "--scheduler", "never",
                 "--estimator", "linear", "--episodes", "5", "--horizon", "50", "--json"]) == 0
    out = json.loads(capsys.readouterr().out)
    assert out["noise"]["means"] == [[0.0, 0.0]] and out["noise"]["weights"] == [1.0]
    bad = '{"weights": [1.0], "means": [[0, 0]], "covs": [[[0.5, 0.9], [0.1, 0.5]]]}'
    assert main(["evaluate", "--scenario", "pendulum-2mode", "--noise", bad, "--scheduler", "never",
                 "--estimator", "linear"]) == 2
    assert "covs[0] must be symmetric" in capsys.readouterr().err
    assert main(["evaluate", "--scenario", "pendulum-2mode", "--noise", "{oops", "--scheduler", "never",
                 "--estimator", "linear"]) == 2
    assert "--noise is not valid JSON" in capsys.readouterr().err
    three = '{"weights": [1.0], "means": [[0, 0, 0]], "covs": [[[1, 0, 0], [0, 1, 0], [0, 0, 1]]]}'
    assert main(["evaluate", "--scenario", "pendulum-2mode", "--noise", three, "--scheduler", "never",
                 "--estimator", "linear"]) == 2
    assert "--noise has dimension 3, the system has 2" in capsys.readouterr().err


def test_scenarios_lists_every_preset_and_the_pretrained_pairs(capsys):
    from calm_viz.pretrained import load_index, pretrained_dir

    assert main(["scenarios"]) == 0
    presets, pairs = capsys.readouterr().out.strip().split("\n\n")
    lines = presets.splitlines()
    assert len(lines) == 9 and lines[0].startswith("pendulum-2mode") and "lambda 45" in lines[0]
    head, *rows = pairs.splitlines()
    assert head == f"pretrained pairs ({len(load_index())}, in {pretrained_dir()}; a spec: pretrained:NAME):"
    listed = re.sub(r"\([^)]*\)", " ", " ".join(rows)).replace(",", " ").split()  # minus the conditioned pairs' boxes
    assert sorted(set(listed) - set(PRESETS)) == sorted({e["name"] for e in load_index()} - set(PRESETS))
    assert main(["scenarios", "--json"]) == 0
    doc = {d["name"]: d["pretrained"] for d in json.loads(capsys.readouterr().out)}
    assert doc["vdp-2mode-flipped"] == ["vdp-2mode-flipped", "vdp-2mode-flipped-ppo-linear"]


def test_scenarios_labels_conditioned_pairs_with_their_box(capsys, tmp_path, monkeypatch):
    """A conditioned entry (kind ``conditioned``) is listed under its preset as conditioned, with its
    box where the index records one (an index in another folder: CALM_VIZ_PRETRAINED)."""
    from calm_viz.pretrained import ENV_VAR, load_index

    dedicated = load_index()[0]
    box = {"lam": [0.5, 450.0], "weight_lo": [0.0, 0.0], "weight_hi": [1.0, 1.0]}
    vdp_box = {"lam": [0.05, 10.0], "weight_lo": [0.15, 0.25], "weight_hi": [0.75, 0.85]}
    entries = [dedicated, {**dedicated, "name": "pc", "kind": "conditioned", "box": box},
               {**dedicated, "name": "vc", "scenario": "vdp-2mode", "kind": "conditioned", "box": vdp_box},
               {**dedicated, "name": "nobox", "kind": "conditioned"}]
    (tmp_path / "index.json").write_text(json.dumps(entries))
    monkeypatch.setenv(ENV_VAR, str(tmp_path))
    assert main(["scenarios"]) == 0
    listed = " ".join(capsys.readouterr().out.split("\n\n")[1].split())
    assert listed.startswith(f"pretrained pairs (4, in {tmp_path}; a spec: pretrained:NAME): ")
    assert ("pendulum-2mode pendulum-2mode, pc (conditioned: lambda 0.5..450, any weights), nobox (conditioned) "
            "vdp-2mode vc (conditioned: lambda 0.05..10, w1 0.15..0.75, w2 0.25..0.85)") in listed
    assert main(["scenarios", "--json"]) == 0
    doc = {d["name"]: d for d in json.loads(capsys.readouterr().out)}
    assert doc["pendulum-2mode"]["pretrained"] == ["pendulum-2mode", "pc", "nobox"]
    assert doc["pendulum-2mode"]["conditioned"] == {"pc": box, "nobox": None}
    assert doc["vdp-2mode"]["conditioned"] == {"vc": vdp_box} and doc["pendulum-3mode"]["conditioned"] == {}


def test_pretrained_specs_need_no_scenario_and_give_the_checkpoints_numbers(capsys, tmp_path, monkeypatch):
    """``pretrained:NAME`` from any directory: without --scenario it runs on the pair's own scenario,
    with the same numbers as ``checkpoint:PATH`` of its file on that preset."""
    from calm_viz.pretrained import checkpoint_path, entry_named

    monkeypatch.chdir(tmp_path)
    tail = ["--episodes", "20", "--horizon", "100", "--json"]
    assert main(["evaluate", "--scheduler", "pretrained:pendulum-2mode-lam5",
                 "--estimator", "pretrained:pendulum-2mode-lam5", *tail]) == 0
    by_name = json.loads(capsys.readouterr().out)
    path = checkpoint_path(entry_named("pendulum-2mode-lam5"))
    assert main(["evaluate", "--scenario", "pendulum-2mode", "--lam", "5", "--scheduler", f"checkpoint:{path}",
                 "--estimator", f"checkpoint:{path}", *tail]) == 0
    by_path = json.loads(capsys.readouterr().out)
    assert by_name["scenario"] == "pendulum-2mode" and by_name["lam"] == 5.0
    assert by_name["cost_mean"] == by_path["cost_mean"] and by_name["transmissions_mean"] == by_path["transmissions_mean"]
    # a half mixes with a baseline, and --lam overrides the pair's own lambda
    assert main(["evaluate", "--scheduler", "threshold:20", "--estimator", "pretrained:vdp-2mode", "--lam", "2",
                 *tail]) == 0
    assert json.loads(capsys.readouterr().out)["lam"] == 2.0


@pytest.mark.parametrize("argv, message", [
    (["--scheduler", "pretrained:nope", "--estimator", "linear"],
     "no pretrained pair 'nope' in "),
    (["--scenario", "vdp-2mode", "--scheduler", "always", "--estimator", "pretrained:pendulum-2mode"],
     "was trained on system 'pendulum', not 'vdp'"),
    (["--scheduler", "checkpoint:pretrained/vdp-2mode.safetensors", "--estimator", "linear", "--scenario", "vdp-2mode"],
     "does not exist (in "),
    (["--scheduler", "pretrained:vdp-2mode", "--estimator", "linear", "--system", "vdp-literal"],
     "a pretrained pair defines its own"),
])
def test_bad_pretrained_specs_name_the_valid_ones(argv, message, capsys, tmp_path, monkeypatch):
    monkeypatch.chdir(tmp_path)
    assert main(["evaluate", *argv]) == 2
    err = capsys.readouterr().err
    assert message in err and err.count("\n") == 1
    if "nope" in message:
        assert "valid: pendulum-2mode, pendulum-3mode, vdp-2mode" in err and "tracking-4mode-lam70-ppo-linear" in err
    if "does not exist" in message:
        assert "a shipped pair is pretrained:NAME" in err


def test_version_and_python_dash_m(capsys):
    import subprocess
    import sys

    from calm_viz import __version__
    with pytest.raises(SystemExit) as exc:
        main(["--version"])
    assert exc.value.code == 0 and capsys.readouterr().out == f"calm-viz {__version__}\n"
    res = subprocess.run([sys.executable, "-m", "calm_viz", "evaluate", "--scenario", "vdp-2mode", "--scheduler",
                          "always", "--estimator", "pretrained:nope"], capture_output=True, text=True, timeout=120)
    assert res.returncode == 2 and res.stderr.startswith("calm-viz evaluate: error: bad estimator spec")


def test_a_checkpoint_alone_is_evaluated_at_its_own_setting_and_a_differing_scenario_is_named(capsys, tmp_path):
    """A pair saved at lambda 33, weights (0.37, 0.63): ``evaluate`` with the checkpoint alone runs there
    and says so; with --scenario pendulum-2mode it runs at the preset's lambda 45, weights (0.3, 0.7)
    as asked, and one line on stderr names the difference; ``reproduce --pair`` alone likewise."""
    from calm_viz.checkpoint import new_pair, save_pair
    from calm_viz.scenarios import get_scenario

    own = get_scenario("pendulum-2mode", lam=33.0, weights=[0.37, 0.63])
    path = save_pair(new_pair(own, hidden=8, layers=1), tmp_path / "run1.safetensors")
    spec = ["--scheduler", f"checkpoint:{path}", "--estimator", f"checkpoint:{path}", "--episodes", "8",
            "--horizon", "50"]
    assert main(["evaluate", *spec, "--json"]) == 0
    captured = capsys.readouterr()
    doc = json.loads(captured.out)
    assert doc["lam"] == 33.0 and doc["noise"]["weights"] == pytest.approx([0.37, 0.63])
    assert "own scenario (no --scenario given)" in doc["scenario_from"] and captured.err == ""
    assert main(["evaluate", *spec]) == 0
    assert "lambda 33, weights (0.37, 0.63)); the checkpoint" in capsys.readouterr().out  # said in the output
    assert main(["evaluate", "--scenario", "pendulum-2mode", *spec, "--json"]) == 0
    captured = capsys.readouterr()
    doc = json.loads(captured.out)
    assert doc["lam"] == 45.0 and doc["noise"]["weights"] == pytest.approx([0.3, 0.7]) and doc["scenario_from"] is None
    assert captured.err.count("\n") == 1 and "was trained for pendulum, lambda 33, weights (0.37, 0.63)" in captured.err
    assert "evaluating it at pendulum, lambda 45, weights (0.30, 0.70) (pendulum-2mode)" in captured.err
    assert main(["evaluate", "--scenario", "pendulum-2mode", "--lam", "33", "--weights", "0.37", "0.63", *spec]) == 0
    assert capsys.readouterr().err == ""  # the pair's own setting given: nothing to name
    assert main(["reproduce", "--pair", str(path), "--episodes", "8"]) == 0
    out = capsys.readouterr().out
    assert "the checkpoint's own, pendulum-2mode (pendulum, lambda 33, weights (0.37, 0.63))" in out


@pytest.mark.long  # about 9 s: a quick and a full refinement; CI runs it after the default suite
def test_evaluate_refine_runs_the_conditioned_pair_as_the_dashboard_shows_it(capsys):
    """``evaluate --refine`` with a conditioned pair: the pair refined at the scenario's setting
    (calm_viz.refine), recorded in the output; at pendulum-3mode lambda 113, weights (0.555, 0.167,
    0.277), where the plain binding is 6% above offset + threshold, it is better than the plain binding
    on the same episodes. Refused with one line: specs that differ, a pair for one setting, a setting
    outside the box. Fails if --refine evaluates the plain binding (mutation: refined_pair returns
    cond.at_scenario)."""
    spec = "pretrained:pendulum-3mode-conditioned"
    base = ["evaluate", "--scheduler", spec, "--estimator", spec, "--lam", "113", "--weights", "0.5553", "0.1673",
            "0.2774", "--episodes", "100", "--json"]
    assert main(base) == 0
    plain = json.loads(capsys.readouterr().out)
    assert main(base + ["--refine"]) == 0
    refined = json.loads(capsys.readouterr().out)
    assert "refined" not in plain and refined["refined"]["kept"] == "refined", refined.get("refined")
    assert refined["cost_mean"] < 0.97 * plain["cost_mean"], (refined["cost_mean"], plain["cost_mean"])
    for argv, message in (
            (["--scheduler", spec, "--estimator", "linear"], "--refine needs --scheduler and --estimator to name the same"),
            (["--scheduler", "pretrained:pendulum-2mode", "--estimator", "pretrained:pendulum-2mode"],
             "is a pair for one setting, not a conditioned pair"),
            (["--scheduler", spec, "--estimator", spec, "--lam", "5000"], "outside the pair's box (lambda 0.5..450")):
        assert main(["evaluate", *argv, "--refine", "--episodes", "5"]) == 2
        err = capsys.readouterr().err
        assert message in err and len(err.strip().splitlines()) == 1, err
