"""Labelled generated cases for the fuzz tests and ``scripts/fuzz_report.py``.

A :class:`Case` calls one entry point with arguments that hypothesis draws: all valid, or exactly one
invalid (``bad`` names it). A valid case must work (and pass the case's ``check``); an invalid one must
raise an accepted exception (ValueError or TypeError; RuntimeError for a call out of order) whose
message is one line naming the argument. :class:`Tally` runs cases and counts the outcomes:

* ``ok``: a valid case worked; ``clean error``: an invalid case was refused with such a message;
* ``silent acceptance``: an invalid case worked (goal 0);
* ``false rejection``: a valid case was refused (goal 0);
* ``traceback``: any other exception, a message that is not one line or does not name the argument, a
  valid result that fails its check, or a hang (goal 0).

Valid numbers come as Python, numpy and torch scalars (0-d arrays and tensors too); invalid ones are
out of range, non-finite, booleans, strings, arrays of other shapes, integers beyond float64.
The surfaces: :func:`env_cases` (``calm_viz.envs``), :func:`api_cases` (the README's Python API) and
:func:`checkpoint_cases` (non-finite weights and metadata).
"""

from __future__ import annotations

import contextlib
import itertools
import json
import math
import signal
import time
import traceback
import warnings
from collections import Counter, defaultdict
from dataclasses import dataclass, field
from functools import lru_cache
from typing import Any, Callable

import numpy as np
import torch
from hypothesis import HealthCheck, Phase, given, settings
from hypothesis import strategies as st

from calm_viz.config import LAM_MAX, SEED_MAX, digit_count, plain

CASE_LIMIT_S = 20.0
"""Per-case time limit: a case running longer counts as a hang."""
OUTCOMES = ("ok", "clean error", "silent acceptance", "false rejection", "traceback")
SHOWN_FAILURES = 8
"""Failures kept per surface for the assertion message."""


class Hang(BaseException):
    """Raised by the per-case alarm (a BaseException, so code under test cannot swallow it)."""


@contextlib.contextmanager
def time_limit(seconds: float):
    """SIGALRM after ``seconds``; restores any alarm already set (pytest-timeout uses one)."""
    def fire(signum, frame):
        raise Hang(f"no result within {seconds:g} s")
    prev_handler = signal.signal(signal.SIGALRM, fire)
    prev_delay, prev_interval = signal.getitimer(signal.ITIMER_REAL)
    t0 = time.monotonic()
    signal.setitimer(signal.ITIMER_REAL, seconds)
    try:
        yield
    finally:
        signal.setitimer(signal.ITIMER_REAL, 0)
        signal.signal(signal.SIGALRM, prev_handler)
        if prev_delay:
            signal.setitimer(signal.ITIMER_REAL, max(1e-3, prev_delay - (time.monotonic() - t0)), prev_interval)


def one_line(text: str) -> bool:
    return bool(text) and "\n" not in text.strip() and "Traceback" not in text and len(text) < 2000


def shown(value) -> str:
    """``value`` for a failure report (an integer too long for ``repr`` by its length)."""
    if isinstance(value, int) and not isinstance(value, bool) and abs(value) > 10 ** 30:
        return f"<{digit_count(value)}-digit int>"
    if isinstance(value, (list, tuple)) and len(value) < 8:
        inner = ", ".join(shown(v) for v in value)
        return f"[{inner}]" if isinstance(value, list) else f"({inner})"
    return repr(value)[:80]


# ------------------------------------------------------------------------------------------- cases
@dataclass
class Case:
    """One call: ``fn()`` with ``bad`` the invalid argument's name (None: every argument valid)."""

    call: str
    fn: Callable[[], Any]
    bad: str | None = None
    names: tuple[str, ...] = ()
    """Words one of which an invalid case's message must hold (default: ``bad``)."""
    accept: tuple[type, ...] = (ValueError, TypeError)
    check: Callable[[Any], None] | None = None
    """Asserts on a valid case's result."""

    def outcome(self) -> tuple[str, str | None]:
        """``(one of OUTCOMES, why)``: why is None for ok and clean error."""
        try:
            with time_limit(CASE_LIMIT_S):
                try:
                    result = self.fn()
                    if self.bad is None and self.check is not None:
                        self.check(result)
                except self.accept as exc:
                    return self._refused(exc)
        except BaseException as exc:  # noqa: BLE001 - a traceback is what we look for
            tail = " | ".join(traceback.format_exc(limit=-3).strip().splitlines()[-4:-1])
            return "traceback", f"{type(exc).__name__}: {str(exc)[:300]} <- {tail}"
        if self.bad is not None:
            return "silent acceptance", f"returned {shown(result)}"
        return "ok", None

    def _refused(self, exc: BaseException) -> tuple[str, str | None]:
        msg = str(exc)
        if self.bad is None:
            return "false rejection", f"{type(exc).__name__}: {msg[:300]}"
        names = self.names or (self.bad,)
        if not one_line(msg) or not any(n in msg for n in names):
            return "traceback", f"unclear {type(exc).__name__} (should name {' or '.join(names)}): {msg[:300]!r}"
        return "clean error", None


@dataclass
class Tally:
    """Outcome counts per surface, and the first failures."""

    counts: dict = field(default_factory=lambda: defaultdict(Counter))
    failures: dict = field(default_factory=lambda: defaultdict(list))

    def run(self, surface: str, case: Case) -> str:
        outcome, why = case.outcome()
        self.counts[surface][outcome] += 1
        if why is not None and len(self.failures[surface]) < SHOWN_FAILURES:
            self.failures[surface].append(f"{outcome}: {case.call} [invalid: {case.bad}]\n    {why}")
        return outcome

    def cases(self, surface: str) -> int:
        return sum(self.counts[surface].values())

    def table(self) -> str:
        head = f"{'surface':<14}{'cases':>7}{'ok':>7}{'clean errors':>14}{'silent acceptances':>20}" \
               f"{'false rejections':>18}{'tracebacks':>12}"
        rows = [head]
        for surface, c in self.counts.items():
            rows.append(f"{surface:<14}{self.cases(surface):>7}" + "".join(
                f"{c[o]:>{w}}" for o, w in zip(OUTCOMES, (7, 14, 20, 18, 12))))
        return "\n".join(rows)

    def assert_clean(self, surface: str, at_least: int) -> None:
        c = self.counts[surface]
        assert not self.failures[surface], (f"{surface}: {sum(c[o] for o in OUTCOMES[2:])} of {self.cases(surface)} "
                                            f"cases failed:\n" + "\n".join(self.failures[surface]))
        assert self.cases(surface) >= at_least, self.table()
        assert c["ok"] > at_least // 10 and c["clean error"] > at_least // 10, self.table()  # both exercised


