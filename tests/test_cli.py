import json

import pytest

from calm_viz.cli import main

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


def test_scenarios_lists_every_preset(capsys):
    assert main(["scenarios"]) == 0
    lines = capsys.readouterr().out.strip().splitlines()
    assert len(lines) == 9 and lines[0].startswith("pendulum-2mode") and "lambda 45" in lines[0]
