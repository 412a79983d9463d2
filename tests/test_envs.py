"""The scheduler's MDP as Gymnasium environments (extra ``[rl]``): checker, cost equality with the
rollout core, seeding, registration, and a short Stable-Baselines3 PPO run."""

import glob
import os
import tempfile

import numpy as np
import pytest
import torch

try:
    import gymnasium as gym
except ModuleNotFoundError:
    if os.environ.get("CI"):
        raise  # CI installs the [rl] extra: its tests must run there
    pytest.skip("the [rl] extra (gymnasium) is not installed", allow_module_level=True)

from gymnasium.utils.env_checker import check_env  # noqa: E402

from calm_viz import envs  # noqa: E402
from calm_viz.metrics import discounted, evaluate  # noqa: E402
from calm_viz.policies import AlwaysScheduler, LinearEstimator, NeverScheduler, ThresholdScheduler  # noqa: E402
from calm_viz.rollout import draw, simulate  # noqa: E402
from calm_viz.scenarios import get_scenario  # noqa: E402

TAU = 20.0


def _drive_threshold(venv, seed, tau=TAU):
    """Run one batch with the threshold scheduler's decisions; per-step -reward * scale, (T, N)."""
    obs, _ = venv.reset(seed=seed)
    costs, obs_seen = [], []
    while True:
        obs_seen.append(obs)
        e = torch.as_tensor(obs[:, :venv.scenario.system.dim])
        action = ThresholdScheduler(tau).transmit_prob(e, 0, None).numpy().astype(np.int64)
        obs, reward, terminated, truncated, _ = venv.step(action)
        assert not terminated.any()
        costs.append(-reward * venv.reward_scale)
        if truncated.any():
            assert truncated.all()
            return np.stack(costs), np.stack(obs_seen), obs


def test_single_env_passes_the_checker():
    env = envs.SchedulingEnv("pendulum-2mode", "linear")
    check_env(env, skip_render_check=True)
    env_aoi = envs.SchedulingEnv("vdp-2mode", "linear", aoi=True, horizon=50)
    check_env(env_aoi, skip_render_check=True)
    obs, _ = env_aoi.reset(seed=0)
    assert obs.shape == (3,) and obs[2] == 0
    obs, *_ = env_aoi.step(0)
    assert obs[2] == 1  # one silent step: age 1
    obs, *_ = env_aoi.step(1)
    assert obs[2] == 1  # transmitted, then one step: age 1 again


@pytest.mark.parametrize("scenario,scale", [("pendulum-2mode", 1.0), ("pendulum-2mode", None), ("vdp-2mode", None)])
def test_threshold_decisions_give_evaluates_J500(scenario, scale):
    s = get_scenario(scenario)
    lin = LinearEstimator(s.system, s.noise)
    tau = TAU if scenario.startswith("pendulum") else 0.4
    venv = envs.SchedulingVectorEnv(s, "linear", 40, reward_scale=scale)
    assert venv.reward_scale == (1.0 if scale == 1.0 else max(s.lam, 1e-3))
    costs, obs_seen, last = _drive_threshold(venv, seed=7, tau=tau)
    assert costs.shape == (500, 40)
    # the per-step costs are exactly what the rollout core charges on draw(s, 40, 500, seed=7)
    rec = simulate(s, ThresholdScheduler(tau), lin, draw(s, 40, 500, seed=7))
    if scale == 1.0:
        assert np.array_equal(costs, (rec.error.double() + s.lam * rec.delta.double()).numpy())
        assert np.array_equal(obs_seen, rec.e.numpy()) and np.array_equal(last, rec.e_next.numpy())
    else:
        np.testing.assert_allclose(costs, (rec.error.double() + s.lam * rec.delta.double()).numpy(), rtol=1e-12, atol=0)
    J = discounted(torch.as_tensor(costs)).numpy().mean()
    ref = evaluate(s, ThresholdScheduler(tau), lin, episodes=40, seed=7)["cost_mean"]
    assert J == pytest.approx(ref, rel=1e-12)  # equal up to the order of the float64 sums
    other = evaluate(s, ThresholdScheduler(tau), lin, episodes=40, seed=8)["cost_mean"]
    assert abs(J - other) > 1e-6 * ref  # and the seed matters