def run_surface(tally: Tally, surface: str, strategy, n: int) -> None:
    """Draw ``n`` cases from ``strategy`` (deterministically) and run each through ``tally``."""
    @settings(max_examples=n, database=None, derandomize=True, deadline=None, phases=[Phase.generate],
              suppress_health_check=list(HealthCheck))
    @given(strategy)
    def one(case):
        tally.run(surface, case)

    one()


@st.composite
def call(draw, name: str, fn: Callable, args: dict, *, names: dict | None = None, accept=(ValueError, TypeError),
         check=None, valid_share: float = 0.4):
    """A case calling ``fn(**kwargs)``: ``args`` maps each keyword to ``(valid strategy, invalid strategy or
    None)``; at most one argument is drawn from its invalid strategy. ``names`` gives the words an
    error about an argument may use instead of its name."""
    can_be_bad = [k for k, (_, bad) in args.items() if bad is not None]
    bad = None if draw(st.floats(0, 1)) < valid_share or not can_be_bad else draw(st.sampled_from(can_be_bad))
    kwargs = {k: draw(bad_s if k == bad else good) for k, (good, bad_s) in args.items()}
    kwargs = {k: v for k, v in kwargs.items() if v is not OMIT}
    text = f"{name}({', '.join(f'{k}={shown(v)}' for k, v in kwargs.items())})"
    return Case(text, lambda: fn(**kwargs), bad, tuple((names or {}).get(bad, (bad,))) if bad else (), accept, check)


OMIT = object()
"""An argument left out of the call (its default)."""


# ------------------------------------------------------------------------------------------ values
def _int_kinds(v: int) -> list[Callable]:
    kinds: list[Callable] = [int]
    if -2 ** 63 <= v < 2 ** 63:
        kinds += [np.int64, np.array, torch.tensor]
    if -2 ** 31 <= v < 2 ** 31:
        kinds += [np.int32, lambda x: torch.tensor(x, dtype=torch.int32)]
    if 0 <= v < 2 ** 16:
        kinds.append(np.uint16)
    if 0 <= v < 2 ** 32:
        kinds.append(np.uint32)
    if 2 ** 63 <= v < 2 ** 64:
        kinds.append(np.uint64)
    return kinds


@st.composite
def ints(draw, lo: int, hi: int):
    """An integer in lo..hi as a Python int or a numpy or torch integer (scalar, 0-d array, 0-d tensor)."""
    v = draw(st.integers(lo, hi))
    return draw(st.sampled_from(_int_kinds(v)))(v)


def _float_kinds(v: float, inside: Callable[[float], bool]) -> list[Callable]:
    kinds = [float, np.float64, np.array, lambda x: torch.tensor(x, dtype=torch.float64)]
    if inside(float(np.float32(v))):
        kinds += [np.float32, lambda x: torch.tensor(x, dtype=torch.float32)]
    if float(v).is_integer() and abs(v) < 2 ** 53:
        kinds += [lambda x: int(x), lambda x: np.int64(int(x))]
    return kinds


@st.composite
def floats(draw, lo: float, hi: float, lo_open: bool = False):
    """A number in [lo, hi] ((lo, hi] with lo_open) as a Python, numpy or torch float (or an integer)."""
    inside = (lambda x: lo < x <= hi) if lo_open else (lambda x: lo <= x <= hi)
    v = draw(st.floats(lo, hi, exclude_min=lo_open).filter(inside) | st.sampled_from([x for x in (lo, hi, 1.0) if inside(x)]))
    return draw(st.sampled_from(_float_kinds(v, inside)))(v)


NAN, INF = float("nan"), float("inf")
NOT_NUMBERS = (None, "8", "", b"8", [8], (8,), {"a": 1}, np.array([8]), torch.tensor([8]), np.array([[1.0]]),
               1 + 2j, np.str_("8"), Ellipsis)
BOOLEANS = (True, False, np.True_, np.False_, torch.tensor(True))
NON_FINITE = (NAN, INF, -INF, np.float64(NAN), np.float32(INF), torch.tensor(NAN))
HUGE = st.sampled_from([400, -400, 5000]).map(lambda d: 10 ** d if d > 0 else -10 ** -d)
"""Integers beyond float64 (and, 5000 digits, beyond ``str``); a strategy, since hypothesis may ``repr``
a ``sampled_from``'s elements."""


def bad_ints(lo: int, hi: int | None):
    """Not an integer in lo..hi: out of range (in every integer kind), a float, boolean, string, array..."""
    out = st.integers(min(lo - 1000, -2 ** 70), lo - 1)
    if hi is not None:
        out = out | st.integers(hi + 1, max(hi * 1000, 2 ** 70))
    wrong = NOT_NUMBERS + BOOLEANS + NON_FINITE + (1.5, 8.0, np.float64(2.0), torch.tensor(3.0), np.float32(1.0))
    return out.flatmap(lambda v: st.sampled_from(_int_kinds(v)).map(lambda k: k(v))) | st.sampled_from(wrong) | HUGE


def bad_floats(lo: float, hi: float | None, lo_open: bool = False):
    """Not a finite number in the range: out of range, non-finite, a boolean, string, array, a 400-digit integer."""
    below = st.floats(max(lo - 1e6, -1e300), lo, exclude_max=not lo_open).filter(lambda x: x < lo or (lo_open and x == lo))
    out = below if hi is None else below | st.floats(hi, 1e300, exclude_min=True).filter(lambda x: x > hi)
    return out.flatmap(lambda v: st.sampled_from([float, np.float64, lambda x: torch.tensor(x, dtype=torch.float64)])
                       .map(lambda k: k(v))) | st.sampled_from(NOT_NUMBERS + BOOLEANS + NON_FINITE) | HUGE


def flags():
    return st.sampled_from([True, False, np.True_, np.False_, torch.tensor(True)])


