"""CALM training (paper, Algorithm 1): PPO for the scheduler, gradient descent through rollouts for
the residual estimator, in alternation.

1. *Pre-training*: the scheduler is trained by PPO against the fixed (initially linear) estimator.
2. *Outer iterations*: PPO on the scheduler with the estimator fixed, then the estimator by
   back-propagation through batched rollouts with the scheduler fixed.

Every rollout is :func:`calm_viz.rollout.simulate`. The training horizon (80) is a truncation, not a
termination: GAE bootstraps the value at the cut. A held-out validation batch (seed + VALIDATION_SEED)
is evaluated after each phase (greedy decisions, 500 steps); the best pair on it is what training
returns, so a stop, a NaN or a late regression never loses the best model.
"""

from __future__ import annotations

import copy
import math
import threading
import time
from dataclasses import asdict, dataclass
from typing import Callable

import torch
from torch import nn
from torch.distributions import Bernoulli

from .checkpoint import Pair, new_pair
from .config import SEED, VALIDATION_SEED, TrainConfig, check_type, get_budget  # noqa: F401 - get_budget re-exported
from .metrics import discounted_cost, evaluate
from .policies import AOI_ONEHOT, AlwaysScheduler, ZeroMeanEstimator, aoi_features, forward_linears, mlp
from .rollout import Interrupted, Record, check_interrupt, draw, interruptible, make_generator, simulate
from .scenarios import Scenario

STOP_WITHIN_STEP = True
"""A run given a ``stop`` event ends within a rollout step or a PPO minibatch of it being set (the
iteration under way is dropped); False: at the end of the iteration. A conditioned run
(:mod:`calm_viz.train_conditioned`, the dashboard's) follows it too (``benchmarks/stop.py`` times both)."""


@dataclass
class TrainResult:
    pair: Pair
    history: list
    status: str
    message: str = ""


class TrainingDiverged(RuntimeError):
    pass


class ValueNet(nn.Module):
    """Critic on (e, aoi): the scheduler's MDP state includes the estimator's age of information."""

    def __init__(self, dim: int, hidden: int, layers: int, e_scale: torch.Tensor):
        super().__init__()
        self.net = mlp(dim + AOI_ONEHOT + 1, 1, hidden, layers)
        self.register_buffer("e_scale", e_scale.clone())

    def forward(self, e, aoi):
        return forward_linears(self.net, torch.cat((e / self.e_scale, aoi_features(aoi)), dim=-1)).squeeze(-1)


def _aoi_before(rec: Record) -> tuple[torch.Tensor, torch.Tensor]:
    """Age of information the scheduler saw before each decision, and after the last step."""
    before = torch.cat((torch.zeros_like(rec.aoi[:1]), rec.aoi[:-1] + 1))
    return before, rec.aoi[-1] + 1


def gae(rewards, values, v_last, gamma, gae_lambda):
    """Generalised advantage estimation over a truncated horizon (bootstrapped with ``v_last``)."""
    T = rewards.shape[0]
    adv = torch.zeros_like(rewards)
    last = torch.zeros_like(v_last)
    for t in reversed(range(T)):
        v_next = v_last if t == T - 1 else values[t + 1]
        delta = rewards[t] + gamma * v_next - values[t]
        last = delta + gamma * gae_lambda * last
        adv[t] = last
    return adv, adv + values


def clipped_surrogate(ratio: torch.Tensor, adv: torch.Tensor, clip: float) -> torch.Tensor:
    """PPO's clipped policy loss ``-mean(min(r A, clip(r, 1 - eps, 1 + eps) A))``: the pessimistic
    bound, so a ratio pushed past 1 +- eps by the advantage's sign earns nothing more."""
    return -torch.min(ratio * adv, ratio.clamp(1 - clip, 1 + clip) * adv).mean()


