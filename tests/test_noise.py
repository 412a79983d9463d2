import math

import pytest
import torch

from calm_viz.noise import GaussianMixture, diag
from calm_viz.scenarios import PRESET_NAMES, get_scenario


def test_sampler_matches_analytic_moments():
    gm = get_scenario("pendulum-3mode").noise
    w, modes = gm.sample((200_000,), torch.Generator().manual_seed(1))
    assert w.shape == (200_000, 2) and modes.shape == (200_000,)
    mean, cov = gm.mean(), gm.covariance()
    emp_mean = w.double().mean(0)
    emp_cov = torch.cov(w.double().T)
    se = (torch.diagonal(cov) / w.shape[0]).sqrt()
    assert ((emp_mean - mean).abs() < 5 * se).all()
    assert (emp_cov - cov).abs().max() < 0.05 * cov.abs().max()
    freq = torch.bincount(modes, minlength=3).double() / modes.numel()
    assert (freq - gm.weights).abs().max() < 0.01


def test_sampling_is_seeded():
    gm = get_scenario("vdp-2mode").noise
    a, _ = gm.sample((50,), torch.Generator().manual_seed(3))
    b, _ = gm.sample((50,), torch.Generator().manual_seed(3))
    c, _ = gm.sample((50,), torch.Generator().manual_seed(4))
    assert torch.equal(a, b) and not torch.equal(a, c)


def test_mean_and_posterior():
    gm = GaussianMixture([0.3, 0.7], [[-3, -3], [3, 3]], [diag(0.5, 0.5)] * 2)
    assert torch.allclose(gm.mean(), torch.tensor([1.2, 1.2], dtype=torch.float64))
    post = gm.posterior(torch.tensor([[3.0, 3.0], [-3.0, -3.0], [0.0, 0.0]]))
    assert post[0, 1] > 0.999 and post[1, 0] > 0.999
    # at the midpoint the likelihoods are equal, so the posterior is the prior
    assert torch.allclose(post[2], torch.tensor([0.3, 0.7], dtype=torch.float64), atol=1e-9)


@pytest.mark.parametrize("kwargs, field", [
    (dict(weights=[0.5, float("nan")]), r"weights\[1\] must be finite"),
    (dict(weights=[1.2, -0.2]), r"weights\[1\] must be >= 0"),
    (dict(weights=[0.5, 0.6]), "weights must sum to 1"),
    (dict(weights=[[0.5, 0.5]]), "weights must be a non-empty 1-D"),
    (dict(means=[[0, 0]]), r"means must have shape \(2, n\)"),
    (dict(means=[[0, 0], [float("inf"), 0]]), r"means\[1\] must be finite"),
    (dict(covs=[diag(1, 1)]), "covs must have shape"),
    (dict(covs=[diag(1, 1), [[1, 0.5], [0.2, 1]]]), r"covs\[1\] must be symmetric"),
    (dict(covs=[diag(1, -1), diag(1, 1)]), r"covs\[0\] must be positive definite"),
    (dict(covs=[diag(1, 1), [[1, 2], [2, 1]]]), r"covs\[1\] must be positive definite"),
    (dict(weights="ab"), "weights must be numeric"),
])
def test_bad_mixtures_name_the_field(kwargs, field):
    good = dict(weights=[0.5, 0.5], means=[[0, 0], [1, 1]], covs=[diag(1, 1), diag(1, 1)])
    good.update(kwargs)
    with pytest.raises(ValueError, match=field):
        GaussianMixture(**good)


def test_normalized_constructor():
    gm = GaussianMixture.normalized([1, 3], [[0, 0], [1, 1]], [diag(1, 1)] * 2)
    assert torch.allclose(gm.weights, torch.tensor([0.25, 0.75], dtype=torch.float64))
    with pytest.raises(ValueError, match="all zero"):
        GaussianMixture.normalized([0, 0], [[0, 0], [1, 1]], [diag(1, 1)] * 2)
    with pytest.raises(ValueError, match=r"weights\[0\] must be >= 0"):
        GaussianMixture.normalized([-1, 2], [[0, 0], [1, 1]], [diag(1, 1)] * 2)


def test_presets_are_the_papers():
    assert len(PRESET_NAMES) == 9
    s = get_scenario("tracking-4mode-lam40")
    assert s.lam == 40 and s.noise.n_modes == 4
    assert torch.allclose(s.noise.weights, torch.tensor([0.4, 0.3, 0.2, 0.1], dtype=torch.float64))
    b = get_scenario("boeing747-2mode")
    assert torch.allclose(b.noise.covs[0], torch.diag(torch.tensor([0.1, 0.2, 0.3, 0.4], dtype=torch.float64)))
    assert torch.allclose(b.noise.covs[1], torch.diag(torch.tensor([0.4, 0.1, 0.3, 0.2], dtype=torch.float64)))
    f = get_scenario("vdp-2mode-flipped")
    assert f.noise.weights.tolist() == [0.7, 0.3] and f.lam == 0.7
    assert get_scenario("vdp-2mode", system="vdp-literal").system.may_diverge
    with pytest.raises(ValueError, match="weights: scenario 'vdp-2mode' has 2 modes, got 3"):
        get_scenario("vdp-2mode", weights=[1, 1, 1])
    with pytest.raises(ValueError, match="lam must be"):
        get_scenario("vdp-2mode", lam=-1)
    assert math.isclose(get_scenario("pendulum-2mode", lam=10).lam, 10)


def test_each_mode_is_drawn_with_its_own_covariance():
    """Per mode, the sample covariance is Sigma_k = L L^T (fails when drawn as L^T z, whose covariance
    is L^T L: a correlated mode such as pendulum-3mode's second, [[1, 0.8], [0.8, 1]], comes out
    [[1.64, 0.48], [0.48, 0.36]]; the mixture-level moments hide it under the spread of the means)."""
    gm = get_scenario("pendulum-3mode").noise
    w, modes = gm.sample((100_000,), torch.Generator().manual_seed(2))
    for k in range(gm.n_modes):
        wk = w[modes == k].double()
        assert (wk.mean(0) - gm.means[k]).abs().max() < 0.03, k
        assert (torch.cov(wk.T) - gm.covs[k]).abs().max() < 0.05, k