BAD_FLAGS = st.sampled_from([1, 0, "yes", "", None, 1.0, np.int64(1), [True], np.array([True, False])])
SEEDS = ints(0, SEED_MAX)
BAD_SEEDS = bad_ints(0, SEED_MAX)
GENERATOR_SEEDS = ints(0, 2 ** 64 - 1)
BAD_GENERATOR_SEEDS = bad_ints(0, 2 ** 64 - 1)
LAMS = floats(0.0, LAM_MAX)
BAD_LAMS = bad_floats(0.0, LAM_MAX)


def in_forms(values: list) -> st.SearchStrategy:
    """A list of numbers as a list, tuple, numpy array, torch tensor or list of numpy/torch scalars."""
    return st.sampled_from([list, tuple, np.array, lambda v: torch.tensor(v, dtype=torch.float64),
                            lambda v: [np.float64(x) for x in v], lambda v: [torch.tensor(x) for x in v],
                            lambda v: np.array(v, dtype=np.float32)]).map(lambda f: f(values))


@lru_cache(maxsize=None)
def scenario(name: str):
    from calm_viz.scenarios import get_scenario
    return get_scenario(name)


SCENARIO_NAMES = ("pendulum-2mode", "vdp-2mode", "boeing747-2mode", "pendulum-3mode")
SCENARIOS = st.sampled_from(SCENARIO_NAMES).map(scenario)
NOT_SCENARIOS = st.sampled_from([None, "pendulum-2mode", 3, {"name": "x"}, [1]])


def finite_result(value) -> None:
    """Assert that every number in a result (dicts, lists, tensors, arrays) is finite (CI of one episode: NaN)."""
    if isinstance(value, dict):
        for k, v in value.items():
            if not (k.endswith("ci95") and value.get("episodes") == 1):
                finite_result(v)
    elif isinstance(value, (list, tuple)):
        for v in value:
            finite_result(v)
    elif isinstance(value, torch.Tensor):
        assert torch.isfinite(value.detach()).all(), f"not finite: {shown(value)}"
    elif isinstance(value, (float, np.ndarray)):
        assert np.isfinite(np.asarray(value, dtype=np.float64)).all(), f"not finite: {shown(value)}"


# -------------------------------------------------------------------------------------------- envs
_ENV_NAMES = itertools.count()


def _fresh_env_name() -> str:
    return f"fuzz-{next(_ENV_NAMES)}"


def _checked_env(env) -> None:
    """The constructed env resets and steps, inside its spaces."""
    obs, _ = env.reset(seed=0)
    assert env.observation_space.contains(obs), obs
    obs, reward, terminated, truncated, _ = env.step(env.action_space.sample() * 0)
    assert env.observation_space.contains(obs) and np.isfinite(reward).all()


@st.composite
def _env_construction(draw):
    from calm_viz import envs
    from calm_viz.policies import LinearEstimator
    kind = draw(st.sampled_from(["single", "vector", "sb3"]))
    name = draw(st.sampled_from(SCENARIO_NAMES))
    est = st.sampled_from(["linear", "zero-mean", LinearEstimator(scenario(name).system, scenario(name).noise)])
    args = {"scenario": (st.sampled_from([name, scenario(name)]), st.sampled_from(["nope", 3, None, ""])),
            "estimator": (est, st.sampled_from(["nope", 3, None, "checkpoint:/nonexistent"])),
            "horizon": (ints(1, 30), bad_ints(1, 10_000)),
            "aoi": (flags(), BAD_FLAGS),
            "reward_scale": (st.none() | floats(1e-3, 1e3), bad_floats(0.0, None, lo_open=True).filter(_not_none))}
    names = {"scenario": ("scenario",), "estimator": ("estimator", "checkpoint")}
    if kind == "single":
        return draw(call("SchedulingEnv", envs.SchedulingEnv, args, names=names, check=_checked_env))
    args["num_envs"] = (ints(1, 16), bad_ints(1, 65_536) | st.just(60_000))
    if kind == "vector":
        return draw(call("SchedulingVectorEnv", _long_if_many(envs.SchedulingVectorEnv), args, names=names,
                         check=_checked_env))
    args["seed"] = (GENERATOR_SEEDS, BAD_GENERATOR_SEEDS)
    return draw(call("sb3_vec_env", _long_if_many(envs.sb3_vec_env), args, names=names, check=_checked_sb3))


def _checked_sb3(env) -> None:
    obs = env.reset()
    assert env.observation_space.contains(obs[0])
    finite_result(env.step(np.zeros(env.num_envs, int))[:3])


def _long_if_many(make):
    """``make(num_envs=..., horizon=..., ...)``, with num_envs 60,000 paired with a horizon of 10,000 (each in
    range, too many steps together)."""
    def build(num_envs, horizon, **kw):
        if isinstance(num_envs, int) and num_envs == 60_000:
            horizon = 10_000
        return make(num_envs=num_envs, horizon=horizon, **kw)
    return build


def _not_none(value) -> bool:
    return value is not None


def _not_whole(value) -> bool:
    """Not a whole float (a periodic scheduler takes ``k = 3.0`` as 3)."""
    v = plain(value)
    return not (isinstance(v, float) and v.is_integer() and 1 <= v <= 10 ** 9)


def _not_a_sweep(value) -> bool:
    """Not a 1-D list of numbers (a threshold or periodic scheduler takes one per episode, for sweeps)."""
    return not (isinstance(value, (list, tuple, np.ndarray, torch.Tensor)) and np.ndim(value) == 1)


@lru_cache(maxsize=None)
def _envs(n: int):
    from calm_viz import envs
    return (envs.SchedulingEnv("pendulum-2mode", horizon=6), envs.SchedulingVectorEnv("pendulum-2mode", num_envs=n, horizon=6),
            envs.sb3_vec_env("pendulum-2mode", num_envs=n, horizon=6))


def _action_forms(n: int | None):
    """Valid actions for one env (n None) or n envs: 0/1 as ints, booleans, numpy and torch integers."""
    if n is None:
        return st.integers(0, 1).flatmap(lambda v: st.sampled_from(
            [int, bool, np.int64, np.int8, np.uint8, np.array, torch.tensor, np.bool_]).map(lambda k: k(v)))
    dtypes = [np.int64, np.int8, np.uint8, np.bool_, np.int32]
    return st.lists(st.integers(0, 1), min_size=n, max_size=n).flatmap(lambda v: st.sampled_from(
        [list, lambda x: torch.tensor(x), lambda x: torch.tensor(x, dtype=torch.bool)]
        + [lambda x, d=d: np.array(x, dtype=d) for d in dtypes]).map(lambda k: k(v)))