def ppo_update(cfg: TrainConfig, gen: torch.Generator, batch: dict, logits: Callable, values: Callable,
               params: list, opt: torch.optim.Optimizer) -> dict:
    """``cfg.ppo_epochs`` passes of clipped-surrogate minibatch updates over one collected ``batch``
    (``d`` decisions, ``logp`` their old log-probabilities, ``adv``, ``ret``); ``logits(idx)`` and
    ``values(idx)`` give the policy's logits and the critic's values at the samples ``idx``. Each
    minibatch is an interruption point (:func:`~calm_viz.rollout.interruptible`)."""
    M = batch["d"].shape[0]
    mb = M // cfg.minibatches
    kls, clips, ents, losses = [], [], [], []
    for _ in range(cfg.ppo_epochs):
        perm = torch.randperm(M, generator=gen)
        for k in range(cfg.minibatches):
            check_interrupt()
            idx = perm[k * mb:(k + 1) * mb]
            d, a = batch["d"][idx], batch["adv"][idx]
            a = (a - a.mean()) / (a.std() + 1e-8)  # per-minibatch advantage normalisation
            dist = Bernoulli(logits=logits(idx), validate_args=False)  # a NaN raises TrainingDiverged below
            log_ratio = dist.log_prob(d) - batch["logp"][idx]
            ratio = log_ratio.exp()
            pg = clipped_surrogate(ratio, a, cfg.clip)
            v_loss = 0.5 * ((values(idx) - batch["ret"][idx]) ** 2).mean()
            ent = dist.entropy().mean()
            loss = pg + cfg.vf_coef * v_loss - cfg.ent_coef * ent
            if not torch.isfinite(loss):
                raise TrainingDiverged("PPO loss is NaN or inf")
            opt.zero_grad()
            loss.backward()
            nn.utils.clip_grad_norm_(params, cfg.max_grad_norm)
            opt.step()
            with torch.no_grad():
                kls.append(((ratio - 1) - log_ratio).mean().item())
                clips.append(((ratio - 1).abs() > cfg.clip).float().mean().item())
            ents.append(ent.item())
            losses.append(loss.item())
    return {"approx_kl": sum(kls) / len(kls), "clip_frac": sum(clips) / len(clips),
            "entropy": sum(ents) / len(ents), "loss": sum(losses) / len(losses)}


def _finite(module: nn.Module) -> bool:
    return all(torch.isfinite(p).all() for p in module.parameters())


