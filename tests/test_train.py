"""Training with tiny budgets: it must still learn, be deterministic, stop, and survive NaNs."""

import threading

import numpy as np
import pytest
import torch

from calm_viz.metrics import evaluate, threshold_front, best_of, visited_errors
from calm_viz.policies import LinearEstimator
from calm_viz.rollout import draw
from calm_viz.scenarios import get_scenario
from calm_viz.train import VALIDATION_SEED, Trainer, clipped_surrogate, gae, get_budget, train

SMALL = dict(pretrain_iters=10, outer_iters=1, ppo_iters=5, est_iters=30, n_envs=64, est_batch=128,
             val_episodes=64, val_horizon=320, hidden=32, starts="paper")
"""Algorithm 1's start alone: what the pair knows, it learned. (With every start, the fitted offset +
threshold start wins here untrained, and these checks would pass with learning broken;
test_multi_start_keeps_the_best_start_and_records_it checks the choice among starts.)"""
TINIER = dict(n_envs=16, est_batch=16, horizon=20, val_episodes=16, val_horizon=80, hidden=8)
"""Overrides that keep a tiny run near a second (for checks of plumbing, not of learning)."""


@pytest.fixture(scope="module")
def pend():
    return get_scenario("pendulum-2mode")


@pytest.fixture(scope="module")
def trained(pend):
    return train(pend, get_budget("fast", **SMALL), seed=0)


def test_trained_pair_beats_untrained_and_best_threshold_baseline(pend, trained):
    assert trained.status == "finished" and trained.pair.meta["start"] == "linear (paper)"
    pair = trained.pair
    ours = evaluate(pend, pair.scheduler, pair.estimator, episodes=100, seed=0)
    untrained = Trainer(pend, get_budget("fast", **SMALL), seed=0).pair  # the same run before any update
    base = evaluate(pend, untrained.scheduler, untrained.estimator, episodes=100, seed=0)
    lin = LinearEstimator(pend.system, pend.noise)
    best_thr = best_of(threshold_front(pend, lin, taus=np.geomspace(10, 80, 16), episodes=100, seed=0).front(pend.lam))
    assert ours["cost_mean"] < 0.7 * base["cost_mean"], (ours, base)
    assert ours["cost_mean"] < 0.85 * best_thr["cost_mean"], (ours, best_thr)


def test_silence_that_speaks(pend, trained):
    """Errors produced by the likely mode (3, 3) meet silence; the unlikely (-3, -3) gets a transmission."""
    pair = trained.pair
    _, rec = evaluate(pend, pair.scheduler, pair.estimator, episodes=100, seed=1, return_record=True)
    v = visited_errors(rec, max_points=10 ** 9)
    fresh = v["aoi"] == 1  # one step after a transmission: the error is one noise draw
    likely, unlikely = fresh & (v["mode"] == 1), fresh & (v["mode"] == 0)
    assert likely.sum() > 100 and unlikely.sum() > 50
    assert v["delta"][likely].mean() < 0.1
    assert v["delta"][unlikely].mean() > 0.9
    # the learned estimator adds (about) the likely mode's mean right after a transmission
    xi = pair.estimator.residual(torch.zeros(1, 2), torch.zeros(1, dtype=torch.long))[0]
    assert xi.min() > 2.0


def test_same_seed_same_weights_bit_for_bit(pend):
    cfg = get_budget("tiny", pretrain_iters=2, ppo_iters=2, est_iters=3, **TINIER)  # every start, few iterations
    a = train(pend, cfg, seed=5).pair
    b = train(pend, cfg, seed=5).pair
    c = train(pend, cfg, seed=6).pair
    for m1, m2 in ((a.scheduler, b.scheduler), (a.estimator, b.estimator)):
        for (k, v1), v2 in zip(m1.state_dict().items(), m2.state_dict().values()):
            assert torch.equal(v1, v2), k
    assert not torch.equal(a.scheduler.net[0].weight, c.scheduler.net[0].weight)
    assert a.meta["seed"] == 5 and a.meta["config"]["budget"] == "tiny"