def test_reset_seed_is_deterministic_and_autoreset_continues():
    venv = envs.SchedulingVectorEnv("pendulum-2mode", "linear", 8, horizon=5)
    a, _ = venv.reset(seed=3)
    b, _ = venv.reset(seed=3)
    c, _ = venv.reset(seed=4)
    assert np.array_equal(a, b) and not np.array_equal(a, c)
    with pytest.raises(ValueError, match="one int seed"):
        venv.reset(seed=[1, 2, 3, 4, 5, 6, 7, 8])
    venv.reset(seed=3)
    rewards = [venv.step(np.ones(8, dtype=np.int64))[1] for _ in range(5)]
    obs, reward, _, truncated, _ = venv.step(np.ones(8, dtype=np.int64))  # next-step autoreset
    assert not truncated.any() and np.all(reward == 0) and not np.array_equal(obs, a)
    # the second batch continues the generator: it is the second draw from seed 3
    gen = torch.Generator().manual_seed(3)
    draw(venv.scenario, 8, 5, generator=gen)
    assert np.array_equal(obs, draw(venv.scenario, 8, 5, generator=gen).x0.numpy())
    assert all(np.all(r == -venv.scenario.lam / venv.reward_scale) for r in rewards[1:])  # always: error 0

    single = envs.SchedulingEnv("pendulum-2mode", "linear", horizon=5)
    x, _ = single.reset(seed=11)
    trace = [single.step(1)[1] for _ in range(3)]
    y, _ = single.reset(seed=11)
    assert np.array_equal(x, y) and [single.step(1)[1] for _ in range(3)] == trace
    assert np.array_equal(x, draw(single.scenario, 1, 5, seed=11).x0[0].numpy())


def test_registered_ids_and_user_scenarios():
    env = gym.make("calm_viz/pendulum-2mode-v0")
    obs, _ = env.reset(seed=0)
    assert obs.shape == (2,)
    venv = gym.make_vec("calm_viz/boeing747-2mode-v0", num_envs=4, vectorization_mode="vector_entry_point")
    assert isinstance(venv, envs.SchedulingVectorEnv) and venv.reset(seed=0)[0].shape == (4, 4)
    s = get_scenario("vdp-2mode").with_weights([0.7, 0.3]).with_lam(2.0)
    eid = envs.register_scenario(s, "vdp-test-flip", horizon=30)
    assert eid == "calm_viz/vdp-test-flip-v0"
    user = gym.make(eid).unwrapped
    assert user.scenario.lam == 2.0 and user.batch.horizon == 30
    assert user.scenario.noise.weights.tolist() == pytest.approx([0.7, 0.3])
    with pytest.raises(ValueError):
        envs.SchedulingEnv("pendulum-2mode", "no-such-estimator")
    from pathlib import Path
    example = Path(__file__).resolve().parent.parent / "examples" / "vdp-2mode.toml"
    if example.is_file():
        eid = envs.register_scenario(str(example), "vdp-from-file")
        assert gym.make(eid).unwrapped.scenario.system.dim == 2


def test_checkpoint_estimator_spec(tmp_path):
    from calm_viz.checkpoint import load_pair, new_pair, save_pair

    s = get_scenario("pendulum-2mode")
    with torch.random.fork_rng():  # the network's initial weights must not depend on the tests before
        torch.manual_seed(0)
        pair = new_pair(s, hidden=16, layers=1)
    with torch.no_grad():  # a residual that is not zero, so the checkpoint estimator is not the linear one
        torch.nn.init.normal_(pair.estimator.net[-1].weight, std=0.5, generator=torch.Generator().manual_seed(0))
    path = save_pair(pair, tmp_path / "pair.safetensors")
    venv = envs.SchedulingVectorEnv(s, f"checkpoint:{path}", 16, reward_scale=1.0)
    costs, _, _ = _drive_threshold(venv, seed=0)
    J = discounted(torch.as_tensor(costs)).numpy().mean()
    ref = evaluate(s, ThresholdScheduler(TAU), load_pair(path).estimator, episodes=16, seed=0)["cost_mean"]
    lin = evaluate(s, ThresholdScheduler(TAU), LinearEstimator(s.system, s.noise), episodes=16, seed=0)["cost_mean"]
    assert J == pytest.approx(ref, rel=1e-12) and abs(J - lin) > 1e-3 * lin


