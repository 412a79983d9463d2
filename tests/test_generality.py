"""Systems beyond the paper's presets: scalar, random walk, 3-D and 4-D, low and high lambda, long horizons.

The cases are scenario files in ``examples/cases/``. Every comparison is paired (the same episodes for
every method). The default run trains with the ``tiny`` budget on the scalar cases; the 3-D / 4-D
cases, the ``fast`` budget and the pendulum lambda sweep are marked ``slow`` (``benchmarks/generality.py``
prints the full table).
"""

from __future__ import annotations

import json
import subprocess
import sys
import warnings
from pathlib import Path

import numpy as np
import pytest
import torch

from calm_viz.baselines import offset_threshold
from calm_viz.checkpoint import load_pair
from calm_viz.metrics import landscape, measure, threshold_front
from calm_viz.policies import AlwaysScheduler, LinearEstimator
from calm_viz.scenarios import get_scenario, load_scenario_file
from calm_viz.train import get_budget, train

CASES = Path(__file__).resolve().parent.parent / "examples" / "cases"
EPISODES = 100
SHORT = dict(n_envs=16, est_batch=16, horizon=20, val_episodes=16, val_horizon=80, hidden=8)
"""Overrides of the tiny budget (shorter rollouts, a narrower net: about 1.5 s a run instead of 4) for
the cases whose checks give the same numbers at either size; the scalar Gaussian keeps the plain tiny
budget (its 1% margin to threshold + linear needs the larger validation batch)."""


def case(name: str):
    """A case file (the random walk warns that it is not asymptotically stable: expected here)."""
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")
        return load_scenario_file(CASES / f"{name}.toml")


def baselines(s, episodes=EPISODES, seed=0, horizon=500):
    """(offset + threshold, threshold + linear at its best tau, always) Costs on the same episodes."""
    ot = offset_threshold(s)
    off, _ = measure(s, ot.scheduler, ot.estimator, episodes=episodes, seed=seed, horizon=horizon)
    front = threshold_front(s, LinearEstimator(s.system, s.noise), episodes=episodes, seed=seed, horizon=horizon)
    lin = front[front.best(s.lam)]
    always, _ = measure(s, AlwaysScheduler(), LinearEstimator(s.system, s.noise), episodes=episodes, seed=seed,
                        horizon=horizon)
    return off, lin, always, ot


def at_or_below(a, b, lam) -> bool:
    """a's J is at or below b's within the paired 95% interval of the difference."""
    d = a.paired(lam, b)
    return d["diff_mean"] - d["diff_ci95"] <= 0.0


@pytest.fixture(scope="module")
def gauss_pair():
    s = case("scalar-gauss")
    return s, train(s, get_budget("tiny"), seed=0).pair


def test_scalar_gaussian_silence_says_nothing(gauss_pair):
    """x' = 0.9x + w, w ~ N(0,1): the learned offsets stay at 0 (within 0.05 sd), the silent set is a
    symmetric interval, and the cost is within 1% of the best threshold + linear."""
    s, pair = gauss_pair
    sd = 1.0
    ages = torch.arange(0, 12)
    with torch.no_grad():
        xi = pair.estimator.residual(torch.zeros(len(ages), 1), ages)[:, 0]
    assert xi.abs().max().item() < 0.05 * sd, xi
    land = landscape(pair.scheduler, extent=6.0, resolution=241)
    silent = land["e1"][land["prob"][0] < 0.5]
    assert len(silent) > 10 and abs(silent.min() + silent.max()) < 0.1 * (silent.max() - silent.min())
    calm, _ = measure(s, pair.scheduler, pair.estimator, episodes=EPISODES, seed=0)
    _, lin, _, _ = baselines(s)
    assert calm.summary(s.lam)["cost_mean"] <= 1.01 * lin.summary(s.lam)["cost_mean"]


def test_scalar_bimodal_beats_threshold_linear_and_matches_offset_threshold():
    s = case("scalar-bimodal")
    pair = train(s, get_budget("tiny", **SHORT), seed=0).pair
    calm, _ = measure(s, pair.scheduler, pair.estimator, episodes=EPISODES, seed=0)
    off, lin, _, _ = baselines(s)
    J, J_off, J_lin = (c.summary(s.lam)["cost_mean"] for c in (calm, off, lin))
    assert J <= 0.8 * J_lin, (J, J_lin)
    assert J <= 1.01 * J_off, (J, J_off)


def test_offset_threshold_finds_the_silent_mode_at_low_lambda():
    """pendulum-2mode at lambda 2: from the linear estimator every silence costs more than lambda; the
    fit's mode-mean starts find the silent mode (about a third below always-transmit)."""
    s = get_scenario("pendulum-2mode", lam=2.0)
    off, lin, always, ot = baselines(s, episodes=64)
    assert "mode 2" in ot.start
    assert off.summary(2.0)["cost_mean"] < 0.75 * always.summary(2.0)["cost_mean"]
    assert off.summary(2.0)["transmission_rate"] < 0.6
    assert at_or_below(off, lin, 2.0)


def test_random_walk_cost_stays_flat_over_2000_steps():
    """A drifting random walk: the residual reads the age only (linear system), so the per-step cost in
    the last 500-step window is within 5% of the second's (no drift of the learned offset)."""
    s = case("random-walk")
    result = train(s, get_budget("tiny", **SHORT), seed=0)
    pair = result.pair
    assert pair.estimator.inputs == "age" and pair.meta["estimator_inputs"] == "age"
    _, rec = measure(s, pair.scheduler, pair.estimator, episodes=64, seed=0, horizon=2000)
    per_step = rec.cost(s.lam).double().mean(1)
    windows = per_step.reshape(4, 500).mean(1)
    assert abs(windows[3] / windows[1] - 1) < 0.05, windows
    assert rec.x.abs().max() > 10 * pair.estimator.x_seen.max() > 0  # the state left the trained range


