"""The four benchmark systems of the paper, and user-defined ones.

A :class:`System` is frozen: a name, the state dimension ``dim`` (n), and a batched transition
``step(x, w) -> x_next`` on ``(N, n)`` tensors. The controlled benchmarks are closed with a
discounted LQR gain computed once (:func:`discounted_lqr`); the plant applies ``u = K x`` and the
estimator predicts with ``u = K xhat``, so for them ``f(x, w) = (A + B K) x + w``.

Every system carries its definition as data (:attr:`System.spec`, JSON-ready): the matrices of a
linear system, or the import path ``package.module:function`` and keyword arguments of a nonlinear
step. :func:`system_from_spec` rebuilds it in any process, so a checkpoint that stores the spec loads
without registration (docs/scenario-files.md describes the format).

Readings of the paper used here (see ``docs/paper-notes.md``):

* LQR: Q = I, R = I, discount ``LQR_DISCOUNT = 0.9999``; sign convention ``u = K x`` with
  ``K = -g (R + g B'PB)^-1 B'PA`` (the paper's printed formula has mismatched dimensions).
* Van der Pol: the standard (Khalil) form ``x2' = x2 + eps[mu (1 - x1^2) x2 - x1 + w2]`` by default;
  ``van_der_pol(literal=True)`` gives the paper's printed ``- x2`` form, which is not an oscillator
  and diverges under the paper's noise (states are clamped to ``STATE_LIMIT`` and flagged).
* Boeing 747: the printed A and B are already discrete (time unit 1 s).
"""

from __future__ import annotations

import functools
import json
import math
import warnings
from dataclasses import dataclass, field
from typing import Callable

import numpy as np
import scipy.linalg
import torch

from .config import Bound
from .steps import SystemError_, check_trusted, load_step

LQR_DISCOUNT = 0.9999
"""Discount of the LQR cost that closes the controlled benchmarks (paper appendix)."""

EPS = 0.05
"""Discretisation interval of the continuous-time benchmarks, in seconds."""

STATE_LIMIT = 1e6
"""States of systems that may diverge are clamped to +-STATE_LIMIT; such episodes are flagged."""

