"""The paper's named configurations (system, mixture, lambda) and its reported numbers, as plain data.

This module imports neither torch nor numpy, so that listing the presets (``calm-viz scenarios``,
every ``--help``) starts at once; :func:`calm_viz.scenarios.get_scenario` builds a
:class:`~calm_viz.scenarios.Scenario` from an entry. The readings behind each entry are in
``docs/paper-notes.md`` (section "Noise").
"""

from __future__ import annotations

from dataclasses import dataclass

DEFAULT_SCENARIO = "pendulum-2mode"
"""The preset the dashboard opens on."""


def _diag(*values: float) -> tuple:
    return tuple(tuple(v if i == j else 0.0 for j in range(len(values))) for i, v in enumerate(values))


C_CORR = [[1.0, 0.8], [0.8, 1.0]]
C_ANTI = [[0.6, -0.3], [-0.3, 0.5]]
C_SMALL = [[0.3, 0.1], [0.1, 0.4]]


@dataclass(frozen=True)
class Preset:
    """A named paper configuration: system name, mixture and lambda."""

    system: str
    weights: tuple
    means: tuple
    covs: tuple
    lam: float
    description: str


PRESETS: dict[str, "Preset"] = {
    "pendulum-2mode": Preset("pendulum", (0.3, 0.7), ((-3, -3), (3, 3)), (_diag(0.5, 0.5),) * 2, 45.0,
                             "inverted pendulum, 2-mode GMM (0.3, 0.7), lambda 45"),
    "pendulum-3mode": Preset("pendulum", (0.6, 0.3, 0.1), ((-3, -3), (-5, 4), (4, 4)),
                             (_diag(0.5, 0.5), C_CORR, C_ANTI), 45.0,
                             "inverted pendulum, 3-mode GMM (0.6, 0.3, 0.1), lambda 45"),
    "vdp-2mode": Preset("vdp", (0.3, 0.7), ((-5, -4), (4, 5)), (_diag(0.5, 0.5),) * 2, 0.7,
                        "Van der Pol (standard form), 2-mode GMM (0.3, 0.7), lambda 0.7"),
    "vdp-2mode-flipped": Preset("vdp", (0.7, 0.3), ((-5, -4), (4, 5)), (_diag(0.5, 0.5),) * 2, 0.7,
                                "Van der Pol (standard form), weights flipped (0.7, 0.3), lambda 0.7"),
    "boeing747-2mode": Preset("boeing747", (0.3, 0.7), ((-5, -4, -3, -2), (4, 5, 3, 2)),
                              (_diag(0.1, 0.2, 0.3, 0.4), _diag(0.4, 0.1, 0.3, 0.2)), 45.0,
                              "Boeing 747 (4-D), 2-mode GMM (0.3, 0.7), lambda 45"),
}
for _lam in (15, 30, 40, 70):
    PRESETS[f"tracking-4mode-lam{_lam}"] = Preset(
        "tracking", (0.4, 0.3, 0.2, 0.1), ((-3, -3), (-5, 4), (2, -2), (4, 4)),
        (_diag(0.5, 0.5), C_CORR, C_ANTI, C_SMALL), float(_lam),
        f"robot trajectory tracking, 4-mode GMM (0.4, 0.3, 0.2, 0.1), lambda {_lam}")

PRESET_NAMES = tuple(PRESETS)

PAPER_RESULTS = {
    "pendulum-2mode": {"calm": (168, 8355.16), "linear": (256, 13386.55)},
    "pendulum-3mode": {"calm": (199, 10385.45), "linear": (174, 11174.44)},
    "tracking-4mode-lam15": {"calm": (499, 7301.67)},
    "tracking-4mode-lam30": {"calm": (386, 11683.64)},
    "tracking-4mode-lam40": {"calm": (374, 16160.71)},
    "tracking-4mode-lam70": {"calm": (249, 19002.01)},
}
"""The paper's reported (transmissions, J_500) per scenario and method (single trajectories)."""
