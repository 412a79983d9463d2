"""Gaussian-mixture process noise: validation, seeded sampling, the mean, mode posteriors.

Dimensions: ``k`` components in ``n`` dimensions; ``weights`` (k,), ``means`` (k, n),
``covs`` (k, n, n). Every error names the component and the field.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field

import torch

from .config import digit_count, from_array_library

WEIGHT_TOL = 1e-6
"""How far the weights may sum from 1 before they are rejected (use ``normalized`` in GUIs)."""
SYMMETRY_RTOL = 1e-9
"""A covariance may differ from its transpose by this much relative to its largest entry (round-off
of a matrix written out in decimal); it is then stored symmetrized."""
MAX_MODES = 64
"""At most this many mixture components."""
MAX_DIM = 64
"""At most this many noise dimensions."""
MEAN_MAX = 1e8
"""|means| <= MEAN_MAX. The rollout runs in float32 and clamps states at systems.STATE_LIMIT (1e6),
so a larger mean only diverges; 1e39 would overflow float32 to inf and print J = nan."""
COV_MAX = 1e16
"""|covariance entries| <= COV_MAX (a standard deviation of at most 1e8, as for the means)."""


def _nested(value, name: str, depth: int = 0):
    """Nested lists of numbers (numpy and torch arrays and scalars among them) -> nested lists of
    floats, checked without recursion beyond 3 levels, without booleans and without numbers float64
    cannot hold (a 400-digit integer)."""
    longest = max(MAX_MODES, MAX_DIM)
    if from_array_library(value):
        if any(d > longest for d in getattr(value, "shape", ())):
            raise ValueError(f"GaussianMixture.{name} has shape {tuple(value.shape)}; at most {MAX_MODES} modes "
                             f"of {MAX_DIM} dimensions")
        value = value.tolist()  # an array as lists, a scalar as its number
    if isinstance(value, (list, tuple)):
        if depth >= 3:
            raise ValueError(f"GaussianMixture.{name} is nested too deeply (at most 3 levels of lists)")
        if len(value) > longest:
            raise ValueError(f"GaussianMixture.{name} has {len(value)} entries in one list; at most "
                             f"{longest} (MAX_MODES {MAX_MODES}, MAX_DIM {MAX_DIM})")
        return [_nested(v, name, depth + 1) for v in value]
    if isinstance(value, bool) or value is None:
        raise ValueError(f"GaussianMixture.{name} must be numeric, got {value!r}"
                         f"{' (booleans are not weights)' if isinstance(value, bool) else ''}")
    if isinstance(value, (int, float)):
        try:
            return float(value)
        except OverflowError:
            raise ValueError(f"GaussianMixture.{name} holds a number too large for float64 "
                             f"({digit_count(value)} digits)") from None
    raise ValueError(f"GaussianMixture.{name} must be numeric, got {type(value).__name__} {str(value)[:40]!r}")


def _as_tensor(value, name: str) -> torch.Tensor:
    if isinstance(value, torch.Tensor):
        if value.dtype == torch.bool or value.is_complex():
            raise ValueError(f"GaussianMixture.{name} must be numeric (real), got a {value.dtype} tensor")
        if value.ndim > 3 or any(d > max(MAX_MODES, MAX_DIM) for d in value.shape):
            raise ValueError(f"GaussianMixture.{name} has shape {tuple(value.shape)}; at most {MAX_MODES} modes "
                             f"of {MAX_DIM} dimensions")
        return value.detach().to(torch.float64)
    nested = _nested(value, name)
    try:
        return torch.as_tensor(nested, dtype=torch.float64)
    except (TypeError, ValueError, RuntimeError) as exc:
        raise ValueError(f"GaussianMixture.{name} must be a rectangular list of numbers ({exc})") from None


@dataclass(frozen=True, eq=False)
class GaussianMixture:
    """A validated Gaussian mixture ``sum_k pi_k N(mu_k, Sigma_k)``.

    Raises ValueError naming the field (``weights``, ``means``, ``covs``) and the component index
    for non-finite, negative or unnormalised weights, wrong shapes, asymmetric or non-positive-
    definite covariances. Limits: at most MAX_MODES (64) components in MAX_DIM (64) dimensions,
    |means| <= MEAN_MAX (1e8), |covariance entries| <= COV_MAX (1e16), no booleans, at most 3
    levels of nested lists; symmetry within SYMMETRY_RTOL of the largest entry.
    """

    weights: torch.Tensor
    means: torch.Tensor
    covs: torch.Tensor
    chol: torch.Tensor = field(init=False, repr=False)

    def __post_init__(self):
        w = _as_tensor(self.weights, "weights")
        mu = _as_tensor(self.means, "means")
        cov = _as_tensor(self.covs, "covs")
        if w.ndim != 1 or w.numel() < 1:
            raise ValueError(f"GaussianMixture.weights must be a non-empty 1-D list, got shape {tuple(w.shape)}")
        k = w.numel()
        if k > MAX_MODES:
            raise ValueError(f"GaussianMixture.weights has {k} modes; at most MAX_MODES = {MAX_MODES}")
        for i in range(k):
            if not math.isfinite(w[i]):
                raise ValueError(f"GaussianMixture.weights[{i}] must be finite, got {w[i].item()}")
            if w[i] < 0:
                raise ValueError(f"GaussianMixture.weights[{i}] must be >= 0, got {w[i].item()}")
        if abs(w.sum().item() - 1.0) > WEIGHT_TOL:
            raise ValueError(f"GaussianMixture.weights must sum to 1 (within {WEIGHT_TOL}), got "
                             f"{w.sum().item():.6g}; use GaussianMixture.normalized() to rescale")
        if mu.ndim != 2 or mu.shape[0] != k:
            raise ValueError(f"GaussianMixture.means must have shape ({k}, n), got {tuple(mu.shape)}")
        n = mu.shape[1]
        if not 1 <= n <= MAX_DIM:
            raise ValueError(f"GaussianMixture.means has dimension {n}; it must be in 1..MAX_DIM = {MAX_DIM}")
        if cov.ndim != 3 or cov.shape != (k, n, n):
            raise ValueError(f"GaussianMixture.covs must have shape ({k}, {n}, {n}), got {tuple(cov.shape)}")
        cov = cov.clone()  # symmetrized below; never the caller's tensor
        chol = torch.empty_like(cov)
        for i in range(k):
            if not torch.isfinite(mu[i]).all():
                raise ValueError(f"GaussianMixture.means[{i}] must be finite, got {mu[i].tolist()}")
            if mu[i].abs().max() > MEAN_MAX:
                raise ValueError(f"GaussianMixture.means[{i}] must be within +-{MEAN_MAX:g} (MEAN_MAX: the rollout "
                                 f"runs in float32), got {mu[i].abs().max().item():g}")
            if not torch.isfinite(cov[i]).all():
                raise ValueError(f"GaussianMixture.covs[{i}] must be finite")
            scale = cov[i].abs().max().item()
            if scale > COV_MAX:
                raise ValueError(f"GaussianMixture.covs[{i}] entries must be within +-{COV_MAX:g} (COV_MAX: the "
                                 f"rollout runs in float32), got {scale:g}")
            if (cov[i] - cov[i].T).abs().max().item() > SYMMETRY_RTOL * scale:
                raise ValueError(f"GaussianMixture.covs[{i}] must be symmetric (within {SYMMETRY_RTOL:g} of its "
                                 f"largest entry), got {cov[i].tolist()}")
            cov[i] = (cov[i] + cov[i].T) / 2
            L, info = torch.linalg.cholesky_ex(cov[i])
            if info != 0:
                raise ValueError(f"GaussianMixture.covs[{i}] must be positive definite, got {cov[i].tolist()}")
            chol[i] = L
        object.__setattr__(self, "weights", w)
        object.__setattr__(self, "means", mu)
        object.__setattr__(self, "covs", cov)
        object.__setattr__(self, "chol", chol)

    @classmethod
    def normalized(cls, weights, means, covs) -> "GaussianMixture":
        """Rescale non-negative weights to sum to 1 (for GUIs); all-zero weights are an error."""
        w = _as_tensor(weights, "weights")
        if w.ndim == 1 and torch.isfinite(w).all() and (w >= 0).all():
            total = w.sum().item()
            if total <= 0:
                raise ValueError("GaussianMixture.weights are all zero; at least one mode needs weight > 0")
            w = w / total
        return cls(w, means, covs)

    def with_weights(self, weights) -> "GaussianMixture":
        """The same components with new (normalised on the way in) weights."""
        return GaussianMixture.normalized(weights, self.means, self.covs)

    @property
    def n_modes(self) -> int:
        return self.weights.numel()

    @property
    def dim(self) -> int:
        return self.means.shape[1]

    def mean(self) -> torch.Tensor:
        """E[w] = sum_k pi_k mu_k, shape (n,)."""
        return self.weights @ self.means

    def covariance(self) -> torch.Tensor:
        """Cov[w] = sum_k pi_k (Sigma_k + mu_k mu_k') - E[w] E[w]', shape (n, n)."""
        m = self.mean()
        second = torch.einsum("k,kij->ij", self.weights, self.covs + self.means[:, :, None] * self.means[:, None, :])
        return second - torch.outer(m, m)

    def sample(self, shape: tuple[int, ...], generator: torch.Generator,
               dtype=torch.float32) -> tuple[torch.Tensor, torch.Tensor]:
        """Draw ``w`` of shape ``shape + (n,)`` and the mode index of each draw (``shape``)."""
        count = math.prod(shape)
        modes = torch.multinomial(self.weights, count, replacement=True, generator=generator)
        z = torch.randn(count, self.dim, generator=generator, dtype=torch.float64)
        w = self.means[modes] + torch.einsum("cij,cj->ci", self.chol[modes], z)
        return w.to(dtype).reshape(*shape, self.dim), modes.reshape(shape)

    def log_prob_components(self, w: torch.Tensor) -> torch.Tensor:
        """log(pi_k) + log N(w; mu_k, Sigma_k) for each sample and mode: shape (..., k)."""
        w = w.to(torch.float64)
        diff = w[..., None, :] - self.means  # (..., k, n)
        sol = torch.linalg.solve_triangular(self.chol, diff[..., None], upper=False)[..., 0]
        maha = (sol ** 2).sum(-1)
        logdet = 2 * torch.log(torch.diagonal(self.chol, dim1=-2, dim2=-1)).sum(-1)
        with torch.no_grad():
            logw = torch.log(self.weights)
        return logw - 0.5 * (maha + logdet + self.dim * math.log(2 * math.pi))

    def posterior(self, w: torch.Tensor) -> torch.Tensor:
        """Posterior mode probabilities P(mode = k | w), shape (..., k)."""
        return torch.softmax(self.log_prob_components(w), dim=-1)

    def to_dict(self) -> dict:
        return {"weights": self.weights.tolist(), "means": self.means.tolist(), "covs": self.covs.tolist()}

    @classmethod
    def from_dict(cls, d: dict) -> "GaussianMixture":
        if not isinstance(d, dict):
            raise ValueError(f"GaussianMixture must be an object with weights, means and covs, got {type(d).__name__}")
        for key in ("weights", "means", "covs"):
            if key not in d:
                raise ValueError(f"GaussianMixture is missing the field {key!r}")
        return cls(d["weights"], d["means"], d["covs"])


def check_noise(owner: str, noise, system) -> GaussianMixture:
    """``noise`` if it is a GaussianMixture of ``system``'s dimension; TypeError or ValueError naming ``owner``."""
    if not isinstance(noise, GaussianMixture):
        raise TypeError(f"{owner}: noise must be a GaussianMixture, got {type(noise).__name__}")
    if noise.dim != system.dim:
        raise ValueError(f"{owner}: noise dimension {noise.dim} does not match system {system.name!r} "
                         f"dimension {system.dim}")
    return noise


def diag(*values: float) -> list[list[float]]:
    """A diagonal covariance as nested lists."""
    return [[v if i == j else 0.0 for j in range(len(values))] for i, v in enumerate(values)]