MAX_DIM = 64
"""Largest state dimension accepted from a system definition."""
DIM = Bound(int, 1, MAX_DIM)
"""A state dimension: of a system, of a network's input, in checkpoint metadata."""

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
        may_diverge: clamp states to +-STATE_LIMIT (the literal Van der Pol form, unstable or
            marginally stable autonomous systems).
        description: one line for listings.
        spec: the definition as data (:func:`system_from_spec` rebuilds the system from it).
    """

    name: str
    dim: int
    step_fn: StepFn = field(repr=False)
    closed_loop: torch.Tensor | None = field(default=None, repr=False)
    noise_gain: torch.Tensor | None = field(default=None, repr=False)
    state_labels: tuple[str, ...] = ()
    may_diverge: bool = False
    description: str = ""
    spec: dict = field(default_factory=dict, repr=False)
    lqr_gain: np.ndarray | None = field(default=None, repr=False)
    """The LQR gain K (u = K x) of a controlled linear system, else None."""

    def __post_init__(self):
        object.__setattr__(self, "dim", DIM.check("System.dim", self.dim))
        if not self.state_labels:
            object.__setattr__(self, "state_labels", tuple(f"x{i + 1}" for i in range(self.dim)))
        object.__setattr__(self, "spec", json.loads(json.dumps(self.spec)))  # a private copy: never shared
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
    def linear(self) -> bool:
        """The error dynamics do not depend on the state (f(x, w) = A x + w)."""
        return self.closed_loop is not None

    def spec_key(self) -> str:
        """The definition as canonical JSON (two systems with equal keys are the same system). Read the
        definition through :meth:`Scenario.to_dict` or this key: ``spec`` itself must not be mutated."""
        return json.dumps(self.spec, sort_keys=True)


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


def _has_bool(value, depth: int = 0) -> bool:
    """A boolean anywhere in nested lists (``true`` is not the number 1 in a matrix)."""
    if isinstance(value, bool):
        return True
    return isinstance(value, (list, tuple)) and depth < 3 and any(_has_bool(v, depth + 1) for v in value)


def _matrix(value, name: str, rows: int | None = None, cols: int | None = None) -> np.ndarray:
    if _has_bool(value):
        raise SystemError_(f"system.{name} must be a numeric matrix: it holds a boolean (true/false)")
    try:
        m = np.asarray(value, dtype=np.float64)
    except (TypeError, ValueError, OverflowError) as exc:
        raise SystemError_(f"system.{name} must be a numeric matrix: {exc}") from None
    if m.ndim != 2 or m.size == 0:
        raise SystemError_(f"system.{name} must be a 2-D matrix, got shape {m.shape}")
    if m.shape[0] > MAX_DIM or m.shape[1] > MAX_DIM:
        raise SystemError_(f"system.{name} is larger than {MAX_DIM}x{MAX_DIM}: shape {m.shape}")
    if (rows is not None and m.shape[0] != rows) or (cols is not None and m.shape[1] != cols):
        raise SystemError_(f"system.{name} must have shape ({rows if rows is not None else 'any'}, "
                           f"{cols if cols is not None else 'any'}), got {m.shape}")
    if not np.isfinite(m).all() or np.abs(m).max() > 1e12:
        raise SystemError_(f"system.{name} must hold finite numbers of magnitude <= 1e12")
    return m


def _definite(m: np.ndarray, name: str, strict: bool) -> np.ndarray:
    """``m`` if it is symmetric and positive definite (``strict``: R) or semi-definite (Q, as LQR needs)."""
    scale = max(1.0, float(np.abs(m).max()))
    if np.abs(m - m.T).max() > 1e-9 * scale:
        raise SystemError_(f"system.{name} must be a symmetric matrix")
    low = float(np.linalg.eigvalsh(m).min())
    if low <= 1e-12 * scale if strict else low < -1e-9 * scale:
        kind = "positive definite (every eigenvalue > 0)" if strict else "positive semi-definite (eigenvalues >= 0)"
        raise SystemError_(f"system.{name} must be {kind}; its smallest eigenvalue is {low:.4g}")
    return m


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

    Without B, A is taken as the closed-loop (or autonomous) matrix itself. A closed loop that is not
    stable (spectral radius >= 1, e.g. a random walk ``[[1.0]]``) is allowed with a warning: its states
    are clamped to +-STATE_LIMIT and diverged episodes are counted.
    """
    A = _matrix(A, "A")
    n = A.shape[0]
    if A.shape[1] != n:
        raise SystemError_(f"system.A must be square, got shape {A.shape}")
    spec = {"kind": "linear", "name": name, "A": A.tolist()}
    if B is None:
        Acl, K = A, None
    else:
        B = _matrix(B, "B", rows=n)
        Qm = None if Q is None else _definite(_matrix(Q, "Q", n, n), "Q", strict=False)
        Rm = None if R is None else _definite(_matrix(R, "R", B.shape[1], B.shape[1]), "R", strict=True)
        try:
            K, _ = discounted_lqr(A, B, Qm, Rm, discount)
        except (np.linalg.LinAlgError, ValueError) as exc:
            raise SystemError_(f"system {name!r}: the LQR problem (A, B, Q, R) has no stabilising solution ({exc})") from None
        Acl = A + B @ K
        spec.update(B=B.tolist(), lqr_discount=discount)
        if Q is not None:
            spec["Q"] = Qm.tolist()
        if R is not None:
            spec["R"] = Rm.tolist()
    rho = float(max(abs(np.linalg.eigvals(Acl))))
    unstable = rho >= 1.0
    if unstable:
        warnings.warn(f"closed loop of system {name!r} is not asymptotically stable (spectral radius {rho:.4f} "
                      f">= 1): states are clamped to +-{STATE_LIMIT:g} and diverged episodes are counted",
                      stacklevel=2)
    if state_labels:
        spec["state_labels"] = list(state_labels)
    if description:
        spec["description"] = description
    Acl_t = torch.tensor(Acl, dtype=torch.float32)
    AclT = Acl_t.T.contiguous()

    def step(x: torch.Tensor, w: torch.Tensor) -> torch.Tensor:
        return torch.addmm(w, x, AclT)

    return System(name, n, step, closed_loop=Acl_t, state_labels=tuple(state_labels), may_diverge=unstable,
                  description=description, spec=spec, lqr_gain=K)


def nonlinear_system(name: str, dim: int, step_fn: StepFn, *, noise_gain=None,
                     state_labels: tuple[str, ...] = (), may_diverge: bool = False,
                     description: str = "", spec: dict | None = None) -> System:
    """A system from a batched function ``f(x, w)``; give ``noise_gain`` G if f is ``f(x,0) + G w``.

    Without ``spec`` (an import path, see :func:`system_from_spec`) the system works in this process
    but a checkpoint of it cannot be loaded elsewhere.
    """
    gain = None if noise_gain is None else torch.as_tensor(noise_gain, dtype=torch.float32)
    return System(name, dim, step_fn, noise_gain=gain, state_labels=state_labels,
                  may_diverge=may_diverge, description=description, spec=spec or {})


