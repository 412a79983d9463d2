"""The one batched simulation core: N episodes of T steps under any scheduler and estimator.

Step order (paper, Algorithm 1; docs/paper-notes.md "Step order"). At each t:

1. the estimator's prior ``xhat_t`` is known; the scheduler sees ``e_t = x_t - xhat_t``;
2. it decides ``delta_t``; on a transmission ``xhat_t <- x_t`` and ``t_last <- t``;
3. the cost of step t is ``||x_t - xhat_t||^2 + lam * delta_t`` with the updated ``xhat_t``
   (lambda is a price applied to the record afterwards: :meth:`Record.cost`);
4. ``x_{t+1} = f(x_t, w_t)`` and ``xhat_{t+1} = estimator(xhat_t, t - t_last)``.

``x0 ~ U[-1, 1]^n``, ``xhat_0 = E[x0] = 0``, ``t_last = 0``. All randomness (x0, the noise and its
modes, the uniforms for sampled decisions) is drawn up front by :func:`draw` from one seeded
generator, so every method run on the same :class:`Draws` sees the same episodes (paired comparison).
Training, evaluation, the landscape, the Pareto sweeps and the dashboard all call :func:`simulate`;
the Gymnasium environment steps with the same :func:`transmit` and :func:`advance`.
"""

from __future__ import annotations

import contextlib
import threading
from collections.abc import Callable
from dataclasses import dataclass, fields

import torch

from .config import EPISODES, LAM, STATE_VALUES_MAX, STEPS, Bound, check_type
from .scenarios import X0_RANGE, Scenario
from .systems import STATE_LIMIT


@dataclass(frozen=True)
class Draws:
    """Pre-drawn randomness for N episodes of T steps.

    x0 (N, n); w (T, N, n) noise; mode (T, N) the mixture component of each w; u (T, N) uniforms
    used by sampled scheduling decisions.
    """

    x0: torch.Tensor
    w: torch.Tensor
    mode: torch.Tensor
    u: torch.Tensor
    seed: int | None = None

    @property
    def episodes(self) -> int:
        return self.x0.shape[0]

    @property
    def horizon(self) -> int:
        return self.w.shape[0]

    def repeat(self, k: int) -> "Draws":
        """Tile the episodes k times along N (for parameter sweeps on common random numbers)."""
        return Draws(self.x0.repeat(k, 1), self.w.repeat(1, k, 1), self.mode.repeat(1, k),
                     self.u.repeat(1, k), self.seed)


GENERATOR_SEED = Bound(int, 0, 2 ** 64 - 1)
"""The seeds ``torch.Generator.manual_seed`` takes. The public entry points take :data:`calm_viz.config.SEED`;
the seeds derived from one (``seed + VALIDATION_SEED``) may be larger."""


def make_generator(seed: int) -> torch.Generator:
    return torch.Generator().manual_seed(GENERATOR_SEED.check("seed", seed))


def batch_size(episodes: int, horizon: int, dim: int, *, name: str = "episodes") -> tuple[int, int]:
    """``(episodes, horizon)`` checked (:data:`EPISODES`, :data:`STEPS`, and at most STATE_VALUES_MAX
    state values in all), as Python ints; ValueError naming the argument (``name`` for the episodes)."""
    episodes, horizon = EPISODES.check(name, episodes), STEPS.check("horizon", horizon)
    if episodes * horizon * dim > STATE_VALUES_MAX:
        raise ValueError(f"{name} x horizon x state dimension is {episodes:,} x {horizon:,} x {dim} = "
                         f"{episodes * horizon * dim:,}; at most {STATE_VALUES_MAX:,} in one batch")
    return episodes, horizon


def draw(scenario: Scenario, episodes: int, horizon: int, seed: int | None = None,
         generator: torch.Generator | None = None) -> Draws:
    """Draw x0, noise, modes and uniforms in a fixed order from ``seed`` (or ``generator``).

    ``episodes`` in 1..65536, ``horizon`` in 1..10000 (numpy and torch integers too), at most
    STATE_VALUES_MAX state values in all; ``seed`` an integer in 0..2**64 - 1."""
    check_type("scenario", scenario, Scenario)
    n = scenario.system.dim
    episodes, horizon = batch_size(episodes, horizon, n)
    seed = None if seed is None else GENERATOR_SEED.check("seed", seed)
    generator = make_generator(seed or 0) if generator is None else check_type("generator", generator, torch.Generator)
    x0 = (torch.rand(episodes, n, generator=generator) * 2 - 1) * X0_RANGE
    w, mode = scenario.noise.sample((horizon, episodes), generator)
    u = torch.rand(horizon, episodes, generator=generator)
    return Draws(x0, w, mode, u, seed)


