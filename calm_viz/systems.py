"""The four benchmark systems of the paper, and user-defined ones.

A :class:`System` is frozen: a name, the state dimension ``dim`` (n), and a batched transition
``step(x, w) -> x_next`` on ``(N, n)`` tensors. The controlled benchmarks are closed with a
discounted LQR gain computed once (:func:`discounted_lqr`); the plant applies ``u = K x`` and the
estimator predicts with ``u = K xhat``, so for them ``f(x, w) = (A + B K) x + w``.

Readings of the paper used here (see ``shared/paper/NOTES.md``):

* LQR: Q = I, R = I, discount ``LQR_DISCOUNT = 0.9999``; sign convention ``u = K x`` with
  ``K = -g (R + g B'PB)^-1 B'PA`` (the paper's printed formula has mismatched dimensions).
* Van der Pol: the standard (Khalil) form ``x2' = x2 + eps[mu (1 - x1^2) x2 - x1 + w2]`` by default;
  ``van_der_pol(literal=True)`` gives the paper's printed ``- x2`` form, which is not an oscillator
  and diverges under the paper's noise (states are clamped to ``STATE_LIMIT`` and flagged).
* Boeing 747: the printed A and B are already discrete (time unit 1 s).
"""

from __future__ import annotations

import functools
import math
from dataclasses import dataclass, field
from typing import Callable

import numpy as np
import scipy.linalg
import torch

LQR_DISCOUNT = 0.9999
"""Discount of the LQR cost that closes the controlled benchmarks (paper appendix)."""

EPS = 0.05
"""Discretisation interval of the continuous-time benchmarks, in seconds."""

STATE_LIMIT = 1e6
"""States of systems that may diverge are clamped to +-STATE_LIMIT; such episodes are flagged."""

StepFn = Callable[[torch.Tensor, torch.Tensor], torch.Tensor]


@dataclass(frozen=True, eq=False)
class System:
    """A discrete-time stochastic system ``x_{t+1} = f(x_t, w_t)``.

    Attributes:
        name: short identifier (``pendulum``, ``vdp``, ``tracking``, ``boeing747`` or the user's).
        dim: state dimension n; the noise has the same dimension.
        step_fn: batched ``f(x, w)`` on ``(N, n)`` tensors, differentiable in ``x``.
        closed_loop: ``(n, n)`` matrix ``A + B K`` for linear systems (None for nonlinear ones).
        noise_gain: ``(n, n)`` matrix G with ``f(x, w) = f(x, 0) + G w`` (f is affine in w for every
            system here), so ``E_w f(x, w) = f(x, 0) + G E[w]``.
        state_labels: names of the state coordinates, for plots.
        may_diverge: clamp states to +-STATE_LIMIT (the literal Van der Pol form runs away).
        description: one line for listings.
    """

    name: str
    dim: int
    step_fn: StepFn = field(repr=False)
    closed_loop: torch.Tensor | None = field(default=None, repr=False)
    noise_gain: torch.Tensor | None = field(default=None, repr=False)
    state_labels: tuple[str, ...] = ()
    may_diverge: bool = False
    description: str = ""
    params: dict = field(default_factory=dict)

    def __post_init__(self):
        if self.dim < 1:
            raise ValueError(f"System.dim must be >= 1, got {self.dim}")
        if not self.state_labels:
            object.__setattr__(self, "state_labels", tuple(f"x{i + 1}" for i in range(self.dim)))
        if self.noise_gain is None:
            object.__setattr__(self, "noise_gain", torch.eye(self.dim))

    def step(self, x: torch.Tensor, w: torch.Tensor) -> torch.Tensor:
        """One transition on a batch: ``x`` and ``w`` of shape ``(N, n)``."""
        return self.step_fn(x, w)

    def predict(self, xhat: torch.Tensor, plus: torch.Tensor | None = None) -> torch.Tensor:
        """The noise-free prediction ``f(xhat, 0)``, plus ``plus`` if given (fused for linear systems)."""
        if self.closed_loop is not None:
            return torch.addmm(torch.zeros(()) if plus is None else plus, xhat, self.closed_loop.T)
        out = self.step_fn(xhat, torch.zeros_like(xhat))
        return out if plus is None else out + plus

    @property
    def is_linear(self) -> bool:
        return self.closed_loop is not None


def discounted_lqr(A, B, Q=None, R=None, discount: float = LQR_DISCOUNT):
    """Discounted infinite-horizon LQR: returns ``(K, P)`` with the convention ``u = K x``.

    P solves ``P = Q + g A'PA - g^2 A'PB (R + g B'PB)^-1 B'PA`` (computed as the undiscounted DARE on
    ``sqrt(g) A, sqrt(g) B``) and ``K = -g (R + g B'PB)^-1 B'PA``. Arrays are float64 numpy.
    """
    A = np.asarray(A, dtype=np.float64)
    B = np.asarray(B, dtype=np.float64)
    if A.ndim != 2 or A.shape[0] != A.shape[1]:
        raise ValueError(f"A must be square, got shape {A.shape}")
    if B.ndim != 2 or B.shape[0] != A.shape[0]:
        raise ValueError(f"B must have {A.shape[0]} rows, got shape {B.shape}")
    Q = np.eye(A.shape[0]) if Q is None else np.asarray(Q, dtype=np.float64)
    R = np.eye(B.shape[1]) if R is None else np.asarray(R, dtype=np.float64)
    if not 0.0 < discount <= 1.0:
        raise ValueError(f"discount must be in (0, 1], got {discount}")
    s = math.sqrt(discount)
    P = scipy.linalg.solve_discrete_are(s * A, s * B, Q, R)
    K = -discount * np.linalg.solve(R + discount * B.T @ P @ B, B.T @ P @ A)
    return K, P


