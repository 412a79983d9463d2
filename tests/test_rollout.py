import numpy as np
import pytest
import torch

from calm_viz.metrics import (EVAL_DISCOUNT, best_of, discounted_cost, evaluate, landscape, periodic_front,
                              summarize, threshold_front, visited_errors)
from calm_viz.policies import (AlwaysScheduler, LearnedScheduler, LinearEstimator, NeverScheduler,
                               PeriodicScheduler, ResidualEstimator, ThresholdScheduler, ZeroMeanEstimator)
from calm_viz.rollout import draw, simulate
from calm_viz.scenarios import get_scenario


@pytest.fixture(scope="module")
def pend():
    return get_scenario("pendulum-2mode")


def test_record_shapes_and_step_order(pend):
    d = draw(pend, 5, 20, seed=1)
    r = simulate(pend, PeriodicScheduler(3), LinearEstimator(pend.system, pend.noise), d)
    assert r.x.shape == (20, 5, 2) and r.delta.shape == (20, 5) and r.e_next.shape == (5, 2)
    assert torch.equal(r.x[0], d.x0)
    assert torch.equal(r.xhat_prior[0], torch.zeros(5, 2))  # xhat_0 = E[x0]
    sent = r.delta.bool()
    assert sent[3].all() and not sent[0].any() and not sent[1].any()
    # on a transmission the posterior is the state, the age resets, and the cost is lambda alone
    assert torch.equal(r.xhat[3], r.x[3]) and (r.aoi[3] == 0).all() and (r.aoi[4] == 1).all()
    assert torch.allclose(r.cost(pend.lam)[3], torch.full((5,), pend.lam))
    # silent steps: posterior = prior, cost = squared lookahead error
    assert torch.equal(r.xhat[4], r.xhat_prior[4])
    assert torch.allclose(r.cost(pend.lam)[4], (r.e[4] ** 2).sum(-1))
    # lambda is a price: the record does not depend on it, the cost is affine in it
    assert torch.allclose(r.cost(7.0) - r.cost(2.0), 5.0 * r.delta)
    # dynamics and prediction, by hand
    Acl = pend.system.closed_loop
    assert torch.allclose(r.x[5], r.x[4] @ Acl.T + d.w[4], atol=1e-5)
    assert torch.allclose(r.xhat_prior[5], r.xhat[4] @ Acl.T + pend.noise.mean().float(), atol=1e-5)
    assert torch.allclose(r.e, r.x - r.xhat_prior)


def test_common_random_numbers_pair_methods(pend):
    d = draw(pend, 8, 30, seed=7)
    a = simulate(pend, AlwaysScheduler(), LinearEstimator(pend.system, pend.noise), d)
    b = simulate(pend, NeverScheduler(), ZeroMeanEstimator(pend.system), d)
    assert torch.equal(a.x[0], b.x[0]) and torch.equal(a.mode, b.mode)
    # the same seed redraws the same episodes; another seed does not
    assert torch.equal(draw(pend, 8, 30, seed=7).w, d.w)
    assert not torch.equal(draw(pend, 8, 30, seed=8).w, d.w)


def test_always_transmitting_costs_lambda_per_step(pend):
    res = evaluate(pend, AlwaysScheduler(), LinearEstimator(pend.system, pend.noise), episodes=10, horizon=500)
    expected = pend.lam * sum(EVAL_DISCOUNT ** t for t in range(500))
    assert res["cost_mean"] == pytest.approx(expected, rel=1e-6)
    assert res["transmissions_mean"] == 500 and res["transmission_rate"] == 1.0


def test_linear_beats_zero_mean_when_silent(pend):
    d = draw(pend, 50, 100, seed=0)
    lin = summarize(simulate(pend, NeverScheduler(), LinearEstimator(pend.system, pend.noise), d), pend.lam)
    zero = summarize(simulate(pend, NeverScheduler(), ZeroMeanEstimator(pend.system), d), pend.lam)
    assert lin["cost_mean"] < 0.5 * zero["cost_mean"]


def test_untrained_residual_estimator_equals_linear(pend):
    d = draw(pend, 16, 50, seed=2)
    sched = ThresholdScheduler(10.0)
    a = simulate(pend, sched, LinearEstimator(pend.system, pend.noise), d)
    b = simulate(pend, sched, ResidualEstimator(pend.system, pend.noise, x_scale=[3.0, 5.0]), d)
    assert torch.allclose(a.cost(pend.lam), b.cost(pend.lam), atol=1e-3)


def test_paper_linear_baseline_is_reproduced(pend):
    """Sweeping tau with the linear estimator passes within 5% of the paper's (256, 13386.55)."""
    front = threshold_front(pend, LinearEstimator(pend.system, pend.noise), taus=np.geomspace(8, 30, 24),
                            episodes=200, seed=0).front(pend.lam)
    close = [(tx, c) for tx, c in zip(front["transmissions_mean"], front["cost_mean"])
             if abs(tx / 256 - 1) < 0.05 and abs(c / 13386.55 - 1) < 0.05]
    assert close, list(zip(front["transmissions_mean"], front["cost_mean"]))