def _bad_actions(n: int | None):
    scalars = [2, -4, NAN, "x", None, 1.0, np.float32(1), torch.tensor(1.0), np.int64(3), 2 ** 70]
    if n is None:
        return st.sampled_from(scalars + [[1], np.array([1])])  # Discrete(2) takes one number, not a list
    shaped = [np.zeros(n - 1, int), np.zeros(n + 1, int), np.zeros((n, 1), int), np.zeros(n), np.full(n, NAN),
              np.full(n, 2), np.full(n, -1), np.array(["1"] * n), [0] * (n - 1) + ["x"], np.zeros((2, n), int),
              torch.zeros(n), torch.full((n,), 2)]
    return st.sampled_from(scalars + shaped)


@st.composite
def _env_use(draw):
    n = draw(st.sampled_from([1, 3, 8]))
    what = draw(st.sampled_from(["reset single", "reset vector", "seed sb3", "step single", "step vector",
                                 "step sb3", "order", "agent", "register"]))
    kind = ("single", "vector", "sb3").index(what.split()[-1]) if what.startswith(("reset", "seed", "step")) else 0
    if what.startswith(("reset", "seed")):
        def fn(seed):
            env = _envs(n)[kind]
            return (env.seed(seed), env.reset()) if kind == 2 else env.reset(seed=seed)
        return draw(call(f"{what}", fn, {"seed": (st.none() | GENERATOR_SEEDS,
                                                   BAD_GENERATOR_SEEDS.filter(_not_none) | st.just([1, 2]))}, check=finite_result))
    if what.startswith("step"):
        return draw(call(f"{what}", lambda action: _step(_envs(n)[kind], action), {"action": (_action_forms(n if kind else None), _bad_actions(n if kind else None))},
                         names={"action": ("action space",)}, check=finite_result))
    if what == "order":
        return draw(st.sampled_from(_order_cases(n)))
    if what == "agent":
        return draw(_agent_case(n))
    return draw(_register_case())


def _step(env, action):
    """One step of ``env`` (reset first, so every case starts an episode)."""
    if hasattr(env, "step_async"):
        env.reset()
        return env.step(action)[:3]
    env.reset(seed=0)
    return env.step(action)[:2]


def _order_cases(n: int) -> list[Case]:
    """Calls out of order: each must be a RuntimeError that says what to call first."""
    from calm_viz import envs

    def wait_first():
        env = envs.sb3_vec_env("pendulum-2mode", num_envs=n, horizon=4)
        env.reset()
        return env.step_wait()

    def async_twice():
        env = envs.sb3_vec_env("pendulum-2mode", num_envs=n, horizon=4)
        env.reset()
        env.step_async(np.zeros(n, int))
        env.step_async(np.zeros(n, int))

    def in_order():
        env = envs.sb3_vec_env("pendulum-2mode", num_envs=n, horizon=4)
        env.reset()
        env.step_async(np.ones(n, int))
        return env.step_wait()[:3]

    def step_before_reset(single: bool):
        env = envs.SchedulingEnv("pendulum-2mode", horizon=4) if single else envs.SchedulingVectorEnv(num_envs=n, horizon=4)
        return env.step(0 if single else np.zeros(n, int))

    def after_truncation():
        env = envs.SchedulingEnv("pendulum-2mode", horizon=2)
        env.reset(seed=1)
        env.step(0), env.step(0)
        return env.step(0)

    order = (RuntimeError,)
    return [Case("step_wait without step_async", wait_first, "order", ("step_async",), order),
            Case("step_async twice", async_twice, "order", ("step_async",), order),
            Case("step_async then step_wait", in_order, check=finite_result),
            Case("SchedulingEnv.step before reset", lambda: step_before_reset(True), "order", ("reset",), order),
            Case("SchedulingVectorEnv.step before reset", lambda: step_before_reset(False), "order", ("reset",), order),
            Case("SchedulingEnv.step after truncation", after_truncation, "order", ("reset",), order)]


class _Model:
    """Stands in for an SB3 model: ``predict(obs, deterministic) -> (actions, state)``."""

    def __init__(self, act):
        self.act = act

    def predict(self, obs, deterministic=False):
        return self.act(obs), None


@st.composite
def _agent_case(draw, episodes: int = 3):
    from calm_viz import envs
    from calm_viz.metrics import evaluate
    from calm_viz.policies import LinearEstimator
    s = scenario("pendulum-2mode")
    good = st.sampled_from([lambda obs: (obs ** 2).sum(-1) > 4.0, lambda obs: np.zeros(len(obs), np.int64),
                            lambda obs: torch.ones(len(obs), dtype=torch.long), _Model(lambda obs: np.ones(len(obs), int)),
                            lambda obs: [1] * len(obs)])
    broken = [lambda obs: np.full(len(obs), 2), lambda obs: np.zeros(len(obs) + 1, int), lambda obs: np.zeros(len(obs)),
              lambda obs: None, _Model(lambda obs: np.full(len(obs), -1)), lambda obs: np.zeros((len(obs), 1), int)]
    not_agents = [None, 2, "always", [1, 0]]

    def run(agent, aoi):
        return evaluate(s, envs.as_scheduler(agent, aoi=aoi), LinearEstimator(s.system, s.noise), episodes=episodes,
                        horizon=5)
    return draw(call("evaluate(as_scheduler(agent, aoi))", run,
                     {"agent": (good, st.sampled_from(broken + not_agents)), "aoi": (st.sampled_from([False, np.False_]), BAD_FLAGS)},
                     names={"agent": ("agent", "action space")}, check=finite_result))


@st.composite
def _register_case(draw):
    from calm_viz import envs
    import gymnasium as gym
    base = envs.env_id("fuzz-base")
    if base not in gym.registry:
        envs.register_scenario("pendulum-2mode", "fuzz-base", horizon=5)

    def register(name, horizon, force):
        name = _fresh_env_name() if name == "<fresh>" else name
        return envs.register_scenario("pendulum-2mode", name, horizon=horizon, force=force)

    def check(eid):
        env = gym.make(eid)
        assert env.unwrapped.scenario.name == "pendulum-2mode"
        env.reset(seed=0)
    names = st.sampled_from(["<fresh>"])
    case = draw(call("register_scenario", register,
                     {"name": (names, st.sampled_from(["", "a b", 3, None, "pendulum-2mode", "fuzz-base", "x" * 65, "a/b"])),
                      "horizon": (ints(1, 20), bad_ints(1, 10_000)), "force": (st.sampled_from([False, np.False_]), BAD_FLAGS)},
                     names={"name": ("name", "already registered")}, check=check))
    if case.bad is None and draw(st.booleans()):  # replacing an id is valid with force=True
        def replace():
            with warnings.catch_warnings():
                warnings.filterwarnings("ignore", ".*Overriding environment")  # Gymnasium says so, as it should
                return envs.register_scenario("pendulum-2mode", "fuzz-base", horizon=5, force=True)
        return Case("register_scenario('fuzz-base', force=True)", replace, check=check)
    return case


