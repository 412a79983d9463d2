"""The README's Python API at its edges: numpy and torch scalars and arrays are accepted where Python
numbers and lists are, and bad input is one ValueError or TypeError naming the argument; checkpoints
with non-finite weights or metadata are refused. Targeted cases from the hardening issue, then the
generated cases of :mod:`fuzzing` (about 100 per surface by default, 1,000 with ``-m slow``)."""

import math

import numpy as np
import pytest
import torch

import fuzzing
from calm_viz.baselines import offset_threshold
from calm_viz.metrics import Costs, evaluate, measure, summarize
from calm_viz.noise import GaussianMixture
from calm_viz.policies import LearnedScheduler, LinearEstimator, ResidualEstimator, ThresholdScheduler
from calm_viz.rollout import draw, simulate
from calm_viz.scenarios import Scenario, get_scenario
from calm_viz.train import train

DEFAULT_CASES = 100
FULL_CASES = 1000


@pytest.fixture(scope="module")
def record():
    s = get_scenario("pendulum-2mode")
    return s, simulate(s, ThresholdScheduler(20.0), LinearEstimator(s.system, s.noise), draw(s, 4, 10, seed=0))


@pytest.mark.parametrize("lam", [-1.0, float("nan"), float("inf"), np.float64("nan"), 1e13, True, "1", 10 ** 400])
def test_a_negative_or_non_finite_lambda_is_refused_by_name(record, lam):
    s, rec = record
    costs = Costs.of(rec)
    for price in (lambda: summarize(rec, lam=lam), lambda: costs.summary(lam), lambda: costs.front(lam),
                  lambda: costs.paired(lam, costs), lambda: rec.cost(lam), lambda: s.with_lam(lam),
                  lambda: offset_threshold(s, episodes=1, lam=lam)):
        with pytest.raises(ValueError, match=r"^lam must be a finite number in 0\.\.1e\+12, got "):
            price()


def test_numpy_and_torch_sizes_and_seeds_are_accepted(record):
    s, _ = record
    lin = LinearEstimator(s.system, s.noise)
    ref = evaluate(s, ThresholdScheduler(20.0), lin, episodes=8, horizon=30, seed=3)
    for episodes, horizon, seed in ((np.int64(8), np.int32(30), np.uint32(3)), (torch.tensor(8), torch.tensor(30), torch.tensor(3)),
                                    (np.array(8), np.int16(30), np.int64(3))):
        assert draw(s, episodes, horizon, seed).x0.shape == (8, 2)
        out = evaluate(s, ThresholdScheduler(20.0), lin, episodes=episodes, horizon=horizon, seed=seed,
                       discount=np.float64(0.9999))
        assert out == ref and type(out["seed"]) is int and type(out["episodes"]) is int
    costs, _ = measure(s, ThresholdScheduler(np.float64(20.0)), lin, episodes=np.int64(8), horizon=30, seed=3)
    assert costs.summary(np.float32(45.0)) == costs.summary(45.0) and costs.summary(torch.tensor(45.0))["lam"] == 45.0


def test_a_mixture_from_numpy_and_torch_pieces_equals_the_one_from_lists():
    lists = GaussianMixture([0.3, 0.7], [[1.0, 0.0], [-1.0, 2.0]], [[[1.0, 0.2], [0.2, 2.0]], [[0.5, 0.0], [0.0, 0.5]]])
    covs = [np.array(c) for c in lists.covs.tolist()]
    for pieces in (([np.float64(0.3), np.float64(0.7)], [np.array([1.0, 0.0]), np.array([-1.0, 2.0])], covs),
                   (torch.tensor([0.3, 0.7]), [torch.tensor([1.0, 0.0]), torch.tensor([-1.0, 2.0])], [torch.tensor(c) for c in covs]),
                   (np.array([0.3, 0.7]), np.array([[1.0, 0.0], [-1.0, 2.0]]), np.stack(covs))):
        gm = GaussianMixture(*pieces)
        assert torch.allclose(gm.covs, lists.covs) and torch.allclose(gm.means, lists.means)
        assert torch.allclose(gm.weights, lists.weights, atol=1e-7)
    s = get_scenario("pendulum-2mode")
    assert s.with_weights(np.array([1.0, 3.0])).noise.weights.tolist() == [0.25, 0.75]
    assert get_scenario("pendulum-2mode", weights=torch.tensor([1.0, 1.0])).noise.weights.tolist() == [0.5, 0.5]
    with pytest.raises(ValueError, match="GaussianMixture.weights must be numeric, got True"):
        GaussianMixture(np.array([True, False]), lists.means, lists.covs)


def test_network_constructors_refuse_bad_sizes_and_inputs_by_name():
    s = get_scenario("pendulum-2mode")
    for args, message in (((0, 8, 1), r"LearnedScheduler.dim must be an integer in 1\.\.64, got 0"),
                          ((-1, 8, 1), r"LearnedScheduler.dim must be an integer in 1\.\.64, got -1"),
                          ((2, 0, 1), r"LearnedScheduler.hidden must be an integer in 1\.\.4096"),
                          ((2, 8, 2.5), r"LearnedScheduler.layers must be an integer in 1\.\.16"),
                          ((2, 8, 1, [1.0, 0.0]), r"LearnedScheduler.e_scale must be 2 positive finite numbers"),
                          ((2, 8, 1, [1.0]), r"LearnedScheduler.e_scale must be 2 positive finite numbers")):
        with pytest.raises(ValueError, match=message):
            LearnedScheduler(*args)
    assert LearnedScheduler(np.int64(2), torch.tensor(8), np.int32(1), np.array([1.0, 2.0])).net[0].in_features == 2
    with pytest.raises(TypeError, match="ResidualEstimator: noise must be a GaussianMixture, got NoneType"):
        ResidualEstimator(s.system, None)
    with pytest.raises(TypeError, match="LinearEstimator: noise must be a GaussianMixture, got NoneType"):
        LinearEstimator(s.system, None)
    with pytest.raises(ValueError, match="ResidualEstimator: noise dimension 4 does not match system 'pendulum'"):
        ResidualEstimator(s.system, get_scenario("boeing747-2mode").noise)
    with pytest.raises(ValueError, match="estimator inputs must be one of auto, age, paper, bounded"):
        ResidualEstimator(s.system, s.noise, inputs="xhat")
    with pytest.raises(ValueError, match=r"^lam must be a finite number in 0\.\.1e\+12, got a 401-digit number$"):
        Scenario("x", s.system, s.noise, 10 ** 400)
    with pytest.raises(TypeError, match="Scenario: noise must be a GaussianMixture, got NoneType"):
        Scenario("x", s.system, None, 1.0)