def test_progress_reports_and_stop_within_an_iteration(pend):
    stop = threading.Event()
    seen = []

    def cb(p):
        seen.append(p)
        if p["phase"] == "pretrain" and p["iteration"] == 2:
            stop.set()

    res = train(pend, get_budget("fast", n_envs=32, est_batch=32, val_episodes=16, horizon=12, val_horizon=50),
                callback=cb, stop=stop)
    assert res.status == "stopped" and "kept the best pair" in res.message
    assert seen[-1]["phase"] == "done" and seen[-2]["iteration"] == 2
    keys = {"start", "outer", "phase", "J", "transmission_rate", "approx_kl", "clip_frac", "entropy", "explained_var",
            "steps_per_s", "eta_s", "fraction"}
    assert keys <= seen[1].keys() and seen[1]["approx_kl"] is not None and seen[1]["steps_per_s"] > 0


class StopAt(threading.Event):
    """A stop that says yes from its ``at``-th question on, counting the questions and where they came
    from (the function that asked, or the one that called ``check_interrupt``)."""

    def __init__(self, at: int):
        super().__init__()
        self.at, self.asked = at, []

    def is_set(self):
        import traceback
        stack = [f.name for f in traceback.extract_stack()[:-1]]
        self.asked.append(stack[-2] if stack[-1] == "check_interrupt" else stack[-1])
        return len(self.asked) >= self.at


def test_a_stop_ends_training_within_a_rollout_step_or_a_minibatch_and_drops_that_iteration(pend):
    cfg = get_budget("fast", pretrain_iters=1, outer_iters=1, ppo_iters=1, est_iters=1, **TINIER)
    # asked once per iteration, at each of the rollout's 20 steps, before each of PPO's 16 minibatches
    # and at each of the validation's 80 steps (pretrain is PPO): at 5 in the pretrain rollout, at 30 in
    # its PPO update, at 80 in its validation, at 240 in the estimator's rollout (after pretrain and the
    # scheduler's iteration, 1 + 20 + 16 + 80 each, and the estimator's own 1)
    for at, where, done in ((5, "simulate", 0), (30, "ppo_update", 0), (80, "simulate", 0), (240, "simulate", 2)):
        trainer = Trainer(pend, cfg, seed=3)
        start = trainer.snapshot()
        stop = StopAt(at)
        res = trainer.run(stop=stop)
        assert res.status == "stopped" and len(stop.asked) == at and stop.asked[-1] == where, (at, stop.asked[-3:])
        assert res.pair.meta["done_iterations"] == done
        if done == 0:  # the half-done update is dropped: the pair is the one validated at the start
            for (k, v), v0 in zip(res.pair.scheduler.state_dict().items(), start[0].values()):
                assert torch.equal(v, v0), k
    # ppo_update asks before each minibatch: a yes before the first changes nothing
    from calm_viz.rollout import Interrupted, interruptible
    from calm_viz.train import ppo_update
    net = torch.nn.Linear(1, 1)
    before = [p.detach().clone() for p in net.parameters()]
    batch = {"d": torch.ones(8), "logp": torch.zeros(8), "adv": torch.ones(8), "ret": torch.zeros(8)}
    with pytest.raises(Interrupted), interruptible(lambda: True):
        ppo_update(cfg, torch.Generator().manual_seed(0), batch, lambda idx: net(torch.ones(len(idx), 1))[:, 0],
                   lambda idx: torch.zeros(len(idx)), list(net.parameters()), torch.optim.SGD(net.parameters(), lr=1.0))
    assert all(torch.equal(a, b) for a, b in zip(before, net.parameters()))


def test_nan_stops_training_and_keeps_last_good_pair(pend):
    def poison(p):
        if p["phase"] == "pretrain" and p["iteration"] == 2:
            with torch.no_grad():
                trainer.pair.estimator.net[0].weight.fill_(float("nan"))

    trainer = Trainer(pend, get_budget("tiny"), seed=0)
    res = trainer.run(callback=poison)
    assert res.status == "failed" and "NaN" in res.message
    assert all(torch.isfinite(p).all() for p in res.pair.estimator.parameters())
    out = evaluate(pend, res.pair.scheduler, res.pair.estimator, episodes=8, horizon=100)
    assert np.isfinite(out["cost_mean"])


def test_warm_start_begins_where_the_init_pair_is(pend, trained):
    target = pend.with_lam(60.0)
    cfg = get_budget("tiny")
    res = train(target, cfg, seed=0, init=trained.pair)
    assert res.pair.meta["warm_start"] is True
    start = res.history[0]
    assert start["phase"] == "start"
    val = draw(target, cfg.val_episodes, cfg.val_horizon, seed=VALIDATION_SEED)
    expected = evaluate(target, trained.pair.scheduler, trained.pair.estimator, draws=val)["cost_mean"]
    assert start["J"] == pytest.approx(expected, rel=1e-9)
    # no pre-training on a warm start, and the init pair itself is left untouched
    assert all(h["phase"] != "pretrain" for h in res.history)
    assert res.pair.scheduler is not trained.pair.scheduler
    assert evaluate(target, trained.pair.scheduler, trained.pair.estimator, draws=val)["cost_mean"] == expected


