"""The offset + threshold baseline's least-squares step (:func:`calm_viz.baselines.refit`) on a record
built by hand, where every residual is known."""

from __future__ import annotations

import warnings
from types import SimpleNamespace

import pytest
import torch

from calm_viz.baselines import MIN_COUNT, refit
from calm_viz.policies import AOI_CAP
from calm_viz.systems import linear_system

OFFSETS = [1.0, 2.0, 3.0, 4.0, 5.0]
"""The residual x_{t+1} - f(xhat_t, 0) at age t (the record's age after the decision at t is t)."""
EPISODES = 30
SENT_AT_3 = 20
"""Episodes that transmit at step 3: the prediction of step 2 is then not used, and age 2 keeps
EPISODES - SENT_AT_3 = 10 < MIN_COUNT silent samples."""


@pytest.fixture(scope="module")
def refitted():
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")  # a random walk is not asymptotically stable
        walk = linear_system("walk", [[1.0]])  # f(x, 0) = x
    T = len(OFFSETS) + 1
    xhat = torch.randn(T, EPISODES, 1, generator=torch.Generator().manual_seed(0))
    x = torch.zeros(T, EPISODES, 1)
    for t, c in enumerate(OFFSETS):
        x[t + 1] = xhat[t] + c
    delta = torch.zeros(T, EPISODES)
    delta[3, :SENT_AT_3] = 1.0
    aoi = torch.arange(T).unsqueeze(1).expand(T, EPISODES)
    record = SimpleNamespace(x=x, xhat=xhat, delta=delta, aoi=aoi)
    start = torch.full((1, AOI_CAP + 1, 1), -7.0)
    return refit(walk, record, start, blocks=1)[0, :, 0]


def test_each_age_gets_the_mean_residual_of_its_silent_next_steps(refitted):
    """Offsets 1, 2, 4, 5 at ages 0, 1, 3, 4. Fails when the offsets are fitted to age + 1 (they
    come out one age late), or when the mask is inverted (the transmitted steps, whose prediction is
    never used, are fitted instead)."""
    assert MIN_COUNT > EPISODES - SENT_AT_3 and EPISODES >= MIN_COUNT
    assert refitted[[0, 1, 3, 4]].tolist() == pytest.approx([1.0, 2.0, 4.0, 5.0])


def test_an_age_with_too_few_silent_samples_keeps_the_previous_ages_offset(refitted):
    """Age 2 has 10 silent samples (< MIN_COUNT 20): it keeps age 1's new offset (2, not its own mean
    3); the ages never seen keep age 4's (5, not 0 or the start's -7). Fails without the MIN_COUNT
    fallback."""
    assert refitted[2].item() == pytest.approx(2.0)
    assert refitted[5:].tolist() == pytest.approx([5.0] * (AOI_CAP + 1 - 5))


def test_the_linear_start_stays_the_linear_estimator_and_the_others_are_refitted():
    """The first start keeps G E[w] at every age (so the family contains threshold + linear); the
    mixture-mean and mode starts are refitted. Fails when ``fixed`` is inverted."""
    from calm_viz.baselines import LINEAR_START, fit, start_offsets
    from calm_viz.scenarios import get_scenario

    s = get_scenario("pendulum-2mode")
    names, starts = start_offsets(s)
    fitted = fit(s, taus=[2.0, 20.0], episodes=32, iters=1)
    assert fitted.starts[0] == LINEAR_START == names[0]
    assert torch.equal(fitted.offsets[0], starts[0].expand_as(fitted.offsets[0]))
    for k in range(1, len(names)):
        assert not torch.equal(fitted.offsets[k], starts[k].expand_as(fitted.offsets[k])), names[k]


def test_the_starts_are_the_linear_estimator_the_mixture_mean_and_each_modes_mean_through_G():
    """Van der Pol's noise enters scaled by eps (G = 0.05 I): the start "silence means mode m" is
    G mu_m, not mu_m. Fails when the mode starts leave out G."""
    from calm_viz.baselines import start_offsets
    from calm_viz.scenarios import get_scenario

    s = get_scenario("vdp-2mode")
    G = s.system.noise_gain.double()
    names, rows = start_offsets(s)
    assert names[1:] == ("mixture mean", "mode 1 mean", "mode 2 mean")
    expected = torch.stack([G @ s.noise.mean(), G @ s.noise.mean(), G @ s.noise.means[0], G @ s.noise.means[1]])
    assert torch.allclose(rows.double(), expected, atol=1e-6)
    assert not torch.allclose(rows[2].double(), s.noise.means[0], atol=1e-3)