def test_paper_inputs_stay_selectable_and_are_recorded(tmp_path):
    s = case("random-walk")
    res = train(s, get_budget("tiny", est_inputs="paper", starts="paper", **SHORT), seed=0)
    assert res.pair.estimator.inputs == "paper"
    path = tmp_path / "rw.safetensors"
    from calm_viz.checkpoint import save_pair
    save_pair(res.pair, path)
    back = load_pair(path)
    assert back.estimator.inputs == "paper" and back.scenario.system.may_diverge


def test_scenario_file_trains_and_evaluates_in_a_new_process(tmp_path):
    """A user scenario file goes through `calm-viz train`, and `calm-viz evaluate` in a fresh process
    loads the pair from the checkpoint alone (the system definition travels inside it)."""
    from calm_viz.cli import main
    out = tmp_path / "bimodal.safetensors"
    src = CASES / "scalar-bimodal.toml"
    assert main(["train", "--scenario-file", str(src), "--budget", "tiny", "--out", str(out), "--quiet",
                 "--eval-episodes", "16", "--starts", "paper", "--pretrain-iters", "2",  # plumbing: a short run
                 *(a for k, v in SHORT.items() for a in (f"--{k.replace('_', '-')}", str(v)))]) == 0
    assert main(["train", "--scenario-file", str(src), "--budget", "tiny", "--out", str(out), "--quiet"]) == 2
    copy = tmp_path / "elsewhere" / "pair.safetensors"
    copy.parent.mkdir()
    copy.write_bytes(out.read_bytes())
    spec = f"checkpoint:{copy}"
    proc = subprocess.run([sys.executable, "-m", "calm_viz.cli", "evaluate", "--scenario-file", str(src),
                           "--scheduler", spec, "--estimator", spec, "--episodes", "16", "--json"],
                          capture_output=True, text=True, timeout=120, cwd=tmp_path)
    assert proc.returncode == 0, proc.stderr
    res = json.loads(proc.stdout)
    assert np.isfinite(res["cost_mean"]) and res["scenario"] == "scalar-bimodal"
    # a checkpoint of one system refuses another system's scenario, in one line
    rc = main(["evaluate", "--scenario", "pendulum-2mode", "--scheduler", spec, "--estimator", "linear"])
    assert rc == 2


@pytest.mark.slow
@pytest.mark.parametrize("name", ["linear-3d", "linear-4d"])
def test_higher_dimensions_at_or_below_offset_threshold(name):
    s = case(name)
    pair = train(s, get_budget("fast"), seed=0).pair
    calm, _ = measure(s, pair.scheduler, pair.estimator, episodes=200, seed=0)
    off, lin, _, _ = baselines(s, episodes=200)
    assert at_or_below(calm, off, s.lam), calm.paired(s.lam, off)
    assert at_or_below(calm, lin, s.lam)


@pytest.mark.slow
@pytest.mark.parametrize("lam", [1.0, 2.0, 3.0, 5.0, 10.0, 20.0, 45.0, 70.0, 150.0, 300.0])
def test_pendulum_lambda_sweep_at_or_below_every_baseline(lam):
    """The shipped pendulum-2mode sweep: at every lambda CALM is at or below always-transmit, threshold +
    linear and offset + threshold, within the paired interval."""
    from calm_viz.pretrained import find_pretrained, load_entry
    s = get_scenario("pendulum-2mode", lam=lam)
    entry = find_pretrained(s)
    assert entry is not None, f"no shipped pair at lambda {lam}"
    pair = load_entry(entry)
    calm, _ = measure(s, pair.scheduler, pair.estimator, episodes=200, seed=0)
    off, lin, always, _ = baselines(s, episodes=200)
    for other in (off, lin, always):
        assert at_or_below(calm, other, lam), calm.paired(lam, other)


def test_a_scenario_file_is_served_next_to_the_presets(tmp_path):
    """`calm-viz serve --scenario-file`: the dashboard lists the user scenario after the presets, opens
    on it, and evaluates it (a 1-D system: the landscape is a line, the scene a moving point)."""
    import viser
    from calm_viz.app.server import Dashboard
    from calm_viz.scenarios import PRESET_NAMES, register_scenario, scenario_names
    s = case("scalar-bimodal")
    register_scenario(s)
    assert scenario_names()[:len(PRESET_NAMES)] == PRESET_NAMES and "scalar-bimodal" in scenario_names()
    server = viser.ViserServer(host="127.0.0.1", port=0, verbose=False)
    try:
        dash = Dashboard(server, "scalar-bimodal", autoplay=False, auto_train=False,
                         session_kw=dict(quick_episodes=8, full_episodes=16, full_delay=0.0))
        assert dash.worker.wait_idle(60)
        assert "scalar-bimodal" in dash.gui_scenario.options
        ev = dash.session.last_evaluation
        assert ev is not None and ev.scenario.name == "scalar-bimodal" and ev.landscape["prob"].shape[0] == 1
        assert np.isfinite(ev.status.J) and dash.scene.frames == 500
        dash.close()
    finally:
        server.stop()