@dataclass
class Record:
    """Everything an episode batch did; time-major tensors. Lambda is not an input of a rollout:
    the cost at a price ``lam`` is :meth:`cost` (J is affine in lambda for fixed policies).

    x (T, N, n) true states; xhat_prior (T, N, n) the estimator's prior; xhat (T, N, n) the
    posterior after the decision; e (T, N, n) lookahead error x - xhat_prior; delta (T, N) float
    transmissions; prob (T, N) the scheduler's probability; aoi (T, N) age after the decision;
    error (T, N) squared error ||x - xhat||^2 after the decision; mode (T, N) the mode of w_t
    (which moves x_t to x_{t+1}); e_next (N, n) the lookahead error at T (for bootstrapping);
    diverged (N,) clamped episodes.
    """

    x: torch.Tensor
    xhat_prior: torch.Tensor
    xhat: torch.Tensor
    e: torch.Tensor
    delta: torch.Tensor
    prob: torch.Tensor
    aoi: torch.Tensor
    error: torch.Tensor
    mode: torch.Tensor
    e_next: torch.Tensor
    diverged: torch.Tensor

    @property
    def horizon(self) -> int:
        return self.x.shape[0]

    @property
    def episodes(self) -> int:
        return self.x.shape[1]

    def cost(self, lam: float) -> torch.Tensor:
        """(T, N) per-step cost ``||x_t - xhat_t||^2 + lam * delta_t`` (step 3)."""
        return self.error + LAM.check("lam", lam) * self.delta

    def episode(self, i: int) -> "Record":
        """One episode as a record with N = 1."""
        out = {}
        for f in fields(self):
            v = getattr(self, f.name)
            out[f.name] = v[i:i + 1] if f.name in ("e_next", "diverged") else v[:, i:i + 1]
        return Record(**out)


def transmit(x: torch.Tensor, xhat: torch.Tensor, aoi: torch.Tensor, d: torch.Tensor):
    """Step 2: on ``d`` the posterior is the state and the age resets. Returns (posterior, aoi)."""
    return torch.where(d.unsqueeze(-1), x, xhat), torch.where(d, 0, aoi)


def advance(system, estimator, x: torch.Tensor, post: torch.Tensor, aoi: torch.Tensor, w: torch.Tensor):
    """Step 4: ``x_{t+1} = f(x_t, w_t)``, ``xhat_{t+1} = estimator(xhat_t, aoi)``; clamped where the
    system may diverge. Returns (x_next, xhat_next, aoi + 1)."""
    x = system.step(x, w)
    xhat = _returned(estimator(post, aoi), post.shape, "estimator")
    if system.may_diverge:
        x = _clamp(x)
        xhat = _clamp(xhat)
    return x, xhat, aoi + 1


def _clamp(v: torch.Tensor) -> torch.Tensor:
    return torch.nan_to_num(v, nan=STATE_LIMIT, posinf=STATE_LIMIT, neginf=-STATE_LIMIT).clamp(-STATE_LIMIT, STATE_LIMIT)


FLAG = Bound(bool)


def check_policies(scenario: Scenario, scheduler, estimator) -> None:
    """TypeError unless ``scenario`` is a Scenario, ``scheduler`` has ``transmit_prob`` and
    ``estimator`` is callable (the protocols of :mod:`calm_viz.policies`)."""
    check_type("scenario", scenario, Scenario)
    if not callable(getattr(scheduler, "transmit_prob", None)):
        raise TypeError(f"scheduler must have a transmit_prob(e, t, aoi) method, got {type(scheduler).__name__}")
    if not callable(estimator):
        raise TypeError(f"estimator must be callable as estimator(xhat, aoi), got {type(estimator).__name__}")
    n = scenario.system.dim
    for what, policy in (("scheduler", scheduler), ("estimator", estimator)):
        dim = getattr(policy, "dim", None) or getattr(getattr(policy, "system", None), "dim", None)
        if isinstance(dim, int) and dim != n:
            raise ValueError(f"{what} is for a {dim}-D system, scenario {scenario.name!r} is {n}-D")