def test_agent_scheduler_pairs_with_evaluate():
    s = get_scenario("pendulum-2mode")
    lin = LinearEstimator(s.system, s.noise)
    agent = envs.as_scheduler(lambda obs: (obs ** 2).sum(-1) >= TAU)
    assert evaluate(s, agent, lin, episodes=20, seed=1) == evaluate(s, ThresholdScheduler(TAU), lin, episodes=20, seed=1)


def _need_sb3() -> None:
    """Skip without stable-baselines3, except on CI (which installs the [rl] extra)."""
    try:
        import stable_baselines3  # noqa: F401
    except ModuleNotFoundError:
        if os.environ.get("CI"):
            raise
        pytest.skip("the [rl] extra (stable-baselines3) is not installed")


def test_sb3_ppo_learns():
    _need_sb3()
    from stable_baselines3 import PPO
    from stable_baselines3.common.logger import Logger

    s = get_scenario("pendulum-2mode")
    lin = LinearEstimator(s.system, s.noise)
    venv = envs.sb3_vec_env(s, "linear", 64, seed=0, horizon=80)
    model = PPO("MlpPolicy", venv, n_steps=80, batch_size=1280, n_epochs=4, gamma=0.97, gae_lambda=0.9,
                learning_rate=1e-3, ent_coef=0.003, seed=0, device="cpu", policy_kwargs={"net_arch": [64, 64]})
    model.set_logger(Logger(None, []))  # SB3's default logger makes an empty /tmp/SB3-<time> folder at every learn()
    litter = lambda: set(glob.glob(os.path.join(tempfile.gettempdir(), "SB3-*")))  # noqa: E731
    before = litter()
    model.learn(2 * 64 * 80)
    assert litter() == before  # the test leaves nothing in the temp folder
    J = evaluate(s, envs.as_scheduler(model), lin, episodes=64, seed=0)["cost_mean"]
    always = evaluate(s, AlwaysScheduler(), lin, episodes=64, seed=0)["cost_mean"]
    never = evaluate(s, NeverScheduler(), lin, episodes=64, seed=0)["cost_mean"]
    assert J < 0.8 * min(always, never), (J, always, never)
    fresh = envs.sb3_vec_env(s, "linear", 4, seed=1, horizon=5)
    fresh.seed(7)  # as PPO(seed=7) does: the batch's seed
    assert np.array_equal(fresh.reset(), draw(s, 4, 5, seed=7).x0.numpy())
    assert not np.array_equal(fresh.reset(), draw(s, 4, 5, seed=7).x0.numpy())  # then the generator goes on


def test_base_modules_do_not_import_the_extras():
    import subprocess
    import sys

    code = ("import sys, calm_viz.cli, calm_viz.sweep, calm_viz.pretrained, calm_viz.app; calm_viz.cli.build_parser(); "
            "bad = [m for m in ('gymnasium', 'ray', 'stable_baselines3') if m in sys.modules]; "
            "assert not bad, bad")
    env = dict(os.environ)
    subprocess.run([sys.executable, "-c", code], check=True, env=env)


def test_a_conditioned_checkpoint_estimator_is_bound_at_the_envs_setting(tmp_path):
    """``checkpoint:PATH`` of a conditioned pair: the environment's estimator is the pair bound at the
    scenario's lambda and weights (mutation: bind at the checkpoint's own setting: the costs differ)."""
    from calm_viz.baselines import start_offsets
    from calm_viz.conditioned import Box, ConditionedPair, save_conditioned

    base = get_scenario("pendulum-2mode")
    s = base.with_lam(20.0).with_weights([0.6, 0.4])
    with torch.random.fork_rng():
        torch.manual_seed(0)
        cond = ConditionedPair(base, Box.full((0.5, 450.0), 2), start_offsets(base)[0], 16, 1, 16)
        with torch.no_grad():
            for p in cond.table_head.parameters():
                p.add_(0.3 * torch.randn_like(p))
    path = save_conditioned(cond, tmp_path / "cond.safetensors")
    venv = envs.SchedulingVectorEnv(s, f"checkpoint:{path}", 16, reward_scale=1.0)
    costs, _, _ = _drive_threshold(venv, seed=0)
    J = discounted(torch.as_tensor(costs)).numpy().mean()
    ref = evaluate(s, ThresholdScheduler(TAU), cond.at(20.0, [0.6, 0.4]).estimator, episodes=16, seed=0)["cost_mean"]
    other = evaluate(s, ThresholdScheduler(TAU), cond.at(45.0, [0.3, 0.7]).estimator, episodes=16, seed=0)["cost_mean"]
    assert J == pytest.approx(ref, rel=1e-9) and abs(J - other) > 1e-3 * other