def env_cases():
    """Cases for ``calm_viz.envs``: constructors, resets, steps, the SB3 call order, agents, registration."""
    return _env_construction() | _env_use()


# --------------------------------------------------------------------------------------- Python API
def _valid_weights(k: int):
    return st.lists(st.floats(0.05, 1.0), min_size=k, max_size=k).flatmap(in_forms)


def _bad_weights(k: int):
    return st.sampled_from([[1.0] * (k + 1), [0.0] * k, [True] * k, [NAN] * k, [-1.0] + [1.0] * (k - 1), "ab", 5,
                            np.ones(k, dtype=bool), [[1.0] * k], torch.ones(k + 1), {"w": 1}, [10 ** 400] * k])


@st.composite
def _get_scenario(draw):
    from calm_viz.scenarios import get_scenario
    name = draw(st.sampled_from(SCENARIO_NAMES))
    k = scenario(name).noise.n_modes
    system = scenario(name).system_name
    return draw(call("get_scenario", get_scenario, {
        "name": (st.just(name), st.sampled_from(["nope", "", None, 3, ["pendulum-2mode"], "PENDULUM-2MODE"])),
        "lam": (st.none() | LAMS, BAD_LAMS.filter(_not_none)),
        "weights": (st.none() | _valid_weights(k), _bad_weights(k)),
        "system": (st.sampled_from([None, system]), st.sampled_from(["nope", "", 3, [system]]))},
        names={"name": ("scenario", "name"), "weights": ("weights",), "system": ("system",)}, check=_finite_scenario))


def _finite_scenario(s) -> None:
    assert abs(float(s.noise.weights.sum()) - 1.0) < 1e-9 and math.isfinite(s.lam)


@st.composite
def _draws(draw):
    from calm_viz.rollout import draw as draw_episodes
    return draw(call("draw", draw_episodes, {
        "scenario": (SCENARIOS, NOT_SCENARIOS), "episodes": (ints(1, 8), bad_ints(1, 65_536)),
        "horizon": (ints(1, 20), bad_ints(1, 10_000)), "seed": (st.none() | GENERATOR_SEEDS, BAD_GENERATOR_SEEDS.filter(_not_none))},
        check=lambda d: finite_result([d.x0, d.w, d.u])))


def _policies(s):
    """Valid (schedulers, estimators) for scenario ``s``, and policies of another dimension."""
    from calm_viz.policies import (AlwaysScheduler, LearnedScheduler, LinearEstimator, NeverScheduler,
                                   PeriodicScheduler, ResidualEstimator, ThresholdScheduler, ZeroMeanEstimator)
    n = s.system.dim
    other = scenario("boeing747-2mode" if n != 4 else "pendulum-2mode")
    schedulers = [AlwaysScheduler(), NeverScheduler(), ThresholdScheduler(2.0), PeriodicScheduler(3), LearnedScheduler(n, 8, 1)]
    estimators = [LinearEstimator(s.system, s.noise), ZeroMeanEstimator(s.system), ResidualEstimator(s.system, s.noise, 8, 1)]
    wrong_schedulers = [None, 2, "always", LinearEstimator(s.system, s.noise), LearnedScheduler(other.system.dim, 8, 1)]
    wrong_estimators = [None, 2, "linear", AlwaysScheduler(), LinearEstimator(other.system, other.noise),
                        ResidualEstimator(other.system, other.noise, 8, 1)]
    return schedulers, estimators, wrong_schedulers, wrong_estimators


@lru_cache(maxsize=None)
def _policies_of(name: str):
    return _policies(scenario(name))


POLICY_NAMES = {"scheduler": ("scheduler",), "estimator": ("estimator",), "scenario": ("scenario",),
                "draws": ("draws",)}


@st.composite
def _simulate(draw):
    from calm_viz.rollout import draw as draw_episodes, simulate
    name = draw(st.sampled_from(SCENARIO_NAMES))
    s = scenario(name)
    sched, est, bad_sched, bad_est = _policies_of(name)
    other = scenario("boeing747-2mode" if s.system.dim != 4 else "pendulum-2mode")
    good_draws = draw_episodes(s, 3, 6, seed=0)
    return draw(call("simulate", simulate, {
        "scenario": (st.just(s), NOT_SCENARIOS), "scheduler": (st.sampled_from(sched), st.sampled_from(bad_sched)),
        "estimator": (st.sampled_from(est), st.sampled_from(bad_est)),
        "draws": (st.just(good_draws), st.sampled_from([None, "draws", draw_episodes(other, 3, 6), {"x0": 1}])),
        "sample": (flags(), BAD_FLAGS)}, names=POLICY_NAMES, check=lambda rec: finite_result([rec.error, rec.prob])))


@st.composite
def _measure(draw):
    from calm_viz.metrics import evaluate, measure
    name = draw(st.sampled_from(SCENARIO_NAMES))
    sched, est, bad_sched, bad_est = _policies_of(name)
    fn = draw(st.sampled_from([evaluate, lambda **kw: measure(**kw)[0].summary(0.5)]))
    return draw(call("evaluate" if fn is evaluate else "measure(...).summary", fn, {
        "scenario": (st.just(scenario(name)), NOT_SCENARIOS),
        "scheduler": (st.sampled_from(sched), st.sampled_from(bad_sched)),
        "estimator": (st.sampled_from(est), st.sampled_from(bad_est)),
        "episodes": (ints(1, 6), bad_ints(1, 65_536)), "horizon": (ints(1, 20), bad_ints(1, 10_000)),
        "seed": (SEEDS, BAD_SEEDS), "discount": (floats(0.0, 1.0, lo_open=True), bad_floats(0.0, 1.0, lo_open=True)),
        "sample": (flags(), BAD_FLAGS)}, names=POLICY_NAMES, check=finite_result))


