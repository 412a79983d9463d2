"""The scheduler's MDP as Gymnasium environments, over the one batched rollout core.

The estimator is held fixed (any estimator spec: ``linear``, ``offset:fit``, ``checkpoint:PATH``, or an
estimator object); the agent is the sensor's scheduler. Every step uses :func:`calm_viz.rollout.transmit` and
:func:`calm_viz.rollout.advance`, the step functions of :func:`calm_viz.rollout.simulate`, so an
agent's episodes are the same MDP CALM's PPO and the baselines are evaluated on.

* **Observation**: the lookahead error ``e_t = x_t - xhat_t`` (n,), float32; with ``aoi=True`` the age
  of information before the decision (``t - t_last``) is appended as one more coordinate.
* **Action**: 0 silent, 1 transmit (``Discrete(2)``; ``MultiDiscrete([2] * N)`` for the vector env),
  as integers or booleans (numpy and torch ones too). As Gymnasium's own environments do, an action
  outside the action space (2, -1, NaN, a float, a string, the wrong shape) is a ValueError naming the
  space, and the episode does not move (:func:`decisions`).
* **Reward**: ``-(||x_t - xhat_t||^2 + lam * delta_t) / reward_scale`` (float64): the step cost the
  rollout core charges (:attr:`Record.error` plus lambda per transmission, priced in float64 as
  :class:`calm_viz.metrics.Costs` does), divided by ``reward_scale``. The default scale is ``max(lam, 1e-3)``
  (the scale CALM's own PPO uses; pass ``reward_scale=1.0`` for the raw cost).
  The paper's metric is ``J_500 = sum_t 0.9999^t (-reward_t * reward_scale)``.
* **Episodes** end by truncation (never termination) after ``horizon`` steps (default 500, the
  metric's); the observation returned with ``truncated`` is ``e_T``, for bootstrapping.
* **Seeding**: ``reset(seed=s)`` draws the episodes with ``draw(scenario, N, horizon, seed=s)``: the
  vector env's first batch after ``reset(seed=s)`` is exactly the episodes that
  ``metrics.evaluate(..., episodes=N, seed=s)`` runs every baseline on, so results are paired.
  Later batches (autoreset, or ``reset()`` without a seed) continue the same generator. A seed is an
  integer (numpy and torch integers too) in 0..2**64 - 1, or None; ``1.5`` or ``"0"`` is a ValueError.
* **Sizes**: ``horizon`` in 1..10000, ``num_envs`` in 1..65536, and at most
  :data:`~calm_viz.config.STATE_VALUES_MAX` state values per batch (:func:`calm_viz.rollout.batch_size`).

Classes: :class:`SchedulingVectorEnv` (N episodes as one batch, next-step autoreset),
:class:`SchedulingEnv` (one episode; passes Gymnasium's and Stable-Baselines3's ``check_env``), and
:func:`sb3_vec_env` (the batch as a Stable-Baselines3 ``VecEnv``). Importing this module registers
``calm_viz/<preset>-v0`` for every paper preset::

    import gymnasium as gym
    env = gym.make("calm_viz.envs:calm_viz/pendulum-2mode-v0")           # one episode
    envs = gym.make_vec("calm_viz.envs:calm_viz/pendulum-2mode-v0", num_envs=256,
                        vectorization_mode="vector_entry_point")         # one batched rollout
    calm_viz.envs.register_scenario(my_scenario, "my-scenario")         # -> "calm_viz/my-scenario-v0"

``register_scenario`` refuses an empty or malformed name and an id already registered (a preset's
among them) unless ``force=True``. The SB3 adapter enforces SB3's call order: ``step_wait`` without a
pending ``step_async``, or a second ``step_async``, is a RuntimeError.

:func:`as_scheduler` wraps any agent's ``obs -> action`` function as a scheduler, so
``metrics.evaluate`` (and every front) can run it beside the baselines.
"""

from __future__ import annotations

from typing import Any, Callable

import gymnasium as gym
import numpy as np
import torch
from gymnasium import spaces

from .config import POSITIVE, show_value
from .rollout import FLAG, GENERATOR_SEED, Draws, advance, batch_size, draw, make_generator, transmit
from .scenarios import PRESET_NAMES, Scenario, check_name, get_scenario
from .systems import STATE_LIMIT

DEFAULT_HORIZON = 500
"""Episode length (the horizon of J_500); a truncation."""
ENV_PREFIX = "calm_viz/"
"""Namespace of the registered ids: ``calm_viz/<name>-v0``."""