class Trainer:
    """Holds the networks, optimizers and generator of one run; ``run()`` executes the budget."""

    def __init__(self, scenario: Scenario, config: TrainConfig, seed: int = 0, init: Pair | None = None):
        self.scenario, self.config, self.seed = scenario, config, seed
        self.gen = make_generator(seed)
        sys = scenario.system
        if init is not None and init.scenario.system.dim != sys.dim:
            raise ValueError(f"init pair is for a {init.scenario.system.dim}-D system, scenario is {sys.dim}-D")
        e_scale = torch.sqrt(torch.diagonal(scenario.noise.covariance()) + scenario.noise.mean() ** 2).float()
        e_scale = e_scale * sys.noise_gain.diagonal().abs()
        with torch.random.fork_rng(devices=[]):
            torch.manual_seed(seed)
            # x does not depend on the scheduler or the estimator (the controller sits with the sensor)
            probe = draw(scenario, 64, 200, generator=self.gen)
            x_probe = simulate(scenario, AlwaysScheduler(), ZeroMeanEstimator(sys), probe).x
            x_scale = x_probe.reshape(-1, sys.dim).std(0).clamp(min=1e-3)
            self.pair = new_pair(scenario, config.hidden, config.layers, e_scale, x_scale, config.est_inputs)
            if init is not None:
                self.pair = Pair(copy.deepcopy(init.scheduler), copy.deepcopy(init.estimator), scenario, {})
                self.pair.estimator.system = sys
            self.value = ValueNet(sys.dim, config.hidden, config.layers, self.pair.scheduler.e_scale)
        self.pair.scheduler.train()
        self.pair.estimator.train()
        self.opt_ppo = torch.optim.Adam(list(self.pair.scheduler.parameters()) + list(self.value.parameters()), lr=config.lr)
        self.opt_est = torch.optim.AdamW(self.pair.estimator.parameters(), lr=config.est_lr,
                                         weight_decay=config.est_weight_decay)
        self.val_draws = draw(scenario, config.val_episodes, config.val_horizon, seed=seed + VALIDATION_SEED)
        self.r_scale = max(scenario.lam, 1e-3)
        self.ret_scale: float | None = None
        self.best_J = math.inf
        self.best_state = None
        self.last_J = None
        self.last_tx = None
        self.steps = 0
        self.warm = init is not None
        self.x_seen = torch.zeros(sys.dim)

    # ------------------------------------------------------------------------------------- phases
    def collect(self) -> tuple[dict, Record]:
        """One rollout with sampled decisions: rewards, values and GAE advantages, flattened for PPO."""
        cfg, sched = self.config, self.pair.scheduler
        draws = draw(self.scenario, cfg.n_envs, cfg.horizon, generator=self.gen)
        rec = simulate(self.scenario, sched, self.pair.estimator, draws, sample=True)
        self.steps += cfg.n_envs * cfg.horizon
        self._seen(rec)
        aoi_b, aoi_last = _aoi_before(rec)
        rewards = -rec.cost(self.scenario.lam) / self.r_scale  # minus the step cost, in units of lambda
        with torch.no_grad():
            logp_old = Bernoulli(logits=sched.logits(rec.e), validate_args=False).log_prob(rec.delta)
            if self.ret_scale is None:  # fixed once: the critic predicts returns / ret_scale
                _, ret0 = gae(rewards, torch.zeros_like(rewards), torch.zeros(cfg.n_envs), cfg.gamma, 1.0)
                self.ret_scale = max(ret0.std().item(), 1e-3)
            values = self.value(rec.e, aoi_b) * self.ret_scale
            v_last = self.value(rec.e_next, aoi_last) * self.ret_scale
            adv, ret = gae(rewards, values, v_last, cfg.gamma, cfg.gae_lambda)
        n = sched.dim
        batch = dict(e=rec.e.reshape(-1, n), aoi=aoi_b.reshape(-1), d=rec.delta.reshape(-1),
                     logp=logp_old.reshape(-1), adv=adv.reshape(-1), ret=ret.reshape(-1) / self.ret_scale,
                     values=values.reshape(-1) / self.ret_scale)
        return batch, rec

    def ppo_update(self, batch: dict) -> dict:
        """``ppo_epochs`` passes of clipped-surrogate minibatch updates over one collected batch."""
        sched = self.pair.scheduler
        stats = ppo_update(self.config, self.gen, batch, lambda idx: sched.logits(batch["e"][idx]),
                           lambda idx: self.value(batch["e"][idx], batch["aoi"][idx]),
                           list(sched.parameters()) + list(self.value.parameters()), self.opt_ppo)
        if not (_finite(sched) and _finite(self.value)):
            raise TrainingDiverged("scheduler parameters became NaN or inf")
        return stats

    def ppo_iteration(self) -> dict:
        batch, rec = self.collect()
        stats = self.ppo_update(batch)
        with torch.no_grad():
            ret, values = batch["ret"], batch["values"]
            explained = 1.0 - ((ret - values).var() / ret.var().clamp(min=1e-12)).item()
        return {**stats, "explained_var": explained, "train_transmission_rate": rec.delta.mean().item()}

    def estimator_iteration(self) -> dict:
        cfg = self.config
        draws = draw(self.scenario, cfg.est_batch, cfg.horizon, generator=self.gen)
        rec = simulate(self.scenario, self.pair.scheduler, self.pair.estimator, draws, sample=cfg.est_sample, grad=True)
        self.steps += cfg.est_batch * cfg.horizon
        self._seen(rec)
        loss = discounted_cost(rec, self.scenario.lam, cfg.est_discount).mean() / (cfg.horizon * self.r_scale)
        if not torch.isfinite(loss):
            raise TrainingDiverged("estimator loss is NaN or inf")
        self.opt_est.zero_grad()
        loss.backward()
        nn.utils.clip_grad_norm_(self.pair.estimator.parameters(), cfg.max_grad_norm)
        self.opt_est.step()
        if not _finite(self.pair.estimator):
            raise TrainingDiverged("estimator parameters became NaN or inf")
        return {"loss": loss.item(), "train_transmission_rate": rec.delta.mean().item()}

    def _seen(self, rec: Record) -> None:
        with torch.no_grad():
            self.x_seen = torch.maximum(self.x_seen, torch.nan_to_num(rec.xhat.detach().abs()).amax((0, 1)))

    def validate(self) -> float:
        res = evaluate(self.scenario, self.pair.scheduler, self.pair.estimator, draws=self.val_draws)
        J, tx = res["cost_mean"], res["transmission_rate"]
        if not math.isfinite(J):
            raise TrainingDiverged("validation cost is NaN or inf")
        self.last_J, self.last_tx = J, tx
        if J < self.best_J:
            self.best_J = J
            self.best_state = self.snapshot()
        return J

    def snapshot(self):
        return (copy.deepcopy(self.pair.scheduler.state_dict()), copy.deepcopy(self.pair.estimator.state_dict()))

    def restore(self, state) -> None:
        self.pair.scheduler.load_state_dict(state[0])
        self.pair.estimator.load_state_dict(state[1])

    # ---------------------------------------------------------------------------------------- run
    def plan(self) -> list[tuple[int, str, int]]:
        """(outer, phase, iterations) in order; no pre-training on a warm start."""
        cfg = self.config
        steps = [] if self.warm or cfg.pretrain_iters == 0 else [(0, "pretrain", cfg.pretrain_iters)]
        for i in range(1, cfg.outer_iters + 1):
            steps += [(i, "scheduler", cfg.ppo_iters), (i, "estimator", cfg.est_iters)]
        return [s for s in steps if s[2] > 0]

    def run(self, callback: Callable[[dict], None] | None = None, stop: threading.Event | None = None, *,
            start: str = "linear", done_before: int = 0, total: int | None = None) -> TrainResult:
        """Execute the plan. ``start`` names this run's starting point; ``done_before`` and ``total``
        place its iterations within a multi-start run for the progress reports."""
        plan = self.plan()
        own = sum(s[2] for s in plan)
        total = own + done_before if total is None else total
        done = done_before
        history: list[dict] = []
        t0 = time.perf_counter()
        status, message = "finished", ""
        diag = {"approx_kl": None, "clip_frac": None, "entropy": None, "explained_var": None}

        def report(outer, phase, it, extra):
            elapsed = time.perf_counter() - t0
            frac = done / total if total else 1.0
            prog = {"start": start, "outer": outer, "phase": phase, "iteration": it, "total_iterations": total,
                    "done_iterations": done,
                    "fraction": frac, "eta_s": (elapsed / frac - elapsed) if frac > 0 else None,
                    "J": self.last_J, "best_J": self.best_J if math.isfinite(self.best_J) else None,
                    "transmission_rate": self.last_tx, **diag, **extra,
                    "steps_per_s": self.steps / elapsed if elapsed > 0 else 0.0, "elapsed_s": elapsed}
            history.append(prog)
            if callback is not None:
                callback(prog)

        try:
            self.validate()
            report(0, "start", 0, {})
            within = stop.is_set if stop is not None and STOP_WITHIN_STEP else None
            for outer, phase, iters in plan:
                for it in range(1, iters + 1):
                    if stop is not None and stop.is_set():
                        raise _Stopped()
                    with interruptible(within):
                        if phase == "estimator":
                            extra = self.estimator_iteration()
                            diag = dict.fromkeys(diag)  # PPO diagnostics are measured in PPO phases only
                        else:
                            extra = self.ppo_iteration()
                            diag = {k: extra[k] for k in diag}
                        if it == iters or it % self.config.val_every == 0:
                            self.validate()
                    done += 1
                    report(outer, phase, it, extra)
        except (_Stopped, Interrupted):  # Interrupted: within an iteration, whose half-done update is dropped
            status, message = "stopped", f"stopped after {done} of {total} iterations; kept the best pair so far"
        except TrainingDiverged as exc:
            status = "failed"
            message = f"training stopped: {exc} (after {done} of {total} iterations); kept the last good pair"
        if self.best_state is not None:
            self.restore(self.best_state)
        self.pair.scheduler.eval()
        self.pair.estimator.eval()
        with torch.no_grad():
            self.pair.estimator.x_seen.copy_(torch.maximum(self.pair.estimator.x_seen, self.x_seen))
        self.pair.meta = {"config": asdict(self.config), "seed": self.seed, "source": "trained",
                          "status": status, "validation_J": self.best_J if math.isfinite(self.best_J) else None, "validation_seed": self.seed + VALIDATION_SEED,
                          "train_seconds": time.perf_counter() - t0, "warm_start": self.warm, "start": start,
                          "done_iterations": done, "estimator_inputs": self.pair.estimator.inputs}
        report(self.config.outer_iters, "done", 0, {"status": status, "message": message})
        return TrainResult(self.pair, history, status, message)