# ------------------------------------------------------------------------------------------ validation
def test_single_env_passes_stable_baselines3s_checker():
    _need_sb3()
    from stable_baselines3.common.env_checker import check_env as sb3_check_env
    import warnings
    for env in (envs.SchedulingEnv("pendulum-2mode", horizon=20), envs.SchedulingEnv("vdp-2mode", horizon=20, aoi=True)):
        with warnings.catch_warnings():
            warnings.simplefilter("error")  # SB3 warns about anything it does not like: none of that here
            sb3_check_env(env, warn=True)


BAD_ACTIONS = [2, -4, float("nan"), "x", None, 1.0, np.float32(1), [1, 0], np.array([1])]


def test_an_action_outside_the_action_space_is_refused_naming_the_space():
    single = envs.SchedulingEnv("pendulum-2mode", horizon=20)
    single.reset(seed=0)
    for action in BAD_ACTIONS:
        with pytest.raises(ValueError, match=r"action must be in the action space Discrete\(2\) \(one integer or boolean"):
            single.step(action)
    for action in (0, 1, True, np.int64(1), np.array(0), torch.tensor(1), np.bool_(False)):
        single.step(action)
    venv = envs.SchedulingVectorEnv("pendulum-2mode", "linear", 4, horizon=5)
    venv.reset(seed=0)
    for actions in [*BAD_ACTIONS, np.zeros(3, int), np.zeros(5, int), np.zeros((4, 1), int), np.zeros(4), np.full(4, 2),
                    np.array(["1"] * 4), torch.zeros(4)]:
        with pytest.raises(ValueError, match=r"action must be in the action space MultiDiscrete\(\[2\] \* 4\) "
                                             r"\(4 integers or booleans"):
            venv.step(actions)
    t0 = venv.batch.t
    for actions in ([0, 1, 1, 0], np.ones(4, np.int8), np.ones(4, bool), torch.ones(4, dtype=torch.long)):
        venv.step(actions)
    assert venv.batch.t == t0 + 4  # every refused action left the episode where it was


def test_seeds_are_integers_or_none_as_gymnasium_takes_them():
    venv = envs.SchedulingVectorEnv("pendulum-2mode", "linear", 4, horizon=5)
    single = envs.SchedulingEnv("pendulum-2mode", horizon=5)
    for env in (venv, single):
        for seed in (1.5, "0", -1, True, 2 ** 64, np.float64(1.0), np.array([1])):
            with pytest.raises(ValueError, match=r"seed must be an integer in 0\.\.18446744073709551615"):
                env.reset(seed=seed)
        first = env.reset(seed=7)[0]
        for seed in (np.int64(7), np.uint32(7), torch.tensor(7), np.array(7)):
            assert np.array_equal(env.reset(seed=seed)[0], first)
    assert np.array_equal(venv.reset(seed=7)[0], draw(venv.scenario, 4, 5, seed=7).x0.numpy())


def test_the_sb3_adapter_enforces_step_async_then_step_wait():
    _need_sb3()
    venv = envs.sb3_vec_env("pendulum-2mode", "linear", 3, horizon=4)
    venv.reset()
    with pytest.raises(RuntimeError, match="step_wait called without step_async"):
        venv.step_wait()
    venv.step_async(np.ones(3, int))
    with pytest.raises(RuntimeError, match="step_async called twice"):
        venv.step_async(np.ones(3, int))
    obs, rewards, dones, _ = venv.step_wait()
    assert obs.shape == (3, 2) and np.allclose(rewards, -venv.batch.lam / venv.batch.reward_scale)  # always: error 0
    with pytest.raises(RuntimeError, match="step_wait called without step_async"):
        venv.step_wait()  # the actions are used once
    with pytest.raises(ValueError, match="action space MultiDiscrete"):
        venv.step_async(np.full(3, 2))
    with pytest.raises(ValueError, match="seed must be an integer"):
        venv.seed("0")
    venv.seed(np.int64(5))
    assert np.array_equal(venv.reset(), draw(venv.batch.scenario, 3, 4, seed=5).x0.numpy())


