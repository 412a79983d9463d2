"""A scenario is a system, its noise and the communication price lambda; the paper's presets.

The presets follow ``shared/paper/NOTES.md`` (section "Noise"). Paper numbers for comparison live in
``PAPER_RESULTS``: (transmissions, J_500) of the paper's single reported trajectory.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, replace

from .noise import GaussianMixture, diag
from .systems import System, get_system

X0_RANGE = 1.0
"""x0 ~ U[-X0_RANGE, X0_RANGE]^n and xhat_0 = E[x0] = 0 (paper, Algorithm 1)."""


@dataclass(frozen=True, eq=False)
class Scenario:
    """System + noise + lambda (the price of one transmission)."""

    name: str
    system: System
    noise: GaussianMixture
    lam: float
    description: str = ""
    system_name: str = ""

    def __post_init__(self):
        if not isinstance(self.lam, (int, float)) or not math.isfinite(self.lam) or self.lam < 0:
            raise ValueError(f"lam must be a finite number >= 0, got {self.lam!r}")
        if self.noise.dim != self.system.dim:
            raise ValueError(f"noise dimension {self.noise.dim} does not match system {self.system.name!r} "
                             f"dimension {self.system.dim}")
        if not self.system_name:
            object.__setattr__(self, "system_name", self.system.name)
        object.__setattr__(self, "lam", float(self.lam))

    def with_lam(self, lam: float) -> "Scenario":
        return replace(self, lam=lam)

    def with_weights(self, weights) -> "Scenario":
        w = list(weights)
        if len(w) != self.noise.n_modes:
            raise ValueError(f"weights: scenario {self.name!r} has {self.noise.n_modes} modes, got {len(w)} weights")
        return replace(self, noise=self.noise.with_weights(w))

    def to_dict(self) -> dict:
        return {"name": self.name, "system": self.system_name, "lam": self.lam, "noise": self.noise.to_dict()}

    @classmethod
    def from_dict(cls, d: dict) -> "Scenario":
        for key in ("name", "system", "lam", "noise"):
            if key not in d:
                raise ValueError(f"scenario record is missing the field {key!r}")
        return cls(d["name"], get_system(d["system"]), GaussianMixture.from_dict(d["noise"]), d["lam"],
                   system_name=d["system"])

    def matches(self, other: "Scenario", tol: float = 1e-6) -> bool:
        """Same system, lambda and mixture (within tol)."""
        if self.system_name != other.system_name or abs(self.lam - other.lam) > tol:
            return False
        a, b = self.noise, other.noise
        return (a.n_modes == b.n_modes and (a.weights - b.weights).abs().max() <= tol
                and (a.means - b.means).abs().max() <= tol and (a.covs - b.covs).abs().max() <= tol)


C_CORR = [[1.0, 0.8], [0.8, 1.0]]
C_ANTI = [[0.6, -0.3], [-0.3, 0.5]]
C_SMALL = [[0.3, 0.1], [0.1, 0.4]]

_PRESETS = {
    "pendulum-2mode": ("pendulum", [0.3, 0.7], [[-3, -3], [3, 3]], [diag(0.5, 0.5)] * 2, 45.0,
                       "inverted pendulum, 2-mode GMM (0.3, 0.7), lambda 45"),
    "pendulum-3mode": ("pendulum", [0.6, 0.3, 0.1], [[-3, -3], [-5, 4], [4, 4]],
                       [diag(0.5, 0.5), C_CORR, C_ANTI], 45.0,
                       "inverted pendulum, 3-mode GMM (0.6, 0.3, 0.1), lambda 45"),
    "vdp-2mode": ("vdp", [0.3, 0.7], [[-5, -4], [4, 5]], [diag(0.5, 0.5)] * 2, 0.7,
                  "Van der Pol (standard form), 2-mode GMM (0.3, 0.7), lambda 0.7"),
    "vdp-2mode-flipped": ("vdp", [0.7, 0.3], [[-5, -4], [4, 5]], [diag(0.5, 0.5)] * 2, 0.7,
                          "Van der Pol (standard form), weights flipped (0.7, 0.3), lambda 0.7"),
    "boeing747-2mode": ("boeing747", [0.3, 0.7], [[-5, -4, -3, -2], [4, 5, 3, 2]],
                        [diag(0.1, 0.2, 0.3, 0.4), diag(0.4, 0.1, 0.3, 0.2)], 45.0,
                        "Boeing 747 (4-D), 2-mode GMM (0.3, 0.7), lambda 45"),
}
for _lam in (15, 30, 40, 70):
    _PRESETS[f"tracking-4mode-lam{_lam}"] = (
        "tracking", [0.4, 0.3, 0.2, 0.1], [[-3, -3], [-5, 4], [2, -2], [4, 4]],
        [diag(0.5, 0.5), C_CORR, C_ANTI, C_SMALL], float(_lam),
        f"robot trajectory tracking, 4-mode GMM (0.4, 0.3, 0.2, 0.1), lambda {_lam}")

PRESET_NAMES = tuple(_PRESETS)

PAPER_RESULTS = {
    "pendulum-2mode": {"calm": (168, 8355.16), "linear": (256, 13386.55)},
    "pendulum-3mode": {"calm": (199, 10385.45), "linear": (174, 11174.44)},
    "tracking-4mode-lam15": {"calm": (499, 7301.67)},
    "tracking-4mode-lam30": {"calm": (386, 11683.64)},
    "tracking-4mode-lam40": {"calm": (374, 16160.71)},
    "tracking-4mode-lam70": {"calm": (249, 19002.01)},
}
"""The paper's reported (transmissions, J_500) per scenario and method (single trajectories)."""


def get_scenario(name: str, *, lam: float | None = None, weights=None, system: str | None = None) -> Scenario:
    """A named preset, optionally with lambda, weights or system (e.g. ``vdp-literal``) overridden."""
    if name not in _PRESETS:
        raise ValueError(f"unknown scenario {name!r}; valid: {', '.join(PRESET_NAMES)}")
    sys_name, w, means, covs, lam0, desc = _PRESETS[name]
    sys_name = system or sys_name
    scenario = Scenario(name, get_system(sys_name), GaussianMixture(w, means, covs),
                        lam0 if lam is None else lam, desc, system_name=sys_name)
    return scenario if weights is None else scenario.with_weights(weights)


def describe_scenarios() -> list[tuple[str, str]]:
    return [(name, spec[-1]) for name, spec in _PRESETS.items()]