def test_fronts_trade_cost_against_transmissions(pend):
    lin = LinearEstimator(pend.system, pend.noise)
    thr = threshold_front(pend, lin, taus=[1.0, 10.0, 100.0], episodes=50).front(pend.lam)
    assert np.all(np.diff(thr["transmissions_mean"]) < 0)
    per = periodic_front(pend, lin, episodes=20).front(pend.lam)
    assert per["transmissions_mean"].tolist() == [499 // k for k in range(1, 11)]
    # the sweep gives the same numbers as evaluating one point alone (common random numbers)
    one = evaluate(pend, ThresholdScheduler(10.0), lin, episodes=50, seed=0)
    assert one["cost_mean"] == pytest.approx(thr["cost_mean"][1], rel=1e-6)
    assert one["cost_ci95"] == pytest.approx(thr["cost_ci95"][1], rel=1e-6)
    assert best_of(thr)["cost_mean"] == thr["cost_mean"].min()


def test_costs_price_lambda_and_pair_episodes(pend):
    """Costs re-priced at another lambda equal a fresh evaluation there; the paired interval is that of
    the per-episode difference (t distribution)."""
    lin = LinearEstimator(pend.system, pend.noise)
    costs = threshold_front(pend, lin, taus=[5.0, 40.0], episodes=30, seed=4)
    for lam in (0.0, 3.0, 45.0, 300.0):
        direct = evaluate(pend.with_lam(lam), ThresholdScheduler(40.0), lin, episodes=30, seed=4)
        assert costs.summary(lam, 1)["cost_mean"] == pytest.approx(direct["cost_mean"], rel=1e-9)
    d = costs.paired(45.0, costs, 1, 0)
    per_episode = costs.costs(45.0)[1] - costs.costs(45.0)[0]
    from scipy import stats
    half = stats.t.ppf(0.975, 29) * per_episode.std(ddof=1) / np.sqrt(30)
    assert d["diff_mean"] == pytest.approx(per_episode.mean()) and d["diff_ci95"] == pytest.approx(half)
    with pytest.raises(ValueError, match="same episodes"):
        costs.paired(45.0, threshold_front(pend, lin, taus=[5.0], episodes=30, seed=5))


def test_block_means_price_each_policy_at_its_own_lambda(pend):
    """The conditioned pair's rollouts price each block of episodes at its own setting's lambda: the
    block means equal each policy's summary at its lambda, and one number prices every block alike."""
    lin = LinearEstimator(pend.system, pend.noise)
    costs = threshold_front(pend, lin, taus=[5.0, 40.0, 90.0], episodes=30, seed=4)
    lams = np.array([3.0, 300.0, 45.0])
    got = costs.block_means(lams)
    assert got.shape == (3,)
    for k, lam in enumerate(lams):
        assert got[k] == pytest.approx(costs.summary(float(lam), k)["cost_mean"], rel=1e-12)
    assert np.array_equal(costs.block_means(45.0), costs.costs(45.0).mean(1))


def test_landscape_of_threshold_is_a_disc():
    L = landscape(ThresholdScheduler(4.0), extent=5.0, resolution=51)
    assert L["prob"].shape == (51, 51)
    e1, e2 = np.meshgrid(L["e1"], L["e2"])
    assert np.array_equal(L["prob"] > 0.5, e1 ** 2 + e2 ** 2 >= 4.0)
    with pytest.raises(ValueError, match="dims"):
        landscape(ThresholdScheduler(1.0), dims=(0, 0))


def test_landscape_slice_for_four_dimensions():
    sched = LearnedScheduler(4)
    L = landscape(sched, extent=3.0, resolution=11, dims=(1, 3), dim=4, fixed=[1, 0, 2, 0])
    e = torch.zeros(1, 4)
    e[0] = torch.tensor([1.0, float(L["e1"][0]), 2.0, float(L["e2"][0])])
    assert L["prob"][0, 0] == pytest.approx(sched.transmit_prob(e).item(), abs=1e-6)


def test_visited_errors_pair_with_the_mode_that_made_them(pend):
    d = draw(pend, 20, 40, seed=3)
    r = simulate(pend, ThresholdScheduler(20.0), ResidualEstimator(pend.system, pend.noise), d)
    v = visited_errors(r)
    assert v["e"].shape[0] == v["mode"].shape[0] == v["delta"].shape[0] == 39 * 20
    # e_{t} right after a transmission at t-1 is w_{t-1} minus the mean, so its sign follows the mode
    after = v["aoi"] == 1
    signs = np.sign(v["e"][after, 0])
    assert np.mean(signs == np.where(v["mode"][after] == 1, 1, -1)) > 0.95


def test_literal_vdp_overflow_is_clamped_and_flagged():
    s = get_scenario("vdp-2mode-flipped", system="vdp-literal")
    res = evaluate(s, NeverScheduler(), LinearEstimator(s.system, s.noise), episodes=10)
    assert res["diverged_episodes"] > 0 and np.isfinite(res["cost_mean"])


def test_discounted_cost_by_hand(pend):
    d = draw(pend, 2, 3, seed=0)
    r = simulate(pend, AlwaysScheduler(), LinearEstimator(pend.system, pend.noise), d)
    assert torch.allclose(discounted_cost(r, 45.0, 0.5), torch.full((2,), 45 * (1 + 0.5 + 0.25), dtype=torch.float64))


def test_x0_is_uniform_on_minus_one_to_one(pend):
    """x0 ~ U[-1, 1]^n (Algorithm 1); fails for U[0, 1] (the mutant drops ``* 2 - 1``)."""
    x0 = draw(pend, 4000, 1, seed=5).x0
    assert -1.0 <= float(x0.min()) < -0.99 and 0.99 < float(x0.max()) <= 1.0
    assert abs(float((x0 < 0).float().mean()) - 0.5) < 0.03 and abs(float(x0.mean())) < 0.03


def test_the_bootstrap_error_at_the_cut_is_the_next_steps_lookahead_error(pend):
    """``e_next`` (the critic's input at the truncation) is ``x_T - xhat_T`` with the *prior* the
    estimator predicts for T, exactly the error the scheduler would see at step T. Fails when it is
    computed from the posterior of step T - 1 (``x - post``)."""
    full = draw(pend, 6, 31, seed=2)
    cut = type(full)(full.x0, full.w[:30], full.mode[:30], full.u[:30], full.seed)
    est = LinearEstimator(pend.system, pend.noise)
    short, longer = simulate(pend, PeriodicScheduler(4), est, cut), simulate(pend, PeriodicScheduler(4), est, full)
    assert torch.equal(short.e, longer.e[:30])
    assert torch.equal(short.e_next, longer.e[30])
    assert not torch.equal(short.e_next, longer.x[30] - short.xhat[29])


class ConstantProbability:
    """A scheduler that transmits with probability ``p`` at every step."""

    def __init__(self, p: float):
        self.p = p

    def transmit_prob(self, e, t, aoi):
        return torch.full((e.shape[0],), self.p)


def test_sampled_decisions_transmit_when_the_uniform_is_below_p(pend):
    """``sample=True`` (training) transmits on ``u_t < p``: with p = 0.2 exactly where the pre-drawn
    uniform is below 0.2 (about a fifth of the steps); greedy decisions (p > 0.5) never transmit.
    Fails for ``u > p`` (transmitting with probability 1 - p)."""
    d = draw(pend, 40, 50, seed=4)
    est = LinearEstimator(pend.system, pend.noise)
    sampled = simulate(pend, ConstantProbability(0.2), est, d, sample=True)
    assert torch.equal(sampled.delta.bool(), d.u < 0.2)
    assert 0.15 < float(sampled.delta.mean()) < 0.25
    assert float(simulate(pend, ConstantProbability(0.2), est, d).delta.sum()) == 0.0


def test_the_linear_estimator_is_the_expected_next_state():
    """``E_w f(xhat, w) = f(xhat, 0) + G E[w]``: on Van der Pol, where the noise enters scaled by eps
    (G = 0.05 I), it is the step at w = E[w] (f is affine in w). Fails without G (the pendulum, G = I,
    cannot tell)."""
    vdp = get_scenario("vdp-2mode")
    xhat = torch.randn(20, 2, generator=torch.Generator().manual_seed(0)) * 3
    aoi = torch.randint(0, 50, (20,))
    mean_w = vdp.noise.mean().float().expand(20, 2)
    got = LinearEstimator(vdp.system, vdp.noise)(xhat, aoi)
    assert torch.allclose(got, vdp.system.step(xhat, mean_w), atol=1e-5)
    assert not torch.allclose(got, vdp.system.step(xhat, torch.zeros(20, 2)) + mean_w, atol=1e-2)


def test_the_age_features_are_bounded_for_any_age():
    """One-hot below AOI_ONEHOT, then ``min(aoi, AOI_CAP) / AOI_CAP``: every age past AOI_CAP (a 500-step
    evaluation after 80-step training) reads as AOI_CAP. Fails for an unbounded ramp ``aoi / AOI_CAP``."""
    from calm_viz.policies import AOI_CAP, AOI_ONEHOT, aoi_features
    ages = torch.tensor([0, 3, AOI_ONEHOT, AOI_CAP, AOI_CAP + 1, 500, 10 ** 6])
    f = aoi_features(ages)
    assert f.shape == (7, AOI_ONEHOT + 1) and float(f.max()) <= 1.0
    assert torch.equal(f[0, :AOI_ONEHOT], torch.eye(AOI_ONEHOT)[0]) and torch.equal(f[1, :AOI_ONEHOT], torch.eye(AOI_ONEHOT)[3])
    assert float(f[2:, :AOI_ONEHOT].sum()) == 0.0
    assert f[2, -1].item() == pytest.approx(AOI_ONEHOT / AOI_CAP)
    assert torch.equal(f[3], f[4]) and torch.equal(f[3], f[6]) and f[3, -1].item() == 1.0