def test_as_scheduler_refuses_what_is_not_an_agent_and_actions_outside_zero_one():
    s = get_scenario("pendulum-2mode")
    lin = LinearEstimator(s.system, s.noise)
    for agent in (None, 2, "always"):
        with pytest.raises(TypeError, match="agent must be a callable obs -> actions or a model with predict()"):
            envs.as_scheduler(agent)
    for act in (lambda obs: np.full(len(obs), 2), lambda obs: np.zeros(len(obs) + 1, int), lambda obs: np.zeros(len(obs)),
                lambda obs: None):
        with pytest.raises(ValueError, match=r"action must be in the action space MultiDiscrete\(\[2\] \* 5\)"):
            evaluate(s, envs.as_scheduler(act), lin, episodes=5, horizon=3)
    with pytest.raises(ValueError, match="aoi must be true or false"):
        envs.as_scheduler(lambda obs: obs, aoi="yes")


def test_register_scenario_refuses_empty_names_and_taken_ids_unless_forced():
    for name in ("", "a b", "x" * 65, "a/b", 3):
        with pytest.raises(ValueError, match=r"name must be 1\.\.64 letters, digits"):
            envs.register_scenario("pendulum-2mode", name)
    for name in (None, "pendulum-2mode"):  # the default name is the scenario's: a built-in id
        with pytest.raises(ValueError, match="environment 'calm_viz/pendulum-2mode-v0' is already registered"):
            envs.register_scenario("pendulum-2mode", name, horizon=7)
    assert gym.spec("calm_viz/pendulum-2mode-v0").kwargs == {"scenario": "pendulum-2mode"}  # untouched
    eid = envs.register_scenario("pendulum-2mode", "taken-once", horizon=7)
    with pytest.raises(ValueError, match="already registered; choose another name or pass force=True"):
        envs.register_scenario("vdp-2mode", "taken-once")
    import warnings
    with warnings.catch_warnings():
        warnings.filterwarnings("ignore", ".*Overriding environment")
        assert envs.register_scenario("vdp-2mode", "taken-once", force=True) == eid
    assert gym.make(eid).unwrapped.scenario.name == "vdp-2mode"
    with pytest.raises(ValueError, match=r"horizon must be an integer in 1\.\.10000"):
        envs.register_scenario("vdp-2mode", "too-long", horizon=10 ** 9)
    with pytest.raises(ValueError, match="force must be true or false"):
        envs.register_scenario("vdp-2mode", "fresh-name", force="yes")


def test_sizes_are_range_errors_not_allocator_failures():
    for make, message in ((lambda: envs.SchedulingEnv(horizon=10 ** 9), r"horizon must be an integer in 1\.\.10000"),
                          (lambda: envs.SchedulingVectorEnv(num_envs=10 ** 9), r"num_envs must be an integer in 1\.\.65536"),
                          (lambda: envs.SchedulingVectorEnv(num_envs=0), r"num_envs must be an integer in 1\.\.65536"),
                          (lambda: envs.SchedulingVectorEnv(num_envs=60_000, horizon=10_000),
                           "num_envs x horizon x state dimension is 60,000 x 10,000 x 2"),
                          (lambda: envs.SchedulingEnv(horizon=2.5), "horizon must be an integer"),
                          (lambda: envs.SchedulingEnv(aoi="no"), "aoi must be true or false"),
                          (lambda: envs.SchedulingEnv(reward_scale=float("nan")), "reward_scale must be a finite number > 0")):
        with pytest.raises(ValueError, match=message):
            make()
    venv = envs.SchedulingVectorEnv(num_envs=np.int64(3), horizon=torch.tensor(4), aoi=np.True_)
    assert venv.num_envs == 3 and venv.batch.horizon == 4 and venv.reset(seed=0)[0].shape == (3, 3)


@pytest.mark.parametrize("n", [100, pytest.param(1000, marks=pytest.mark.slow)])
def test_envs_fuzz(n):
    _need_sb3()  # the cases drive the SB3 adapter too
    import fuzzing
    tally = fuzzing.Tally()
    fuzzing.run_surface(tally, "envs", fuzzing.env_cases(), n)
    print(tally.table())
    tally.assert_clean("envs", at_least=n)