class _Stopped(Exception):
    pass


def start_pairs(trainer: Trainer) -> list[tuple[str, Pair]]:
    """The baseline starting points, each a pair of the learned class that *is* the baseline: always
    transmit; the best threshold with the linear estimator; the fitted offset + threshold from each of
    its starts (the mixture mean and each mode's mean). Fitted on their own episodes (seed-derived)."""
    from .baselines import FIT_EPISODES, FIT_SEED, OffsetFit, family, fitted_for
    from .metrics import threshold_front
    from .policies import LinearEstimator

    s, seed = trainer.scenario, trainer.seed
    base = trainer.pair

    def make(tau: float, offsets=None) -> Pair:
        pair = Pair(copy.deepcopy(base.scheduler).set_threshold(tau), copy.deepcopy(base.estimator), s, {})
        if offsets is not None:
            with torch.no_grad():
                pair.estimator.age_offset.copy_(offsets - pair.estimator.offset)
        return pair

    out = [("always transmit", make(0.0))]
    lin = threshold_front(s, LinearEstimator(s.system, s.noise), episodes=FIT_EPISODES, seed=seed + FIT_SEED)
    out.append(("threshold + linear", make(float(lin.values[lin.best(s.lam)]))))
    fitted = fitted_for(s, seed)  # deterministic, so cached: a second run on the same settings skips it
    for i, name in enumerate(fitted.starts):
        one = OffsetFit(fitted.taus, fitted.starts[i:i + 1], fitted.offsets[i:i + 1])
        costs, _ = family(s, one, episodes=FIT_EPISODES, seed=seed + FIT_SEED)
        k = costs.best(s.lam)
        out.append((f"offset + threshold from the {name}", make(float(fitted.taus[k]), fitted.offsets[i, k])))
    return out


