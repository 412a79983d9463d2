"""CALM's PPO against Stable-Baselines3's PPO on the same MDP: pendulum-2mode, the linear estimator
held fixed (CALM's stage one: ``outer_iters=0``, Algorithm 1's start, PPO from scratch).

    pip install -e ".[rl]" && python benchmarks/rl_compare.py [--iters 60] [--eval-every 2]

Both learn on 128 episodes x 80 steps per iteration (a truncation, bootstrapped), 4 epochs x 4
minibatches, gamma 0.97, GAE 0.9, clip 0.2, lr 1e-3, entropy 0.003, 2 x 64 ReLU networks, reward
-cost / lambda; SB3 steps the batched env through :func:`calm_viz.envs.sb3_vec_env` (one rollout-core
step per SB3 step, as CALM's own rollouts). Differences that remain: CALM's scheduler sees
``e / e_scale`` and its critic ``(e, aoi)`` with normalised returns; SB3's networks see raw ``e``.

Every ``--eval-every`` iterations the greedy scheduler is evaluated on the same 128 held-out episodes
(seed 12345, 500 steps) as the best threshold scheduler (tau swept, linear estimator). Reported: the
training CPU-seconds (``time.process_time``, evaluation excluded, one torch thread) until J_500 is
within 2% of that best threshold's, env-steps per CPU-second, and the ratios SB3 / CALM.
"""

from __future__ import annotations

import argparse
import time
from dataclasses import fields

import torch

from calm_viz.metrics import evaluate, threshold_front
from calm_viz.policies import LinearEstimator
from calm_viz.scenarios import get_scenario
from calm_viz.train import TrainConfig, Trainer, get_budget

SCENARIO = "pendulum-2mode"
EVAL_SEED = 12345
EVAL_EPISODES = 128
TARGET = 1.02
"""Within 2% of the best threshold scheduler's J_500."""


class Clock:
    """Training CPU time with evaluation pauses taken out."""

    def __init__(self):
        self.total, self.since = 0.0, None

    def start(self):
        self.since = time.process_time()

    def pause(self) -> float:
        self.total += time.process_time() - self.since
        return self.total


def calm_ppo(s, iters: int, every: int, target: float, seed: int) -> dict:
    over = {"outer_iters": 0, "pretrain_iters": iters, "val_every": 10**6}
    if "starts" in {f.name for f in fields(TrainConfig)}:
        over["starts"] = "paper"
    cfg = get_budget("fast", **over)
    lin = LinearEstimator(s.system, s.noise)
    trainer = Trainer(s, cfg, seed)
    clock, curve = Clock(), []

    def cb(p):
        if p["phase"] == "start":
            clock.start()
            return
        if p["phase"] != "pretrain":
            return
        cpu = clock.pause()
        if p["iteration"] % every == 0 or p["iteration"] == iters:
            J = evaluate(s, trainer.pair.scheduler, lin, episodes=EVAL_EPISODES, seed=EVAL_SEED)["cost_mean"]
            curve.append((p["iteration"], cpu, J))
            print(f"  CALM it {p['iteration']:3d}  cpu {cpu:6.1f} s  J_500 {J:9.1f}", flush=True)
        clock.start()

    trainer.run(cb)
    steps = iters * cfg.n_envs * cfg.horizon
    return _summary("CALM PPO", curve, steps, clock.total, target)


def sb3_ppo(s, iters: int, every: int, target: float, seed: int) -> dict:
    from stable_baselines3 import PPO
    from stable_baselines3.common.logger import Logger

    from calm_viz.envs import as_scheduler, sb3_vec_env

    cfg = get_budget("fast")
    lin = LinearEstimator(s.system, s.noise)
    venv = sb3_vec_env(s, "linear", cfg.n_envs, seed=seed, horizon=cfg.horizon)
    per_iter = cfg.n_envs * cfg.horizon
    model = PPO("MlpPolicy", venv, n_steps=cfg.horizon, batch_size=per_iter // cfg.minibatches, n_epochs=cfg.ppo_epochs,
                gamma=cfg.gamma, gae_lambda=cfg.gae_lambda, clip_range=cfg.clip, learning_rate=cfg.lr,
                ent_coef=cfg.ent_coef, vf_coef=cfg.vf_coef, max_grad_norm=cfg.max_grad_norm, seed=seed, device="cpu",
                policy_kwargs={"net_arch": [cfg.hidden] * cfg.layers, "activation_fn": torch.nn.ReLU})
    model.set_logger(Logger(None, []))  # not SB3's default, which makes a /tmp/SB3-<time> folder at every learn()
    clock, curve = Clock(), []
    for it in range(1, iters + 1):
        clock.start()
        model.learn(per_iter, reset_num_timesteps=False)
        cpu = clock.pause()
        if it % every == 0 or it == iters:
            J = evaluate(s, as_scheduler(model), lin, episodes=EVAL_EPISODES, seed=EVAL_SEED)["cost_mean"]
            curve.append((it, cpu, J))
            print(f"  SB3  it {it:3d}  cpu {cpu:6.1f} s  J_500 {J:9.1f}", flush=True)
    return _summary("SB3 PPO", curve, model.num_timesteps, clock.total, target)


def _summary(name, curve, steps, cpu, target) -> dict:
    hit = next(((it, t, J) for it, t, J in curve if J <= target), None)
    best = min(J for _, _, J in curve)
    out = {"name": name, "reached": hit is not None, "iterations": hit[0] if hit else None,
           "cpu_s_to_target": hit[1] if hit else None, "best_J": best, "steps": steps, "cpu_s": cpu,
           "steps_per_cpu_s": steps / cpu}
    when = f"{hit[1]:.1f} CPU-s (iteration {hit[0]})" if hit else f"not within {cpu:.1f} CPU-s"
    print(f"{name}: within 2% {when}; best J_500 {best:.1f}; {out['steps_per_cpu_s']:,.0f} env-steps/CPU-s", flush=True)
    return out


def main():
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--iters", type=int, default=60, help="PPO iterations (rollout + update) for each")
    ap.add_argument("--eval-every", type=int, default=2)
    ap.add_argument("--seed", type=int, default=0)
    args = ap.parse_args()
    torch.set_num_threads(1)
    s = get_scenario(SCENARIO)
    lin = LinearEstimator(s.system, s.noise)
    thr = threshold_front(s, lin, episodes=EVAL_EPISODES, seed=EVAL_SEED)
    i = thr.best(s.lam)
    J_thr = float(thr.costs(s.lam)[i].mean())
    target = TARGET * J_thr
    print(f"{SCENARIO}: best threshold tau={float(thr.values[i]):.3g} J_500 {J_thr:.1f} "
          f"({EVAL_EPISODES} episodes, seed {EVAL_SEED}); target {target:.1f}; torch {torch.__version__}, 1 thread")
    calm = calm_ppo(s, args.iters, args.eval_every, target, args.seed)
    sb3 = sb3_ppo(s, args.iters, args.eval_every, target, args.seed)
    rate = sb3["steps_per_cpu_s"] / calm["steps_per_cpu_s"]
    if calm["reached"] and sb3["reached"]:
        ratio = f"{sb3['cpu_s_to_target'] / calm['cpu_s_to_target']:.2f}"
    elif calm["reached"]:
        ratio = f"> {sb3['cpu_s'] / calm['cpu_s_to_target']:.2f} (SB3 did not reach it)"
    else:
        ratio = "n/a (CALM did not reach it)"
    print(f"ratio SB3 / CALM: CPU-seconds to within 2% of the best threshold {ratio}; "
          f"env-steps per CPU-second {rate:.2f}")


if __name__ == "__main__":
    main()