@lru_cache(maxsize=None)
def _costs(episodes: int, seed: int = 0):
    from calm_viz.metrics import measure
    from calm_viz.policies import LinearEstimator, ThresholdScheduler
    s = scenario("pendulum-2mode")
    return measure(s, ThresholdScheduler(20.0), LinearEstimator(s.system, s.noise), episodes=episodes, horizon=10, seed=seed)


@st.composite
def _pricing(draw):
    from calm_viz.metrics import Costs, summarize
    what = draw(st.sampled_from(["summarize", "Costs.summary", "Costs.of", "Costs.paired"]))
    costs, record = _costs(4)
    lam = (LAMS, BAD_LAMS)
    if what == "summarize":
        return draw(call(what, summarize, {"record": (st.just(record), st.sampled_from([None, costs, "record", {}])),
                                           "lam": lam, "discount": (floats(0.0, 1.0, lo_open=True), bad_floats(0.0, 1.0, lo_open=True))},
                         check=finite_result))
    if what == "Costs.summary":
        return draw(call(what, costs.summary, {"lam": lam, "i": (ints(0, 0), bad_ints(0, 0))}, check=finite_result))
    if what == "Costs.of":
        return draw(call(what, lambda **kw: Costs.of(**kw).summary(1.0), {
            "record": (st.just(record), st.sampled_from([None, costs, "record"])),
            "k": (st.sampled_from([1, 2, 4]).flatmap(lambda k: ints(k, k)), bad_ints(1, 4) | st.just(3)),
            "discount": (floats(0.0, 1.0, lo_open=True), bad_floats(0.0, 1.0, lo_open=True))}, check=finite_result))
    other_seed, _ = _costs(4, seed=1)
    return draw(call(what, costs.paired, {"lam": lam, "other": (st.just(costs), st.sampled_from([None, 3, other_seed, _costs(2)[0]])),
                                          "i": (ints(0, 0), bad_ints(0, 0)), "j": (ints(0, 0), bad_ints(0, 0))},
                     names={"other": ("other", "same episodes")}, check=finite_result))


@st.composite
def _offset_threshold(draw):
    from calm_viz.baselines import offset_threshold
    return draw(call("offset_threshold", offset_threshold, {
        "scenario": (st.just(scenario("pendulum-2mode")), NOT_SCENARIOS),
        "seed": (ints(0, 0), BAD_SEEDS), "episodes": (ints(1, 2), bad_ints(1, 65_536)),
        "lam": (st.none() | LAMS, BAD_LAMS.filter(_not_none))}, check=lambda b: finite_result([b.tau, b.estimator.offsets])))


class Started(Exception):
    """Raised by the training callback at the first progress report: the arguments were accepted."""


def _started(p):
    raise Started


def _train_until_started(**kw):
    from calm_viz.train import train
    try:
        train(callback=_started, **kw)
    except Started:
        return "started"
    return "finished"


TINY = dict(starts="paper", pretrain_iters=2, outer_iters=0, n_envs=8, est_batch=8, val_episodes=8, horizon=5,
            val_horizon=20, hidden=8, layers=1)


@st.composite
def _training(draw):
    from calm_viz.config import get_budget
    what = draw(st.sampled_from(["get_budget", "train"]))
    if what == "get_budget":
        field = draw(st.sampled_from(["hidden", "lr", "gamma", "est_sample", "n_envs", "ent_coef", "est_inputs"]))
        good = {"hidden": ints(1, 4096), "lr": floats(1e-6, 1.0), "gamma": floats(0.0, 1.0, lo_open=True),
                "est_sample": flags(), "n_envs": ints(1, 65_536), "ent_coef": floats(0.0, 10.0),
                "est_inputs": st.sampled_from(["auto", "age", "paper", "bounded"])}[field]
        bad = {"hidden": bad_ints(1, 4096), "lr": bad_floats(0.0, None, lo_open=True),
               "gamma": bad_floats(0.0, 1.0, lo_open=True), "est_sample": BAD_FLAGS, "n_envs": bad_ints(1, 65_536),
               "ent_coef": bad_floats(0.0, None), "est_inputs": st.sampled_from(["xhat", "", None, 3])}[field]
        return draw(call("get_budget", lambda name, **kw: get_budget(name, **kw), {
            "name": (st.sampled_from(["tiny", "fast", "paper"]), st.sampled_from(["huge", "", None, 3])),
            field: (good, bad)}, names={"name": ("budget",), field: (f"TrainConfig.{field}",)}))
    return draw(call("train", _train_until_started, {
        "scenario": (st.just(scenario("pendulum-2mode")), NOT_SCENARIOS),
        "config": (st.just(get_budget("tiny", **TINY)), st.sampled_from(["tiny", {"hidden": 8}, 3, TINY])),
        "seed": (SEEDS, BAD_SEEDS), "init": (st.none(), st.sampled_from([3, "pair", {}])),
        "stop": (st.none(), st.sampled_from([True, 3, "stop"]))}, valid_share=0.15,
        check=lambda out: None if out == "started" else (_ for _ in ()).throw(AssertionError(out))))


SCENARIO_FILE = {"name": "fuzz-case", "lam": 4.0, "description": "x' = 0.9 x + w",
                 "system": {"kind": "linear", "A": [[0.9]]}, "noise": {"weights": [0.5, 0.5], "means": [[-1.0], [1.0]],
                                                                        "covs": [[[1.0]], [[0.5]]]}}


def _scenario_file_edits():
    """``(field, edit, valid)``: changes to a valid scenario file, each labelled."""
    good = [("lam", lambda d: d.update(lam=0), True), ("lam", lambda d: d.update(lam=1e12), True),
            ("name", lambda d: d.update(name="a.b_c-1"), True), ("description", lambda d: d.pop("description"), True),
            ("weights", lambda d: d["noise"].update(weights=[1, 3]), False), ("none", lambda d: None, True),
            ("weights", lambda d: d["noise"].update(weights=[0.25, 0.75]), True)]
    bad = [("lam", lambda d: d.update(lam=v), False) for v in (-1, NAN, INF, 1e13, "4", True, None, [4.0])]
    bad += [("name", lambda d: d.update(name=v), False) for v in ("", "a b", "x" * 65, 3, None)]
    bad += [("weights", lambda d: d["noise"].update(weights=[-0.5, 1.5]), False),
            ("weights", lambda d: d["noise"].update(weights=[NAN, 1.0]), False),
            ("means", lambda d: d["noise"].update(means=[[1e39], [0.0]]), False),
            ("covs", lambda d: d["noise"].update(covs=[[[-1.0]], [[1.0]]]), False),
            ("missing field", lambda d: d.pop("noise"), False), ("unknown field", lambda d: d.update(extra=1), False),
            ("system", lambda d: d.update(system="nope"), False), ("system", lambda d: d.update(system={"kind": "x"}), False),
            ("A", lambda d: d["system"].update(A=[[NAN]]), False), ("noise", lambda d: d.update(noise=[1]), False)]
    return good + bad