def _returned(value, shape, what: str) -> torch.Tensor:
    """``value`` if it is a tensor of ``shape``; else ValueError (a policy broke its protocol)."""
    if not isinstance(value, torch.Tensor) or value.shape != shape:
        got = tuple(value.shape) if isinstance(value, torch.Tensor) else type(value).__name__
        raise ValueError(f"{what} returned {got}, expected a tensor of shape {tuple(shape)}")
    return value


class Interrupted(Exception):
    """A ``stopped()`` of :func:`interruptible` said so."""


class _Stops(threading.local):
    stack: tuple = ()
    """This thread's ``stopped()`` callables, outermost first."""


_STOPS = _Stops()


@contextlib.contextmanager
def interruptible(stopped: Callable[[], bool] | None):
    """Within this block, on this thread, every rollout step (:func:`simulate`) and every
    :func:`check_interrupt` asks ``stopped()`` and raises :class:`Interrupted` once it says yes: work
    nobody waits for any more (a Stop, a newer request) ends within a step. ``None`` adds nothing;
    blocks nest (any of their ``stopped()`` saying yes interrupts)."""
    if stopped is None:
        yield
        return
    outer = _STOPS.stack
    _STOPS.stack = (*outer, stopped)
    try:
        yield
    finally:
        _STOPS.stack = outer


def check_interrupt() -> None:
    """:class:`Interrupted` if a ``stopped()`` of an enclosing :func:`interruptible` says yes."""
    for stopped in _STOPS.stack:
        if stopped():
            raise Interrupted


def simulate(scenario: Scenario, scheduler, estimator, draws: Draws, *, sample: bool = False,
             grad: bool = False) -> Record:
    """Run the batch of episodes in ``draws``; see the module docstring for the step order.

    Only ``scenario.system`` is read (lambda prices a record afterwards, :meth:`Record.cost`).
    ``sample``: transmit on ``u < p`` (the stochastic policy, used in training) instead of ``p > 0.5``.
    ``grad``: keep the autograd graph through the estimator (for training it by gradient descent).
    """
    check_policies(scenario, scheduler, estimator)
    check_type("draws", draws, Draws)
    sample, grad = FLAG.check("sample", sample), FLAG.check("grad", grad)
    system = scenario.system
    T, N = draws.horizon, draws.episodes
    if draws.x0.shape[1] != system.dim:
        raise ValueError(f"draws have state dimension {draws.x0.shape[1]}, system {system.name!r} has {system.dim}")
    ctx = contextlib.nullcontext() if grad else torch.no_grad()
    xs, priors, posts, es, deltas, probs, aois = ([] for _ in range(7))
    with ctx:
        x = draws.x0
        xhat = torch.zeros_like(x)
        aoi = torch.zeros(N, dtype=torch.long)  # t - t_last before the decision (t_last = 0 at start)
        for t in range(T):
            check_interrupt()
            e = x - xhat
            with torch.no_grad():  # decisions are never differentiated (the estimator is trained alone)
                p = _returned(scheduler.transmit_prob(e, t, aoi), (N,), "scheduler.transmit_prob")
            d = (draws.u[t] < p) if sample else (p > 0.5)
            post, aoi = transmit(x, xhat, aoi, d)
            xs.append(x); priors.append(xhat); posts.append(post); es.append(e)
            deltas.append(d); probs.append(p); aois.append(aoi)
            x, xhat, aoi = advance(system, estimator, x, post, aoi, draws.w[t])
        x_all, post_all, delta_all = torch.stack(xs), torch.stack(posts), torch.stack(deltas).float()
        err = x_all - post_all
        diverged = ((x_all.abs() >= STATE_LIMIT).any(dim=0).any(dim=-1) if system.may_diverge
                    else torch.zeros(N, dtype=torch.bool))
        return Record(
            x=x_all, xhat_prior=torch.stack(priors), xhat=post_all, e=torch.stack(es),
            delta=delta_all, prob=torch.stack(probs), aoi=torch.stack(aois), error=(err * err).sum(-1),
            mode=draws.mode, e_next=(x - xhat), diverged=diverged)
