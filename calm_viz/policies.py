"""Schedulers (when to transmit) and estimators (how to predict between transmissions).

Protocols, as the rollout core calls them on batches of N episodes:

* a **scheduler** gives ``transmit_prob(e, t, aoi) -> (N,)`` in [0, 1]: the probability of
  transmitting given the lookahead error ``e`` (N, n), the step ``t`` and the age of information
  ``aoi`` (N,) before the decision. The rollout transmits on ``p > 0.5`` (greedy) or ``u < p``
  (sampled, with a pre-drawn uniform u); for the deterministic baselines both agree.
* an **estimator** is called as ``estimator(xhat, aoi) -> xhat_next`` on silence: the prior for the
  next step from the current posterior ``xhat`` (N, n) and ``aoi = t - t_last`` (N,).

The ``linear`` estimator is filterpy's ``update(None)`` made concrete: silence is treated as missing
data, so the estimator predicts ``E_w f(xhat, w) = f(xhat, 0) + G E[w]`` whatever the silence
means. That is exactly the baseline CALM improves on by learning the residual ``xi(xhat, aoi)``.
"""

from __future__ import annotations

import torch
from torch import nn

from .noise import GaussianMixture
from .systems import System

AOI_ONEHOT = 8
"""The learned estimator sees aoi one-hot for aoi < AOI_ONEHOT ..."""
AOI_CAP = 64
"""... and min(aoi, AOI_CAP) / AOI_CAP, so any horizon (e.g. 500 > training 80) is in range."""


# ----------------------------------------------------------------------------------------- schedulers
class AlwaysScheduler:
    """Transmit at every step."""

    spec = "always"

    def transmit_prob(self, e, t, aoi):
        return torch.ones(e.shape[0])


class NeverScheduler:
    """Never transmit (open-loop prediction from xhat_0 = 0)."""

    spec = "never"

    def transmit_prob(self, e, t, aoi):
        return torch.zeros(e.shape[0])


class PeriodicScheduler:
    """Open loop: transmit at t = k, 2k, 3k, ... (``k`` an int, or a (N,) tensor for sweeps).

    t = 0 is never a transmission (the prior E[x0] = 0 is already good), so k = 1 sends 499 of 500.
    """

    def __init__(self, k):
        k_t = torch.as_tensor(k)
        if (k_t < 1).any():
            raise ValueError(f"periodic: period k must be an integer >= 1, got {k}")
        self.k = k_t.long()
        self.spec = f"periodic:{int(self.k)}" if self.k.ndim == 0 else "periodic:sweep"

    def transmit_prob(self, e, t, aoi):
        if t == 0:
            return torch.zeros(e.shape[0])
        return (t % self.k == 0).float().expand(e.shape[0])


class ThresholdScheduler:
    """Event-triggered: transmit when ``||e||^2 >= tau`` (``tau`` a float, or a (N,) tensor)."""

    def __init__(self, tau):
        tau_t = torch.as_tensor(tau, dtype=torch.float32)
        if not torch.isfinite(tau_t).all() or (tau_t < 0).any():
            raise ValueError(f"threshold: tau must be a finite number >= 0, got {tau}")
        self.tau = tau_t
        self.spec = f"threshold:{float(self.tau):g}" if self.tau.ndim == 0 else "threshold:sweep"

    def transmit_prob(self, e, t, aoi):
        return ((e * e).sum(-1) >= self.tau).float()


def forward_linears(net: nn.Sequential, h: torch.Tensor, start: int = 0) -> torch.Tensor:
    """``net(h)`` for an :func:`mlp`, from its Linear number ``start`` on, without per-module call
    overhead (the rollout calls the networks 500 times per episode batch; this is ~2x faster at
    small batches and gives the same numbers: ``nn.Linear`` is this same addmm)."""
    linears = net.linears
    lead = h.shape[:-1]
    h = h.reshape(-1, h.shape[-1])
    last = len(linears) - 1
    for i in range(start, last + 1):
        lin = linears[i]
        h = torch.addmm(lin.bias, h, lin.weight.t())
        if i < last:
            h = h.relu_()
    return h.reshape(*lead, h.shape[-1])


def mlp(n_in: int, n_out: int, hidden: int, layers: int) -> nn.Sequential:
    mods: list[nn.Module] = []
    width = n_in
    for _ in range(layers):
        mods += [nn.Linear(width, hidden), nn.ReLU()]
        width = hidden
    mods.append(nn.Linear(width, n_out))
    net = nn.Sequential(*mods)
    object.__setattr__(net, "linears", tuple(m for m in mods if isinstance(m, nn.Linear)))  # not registered twice
    return net