def test_gae_bootstraps_at_the_truncation_and_weighs_by_gae_lambda():
    r = torch.tensor([[1.0], [1.0]])
    v = torch.tensor([[0.0], [0.5]])
    adv, ret = gae(r, v, torch.tensor([10.0]), gamma=0.5, gae_lambda=0.5)
    # by hand: delta_1 = 1 + 0.5 * 10 - 0.5 = 5.5, delta_0 = 1 + 0.5 * 0.5 - 0 = 1.25,
    # A_1 = 5.5, A_0 = delta_0 + gamma * gae_lambda * A_1 = 1.25 + 0.25 * 5.5
    assert adv[1, 0].item() == pytest.approx(5.5)
    assert adv[0, 0].item() == pytest.approx(1.25 + 0.25 * 5.5)
    assert ret[0, 0].item() == pytest.approx(1.25 + 0.25 * 5.5)  # returns = advantages + values
    assert ret[1, 0].item() == pytest.approx(6.0)


def test_the_clipped_surrogate_takes_the_pessimistic_bound():
    """By hand, with eps 0.2: r = 1.5, A = +1 -> min(1.5, 1.2) = 1.2; r = 0.5, A = -1 -> min(-0.5, -0.8)
    = -0.8; inside the clip range the plain r A. Fails with torch.max instead of torch.min (the
    optimistic bound, which lets one update move the policy without limit)."""
    ratio = torch.tensor([1.5, 0.5, 1.1, 0.5])
    adv = torch.tensor([1.0, -1.0, 2.0, 1.0])
    per_sample = torch.tensor([1.2, -0.8, 2.2, 0.5])
    assert clipped_surrogate(ratio, adv, 0.2).item() == pytest.approx(-per_sample.mean().item())
    assert clipped_surrogate(ratio[:1], adv[:1], 0.2).item() == pytest.approx(-1.2)
    assert clipped_surrogate(ratio[1:2], adv[1:2], 0.2).item() == pytest.approx(0.8)


def test_the_entropy_bonus_raises_the_entropy(pend):
    """With no advantage to follow and no value loss, a PPO update only follows the entropy bonus: the
    scheduler's decisions get less certain. Fails when the bonus enters the loss as a penalty."""
    from torch.distributions import Bernoulli

    cfg = get_budget("tiny", **TINIER, ent_coef=0.5, vf_coef=0.0, ppo_epochs=2, minibatches=1, lr=1e-4)
    trainer = Trainer(pend, cfg, seed=0)
    batch, _ = trainer.collect()
    batch["adv"] = torch.zeros_like(batch["adv"])

    def entropy():
        with torch.no_grad():
            return Bernoulli(logits=trainer.pair.scheduler.logits(batch["e"])).entropy().mean().item()
    before = entropy()
    trainer.ppo_update(batch)
    assert entropy() > before


@pytest.mark.parametrize("bad, field", [(dict(horizon=0), "horizon"), (dict(gamma=1.5), "gamma"),
                                        (dict(lr=float("nan")), "lr"), (dict(pretrain_iters=-1), "pretrain_iters"),
                                        (dict(val_horizon=100), "val_horizon"), (dict(starts="some"), "starts"),
                                        (dict(est_inputs="x"), "est_inputs")])
def test_bad_config_names_the_field(bad, field):
    with pytest.raises(ValueError, match=f"TrainConfig.{field}"):
        get_budget("tiny", **bad)


def test_multi_start_keeps_the_best_start_and_records_it(pend):
    """At lambda 2 the paper's start stays always-transmit; the offset starts find the silent mode and win."""
    low = pend.with_lam(2.0)
    res = train(low, get_budget("tiny", **TINIER), seed=0)
    meta = res.pair.meta
    assert meta["start"].startswith("offset + threshold")
    assert meta["validation_J"] == min(v for v in meta["starts"].values() if v is not None)
    assert meta["starts"]["always transmit"] > meta["validation_J"] * 1.2
    out = evaluate(low, res.pair.scheduler, res.pair.estimator, episodes=64, seed=0)
    assert out["transmission_rate"] < 0.7 and out["cost_mean"] < 0.8 * 2.0 * sum(0.9999 ** t for t in range(500))
