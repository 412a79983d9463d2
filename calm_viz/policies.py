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

from dataclasses import dataclass, field
from typing import TYPE_CHECKING, Protocol, runtime_checkable

import torch
from torch import nn

from .config import ESTIMATOR_INPUTS, HIDDEN, LAYERS, Bound, check_type, from_array_library, plain, show_value
from .noise import GaussianMixture, check_noise
from .systems import DIM, System

if TYPE_CHECKING:  # a pair records its scenario; the scenarios module builds on this one
    from .scenarios import Scenario

AOI_ONEHOT = 8
"""The learned estimator sees aoi one-hot for aoi < AOI_ONEHOT ..."""
AOI_CAP = 64
"""... and min(aoi, AOI_CAP) / AOI_CAP, so any horizon (e.g. 500 > training 80) is in range."""


@runtime_checkable
class Scheduler(Protocol):
    """When to transmit: ``transmit_prob(e (N, n), t, aoi (N,)) -> (N,)`` probabilities in [0, 1]."""

    def transmit_prob(self, e: torch.Tensor, t: int, aoi: torch.Tensor) -> torch.Tensor: ...


@runtime_checkable
class Estimator(Protocol):
    """How to predict on silence: ``estimator(xhat (N, n), aoi (N,)) -> xhat_next (N, n)``."""

    def __call__(self, xhat: torch.Tensor, aoi: torch.Tensor) -> torch.Tensor: ...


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


PERIOD_MAX = 10 ** 9
"""The largest period ``k`` of a periodic scheduler (beyond any horizon)."""
TAU_MAX = 1e30
"""The largest threshold ``tau`` (squared error; float32 holds it with room to spare)."""


STANDARD_INTS = (torch.int8, torch.int16, torch.int32, torch.int64, torch.uint8)
"""Integer dtypes torch computes with everywhere; wider unsigned ones (numpy's uint32) go through Python ints."""


def _number_tensor(value, name: str) -> torch.Tensor:
    """``value`` (a number, a list or a tensor of numbers, numpy and torch ones too, not booleans) as a
    tensor, or ValueError naming ``name``."""
    value = plain(value)
    if isinstance(value, bool) or (isinstance(value, torch.Tensor) and value.dtype == torch.bool):
        raise ValueError(f"{name} must be a number, got {show_value(value)}")
    try:
        t = torch.as_tensor(value)
        if t.dtype == torch.float32 and not from_array_library(value):  # Python floats: keep float64's precision
            t = torch.as_tensor(value, dtype=torch.float64)
        if not (t.is_floating_point() or t.is_complex() or t.dtype == torch.bool or t.dtype in STANDARD_INTS):
            t = torch.as_tensor(t.tolist())
    except (TypeError, ValueError, RuntimeError, OverflowError) as exc:
        raise ValueError(f"{name} must be a number, got {show_value(value)} ({str(exc)[:100]})") from None
    if t.dtype == torch.bool or t.is_complex() or not (t.is_floating_point() or t.dtype in STANDARD_INTS):
        raise ValueError(f"{name} must be a number, got {show_value(value)}")
    if t.ndim > 1 or t.numel() == 0:
        raise ValueError(f"{name} must be a number or a 1-D list of numbers, got shape {tuple(t.shape)}")
    return t


class PeriodicScheduler:
    """Open loop: transmit at t = k, 2k, 3k, ... (``k`` an int, or a (N,) tensor for sweeps).

    t = 0 is never a transmission (the prior E[x0] = 0 is already good), so k = 1 sends 499 of 500.
    ``k`` must be an integer in 1..PERIOD_MAX (1.5, NaN or a boolean is a ValueError, not rounded).
    """

    def __init__(self, k):
        k_t = _number_tensor(k, "periodic: period k")
        if k_t.is_floating_point():
            k64 = k_t.double()
            if not torch.isfinite(k64).all() or (k64 != k64.round()).any():
                raise ValueError(f"periodic: period k must be an integer in 1..{PERIOD_MAX}, got {k}")
            if (k64 < 1).any() or (k64 > PERIOD_MAX).any():
                raise ValueError(f"periodic: period k must be an integer in 1..{PERIOD_MAX}, got {k}")
        elif (k_t < 1).any() or (k_t > PERIOD_MAX).any():
            raise ValueError(f"periodic: period k must be an integer in 1..{PERIOD_MAX}, got {k}")
        self.k = k_t.long()
        self.spec = f"periodic:{int(self.k)}" if self.k.ndim == 0 else "periodic:sweep"

    def transmit_prob(self, e, t, aoi):
        if t == 0:
            return torch.zeros(e.shape[0])
        return (t % self.k == 0).float().expand(e.shape[0])