def function_system(name: str, dim: int, function: str, *, args: dict | None = None, noise_gain=None,
                    state_labels: tuple[str, ...] = (), may_diverge: bool = False,
                    description: str = "") -> System:
    """A nonlinear system whose batched step ``f(x, w, **args)`` is named by an import path, so it can be
    rebuilt anywhere from its spec. The step is loaded by :func:`calm_viz.steps.load_step` and checked
    once on a small batch (its shape); calling this trusts ``function`` (a definition read from data is
    checked first: :func:`system_from_spec`)."""
    if not isinstance(dim, int) or isinstance(dim, bool) or not 1 <= dim <= MAX_DIM:
        raise SystemError_(f"system.dim must be an integer in 1..{MAX_DIM}, got {dim!r}")
    args = dict(args or {})

    def probe(fn):
        try:
            out = fn(torch.zeros(3, dim), torch.zeros(3, dim), **args)
        except Exception as exc:  # noqa: BLE001 - the user's function: report, do not crash
            raise SystemError_(f"system.function {function!r} failed on a (3, {dim}) batch: "
                               f"{type(exc).__name__}: {exc}"[:400]) from None
        if not isinstance(out, torch.Tensor) or tuple(out.shape) != (3, dim):
            got = tuple(out.shape) if isinstance(out, torch.Tensor) else type(out).__name__
            raise SystemError_(f"system.function {function!r} must return a (N, {dim}) tensor, got {got}")

    gain = None if noise_gain is None else _matrix(noise_gain, "noise_gain", dim, dim)
    fn, _ = load_step(function, probe)

    def step(x: torch.Tensor, w: torch.Tensor) -> torch.Tensor:
        return fn(x, w, **args)

    spec = {"kind": "nonlinear", "name": name, "dim": dim, "function": function, "args": args,
            "may_diverge": bool(may_diverge)}
    if gain is not None:
        spec["noise_gain"] = gain.tolist()
    if state_labels:
        spec["state_labels"] = list(state_labels)
    if description:
        spec["description"] = description
    return nonlinear_system(name, dim, step, noise_gain=gain, state_labels=tuple(state_labels),
                            may_diverge=may_diverge, description=description, spec=spec)


SPEC_KINDS = ("linear", "nonlinear")


def system_from_spec(spec: dict, *, vouched_by: str | None = None) -> System:
    """Build a system from its definition (see docs/scenario-files.md); errors name the field. A
    nonlinear step must be trusted (:func:`calm_viz.steps.check_trusted`), or ``vouched_by`` names the
    scenario file that defines it."""
    return _from_spec_json(json.dumps(_check_spec(spec, vouched_by), sort_keys=True))


def _check_spec(spec, vouched_by: str | None = None) -> dict:
    if not isinstance(spec, dict):
        raise SystemError_(f"system must be a table/object with a 'kind' ({', '.join(SPEC_KINDS)}), got "
                           f"{type(spec).__name__}")
    kind = spec.get("kind")
    if kind not in SPEC_KINDS:
        raise SystemError_(f"system.kind must be one of {', '.join(SPEC_KINDS)}, got {kind!r}")
    allowed = {"linear": {"kind", "name", "A", "B", "Q", "R", "lqr_discount", "state_labels", "description"},
               "nonlinear": {"kind", "name", "dim", "function", "args", "noise_gain", "may_diverge",
                             "state_labels", "description"}}[kind]
    unknown = sorted(set(spec) - allowed)
    if unknown:
        raise SystemError_(f"system has unknown field(s) {', '.join(unknown)}; allowed for kind {kind!r}: "
                           f"{', '.join(sorted(allowed))}")
    name = spec.get("name", "custom")
    if not isinstance(name, str) or not 1 <= len(name) <= 64:
        raise SystemError_(f"system.name must be a string of 1..64 characters, got {name!r}")
    labels = spec.get("state_labels", [])
    if not isinstance(labels, list) or not all(isinstance(v, str) and len(v) <= 64 for v in labels):
        raise SystemError_("system.state_labels must be a list of strings (at most 64 characters each)")
    args = spec.get("args", {})
    if not isinstance(args, dict) or len(args) > 64:
        raise SystemError_("system.args must be a table/object of at most 64 keyword arguments")
    for key, value in args.items():
        _check_arg(key, value)
    if kind == "nonlinear" and "function" in spec:
        check_trusted(spec["function"], vouched_by)
    return spec