def linear_system(
    name: str,
    A,
    B=None,
    *,
    Q=None,
    R=None,
    discount: float = LQR_DISCOUNT,
    state_labels: tuple[str, ...] = (),
    description: str = "",
) -> System:
    """A linear system ``x+ = A x + B u + w``, closed with discounted LQR when B is given.

    Without B, A is taken as the closed-loop (or autonomous) matrix itself.
    """
    A = np.asarray(A, dtype=np.float64)
    if B is None:
        if A.ndim != 2 or A.shape[0] != A.shape[1]:
            raise ValueError(f"A must be square, got shape {A.shape}")
        Acl, K = A, None
    else:
        K, _ = discounted_lqr(A, B, Q, R, discount)
        Acl = A + np.asarray(B, dtype=np.float64) @ K
    rho = max(abs(np.linalg.eigvals(Acl)))
    if rho >= 1.0:
        raise ValueError(f"closed loop of system {name!r} is not stable (spectral radius {rho:.4f} >= 1)")
    Acl_t = torch.tensor(Acl, dtype=torch.float32)
    AclT = Acl_t.T.contiguous()

    def step(x: torch.Tensor, w: torch.Tensor) -> torch.Tensor:
        return torch.addmm(w, x, AclT)

    params = {"A": A.tolist(), "closed_loop": Acl.tolist()}
    if K is not None:
        params.update(B=np.asarray(B).tolist(), K=K.tolist(), lqr_discount=discount)
    return System(name, A.shape[0], step, closed_loop=Acl_t, state_labels=state_labels,
                  description=description, params=params)


def nonlinear_system(name: str, dim: int, step_fn: StepFn, *, noise_gain=None,
                     state_labels: tuple[str, ...] = (), may_diverge: bool = False,
                     description: str = "") -> System:
    """A system from a batched function ``f(x, w)``; give ``noise_gain`` G if f is ``f(x,0) + G w``."""
    gain = None if noise_gain is None else torch.as_tensor(noise_gain, dtype=torch.float32)
    return System(name, dim, step_fn, noise_gain=gain, state_labels=state_labels,
                  may_diverge=may_diverge, description=description)


def inverted_pendulum(g: float = 9.81, m: float = 0.15, b: float = 0.1, l: float = 0.5,
                      eps: float = EPS) -> System:
    """Linearised inverted pendulum, state (theta, theta_dot), closed with discounted LQR."""
    A = [[1.0, eps], [g / l * eps, 1.0 - b / (m * l * l) * eps]]
    B = [[0.0], [eps / (m * l * l)]]
    return linear_system("pendulum", A, B, state_labels=("theta", "theta_dot"),
                         description="inverted pendulum (linearised, LQR closed loop)")


def trajectory_tracking(eps: float = EPS) -> System:
    """Robot trajectory tracking, state (distance error, angle error), closed with discounted LQR."""
    A = [[1.0, 2.0], [0.0, 1.0 - 0.04 * eps]]
    B = [[0.0], [eps]]
    return linear_system("tracking", A, B, state_labels=("distance_err", "angle_err"),
                         description="robot trajectory tracking (LQR closed loop)")


BOEING_A = [[0.99, 0.03, -0.02, -0.32],
            [0.01, 0.47, 4.7, 0.0],
            [0.02, -0.06, 0.40, 0.0],
            [0.01, -0.04, 0.72, 0.99]]
BOEING_B = [[0.01, 0.99], [-3.44, 1.66], [-0.83, 0.44], [-0.47, 0.25]]


def boeing747() -> System:
    """Boeing 747 longitudinal dynamics (already discrete, 1 s), closed with discounted LQR."""
    return linear_system("boeing747", BOEING_A, BOEING_B, state_labels=("u", "w", "q", "theta"),
                         description="Boeing 747 longitudinal flight control (LQR closed loop)")


def van_der_pol(mu: float = 0.025, eps: float = EPS, literal: bool = False) -> System:
    """Euler-discretised Van der Pol oscillator; the noise enters scaled by eps.

    Standard form (default): ``x2+ = x2 + eps [mu (1 - x1^2) x2 - x1 + w2]``.
    ``literal=True``: the paper's printed ``- x2`` in place of ``- x1`` (diverges; clamped).
    """

    def step(x: torch.Tensor, w: torch.Tensor) -> torch.Tensor:
        x1, x2 = x[:, 0], x[:, 1]
        restoring = x2 if literal else x1
        dx1 = x2 + w[:, 0]
        dx2 = mu * (1.0 - x1 * x1) * x2 - restoring + w[:, 1]
        return x + eps * torch.stack((dx1, dx2), dim=1)

    form = "literal (paper's -x2)" if literal else "standard (-x1)"
    sys = nonlinear_system("vdp-literal" if literal else "vdp", 2, step, noise_gain=eps * torch.eye(2),
                           state_labels=("x1", "x2"), may_diverge=literal,
                           description=f"Van der Pol oscillator, {form} form")
    sys.params.update(mu=mu, eps=eps, literal=literal)
    return sys


SYSTEMS: dict[str, Callable[[], System]] = {
    "pendulum": inverted_pendulum,
    "vdp": van_der_pol,
    "vdp-literal": lambda: van_der_pol(literal=True),
    "tracking": trajectory_tracking,
    "boeing747": boeing747,
}
"""Builders of the named systems."""


@functools.lru_cache(maxsize=None)
def get_system(name: str) -> System:
    """The named system, built once (building solves the LQR); systems are immutable, so it is shared."""
    if name not in SYSTEMS:
        raise ValueError(f"unknown system {name!r}; valid: {', '.join(SYSTEMS)}")
    return SYSTEMS[name]()