@st.composite
def _load_scenario_file(draw, root):
    from calm_viz.scenarios import load_scenario_file
    field_name, edit, valid = draw(st.sampled_from(_scenario_file_edits()))
    doc = json.loads(json.dumps(SCENARIO_FILE))
    edit(doc)
    path = root / f"case-{draw(st.integers(0, 10 ** 9))}.json"
    path.write_text(json.dumps(doc))
    names = {"missing field": ("missing field",), "unknown field": ("unknown field",), "A": ("A", "system")}
    return Case(f"load_scenario_file({json.dumps(doc)[:120]})", lambda: load_scenario_file(path),
                None if valid else field_name, names.get(field_name, (field_name,)), check=_finite_scenario)


@st.composite
def _networks(draw):
    from calm_viz.policies import LearnedScheduler, ResidualEstimator
    name = draw(st.sampled_from(SCENARIO_NAMES))
    s, other = scenario(name), scenario("boeing747-2mode" if scenario(name).system.dim != 4 else "pendulum-2mode")
    n = s.system.dim
    scales = (st.none() | st.lists(st.floats(0.1, 10.0), min_size=n, max_size=n).flatmap(in_forms),
              st.sampled_from([[1.0] * (n + 1), [0.0] * n, [-1.0] * n, [NAN] * n, "x", [[1.0] * n], np.ones(n, bool), 2.0]))
    if draw(st.booleans()):
        dim = draw(ints(n, n))
        return draw(call("LearnedScheduler", LearnedScheduler, {
            "dim": (st.just(dim), bad_ints(1, 64)), "hidden": (ints(1, 16), bad_ints(1, 4096)),
            "layers": (ints(1, 3), bad_ints(1, 16)), "e_scale": scales}, names={"e_scale": ("e_scale",)},
            check=lambda m: finite_result(m.transmit_prob(torch.ones(3, n)))))
    return draw(call("ResidualEstimator", ResidualEstimator, {
        "system": (st.just(s.system), st.sampled_from([None, "pendulum", 3])),
        "noise": (st.just(s.noise), st.sampled_from([None, other.noise, [1.0]])),
        "hidden": (ints(1, 16), bad_ints(1, 4096)), "layers": (ints(1, 3), bad_ints(1, 16)), "x_scale": scales,
        "inputs": (st.sampled_from(["auto", "age", "paper", "bounded", np.str_("age")]), st.sampled_from(["xhat", "", None, 3, ["age"]]))},
        names={"noise": ("noise",), "inputs": ("inputs",)},
        check=lambda m: finite_result(m(torch.ones(3, n), torch.arange(3)))))


@st.composite
def _small_policies(draw):
    from calm_viz.policies import LinearEstimator, PeriodicScheduler, ThresholdScheduler
    s = scenario(draw(st.sampled_from(SCENARIO_NAMES)))
    what = draw(st.sampled_from(["threshold", "periodic", "linear"]))
    if what == "threshold":
        return draw(call("ThresholdScheduler", ThresholdScheduler, {"tau": (
            floats(0.0, 1e30), bad_floats(0.0, 1e30).filter(_not_a_sweep))}, names={"tau": ("tau",)}))
    if what == "periodic":
        return draw(call("PeriodicScheduler", PeriodicScheduler, {"k": (ints(1, 10 ** 9), bad_ints(1, 10 ** 9).filter(_not_a_sweep).filter(_not_whole))},
                         names={"k": ("period k",)}))
    other = scenario("boeing747-2mode" if s.system.dim != 4 else "pendulum-2mode")
    return draw(call("LinearEstimator", LinearEstimator, {
        "system": (st.just(s.system), st.sampled_from([None, "pendulum", 3])),
        "noise": (st.just(s.noise), st.sampled_from([None, other.noise, {"weights": [1]}]))}))


@st.composite
def _mixture(draw):
    """GaussianMixture from numpy and torch pieces: arrays, lists of arrays, lists of numpy scalars."""
    from calm_viz.noise import GaussianMixture
    k, n = draw(st.integers(1, 3)), draw(st.integers(1, 3))
    w = draw(st.lists(st.floats(0.1, 1.0), min_size=k, max_size=k))
    w = [x / sum(w) for x in w]
    means = draw(st.lists(st.lists(st.floats(-5, 5), min_size=n, max_size=n), min_size=k, max_size=k))
    scale = draw(st.floats(0.1, 3.0))
    covs = [np.eye(n) * scale for _ in range(k)]
    form = draw(st.sampled_from(["numpy", "torch", "list of numpy", "list of torch", "numpy scalars"]))
    if form == "numpy":
        args = (np.array(w), np.array(means), np.stack(covs))
    elif form == "torch":
        args = (torch.tensor(w), torch.tensor(means), torch.tensor(np.stack(covs)))
    elif form == "list of numpy":
        args = (list(np.array(w)), [np.array(m) for m in means], covs)
    elif form == "list of torch":
        args = ([torch.tensor(x) for x in w], [torch.tensor(m) for m in means], [torch.tensor(c) for c in covs])
    else:
        args = ([np.float32(x) for x in w], [[np.float64(v) for v in m] for m in means], [c.tolist() for c in covs])
    bad = draw(st.sampled_from([None, None, "weights", "means", "covs"]))
    if bad == "weights":
        args = (np.array(w) > 0.2, *args[1:]) if draw(st.booleans()) else (np.full(k, NAN), *args[1:])
    elif bad == "means":
        args = (args[0], [np.full(n, 1e39)] * k, args[2])
    elif bad == "covs":
        args = (*args[:2], [np.eye(n) * -1.0] * k)
    return Case(f"GaussianMixture({form}, k={k}, n={n})", lambda: GaussianMixture(*args), bad,
                check=lambda gm: finite_result([gm.mean(), gm.covariance()]))


