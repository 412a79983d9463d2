"""Training hyperparameters and the named budgets, with the one range checker behind every field and flag.

A :class:`Bound` says what a value may be (an integer in 1..4096, a number in (0, 1], one of a few
words) and turns a bad value into one error message that names the field and the range. The same
bound checks a :class:`TrainConfig` field on construction, parses the ``calm-viz train`` flag
generated from it, and checks checkpoint metadata and the other command-line flags.

This module imports neither torch nor numpy: ``calm-viz --help`` and the parsers load it at once.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field, fields, replace

INT_MAX = 2 ** 31 - 1
"""The largest integer any field or flag accepts unless its bound says less."""
SEED_MAX = 2 ** 32 - 1
"""Seeds are integers in 0..SEED_MAX (numpy's and torch's common range, exact in a browser's numbers)."""
LAM_MAX = 1e12
"""Largest accepted lambda (a price beyond it overflows float32 costs)."""
TRUE_WORDS = ("1", "true", "yes", "on")
FALSE_WORDS = ("0", "false", "no", "off")
SHOWN_CHARS = 40
"""A rejected value is shown up to this many characters."""
STATE_VALUES_MAX = 20_000_000
"""Episodes x horizon x state dimension: at most this many state values in one batch of draws (a
rollout holds several tensors of that size: about 2 GB at the limit)."""
ARRAY_LIBRARIES = ("numpy", "torch")


def from_array_library(value) -> bool:
    """Whether ``value`` is a numpy or torch object with ``tolist`` (an array, tensor or scalar)."""
    return type(value).__module__.split(".")[0] in ARRAY_LIBRARIES and hasattr(value, "tolist")


def plain(value):
    """A numpy or torch scalar (``np.int64(8)``, a 0-d array or tensor) as the Python number it holds;
    anything else as given. Booleans stay booleans (``np.True_`` -> ``True``), so a numeric
    :class:`Bound` refuses them as it refuses ``True``; arrays of other shapes stay arrays."""
    if from_array_library(value) and getattr(value, "ndim", None) == 0:
        return value.tolist()
    return value


def digit_count(n: int) -> int:
    """Decimal digits of the integer ``n`` (without ``str``, which refuses integers beyond 4300 digits)."""
    digits = int(abs(n).bit_length() * math.log10(2)) + 1  # exact or one too many
    return max(1, digits - (10 ** (digits - 1) > abs(n)))


def show_value(value) -> str:
    """``value`` as an error message shows it: its repr up to SHOWN_CHARS, a long integer by its length."""
    if isinstance(value, int) and not isinstance(value, bool) and abs(value) >= 10 ** (SHOWN_CHARS - 1):
        return f"a {digit_count(value)}-digit number"
    return " ".join(repr(value).split())[:SHOWN_CHARS]


def check_type(name: str, value, kind: type):
    """``value`` if it is a ``kind``; else TypeError naming ``name``."""
    if not isinstance(value, kind):
        raise TypeError(f"{name} must be a {kind.__name__}, got {type(value).__name__}")
    return value


@dataclass(frozen=True)
class Bound:
    """The values a field or flag takes: ``kind`` (int, float, bool or str) and a range or choices.

    ``lo``/``hi`` are inclusive; ``lo_open`` excludes ``lo``. Floats must be finite."""

    kind: type
    lo: float | None = None
    hi: float | None = None
    lo_open: bool = False
    choices: tuple[str, ...] = ()

    def describe(self) -> str:
        if self.choices:
            return f"one of {', '.join(self.choices)}"
        if self.kind is bool:
            return "true or false (1/0, yes/no, on/off)"
        if self.kind is str:
            return "a string"
        noun = "an integer" if self.kind is int else "a finite number"
        lo, hi = self.lo, self.hi
        if lo is not None and hi is not None:
            if self.lo_open:
                return f"{noun} in ({lo:g}, {hi:g}]"
            return f"{noun} in {lo}..{hi}" if self.kind is int else f"{noun} in {lo:g}..{hi:g}"
        if lo is not None:
            return f"{noun} {'>' if self.lo_open else '>='} {lo:g}"
        return noun

    def fail(self, name: str, shown) -> ValueError:
        return ValueError(f"{name} must be {self.describe()}, got {shown}")

    def check(self, name: str, value):
        """``value`` if it is in bounds (ints accepted for floats, as floats; numpy and torch scalars as the
        Python numbers they hold, :func:`plain`); ValueError naming ``name``."""
        value = plain(value)
        shown = show_value(value)
        if self.kind is bool:
            if not isinstance(value, bool):
                raise self.fail(name, shown)
            return value
        if self.kind is str:
            if not isinstance(value, str) or (self.choices and value not in self.choices):
                raise self.fail(name, shown)
            return value
        if isinstance(value, bool) or not isinstance(value, (int, float) if self.kind is float else int):
            raise self.fail(name, shown)
        if self.kind is float:
            try:
                value = float(value) + 0.0  # + 0.0: -0.0 is 0 (a lambda shows as 0, not -0)
            except OverflowError:  # an int beyond float64
                raise self.fail(name, show_value(value)) from None
            if not math.isfinite(value):
                raise self.fail(name, shown)
        low_ok = self.lo is None or (value > self.lo if self.lo_open else value >= self.lo)
        if not (low_ok and (self.hi is None or value <= self.hi)):
            raise self.fail(name, shown)
        return value

    def parse(self, name: str, text: str):
        """The value typed as ``text`` (a flag, a form field), checked."""
        t = str(text).strip()
        shown = repr(t[:SHOWN_CHARS])
        if self.kind is bool:
            if t.lower() not in TRUE_WORDS + FALSE_WORDS:
                raise self.fail(name, shown)
            return t.lower() in TRUE_WORDS
        if self.kind is str:
            return self.check(name, t)
        try:
            value = int(t) if self.kind is int else float(t)
        except ValueError:
            raise self.fail(name, shown) from None
        return self.check(name, value)

    def argtype(self, flag: str):
        """An argparse ``type=``: the parsed value, or argparse's error with this bound's message."""
        import argparse

        def parse(text):
            try:
                return self.parse(flag, text)
            except ValueError as exc:
                raise argparse.ArgumentTypeError(str(exc)) from None
        return parse


def knob(default, bound: Bound, doc: str):
    """A TrainConfig field: its default, its bound and its one-line description (CLI help, README)."""
    return field(default=default, metadata={"bound": bound, "doc": doc})


SEED = Bound(int, 0, SEED_MAX)
"""Every seed: the CLI's ``--seed``, the dashboard's Seed box, a sweep run, :class:`~calm_viz.app.settings.Settings`."""
LAM = Bound(float, 0.0, LAM_MAX)
"""Every lambda: :class:`~calm_viz.scenarios.Scenario`, the CLI's ``--lam``, the dashboard's lambda box."""
NONNEG_INT = Bound(int, 0)
POSITIVE_INT = Bound(int, 1)
ITERATIONS = Bound(int, 0, 1_000_000)
EPISODES = Bound(int, 1, 65_536)
STEPS = Bound(int, 1, 10_000)
UNIT = Bound(float, 0.0, 1.0, lo_open=True)
POSITIVE = Bound(float, 0.0, lo_open=True)
NONNEG = Bound(float, 0.0)
HIDDEN = Bound(int, 1, 4096)
"""Network width; checkpoints are refused outside it too."""
LAYERS = Bound(int, 1, 16)
"""Hidden layers; checkpoints are refused outside it too."""

ESTIMATOR_INPUTS = ("auto", "age", "paper", "bounded")
"""What the residual estimator reads besides the age (:class:`calm_viz.policies.ResidualEstimator`)."""
STARTS = ("all", "paper")
"""Values of TrainConfig.starts."""
TABLE_STARTS = ("own", "cold")
"""Values of ConditionedConfig.table_starts."""
VALIDATION_FACTOR = 4
"""The validation horizon is at least this many training horizons (a residual that drifts shows)."""
VALIDATION_SEED = 1_000_003
"""Validation episodes use seed + VALIDATION_SEED, never the evaluation seeds."""


@dataclass(frozen=True)
class TrainConfig:
    """Every hyperparameter of a CALM run; recorded in each checkpoint. Frozen and validated on
    construction (ValueError naming the field): derive variants with ``dataclasses.replace``."""

    budget: str = knob("fast", Bound(str), "Name of the budget these numbers came from (informational).")
    pretrain_iters: int = knob(20, ITERATIONS, "PPO iterations of scheduler pre-training against the fixed "
                               "initial estimator (paper: 1000).")
    outer_iters: int = knob(3, ITERATIONS, "Outer iterations of the alternation (paper: 10).")
    ppo_iters: int = knob(10, ITERATIONS, "PPO iterations (rollout + update) per outer iteration (paper: 80).")
    est_iters: int = knob(40, ITERATIONS, "Estimator gradient steps per outer iteration, one batched rollout "
                          "each (paper: 150).")
    horizon: int = knob(80, STEPS, "Training rollout length; a truncation, bootstrapped (paper: 80).")
    n_envs: int = knob(128, EPISODES, "Episodes per PPO rollout.")
    est_batch: int = knob(256, EPISODES, "Episodes per estimator gradient step.")
    ppo_epochs: int = knob(4, Bound(int, 1, 1000), "Passes over each PPO rollout.")
    minibatches: int = knob(4, Bound(int, 1, INT_MAX), "Minibatches per PPO pass.")
    gamma: float = knob(0.97, UNIT, "Discount of the PPO returns (the paper does not give one).")
    gae_lambda: float = knob(0.9, UNIT, "GAE lambda (paper: 0.9).")
    clip: float = knob(0.2, POSITIVE, "PPO clipping epsilon (paper: 0.2).")
    ent_coef: float = knob(0.003, NONNEG, "Entropy bonus weight.")
    vf_coef: float = knob(0.5, NONNEG, "Value-loss weight.")
    max_grad_norm: float = knob(1.0, POSITIVE, "Gradient-norm clip, applied before every optimizer step.")
    lr: float = knob(1e-3, POSITIVE, "Adam learning rate of the scheduler and value networks (paper: 1e-3).")
    est_lr: float = knob(3e-3, POSITIVE, "Adam learning rate of the estimator (paper: 1e-3; the paper "
                         "budget uses it).")
    est_weight_decay: float = knob(1e-5, NONNEG, "Weight decay of the estimator's AdamW (paper: Adam with "
                                   "weight decay).")
    est_discount: float = knob(0.9999, UNIT, "Discount of the estimator's rollout loss (the paper's metric "
                               "discount).")
    est_sample: bool = knob(False, Bound(bool), "Estimator rollouts use sampled (true) or greedy (false) "
                            "scheduler decisions.")
    hidden: int = knob(64, HIDDEN, "Width of every network.")
    layers: int = knob(2, LAYERS, "Hidden layers of every network.")
    val_episodes: int = knob(128, EPISODES, "Validation episodes (greedy, val_horizon steps) after each phase.")
    val_horizon: int = knob(500, STEPS, "Validation horizon.")
    val_every: int = knob(10, Bound(int, 1, INT_MAX), "Also validate every this many iterations inside a "
                          "phase (for the live curve).")
    est_inputs: str = knob("auto", Bound(str, choices=ESTIMATOR_INPUTS),
                           "What the residual net reads besides the age: age, paper (xhat, as in the paper), "
                           "bounded, or auto (age for linear systems, bounded otherwise).")
    starts: str = knob("all", Bound(str, choices=STARTS),
                       "all: the baseline starts compete and the paper's start and the best baseline start "
                       "are trained; paper: only Algorithm 1's start (linear estimator, PPO from scratch).")

    def __post_init__(self):
        for f in fields(self):
            object.__setattr__(self, f.name, f.metadata["bound"].check(f"TrainConfig.{f.name}", getattr(self, f.name)))
        if self.n_envs * self.horizon < self.minibatches:
            raise ValueError("TrainConfig.minibatches must not exceed n_envs * horizon")
        if self.val_horizon < VALIDATION_FACTOR * self.horizon:
            raise ValueError(f"TrainConfig.val_horizon must be >= {VALIDATION_FACTOR} x horizon "
                             f"({VALIDATION_FACTOR * self.horizon}), got {self.val_horizon}")

    @property
    def total_iterations(self) -> int:
        return self.pretrain_iters + self.outer_iters * (self.ppo_iters + self.est_iters)

    @classmethod
    def knobs(cls):
        """``(name, bound, doc)`` of every hyperparameter (every field but ``budget``)."""
        return [(f.name, f.metadata["bound"], f.metadata["doc"]) for f in fields(cls) if f.name != "budget"]


@dataclass(frozen=True)
class ConditionedConfig:
    """The closed-form stages of a conditioned run (the CALM stage reads a :class:`TrainConfig`:
    ``outer_iters``, ``ppo_iters``, ``est_iters``, ``n_envs``, ``est_batch``, ``horizon``, the PPO and
    estimator settings). Frozen and validated like TrainConfig."""

    anchor_steps: int = knob(10, Bound(int, 1, 64), "Anchor weights on the simplex lattice k / anchor_steps.")
    anchor_lams: int = knob(17, Bound(int, 2, 256), "Lambdas per anchor (log grid over the box).")
    anchor_taus: int = knob(56, Bound(int, 3, 1024), "Thresholds in the anchors' common grid.")
    distill_steps: int = knob(1500, ITERATIONS, "Gradient steps of the first distillation (anchors).")
    refine_rounds: int = knob(40, ITERATIONS, "Rounds of the closed form amortised over the box (probe + distil).")
    refine_settings: int = knob(16, Bound(int, 1, 4096), "Settings drawn per refinement round.")
    refine_episodes: int = knob(32, EPISODES, "Episodes per setting, expert and threshold probe in a round.")
    refine_steps: int = knob(150, ITERATIONS, "Distillation steps per refinement round.")
    refine_memory: int = knob(16, Bound(int, 1, 100_000), "Refinement rounds whose targets are kept.")
    block: int = knob(8, EPISODES, "Episodes per setting in CALM's rollouts (a setting per block).")
    val_settings: int = knob(12, Bound(int, 1, 4096), "Validation settings (their own seed).")
    val_setting_episodes: int = knob(64, EPISODES, "Validation episodes per setting (val_horizon steps).")
    refit_rounds: int = knob(30, Bound(int, 0, 100_000),
                             "Rounds of the head refit after CALM (probe with the trained networks + distil of the "
                             "gate, quad and table heads on every round's targets); 0: none.")
    refit_settings: int = knob(64, Bound(int, 1, 4096), "Settings drawn per head-refit round.")
    refit_episodes: int = knob(8, EPISODES, "Episodes per setting, expert and threshold probe in a head-refit round.")
    calibrate_episodes: int = knob(128, Bound(int, 0, 65_536),
                                   "Episodes per threshold probe of the threshold calibration at the validation "
                                   "settings after training (calm_viz.refine.calibrate_threshold); 0: none.")
    gate_rounds: int = knob(30, Bound(int, 0, 100_000),
                            "Rounds of the gate's fit to the plain bindings after the calibration (each expert's "
                            "bound pair measured at the round's settings; then a fresh gate); 0: none.")
    gate_settings: int = knob(256, Bound(int, 1, 65_536), "Settings drawn per round of the gate's fit.")
    gate_episodes: int = knob(8, EPISODES, "Episodes per setting and expert in a round of the gate's fit.")
    gate_steps: int = knob(6000, ITERATIONS, "Gradient steps of the fresh gate's fit.")
    table_settings: int = knob(1200, Bound(int, 0, 65_536),
                               "Settings of the table refit after the calibration (each plain binding's offsets "
                               "polished there, then the table head fitted to them); 0: none.")
    table_episodes: int = knob(256, EPISODES, "Episodes per setting of each least-squares step of the table refit.")
    table_steps: int = knob(4, Bound(int, 1, 64), "Least-squares steps at each setting of the table refit.")
    table_fit_steps: int = knob(2000, ITERATIONS, "Gradient steps of the table head's fit to the polished offsets.")
    table_starts: str = knob("own", Bound(str, choices=TABLE_STARTS),
                             "own: the table refit polishes the gate's expert from the table head's offsets at each "
                             "setting; cold: every refitted expert from its starting offset (the closed form's "
                             "start), a target only where it beats the head's offsets by table_margin.")
    table_margin: float = knob(0.01, Bound(float, 0.0, 0.5),
                               "With table_starts = cold: the relative J a cold polish must gain over the head's "
                               "offsets to become a target.")
    table_seed: int = knob(0, SEED, "0: the table refit draws its settings from the run's generator; otherwise from "
                                    "its own, seeded with this (a further refit of a finished pair, on fresh settings).")
    head_hidden: int = knob(64, HIDDEN, "Width of the quad and table heads.")
    gate_hidden: int = knob(128, HIDDEN, "Width of the gate (each expert's predicted log J at the setting).")
    gate_layers: int = knob(3, LAYERS, "Hidden layers of the gate.")

    def __post_init__(self):
        for f in fields(self):
            object.__setattr__(self, f.name, f.metadata["bound"].check(f"ConditionedConfig.{f.name}", getattr(self, f.name)))

    @classmethod
    def knobs(cls):
        """``(name, bound, doc)`` of every field."""
        return [(f.name, f.metadata["bound"], f.metadata["doc"]) for f in fields(cls)]


def describe_box(lam, weight_lo, weight_hi) -> str:
    """A conditioned pair's box in words: ``lambda 0.5..450, any weights`` or ``..., w1 0.15..0.75``
    (:meth:`calm_viz.conditioned.Box.describe`; torch-free, for ``calm-viz scenarios``)."""
    bounds = ", ".join(f"w{m + 1} {a:g}..{b:g}" for m, (a, b) in enumerate(zip(weight_lo, weight_hi))
                       if (a, b) != (0.0, 1.0))
    return f"lambda {lam[0]:g}..{lam[1]:g}" + (f", {bounds}" if bounds else ", any weights")


CONDITIONED_TRAIN = {"outer_iters": 2, "lr": 3e-4, "est_lr": 3e-4}
"""The CALM stage of a conditioned pair (on the named budget): two outer iterations at a tenth of the
dedicated pairs' learning rates (one network serves every setting: a step that helps one setting must
not undo others)."""


BUDGETS = {
    "tiny": TrainConfig(budget="tiny", pretrain_iters=6, outer_iters=1, ppo_iters=4, est_iters=6, n_envs=64,
                        est_batch=64, val_episodes=64, val_horizon=320, hidden=32),
    "fast": TrainConfig(),
    "paper": TrainConfig(budget="paper", pretrain_iters=1000, outer_iters=10, ppo_iters=80, est_iters=150,
                          n_envs=256, est_lr=1e-3),
}
"""Named budgets: ``paper`` is Algorithm 1's schedule; ``fast`` our default; ``tiny`` for tests."""


def get_budget(name: str, **overrides) -> TrainConfig:
    """A named budget with some fields replaced (checked: ValueError naming the field)."""
    if name not in BUDGETS:
        raise ValueError(f"unknown budget {name!r}; valid: {', '.join(BUDGETS)}")
    unknown = sorted(set(overrides) - {f.name for f in fields(TrainConfig)})
    if unknown:
        raise ValueError(f"unknown TrainConfig field {unknown[0]!r}; valid: {', '.join(n for n, _, _ in TrainConfig.knobs())}")
    return replace(BUDGETS[name], **overrides)