class ThresholdScheduler:
    """Event-triggered: transmit when ``||e||^2 >= tau`` (``tau`` a float, or a (N,) tensor).

    ``tau`` must be a finite number in 0..TAU_MAX (NaN, inf or a boolean is a ValueError).
    """

    def __init__(self, tau):
        raw = _number_tensor(tau, "threshold: tau").double()
        if not torch.isfinite(raw).all() or (raw < 0).any() or (raw > TAU_MAX).any():
            raise ValueError(f"threshold: tau must be a finite number in 0..{TAU_MAX:g}, got {tau}")
        self.tau = (raw + 0.0).float()  # -0.0 is 0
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


THRESHOLD_SHARPNESS = 4.0
"""A scheduler started from a threshold tau has logit THRESHOLD_SHARPNESS at ||e||^2 = 2 tau."""


def _sizes(owner: str, dim, hidden, layers) -> tuple[int, int, int]:
    """A network's (input dimension, width, hidden layers), checked against their bounds."""
    return (DIM.check(f"{owner}.dim", dim), HIDDEN.check(f"{owner}.hidden", hidden),
            LAYERS.check(f"{owner}.layers", layers))


def _scale(value, dim: int, name: str) -> torch.Tensor:
    """An input scaling: ``dim`` positive finite numbers (a list, array or tensor), ones if None."""
    if value is None:
        return torch.ones(dim)
    t = _number_tensor(value, name).float()
    if t.shape != (dim,) or not torch.isfinite(t).all() or (t <= 0).any():
        raise ValueError(f"{name} must be {dim} positive finite numbers (float32), got {str(value)[:80]}")
    return t


class LearnedScheduler(nn.Module):
    """Bernoulli policy on the lookahead error: ``p = sigmoid(net(e / e_scale) + a ||e||^2 + b)``.

    It sees only ``e`` (what the sensor knows); ``e_scale`` (n,) is a fixed input scaling. The
    quadratic head ``(a, b)`` (``quad``, zero by default) lets the class hold every threshold scheduler
    exactly (:meth:`from_threshold`: greedy decisions ``||e||^2 > tau``), so training can start from one.
    """

    spec = "learned"

    def __init__(self, dim: int, hidden: int = 64, layers: int = 2, e_scale=None):
        super().__init__()
        self.dim, self.hidden, self.layers = _sizes("LearnedScheduler", dim, hidden, layers)
        self.net = mlp(self.dim, 1, self.hidden, self.layers)
        self.quad = nn.Parameter(torch.zeros(2))
        self.register_buffer("e_scale", _scale(e_scale, self.dim, "LearnedScheduler.e_scale"))

    def set_threshold(self, tau: float) -> "LearnedScheduler":
        """Become the threshold scheduler ``||e||^2 > tau`` (net output zeroed; tau <= 0: always)."""
        with torch.no_grad():
            last = self.net.linears[-1]
            last.weight.zero_()
            last.bias.zero_()
            if tau <= 1e-9:
                self.quad.copy_(torch.tensor([0.0, 2 * THRESHOLD_SHARPNESS]))
            else:
                self.quad.copy_(torch.tensor([THRESHOLD_SHARPNESS / tau, -THRESHOLD_SHARPNESS]))
        return self

    def logits(self, e: torch.Tensor) -> torch.Tensor:
        out = forward_linears(self.net, e / self.e_scale).squeeze(-1)
        return out + self.quad[0] * (e * e).sum(-1) + self.quad[1]

    def transmit_prob(self, e, t=None, aoi=None):
        return torch.sigmoid(self.logits(e))