def _scenario(scenario) -> Scenario:
    if isinstance(scenario, Scenario):
        return scenario
    if isinstance(scenario, str):
        if scenario.lower().endswith((".toml", ".json")):
            from .scenarios import load_scenario_file
            return load_scenario_file(scenario)
        return get_scenario(scenario)
    if isinstance(scenario, dict):
        return Scenario.from_dict(scenario)
    raise TypeError("scenario must be a Scenario, a preset name, a scenario file or a scenario record, "
                    f"got {type(scenario).__name__}")


def _estimator(estimator, scenario: Scenario):
    if isinstance(estimator, str):
        from .specs import parse_estimator
        return parse_estimator(estimator, scenario)
    if not callable(estimator):
        raise TypeError("estimator must be an estimator spec string or a callable estimator(xhat, aoi)")
    return estimator


class SchedulingBatch:
    """N episodes of the scheduler's MDP as torch tensors (no Gymnasium here): the core the env
    classes wrap. ``start(draws)`` then ``step(d)`` until ``t == horizon``."""

    def __init__(self, scenario, estimator="linear", *, horizon: int = DEFAULT_HORIZON, aoi: bool = False,
                 reward_scale: float | None = None):
        self.scenario = _scenario(scenario)
        self.estimator = _estimator(estimator, self.scenario)
        self.dim = self.scenario.system.dim
        self.horizon = batch_size(1, horizon, self.dim)[1]
        self.observe_aoi = FLAG.check("aoi", aoi)
        self.lam = self.scenario.lam
        self.reward_scale = POSITIVE.check("reward_scale", max(self.lam, 1e-3) if reward_scale is None else reward_scale)
        self.obs_dim = self.dim + int(self.observe_aoi)
        self.draws: Draws | None = None

    def check_num_envs(self, num_envs) -> int:
        """``num_envs`` checked with this batch's horizon and dimension (:func:`calm_viz.rollout.batch_size`)."""
        return batch_size(num_envs, self.horizon, self.dim, name="num_envs")[0]

    def space(self) -> spaces.Box:
        return _obs_space(self.dim, self.observe_aoi, self.horizon)

    def start(self, draws: Draws) -> torch.Tensor:
        if draws.horizon != self.horizon or draws.x0.shape[1] != self.dim:
            raise ValueError("draws do not match this environment's horizon or state dimension")
        self.draws, self.t = draws, 0
        self.x = draws.x0
        self.xhat = torch.zeros_like(self.x)
        self.aoi = torch.zeros(draws.episodes, dtype=torch.long)
        return self.observe()

    def observe(self) -> torch.Tensor:
        e = self.x - self.xhat
        return torch.cat((e, self.aoi.unsqueeze(-1).float()), -1) if self.observe_aoi else e

    @torch.no_grad()
    def step(self, d: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
        """Steps 2-4 of the rollout core for decisions ``d`` (N,) bool. Returns the next observation,
        the step cost (N,) float64 and the squared error (N,) float32 (exactly :attr:`Record.error`).
        The cost is ``error + lam * delta`` in float64, as :class:`calm_viz.metrics.Costs` prices it."""
        if self.draws is None or self.t >= self.horizon:
            raise RuntimeError("episode is over (or not started): reset first")
        post, aoi = transmit(self.x, self.xhat, self.aoi, d)
        diff = self.x - post
        error = (diff * diff).sum(-1)
        cost = error.double() + self.lam * d.double()
        self.x, self.xhat, self.aoi = advance(self.scenario.system, self.estimator, self.x, post, aoi,
                                              self.draws.w[self.t])
        self.t += 1
        return self.observe(), cost, error

    def reward(self, cost: torch.Tensor) -> np.ndarray:
        return -(cost.numpy() / self.reward_scale)


OBS_BOUND = 2 * STATE_LIMIT
"""|e| <= 2 * STATE_LIMIT: states are clamped at STATE_LIMIT where a system may diverge."""


def _obs_space(dim: int, aoi: bool = False, horizon: int = DEFAULT_HORIZON) -> spaces.Box:
    low = np.full(dim + int(aoi), -OBS_BOUND, np.float32)
    high = np.full(dim + int(aoi), OBS_BOUND, np.float32)
    if aoi:
        low[-1], high[-1] = 0.0, float(horizon)
    return spaces.Box(low, high, dtype=np.float32)


def _space_name(space: spaces.Space) -> str:
    return f"MultiDiscrete([2] * {space.shape[0]})" if isinstance(space, spaces.MultiDiscrete) else str(space)


def decisions(space: spaces.Space, actions) -> torch.Tensor:
    """``actions`` (a number, list, numpy array or tensor) as bool decisions if they are in ``space``
    (``Discrete(2)`` or ``MultiDiscrete([2] * N)``): integers or booleans of the space's shape, each 0
    (silent) or 1 (transmit). Anything else is a ValueError naming the space, as Gymnasium's own
    environments refuse an action outside their ``action_space``."""
    try:
        a = np.asarray(actions.detach().cpu() if isinstance(actions, torch.Tensor) else actions)
    except (TypeError, ValueError, RuntimeError):
        a = None
    if a is None or a.dtype.kind not in "biu" or a.shape != space.shape or not ((a == 0) | (a == 1)).all():
        what = f"{space.shape[0]} integers or booleans" if space.shape else "one integer or boolean"
        raise ValueError(f"action must be in the action space {_space_name(space)} ({what}: 0 silent, 1 transmit), "
                         f"got {show_value(actions)}")
    return torch.as_tensor(a.astype(bool).reshape(-1))


def _seed(seed) -> int | None:
    """A reset's seed: None or an integer (numpy and torch integers too) in 0..2**64 - 1, as Gymnasium takes them."""
    if isinstance(seed, (list, tuple)):
        raise ValueError("the batch is seeded as a whole (common random numbers): give one int seed, "
                         "not one per episode")
    return None if seed is None else GENERATOR_SEED.check("seed", seed)


class _OnBatch:
    """What both Gymnasium wrappers read from their :class:`SchedulingBatch`."""

    @property
    def scenario(self) -> Scenario:
        return self.batch.scenario

    @property
    def reward_scale(self) -> float:
        return self.batch.reward_scale


class SchedulingVectorEnv(_OnBatch, gym.vector.VectorEnv):
    """N episodes stepping as one batch (see the module docstring). Autoreset: next step (Gymnasium's
    default): the step after the batch's truncation starts a new batch of episodes from the env's
    generator, returns its first observation with reward 0, and ignores the action."""

    metadata = {"autoreset_mode": gym.vector.AutoresetMode.NEXT_STEP, "render_modes": []}

    def __init__(self, scenario="pendulum-2mode", estimator="linear", num_envs: int = 64, *,
                 horizon: int = DEFAULT_HORIZON, aoi: bool = False, reward_scale: float | None = None):
        self.batch = SchedulingBatch(scenario, estimator, horizon=horizon, aoi=aoi, reward_scale=reward_scale)
        self.num_envs = num_envs = self.batch.check_num_envs(num_envs)
        self.single_observation_space = self.batch.space()
        self.single_action_space = spaces.Discrete(2)
        self.observation_space = gym.vector.utils.batch_space(self.single_observation_space, num_envs)
        self.action_space = gym.vector.utils.batch_space(self.single_action_space, num_envs)
        self.render_mode = None
        self._gen: torch.Generator | None = None
        self._autoreset = False

    def _new_batch(self) -> np.ndarray:
        if self._gen is None:
            self._gen = make_generator(int(np.random.SeedSequence().generate_state(1)[0]))
        draws = draw(self.batch.scenario, self.num_envs, self.batch.horizon, generator=self._gen)
        return self.batch.start(draws).numpy()

    def reset(self, *, seed: int | None = None, options: dict | None = None):
        seed = _seed(seed)
        if seed is not None:
            self._gen = make_generator(seed)
        self._autoreset = False
        return self._new_batch(), {}

    def step(self, actions):
        n = self.num_envs
        d = decisions(self.action_space, actions)
        if self._autoreset:
            self._autoreset = False
            zeros = np.zeros(n, dtype=bool)
            return self._new_batch(), np.zeros(n), zeros, zeros.copy(), {}
        obs, cost, error = self.batch.step(d)
        done = self.batch.t >= self.batch.horizon
        self._autoreset = done
        truncated = np.full(n, done)
        return (obs.numpy(), self.batch.reward(cost), np.zeros(n, dtype=bool), truncated,
                {"error": error.double().numpy(), "_error": np.ones(n, dtype=bool)})


class SchedulingEnv(_OnBatch, gym.Env):
    """One episode of the scheduler's MDP (see the module docstring). ``reset(seed=s)`` runs the
    episode ``draw(scenario, 1, horizon, seed=s)``; a reset without a seed continues the generator."""

    metadata = {"render_modes": []}

    def __init__(self, scenario="pendulum-2mode", estimator="linear", *, horizon: int = DEFAULT_HORIZON,
                 aoi: bool = False, reward_scale: float | None = None):
        self.batch = SchedulingBatch(scenario, estimator, horizon=horizon, aoi=aoi, reward_scale=reward_scale)
        self.observation_space = self.batch.space()
        self.action_space = spaces.Discrete(2)
        self._gen: torch.Generator | None = None

    def reset(self, *, seed: int | None = None, options: dict | None = None):
        seed = _seed(seed)
        super().reset(seed=seed)
        if seed is not None:
            self._gen = make_generator(seed)
        elif self._gen is None:
            self._gen = make_generator(int(self.np_random.integers(2**31)))
        draws = draw(self.batch.scenario, 1, self.batch.horizon, generator=self._gen)
        return self.batch.start(draws)[0].numpy(), {"aoi": 0}

    def step(self, action):
        obs, cost, error = self.batch.step(decisions(self.action_space, action))
        truncated = self.batch.t >= self.batch.horizon
        return (obs[0].numpy(), float(self.batch.reward(cost)[0]), False, truncated,
                {"error": float(error[0]), "aoi": int(self.batch.aoi[0])})


# ----------------------------------------------------------------------------------- agents as schedulers
class AgentScheduler:
    """Any agent's ``predict(obs: (N, obs_dim) float32 ndarray) -> actions (N,)`` as a scheduler
    (``transmit_prob(e, t, aoi)``), so :func:`calm_viz.metrics.evaluate` and the fronts can run it."""

    spec = "agent"

    def __init__(self, predict: Callable[[np.ndarray], Any], aoi: bool = False):
        if not callable(predict):
            raise TypeError(f"agent must be a callable obs -> actions or a model with predict(), got {type(predict).__name__}")
        self.predict, self.aoi = predict, FLAG.check("aoi", aoi)

    def transmit_prob(self, e, t, aoi):
        obs = torch.cat((e, aoi.unsqueeze(-1).float()), -1) if self.aoi else e
        actions = self.predict(obs.numpy().astype(np.float32, copy=False))
        return decisions(spaces.MultiDiscrete([2] * e.shape[0]), actions).float()


def as_scheduler(agent, aoi: bool = False) -> AgentScheduler:
    """A scheduler from a callable ``obs -> actions`` or from an SB3 model (greedy: ``deterministic=True``).
    The agent's actions are checked as the vector env checks them (:func:`decisions`)."""
    if callable(getattr(agent, "predict", None)) and not callable(getattr(agent, "transmit_prob", None)):
        model = agent
        return AgentScheduler(lambda obs: model.predict(obs, deterministic=True)[0], aoi)
    return AgentScheduler(agent, aoi)


# ---------------------------------------------------------------------------------------- SB3 adapter
class _SB3Methods:
    """The body of :func:`sb3_vec_env`'s ``VecEnv``: one :class:`SchedulingBatch` as ``num_envs`` SB3
    envs. Mixed into SB3's ``VecEnv`` by :func:`_sb3_vec_env_class`, so this module imports
    stable-baselines3 only when an SB3 env is asked for."""

    def __init__(self, batch: SchedulingBatch, num_envs: int, seed: int):
        self.batch = batch
        self.render_mode = None
        num_envs = batch.check_num_envs(num_envs)
        self._gen = make_generator(seed)
        super().__init__(num_envs, self.batch.space(), spaces.Discrete(2))  # VecEnv.__init__, next in the MRO
        self._space = spaces.MultiDiscrete([2] * num_envs)
        self._actions: torch.Tensor | None = None

    def _new_batch(self):
        return self.batch.start(draw(self.batch.scenario, self.num_envs, self.batch.horizon,
                                     generator=self._gen)).numpy()

    def seed(self, seed: int | None = None):
        """SB3's ``VecEnv.seed`` (``PPO(..., seed=s)`` calls it), with the seed checked first."""
        return super().seed(_seed(seed))

    def reset(self):
        if self._seeds[0] is not None:  # VecEnv.seed(s), e.g. from PPO(..., seed=s): the batch's seed
            self._gen = make_generator(self._seeds[0])
        self._reset_seeds()
        self._actions = None
        return self._new_batch()

    def step_async(self, actions):
        if self._actions is not None:
            raise RuntimeError("step_async called twice: call step_wait for the pending step first")
        self._actions = decisions(self._space, actions)

    def step_wait(self):
        if self._actions is None:
            raise RuntimeError("step_wait called without step_async: give the actions with step_async first")
        d, self._actions = self._actions, None
        obs, cost, _ = self.batch.step(d)
        obs = obs.numpy()
        rewards = self.batch.reward(cost).astype(np.float32)
        done = self.batch.t >= self.batch.horizon
        dones = np.full(self.num_envs, done)
        if done:
            infos = [{"terminal_observation": o, "TimeLimit.truncated": True} for o in obs]
            obs = self._new_batch()
        else:
            infos = [{} for _ in range(self.num_envs)]
        return obs, rewards, dones, infos

    def close(self):
        pass

    def get_attr(self, attr_name, indices=None):
        return [getattr(self, attr_name)] * len(self._get_indices(indices))

    def set_attr(self, attr_name, value, indices=None):
        setattr(self, attr_name, value)

    def env_method(self, method_name, *args, indices=None, **kwargs):
        return [getattr(self, method_name)(*args, **kwargs)] * len(self._get_indices(indices))

    def env_is_wrapped(self, wrapper_class, indices=None):
        return [False] * len(self._get_indices(indices))

    def _get_indices(self, indices):
        if indices is None:
            return range(self.num_envs)
        return [indices] if isinstance(indices, int) else indices


def _sb3_vec_env_class() -> type:
    """SB3's ``VecEnv`` with :class:`_SB3Methods` (imports stable-baselines3)."""
    from stable_baselines3.common.vec_env import VecEnv

    class _SB3SchedulingVecEnv(_SB3Methods, VecEnv):
        pass

    return _SB3SchedulingVecEnv


def sb3_vec_env(scenario="pendulum-2mode", estimator="linear", num_envs: int = 64, *, seed: int = 0,
                horizon: int = DEFAULT_HORIZON, aoi: bool = False, reward_scale: float | None = None):
    """The batch as a Stable-Baselines3 ``VecEnv`` (one rollout core step per SB3 step). SB3's own
    autoreset: at the truncation the done flags are set, ``infos[i]["terminal_observation"]`` holds
    ``e_T`` and ``"TimeLimit.truncated"`` is True (SB3's PPO bootstraps there), and the returned
    observation starts the next batch. The first batch is ``draw(scenario, num_envs, horizon, seed)``;
    ``VecEnv.seed(s)`` (which ``PPO(..., seed=s)`` calls) makes the next reset start from seed ``s``."""
    cls = _sb3_vec_env_class()
    batch = SchedulingBatch(scenario, estimator, horizon=horizon, aoi=aoi, reward_scale=reward_scale)
    return cls(batch, num_envs, seed)


# ---------------------------------------------------------------------------------------- registration
def env_id(name: str) -> str:
    return f"{ENV_PREFIX}{name}-v0"


def register_scenario(scenario, name: str | None = None, *, estimator="linear", horizon: int = DEFAULT_HORIZON,
                      force: bool = False, **kwargs) -> str:
    """Register a scenario (a Scenario, a preset name, a scenario file or a record) for ``gymnasium.make``
    (one episode) and ``gymnasium.make_vec(..., vectorization_mode="vector_entry_point")`` (batched).
    Returns its id, ``calm_viz/<name>-v0`` (``name`` defaults to the scenario's name: 1..64 letters,
    digits, '-', '_' or '.'). An id that is already registered (a preset's among them) is refused
    unless ``force=True``."""
    s, force = _scenario(scenario), FLAG.check("force", force)
    eid = env_id(check_name("name", s.name if name is None else name))
    if eid in gym.registry and not force:
        raise ValueError(f"environment {eid!r} is already registered; choose another name or pass force=True")
    horizon = batch_size(1, horizon, s.system.dim)[1]
    kw = {"scenario": s, "estimator": estimator, "horizon": horizon, **kwargs}
    gym.register(eid, entry_point=SchedulingEnv, vector_entry_point=SchedulingVectorEnv, kwargs=kw,
                 max_episode_steps=None)
    return eid


def _register_presets() -> None:
    for name in PRESET_NAMES:
        eid = env_id(name)
        if eid not in gym.registry:
            gym.register(eid, entry_point=SchedulingEnv, vector_entry_point=SchedulingVectorEnv,
                         kwargs={"scenario": name})


_register_presets()