def api_cases(root):
    """Cases for the README's Python API (``root``: a directory for scenario files)."""
    return st.one_of(_get_scenario(), _draws(), _simulate(), _measure(), _pricing(), _offset_threshold(),
                     _training(), _load_scenario_file(root), _networks(), _small_policies(), _mixture())


# -------------------------------------------------------------------------------------------- checkpoints
@lru_cache(maxsize=None)
def checkpoint_files(root) -> tuple:
    """A trained-looking pair and a conditioned pair saved under ``root`` (random weights, metrics in the metadata)."""
    from calm_viz.baselines import start_offsets
    from calm_viz.checkpoint import new_pair, save_pair
    from calm_viz.conditioned import Box, ConditionedPair, save_conditioned
    s = scenario("pendulum-2mode")
    with torch.random.fork_rng():
        torch.manual_seed(0)
        pair = new_pair(s, hidden=8, layers=1)
        conditioned = ConditionedPair(s, Box.full((0.5, 50.0), 2), start_offsets(s)[0], hidden=8, layers=1, head_hidden=8)
        with torch.no_grad():
            for p in list(pair.scheduler.parameters()) + list(pair.estimator.parameters()) + list(conditioned.parameters()):
                p.add_(0.1 * torch.randn_like(p))
    pair.meta = {"seed": 3, "metrics": {"cost_mean": 12.5, "cost_ci95": 0.5, "episodes": 200}, "config": {"lr": 0.001}}
    conditioned.meta = {"metrics": {"cost_mean": 10.0}}
    return save_pair(pair, root / "pair.safetensors"), save_conditioned(conditioned, root / "conditioned.safetensors")


def rewrite_checkpoint(path, out, *, tensors=None, meta_text=None, edit=None, fmt=None):
    """``path`` copied to ``out`` with tensors replaced or added, its metadata edited (``edit(doc)``) and
    its format set (``fmt``, default the file's), the checksum recomputed as the writer does (format 3:
    over the metadata too), so only the loader's own checks can refuse it; or with the metadata text
    replaced by ``meta_text``."""
    from safetensors.torch import load_file, save_file
    from calm_viz.checkpoint import checksum, read_meta
    weights = {**load_file(str(path)), **(tensors or {})}
    doc = read_meta(path)
    if edit is not None:
        edit(doc)
    doc["format"] = fmt or doc["format"]
    doc["checksum"] = checksum(weights, doc if doc["format"] == 3 else None)
    save_file(weights, str(out), metadata={"calm_viz": meta_text or json.dumps(doc)})
    return out


def _numeric_leaves(doc, where=""):
    """Dotted paths of every number in a JSON document."""
    if isinstance(doc, dict):
        return [p for k, v in doc.items() for p in _numeric_leaves(v, f"{where}.{k}" if where else k)]
    if isinstance(doc, list):
        return [p for i, v in enumerate(doc) for p in _numeric_leaves(v, f"{where}[{i}]")]
    return [where] if isinstance(doc, (int, float)) and not isinstance(doc, bool) else []


def _set_leaf(doc, dotted: str, value) -> None:
    keys = dotted.replace("[", ".").replace("]", "").split(".")
    node = doc
    for k in keys[:-1]:
        node = node[int(k)] if isinstance(node, list) else node[k]
    node[int(keys[-1]) if isinstance(node, list) else keys[-1]] = value


@st.composite
def _checkpoint_case(draw, root):
    from safetensors.torch import load_file
    from calm_viz.checkpoint import CheckpointError, load_pair, read_meta
    which = draw(st.sampled_from([0, 1]))
    path = checkpoint_files(root)[which]
    out = root / f"case-{draw(st.integers(0, 10 ** 12))}.safetensors"
    kind = draw(st.sampled_from(["unchanged", "finite metadata", "added finite field", "non-finite weight",
                                 "non-finite metadata", "added non-finite field"]))
    doc = read_meta(path)
    if kind in ("unchanged", "non-finite weight"):
        tensors = None
        if kind == "non-finite weight":
            weights = load_file(str(path))
            name = draw(st.sampled_from(sorted(k for k, v in weights.items() if v.is_floating_point() and v.numel())))
            t = weights[name].clone()
            t.view(-1)[draw(st.integers(0, t.numel() - 1))] = draw(st.sampled_from([NAN, INF, -INF]))
            tensors = {name: t}
        make = lambda: rewrite_checkpoint(path, out, tensors=tensors)  # noqa: E731
        bad, names = (None, ()) if kind == "unchanged" else ("weights", ("contains NaN or inf",))
    else:
        leaves = _numeric_leaves(doc)
        if kind == "finite metadata":
            leaf = draw(st.sampled_from([p for p in leaves if p.startswith("metrics")]))
            _set_leaf(doc, leaf, draw(st.floats(-1e300, 1e300) | st.integers(-10 ** 6, 10 ** 6)))
        elif kind == "added finite field":
            doc["notes"] = draw(st.lists(st.floats(-1e300, 1e300) | st.integers(), max_size=4))
        elif kind == "non-finite metadata":
            _set_leaf(doc, draw(st.sampled_from(leaves)), "@@")
        else:
            doc[draw(st.sampled_from(["notes", "metrics2"]))] = {"value": "@@"}
        text = json.dumps(doc).replace('"@@"', draw(st.sampled_from(["NaN", "Infinity", "-Infinity", "1e400", "-1e999"])))
        if "non-finite" in kind:  # refused by name before the checksum is read
            make = lambda: rewrite_checkpoint(path, out, meta_text=text)  # noqa: E731
        else:  # a valid edit, its checksum recomputed (format 3 covers the metadata)
            make = lambda: rewrite_checkpoint(path, out, edit=lambda d: (d.clear(), d.update(json.loads(text))))  # noqa: E731
        bad, names = (None, ()) if "non-finite" not in kind else ("metadata", ("finite numbers only",))

    def load():
        pair = load_pair(make())
        with torch.no_grad():
            return [pair.scheduler.transmit_prob(torch.ones(4, 2)), pair.estimator(torch.ones(4, 2), torch.arange(4))]
    return Case(f"load_pair({kind}, {'conditioned' if which else 'pair'})", load, bad, names, (CheckpointError,),
                check=finite_result)


def checkpoint_cases(root):
    """Cases for checkpoint loading: forged files with non-finite weights or metadata values, and valid edits."""
    return _checkpoint_case(root)