def test_policies_of_another_dimension_and_broken_protocols_are_refused_before_stepping():
    s, boeing = get_scenario("pendulum-2mode"), get_scenario("boeing747-2mode")
    d = draw(s, 2, 5)
    lin = LinearEstimator(s.system, s.noise)
    with pytest.raises(ValueError, match="scheduler is for a 4-D system, scenario 'pendulum-2mode' is 2-D"):
        simulate(s, LearnedScheduler(4), lin, d)
    with pytest.raises(ValueError, match="estimator is for a 4-D system"):
        simulate(s, ThresholdScheduler(1.0), LinearEstimator(boeing.system, boeing.noise), d)
    with pytest.raises(TypeError, match="scheduler must have a transmit_prob"):
        simulate(s, "always", lin, d)
    with pytest.raises(TypeError, match="estimator must be callable"):
        simulate(s, ThresholdScheduler(1.0), None, d)

    class Scalar:
        def transmit_prob(self, e, t, aoi):
            return torch.tensor(1.0)
    with pytest.raises(ValueError, match=r"scheduler.transmit_prob returned \(\), expected a tensor of shape \(2,\)"):
        simulate(s, Scalar(), lin, d)
    with pytest.raises(ValueError, match=r"estimator returned \(2,\), expected a tensor of shape \(2, 2\)"):
        simulate(s, ThresholdScheduler(1.0), lambda xhat, aoi: xhat.sum(-1), d)


def test_sizes_that_would_exhaust_memory_are_range_errors():
    s = get_scenario("pendulum-2mode")
    with pytest.raises(ValueError, match=r"episodes must be an integer in 1\.\.65536, got 1000000000"):
        draw(s, 10 ** 9, 5)
    with pytest.raises(ValueError, match="episodes x horizon x state dimension is 60,000 x 10,000 x 2"):
        draw(s, 60_000, 10_000)
    with pytest.raises(ValueError, match=r"seed must be an integer in 0\.\.18446744073709551615, got 18446744073709551616"):
        draw(s, 1, 1, seed=2 ** 64)


def test_train_refuses_bad_arguments_before_training():
    s = get_scenario("pendulum-2mode")
    for kw, error, message in ((dict(config="tiny"), TypeError, "config must be a TrainConfig, got str"),
                               (dict(seed=-1), ValueError, r"seed must be an integer in 0\.\.4294967295"),
                               (dict(seed=1.5), ValueError, "seed must be"), (dict(callback=3), TypeError, "callback"),
                               (dict(init="pair"), TypeError, "init must be a Pair"), (dict(stop=True), TypeError, "stop")):
        with pytest.raises(error, match=message):
            train(s, **kw)
    with pytest.raises(TypeError, match="scenario must be a Scenario, got str"):
        train("pendulum-2mode")


@pytest.mark.parametrize("n", [DEFAULT_CASES, pytest.param(FULL_CASES, marks=pytest.mark.slow)])
def test_api_fuzz(n, tmp_path):
    tally = fuzzing.Tally()
    fuzzing.run_surface(tally, "Python API", fuzzing.api_cases(tmp_path), n)
    print(tally.table())
    tally.assert_clean("Python API", at_least=n)


@pytest.mark.parametrize("n", [DEFAULT_CASES // 2, pytest.param(FULL_CASES, marks=pytest.mark.slow)])
def test_checkpoint_fuzz(n, tmp_path):
    tally = fuzzing.Tally()
    fuzzing.run_surface(tally, "checkpoints", fuzzing.checkpoint_cases(tmp_path), n)
    print(tally.table())
    tally.assert_clean("checkpoints", at_least=n)


def test_the_tally_classifies_every_outcome():
    """The fuzz tests are only as good as this judge: each outcome from a case built to produce it."""
    def raise_(exc):
        raise exc
    cases = {"ok": fuzzing.Case("ok", lambda: 1.0, check=lambda v: None),
             "clean error": fuzzing.Case("clean", lambda: raise_(ValueError("episodes must be >= 1")), "episodes"),
             "silent acceptance": fuzzing.Case("silent", lambda: float("nan"), "lam"),
             "false rejection": fuzzing.Case("refused", lambda: raise_(ValueError("no")), None),
             "traceback": fuzzing.Case("attr", lambda: raise_(AttributeError("x")), "lam")}
    unclear = [fuzzing.Case("unnamed", lambda: raise_(ValueError("bad value")), "episodes"),
               fuzzing.Case("two lines", lambda: raise_(ValueError("episodes\nmore")), "episodes"),
               fuzzing.Case("bad result", lambda: math.nan, check=fuzzing.finite_result),
               fuzzing.Case("overflow", lambda: raise_(OverflowError("episodes")), "episodes")]
    for expected, case in cases.items():
        assert case.outcome()[0] == expected, case.call
    for case in unclear:
        assert case.outcome()[0] == "traceback", case.call