def train(scenario: Scenario, config: TrainConfig | None = None, *, seed: int = 0, init: Pair | None = None,
          callback: Callable[[dict], None] | None = None, stop: threading.Event | None = None) -> TrainResult:
    """Train a CALM pair; see the module docstring. Deterministic for a given config and seed.

    With ``init`` this is one warm-started run. Otherwise several starts compete on the validation
    batch: the baseline starting points (:func:`start_pairs`) are evaluated as they are, the paper's
    start (linear estimator, PPO from scratch) and the best baseline start are trained
    (``config.starts == "all"``; ``"paper"`` runs Algorithm 1's start alone), and the best pair seen
    on validation is returned, so the result is never worse on validation than always-transmit,
    threshold + linear or offset + threshold. The checkpoint metadata records every start's best
    validation J and which one won (``start``).
    """
    config = get_budget("fast") if config is None else check_type("config", config, TrainConfig)
    seed = _check_run(scenario, seed, init, callback, stop)
    if init is not None:
        return Trainer(scenario, config, seed, init).run(callback, stop, start="warm start")
    if config.starts == "paper":
        return Trainer(scenario, config, seed).run(callback, stop, start="linear (paper)")
    t0 = time.perf_counter()
    paper = Trainer(scenario, config, seed)
    candidates = start_pairs(paper)
    scored = sorted(((_validation_J(paper, pair), name, pair) for name, pair in candidates), key=lambda c: c[0])
    runs: list[tuple[str, Trainer]] = [("linear (paper)", paper)]
    for J, name, pair in scored[:1]:
        runs.append((name, Trainer(scenario, config, seed, init=pair)))
    total = sum(sum(p[2] for p in t.plan()) for _, t in runs)
    done, results, history = 0, [], []
    for name, trainer in runs:
        if stop is not None and stop.is_set() and results:
            break
        res = trainer.run(callback, stop, start=name, done_before=done, total=total)
        done = res.pair.meta["done_iterations"]
        history += res.history
        results.append((trainer.best_J, name, res))
    starts = {name: J for J, name, _ in scored}
    starts.update({name: J for J, name, _ in results})
    best_J, best_name, best = min(results, key=lambda r: r[0])
    if scored and scored[0][0] < best_J:  # an untrained baseline start beats every trained run
        best_J, best_name = scored[0][0], scored[0][1]
        pair = scored[0][2]
        pair.scheduler.eval()
        pair.estimator.eval()
        best = TrainResult(pair, best.history, best.status, best.message)
        best.pair.meta = dict(results[-1][2].pair.meta, validation_J=best_J, warm_start=False)
    best.pair.meta.update(start=best_name, validation_J=best_J if math.isfinite(best_J) else None,
                          train_seconds=time.perf_counter() - t0,
                          starts={k: (v if math.isfinite(v) else None) for k, v in starts.items()})
    status = "stopped" if any(r[2].status == "stopped" for r in results) else best.status
    message = best.message or f"best start: {best_name} (validation J {best_J:.4g})"
    return TrainResult(best.pair, history, status, message)


