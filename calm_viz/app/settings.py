"""What the dashboard's controls say, validated (:class:`Settings`), the presets they start from, what
they offer (:func:`lambda_range`, :func:`compatible_systems`, :func:`slice_options`,
:func:`weight_sliders`), and how the weight sliders keep the weights normalised (:func:`rebalance`,
:func:`weight_steps`)."""

from __future__ import annotations

import functools
import math
from dataclasses import dataclass

from ..config import LAM, SEED
from ..scenarios import Scenario, get_scenario, scenario_names
from ..systems import SYSTEMS

LAMBDA_RANGE = 10.0
"""The lambda slider spans 0 .. LAMBDA_RANGE x the preset's lambda (at least 0..LAMBDA_RANGE). The range
is the scenario's: no input changes it, and the text box takes any number within it."""
SLICE_ZERO = "other coordinates at 0"
SLICE_LIKELY = "through the likely mode's errors' mean"
"""The default slice: it follows the likely mode (after Flip, the other one)."""
THROUGH_ZERO, THROUGH_LIKELY = -1, -2
"""``Settings.through`` of the slices at 0 and through the likely mode (a mode k >= 0 otherwise)."""


@functools.lru_cache(maxsize=32)
def base_scenario(name: str, system: str | None) -> Scenario:
    """A preset with its system built once (building a system solves its LQR)."""
    return get_scenario(name, system=system)


@dataclass(frozen=True)
class Settings:
    """Everything the controls say; :meth:`scenario` validates it (ValueError naming the field)."""

    scenario_name: str
    system: str | None = None
    lam: float | None = None
    weights: tuple[float, ...] | None = None
    seed: int = 0
    budget: str = "fast"
    dims: tuple[int, int] = (0, 1)
    through: int = THROUGH_ZERO
    """Landscape slice of an n > 2 system: other coordinates at 0 (THROUGH_ZERO), at the visited-error
    mean of mode k (k >= 0) or of the likely mode (THROUGH_LIKELY: :meth:`slice_mode`)."""
    auto_train: bool = False
    offset: bool = False
    """Include the offset + threshold baseline in the full stage (its fit takes seconds)."""
    lam_step: float = 0.0
    """The lambda slider's step (the session prefetches one step either side for a conditioned pair)."""

    def scenario(self) -> Scenario:
        lam = self.lam if self.lam is None else LAM.check("lambda", self.lam)
        SEED.check("seed", self.seed)
        base = base_scenario(self.scenario_name, self.system)
        scenario = base if lam is None else base.with_lam(lam)
        scenario = scenario if self.weights is None else scenario.with_weights(self.weights)
        n = scenario.system.dim
        if n == 1 and tuple(self.dims) == (0, 0):
            pass  # a 1-D system: the landscape is a line
        elif len(self.dims) != 2 or self.dims[0] == self.dims[1] or not all(0 <= d < n for d in self.dims):
            raise ValueError(f"landscape coordinates must be two different ones in 0..{n - 1}, got {self.dims}")
        return scenario

    def slice_mode(self, scenario: Scenario) -> int:
        """The mode the landscape slice goes through (-1: none, the other coordinates at 0)."""
        if self.through == THROUGH_LIKELY:
            return int(scenario.noise.weights.argmax())
        return self.through

    @classmethod
    def preset(cls, name: str, **kw) -> "Settings":
        """The settings of a named preset (its system, lambda and weights)."""
        s = get_scenario(name)
        return cls(name, s.system_name, s.lam, tuple(s.noise.weights.tolist()), **kw)


def rebalance(weights: list[float], k: int, value: float) -> list[float] | None:
    """Weights with mode ``k`` set to ``value`` and the others rescaled to sum to 1 - value.

    Others at zero share 1 - value equally (from (1, 0), weight 1 to 0 gives (0, 1)). None if that
    would leave every weight at zero (a one-mode mixture's weight set to 0).
    """
    value = min(max(float(value), 0.0), 1.0)
    others = [w for i, w in enumerate(weights) if i != k]
    rest = sum(others)
    if value == 0.0 and not others:
        return None
    if rest > 0:
        scaled = [w * (1.0 - value) / rest for w in others]
    else:
        scaled = [(1.0 - value) / len(others)] * len(others) if others else []
    return scaled[:k] + [value] + scaled[k:]


def weight_steps(weights: list[float], step: float) -> list[list[float]]:
    """The weights one slider step either side of each weight, as :func:`rebalance` leaves them
    (from the corner (1, 0) one step gives (0.99, 0.01)); steps beyond [0, 1] are left out. Two modes
    have two: moving either slider gives the same ones."""
    out: list[list[float]] = []
    for k in range(1 if len(weights) == 2 else len(weights)):
        for value in (weights[k] + step, weights[k] - step):
            new = rebalance(weights, k, value) if 0.0 <= value <= 1.0 else None
            if new is not None and new not in out:
                out.append(new)
    return out


def lambda_range(preset_lam: float) -> tuple[float, float]:
    """(max, step) of the lambda slider for a preset: a nice max, 1000 steps."""
    top = LAMBDA_RANGE * max(preset_lam, 1.0)
    mag = 10 ** math.floor(math.log10(top))
    top = math.ceil(top / mag) * mag
    return float(top), float(top / 1000)


def weight_sliders() -> int:
    """Weight sliders to create: the most modes of any scenario on offer (presets: 4; unused ones are
    hidden). A mixture may have up to :data:`calm_viz.noise.MAX_MODES` modes."""
    return max(base_scenario(name, None).noise.n_modes for name in scenario_names())


def compatible_systems(scenario_name: str) -> list[str]:
    """The preset's system and its variants (``vdp`` and the paper's literal ``vdp-literal``)."""
    own = base_scenario(scenario_name, None).system_name
    return [own] + [name for name in SYSTEMS if name != own and name.startswith(own + "-")]


def slice_options(n_modes: int) -> list[str]:
    """The landscape slices of an n > 2 system: the other coordinates at 0, through the likely mode
    (the default), or through a given mode."""
    return [SLICE_ZERO, SLICE_LIKELY] + [f"through mode {k + 1}'s errors' mean" for k in range(n_modes)]


def slice_through(option: str, options: list[str]) -> int:
    """``Settings.through`` of a slice option (:func:`slice_options`)."""
    k = options.index(option) if option in options else 0
    return {0: THROUGH_ZERO, 1: THROUGH_LIKELY}.get(k, k - 2)