class LearnedScheduler(nn.Module):
    """Bernoulli policy on the lookahead error: ``p = sigmoid(net(e / e_scale))``.

    It sees only ``e`` (what the sensor knows); ``e_scale`` (n,) is a fixed input scaling.
    """

    spec = "learned"

    def __init__(self, dim: int, hidden: int = 64, layers: int = 2, e_scale=None):
        super().__init__()
        self.dim, self.hidden, self.layers = dim, hidden, layers
        self.net = mlp(dim, 1, hidden, layers)
        self.register_buffer("e_scale", torch.ones(dim) if e_scale is None else torch.as_tensor(e_scale, dtype=torch.float32))

    def logits(self, e: torch.Tensor) -> torch.Tensor:
        return forward_linears(self.net, e / self.e_scale).squeeze(-1)

    def transmit_prob(self, e, t=None, aoi=None):
        return torch.sigmoid(self.logits(e))


# ----------------------------------------------------------------------------------------- estimators
class ZeroMeanEstimator:
    """``f(xhat, 0)``: ignores both silence and the noise mean."""

    spec = "zero-mean"

    def __init__(self, system: System):
        self.system = system

    def __call__(self, xhat, aoi):
        return self.system.predict(xhat)


class LinearEstimator:
    """``E_w f(xhat, w) = f(xhat, 0) + G E[w]``: the "best Kalman filter" that ignores silence.

    For the additive-noise systems G = I, i.e. ``f(xhat, 0) + E[w]``; for Van der Pol G = eps I.
    """

    spec = "linear"

    def __init__(self, system: System, noise: GaussianMixture):
        self.system = system
        self.offset = (system.noise_gain.double() @ noise.mean()).float()

    def __call__(self, xhat, aoi):
        return self.system.predict(xhat, plus=self.offset.expand_as(xhat))


def aoi_features(aoi: torch.Tensor) -> torch.Tensor:
    """(...) integer ages -> (..., AOI_ONEHOT + 1) features, bounded for any age."""
    onehot = nn.functional.one_hot(aoi.clamp(max=AOI_ONEHOT).long(), AOI_ONEHOT + 1)[..., :AOI_ONEHOT].float()
    ramp = (aoi.clamp(max=AOI_CAP).float() / AOI_CAP).unsqueeze(-1)
    return torch.cat((onehot, ramp), dim=-1)


class ResidualEstimator(nn.Module):
    """CALM's estimator on silence: ``xhat_{t+1} = f(xhat, 0) + xi(xhat, aoi)``.

    ``xi = G E[w] + net([xhat / x_scale, aoi_features(aoi)])`` with the net's last layer zeroed at
    initialisation, so the untrained estimator *is* the ``linear`` baseline.
    """

    spec = "learned"

    def __init__(self, system: System, noise: GaussianMixture, hidden: int = 64, layers: int = 2, x_scale=None):
        super().__init__()
        self.system = system
        self.dim, self.hidden, self.layers = system.dim, hidden, layers
        self.net = mlp(system.dim + AOI_ONEHOT + 1, system.dim, hidden, layers)
        nn.init.zeros_(self.net[-1].weight)
        nn.init.zeros_(self.net[-1].bias)
        self.register_buffer("offset", (system.noise_gain.double() @ noise.mean()).float())
        self.register_buffer("x_scale", torch.ones(system.dim) if x_scale is None else torch.as_tensor(x_scale, dtype=torch.float32))
        self.register_buffer("aoi_basis", aoi_features(torch.arange(AOI_CAP + 1)), persistent=False)

    def residual(self, xhat, aoi):
        # Equal to net(cat(xhat / x_scale, aoi_features(aoi))), computed with the first layer split:
        # the aoi part is a lookup in a (AOI_CAP + 1, hidden) table, which is much faster per step.
        first = self.net[0]
        n = self.dim
        table = torch.addmm(first.bias, self.aoi_basis, first.weight[:, n:].T)
        h = torch.addmm(table.index_select(0, aoi.clamp(max=AOI_CAP)), xhat, (first.weight[:, :n] / self.x_scale).T)
        return self.offset + forward_linears(self.net, h.relu_(), start=1)

    def forward(self, xhat, aoi):
        return self.system.predict(xhat, plus=self.residual(xhat, aoi))