# ----------------------------------------------------------------------------------------- estimators
class ZeroMeanEstimator:
    """``f(xhat, 0)``: ignores both silence and the noise mean."""

    spec = "zero-mean"

    def __init__(self, system: System):
        self.system = check_type("ZeroMeanEstimator: system", system, System)

    def __call__(self, xhat, aoi):
        return self.system.predict(xhat)


class LinearEstimator:
    """``E_w f(xhat, w) = f(xhat, 0) + G E[w]``: the "best Kalman filter" that ignores silence.

    For the additive-noise systems G = I, i.e. ``f(xhat, 0) + E[w]``; for Van der Pol G = eps I.
    """

    spec = "linear"

    def __init__(self, system: System, noise: GaussianMixture):
        self.system = check_type("LinearEstimator: system", system, System)
        check_noise("LinearEstimator", noise, system)
        self.offset = (system.noise_gain.double() @ noise.mean()).float()

    def __call__(self, xhat, aoi):
        return self.system.predict(xhat, plus=self.offset.expand_as(xhat))


def aoi_features(aoi: torch.Tensor) -> torch.Tensor:
    """(...) integer ages -> (..., AOI_ONEHOT + 1) features, bounded for any age."""
    onehot = nn.functional.one_hot(aoi.clamp(max=AOI_ONEHOT).long(), AOI_ONEHOT + 1)[..., :AOI_ONEHOT].float()
    ramp = (aoi.clamp(max=AOI_CAP).float() / AOI_CAP).unsqueeze(-1)
    return torch.cat((onehot, ramp), dim=-1)


def aoi_basis() -> torch.Tensor:
    """(AOI_CAP + 1, AOI_ONEHOT + 1): the features of every age a table holds, on the CPU even inside a
    ``torch.device("meta")`` block (a checkpoint's skeleton): there ``one_hot`` runs through torch's Python
    decompositions, and their first use imports ``torch._dynamo`` (about 2.5 s)."""
    return aoi_features(torch.arange(AOI_CAP + 1, device="cpu"))


"""What the residual network reads besides the age of information:

* ``age``: the age only. For linear systems the error dynamics do not depend on xhat, so the optimal
  residual depends on the age alone, and it extrapolates to any state (default for linear systems);
* ``paper``: ``xhat / x_scale`` as in the paper's ``xi(xhat, aoi)`` (unbounded: a drifting state
  leaves the range seen in training);
* ``bounded``: ``BOUND tanh(xhat / (BOUND x_scale))``, linear near the training range and saturating
  beyond it (default for nonlinear systems);
* ``auto``: ``age`` for linear systems, ``bounded`` otherwise.
"""
BOUND = 3.0
"""The ``bounded`` input saturates at +-BOUND training standard deviations."""


INPUTS = Bound(str, choices=ESTIMATOR_INPUTS)


def resolve_inputs(inputs: str, system: System) -> str:
    INPUTS.check("estimator inputs", inputs)
    if inputs == "auto":
        return "age" if system.linear else "bounded"
    return inputs