def _check_run(scenario, seed, init, callback, stop) -> int:
    """:func:`train`'s other arguments checked (TypeError or ValueError naming the argument); the seed as an int."""
    check_type("scenario", scenario, Scenario)
    if init is not None:
        check_type("init", init, Pair)
    if callback is not None and not callable(callback):
        raise TypeError(f"callback must be callable, got {type(callback).__name__}")
    if stop is not None and not callable(getattr(stop, "is_set", None)):
        raise TypeError(f"stop must be a threading.Event, got {type(stop).__name__}")
    return SEED.check("seed", seed)


def _validation_J(trainer: Trainer, pair: Pair) -> float:
    res = evaluate(trainer.scenario, pair.scheduler, pair.estimator, draws=trainer.val_draws)
    return res["cost_mean"] if math.isfinite(res["cost_mean"]) else math.inf


def train_and_save(scenario: Scenario, config: TrainConfig, out, *, seed: int = 0, eval_episodes: int = 200,
                   meta: dict | None = None, **kw) -> tuple[TrainResult, dict]:
    """Train, evaluate the returned pair on ``eval_episodes`` seeded episodes (seed 0), record the
    metrics (and ``meta``) in the pair and save it to ``out``. Returns the result and the metrics."""
    from .checkpoint import save_pair

    result = train(scenario, config, seed=seed, **kw)
    metrics = evaluate(scenario, result.pair.scheduler, result.pair.estimator, episodes=eval_episodes, seed=0)
    result.pair.meta.update({"metrics": metrics, "scenario_name": scenario.name, **(meta or {})})
    save_pair(result.pair, out)
    return result, metrics