ARG_MAX = 1e12
"""Numeric keyword arguments of a nonlinear step must be finite with magnitude <= ARG_MAX."""


def _check_arg(key, value) -> None:
    """A keyword argument of a nonlinear step: a finite number, a boolean or a short string."""
    if not isinstance(key, str) or not key.isidentifier():
        raise SystemError_(f"system.args: {str(key)[:40]!r} is not a valid argument name")
    if isinstance(value, bool) or (isinstance(value, str) and len(value) <= 200):
        return
    if isinstance(value, (int, float)) and math.isfinite(value) and abs(value) <= ARG_MAX:
        return
    raise SystemError_(f"system.args.{key} must be a finite number of magnitude <= {ARG_MAX:g}, a boolean or a "
                       f"short string, got {str(value)[:40]!r}")


@functools.lru_cache(maxsize=256)
def _from_spec_json(text: str) -> System:
    spec = json.loads(text)
    name = spec.get("name", "custom")
    labels = tuple(spec.get("state_labels", ()))
    desc = spec.get("description", "")
    if spec["kind"] == "linear":
        if "A" not in spec:
            raise SystemError_("system.A is required for kind 'linear'")
        disc = spec.get("lqr_discount", LQR_DISCOUNT)
        if not isinstance(disc, (int, float)) or isinstance(disc, bool) or not 0 < disc <= 1:
            raise SystemError_(f"system.lqr_discount must be a number in (0, 1], got {disc!r}")
        with warnings.catch_warnings():
            warnings.simplefilter("ignore")  # the loader warns once, below
            sys = linear_system(name, spec["A"], spec.get("B"), Q=spec.get("Q"), R=spec.get("R"), discount=disc,
                                state_labels=labels, description=desc)
        if len(labels) not in (0, sys.dim):
            raise SystemError_(f"system.state_labels must have {sys.dim} entries, got {len(labels)}")
        return sys
    for key in ("dim", "function"):
        if key not in spec:
            raise SystemError_(f"system.{key} is required for kind 'nonlinear'")
    args = spec.get("args", {})
    if not isinstance(args, dict):
        raise SystemError_("system.args must be a table/object of keyword arguments")
    if len(labels) not in (0, spec["dim"] if isinstance(spec["dim"], int) else 0):
        raise SystemError_(f"system.state_labels must have {spec['dim']} entries, got {len(labels)}")
    return function_system(name, spec["dim"], spec["function"], args=args, noise_gain=spec.get("noise_gain"),
                           state_labels=labels, may_diverge=bool(spec.get("may_diverge", False)), description=desc)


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


def van_der_pol_step(x: torch.Tensor, w: torch.Tensor, mu: float = 0.025, eps: float = EPS,
                     literal: bool = False) -> torch.Tensor:
    """One Euler step of the (noisy) Van der Pol oscillator on a batch; see :func:`van_der_pol`."""
    x1, x2 = x[:, 0], x[:, 1]
    restoring = x2 if literal else x1
    dx1 = x2 + w[:, 0]
    dx2 = mu * (1.0 - x1 * x1) * x2 - restoring + w[:, 1]
    return x + eps * torch.stack((dx1, dx2), dim=1)


def van_der_pol(mu: float = 0.025, eps: float = EPS, literal: bool = False) -> System:
    """Euler-discretised Van der Pol oscillator; the noise enters scaled by eps.

    Standard form (default): ``x2+ = x2 + eps [mu (1 - x1^2) x2 - x1 + w2]``.
    ``literal=True``: the paper's printed ``- x2`` in place of ``- x1`` (diverges; clamped).
    Both are clamped and count diverged episodes: the standard form runs away too when the noise's
    mean is large (weights (0.1, 0.9), (0.8, 0.2) or (0.9, 0.1) of the paper's mixture).
    """
    form = "literal (paper's -x2)" if literal else "standard (-x1)"
    return function_system("vdp-literal" if literal else "vdp", 2, "calm_viz.systems:van_der_pol_step",
                           args={"mu": mu, "eps": eps, "literal": literal}, noise_gain=(eps * np.eye(2)).tolist(),
                           state_labels=("x1", "x2"), may_diverge=True,
                           description=f"Van der Pol oscillator, {form} form")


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