class ResidualEstimator(nn.Module):
    """CALM's estimator on silence: ``xhat_{t+1} = f(xhat, 0) + xi(xhat, aoi)``.

    ``xi = G E[w] + c[min(aoi, AOI_CAP)] + net([input(xhat), aoi_features(aoi)])``: ``c`` is a per-age
    offset table (``age_offset``, zero at initialisation) and the net's last layer is zeroed, so the
    untrained estimator *is* the ``linear`` baseline, and any per-age offset estimator (the offset +
    threshold baseline) is exactly representable. ``inputs`` chooses what the net reads
    (:data:`ESTIMATOR_INPUTS`).
    """

    spec = "learned"

    def __init__(self, system: System, noise: GaussianMixture, hidden: int = 64, layers: int = 2, x_scale=None,
                 inputs: str = "auto"):
        super().__init__()
        self.system = check_type("ResidualEstimator: system", system, System)
        check_noise("ResidualEstimator", noise, system)
        self.inputs = resolve_inputs(inputs, system)
        self.dim, self.hidden, self.layers = _sizes("ResidualEstimator", system.dim, hidden, layers)
        n_x = 0 if self.inputs == "age" else system.dim
        self.net = mlp(n_x + AOI_ONEHOT + 1, system.dim, self.hidden, self.layers)
        nn.init.zeros_(self.net[-1].weight)
        nn.init.zeros_(self.net[-1].bias)
        self.age_offset = nn.Parameter(torch.zeros(AOI_CAP + 1, system.dim))
        self.register_buffer("offset", (system.noise_gain.double() @ noise.mean()).float())
        self.register_buffer("x_scale", _scale(x_scale, system.dim, "ResidualEstimator.x_scale"))
        self.register_buffer("x_seen", torch.zeros(system.dim))
        """Largest |xhat| per coordinate met in training (to flag extrapolation at evaluation)."""
        self.register_buffer("aoi_basis", aoi_basis(), persistent=False)

    def age_table(self) -> torch.Tensor:
        """(AOI_CAP + 1, n) residual per age, for ``inputs == 'age'``."""
        return self.offset + self.age_offset + forward_linears(self.net, self.aoi_basis)

    def residual(self, xhat, aoi):
        idx = aoi.clamp(max=AOI_CAP)
        if self.inputs == "age":
            return self.age_table().index_select(0, idx)
        # Equal to net(cat(input(xhat), aoi_features(aoi))), computed with the first layer split:
        # the aoi part is a lookup in a (AOI_CAP + 1, hidden) table, which is much faster per step.
        first = self.net[0]
        n = self.dim
        u = xhat / self.x_scale
        if self.inputs == "bounded":
            u = BOUND * torch.tanh(u / BOUND)
        table = torch.addmm(first.bias, self.aoi_basis, first.weight[:, n:].T)
        h = torch.addmm(table.index_select(0, idx), u, first.weight[:, :n].T)
        return self.offset + self.age_offset.index_select(0, idx) + forward_linears(self.net, h.relu_(), start=1)

    def forward(self, xhat, aoi):
        return self.system.predict(xhat, plus=self.residual(xhat, aoi))


class OffsetEstimator:
    """``xhat_{t+1} = f(xhat, 0) + c[min(aoi, AOI_CAP)]``: a per-age offset, the estimator of the
    offset + threshold baseline (:mod:`calm_viz.baselines` fits ``c`` by least squares).

    ``offsets``: (AOI_CAP + 1, n), or (N, AOI_CAP + 1, n) for one table per episode (batched fits).
    """

    spec = "offset"

    def __init__(self, system: System, offsets):
        self.system = check_type("OffsetEstimator: system", system, System)
        try:
            self.offsets = torch.as_tensor(offsets, dtype=torch.float32)
        except (TypeError, ValueError, RuntimeError, OverflowError) as exc:
            raise ValueError(f"offsets must be an array of numbers ({str(exc)[:100]})") from None
        if not torch.isfinite(self.offsets).all():
            raise ValueError("offsets must be finite")
        if self.offsets.shape[-2:] != (AOI_CAP + 1, system.dim):
            raise ValueError(f"offsets must have shape (..., {AOI_CAP + 1}, {system.dim}), got {tuple(self.offsets.shape)}")

    def __call__(self, xhat, aoi):
        idx = aoi.clamp(max=AOI_CAP)
        if self.offsets.ndim == 2:
            plus = self.offsets.index_select(0, idx)
        else:
            plus = self.offsets[torch.arange(xhat.shape[0]), idx]
        return self.system.predict(xhat, plus=plus)


@dataclass
class Pair:
    """A learned scheduler and estimator for one scenario, with their metadata."""

    scheduler: LearnedScheduler
    estimator: ResidualEstimator
    scenario: "Scenario"
    meta: dict = field(default_factory=dict)
