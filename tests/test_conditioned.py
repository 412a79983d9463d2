"""The conditioned pair: its box, exact binding to an ordinary pair, checkpoints, and learning (tiny budgets)."""

import copy
import math
import threading

import pytest
import torch

from conditions import calibration_shift_off

from calm_viz.checkpoint import CheckpointError, load_conditioned, load_pair
from calm_viz.conditioned import Box, ConditionedPair, save_conditioned
from calm_viz.baselines import offset_threshold, start_offsets
from calm_viz.config import get_budget
from calm_viz.metrics import measure
from calm_viz.rollout import draw, make_generator, simulate
from calm_viz.scenarios import get_scenario, load_scenario_file
from calm_viz.train_conditioned import ConditionedConfig, ConditionedTrainer, distill, make_anchors, simplex_lattice

ROOT = __import__("pathlib").Path(__file__).resolve().parent.parent


def _perturbed(scenario, box, inputs="auto", seed=1) -> ConditionedPair:
    """A pair whose every parameter is random (the zero-initialised last layers too), so binding is
    checked on all of them."""
    torch.manual_seed(seed)
    pair = ConditionedPair(scenario, box, start_offsets(scenario)[0], hidden=16, layers=2, head_hidden=16,
                           inputs=inputs)
    with torch.no_grad():
        for p in pair.parameters():
            p.add_(0.3 * torch.randn_like(p))
    return pair


def test_box_samples_inside_its_bounds_and_refuses_bad_bounds():
    box = Box((0.5, 50.0), (0.1, 0.0, 0.0), (0.7, 1.0, 0.5))
    lam, w = box.sample(500, make_generator(0))
    assert ((lam >= 0.5) & (lam <= 50.0)).all() and torch.allclose(w.sum(1), torch.ones(500, dtype=w.dtype))
    assert (w[:, 0] >= 0.1).all() and (w[:, 0] <= 0.7).all() and (w[:, 2] <= 0.5).all()
    assert all(box.contains(a, b) for a, b in zip(lam.tolist(), w.tolist()))
    assert not box.contains(0.4, [0.3, 0.3, 0.4]) and not box.contains(5.0, [0.05, 0.5, 0.45])
    phi = box.features(lam, w)
    assert phi.abs().max() <= 1.0 + 1e-6 and phi[:, 0].min() < -0.9 and phi[:, 0].max() > 0.9
    _, near = box.sample(2000, make_generator(1), faces=True)  # near the faces (the gate's fit), still inside
    _, flat = Box.full((0.5, 50.0), 4).sample(2000, make_generator(1))
    _, face = Box.full((0.5, 50.0), 4).sample(2000, make_generator(1), faces=True)
    assert all(box.contains(1.0, b) for b in near.tolist())
    assert (face.min(1).values < 0.01).float().mean() > 3 * (flat.min(1).values < 0.01).float().mean()
    with pytest.raises(ValueError, match="lam"):
        Box((0.0, 1.0), (0.0, 0.0), (1.0, 1.0))
    with pytest.raises(ValueError, match="mode 2"):
        Box((0.1, 1.0), (0.0, 0.5), (1.0, 0.4))
    with pytest.raises(ValueError, match="no point of the simplex"):
        Box((0.1, 1.0), (0.6, 0.6), (1.0, 1.0))
    assert Box.from_dict(box.to_dict()) == box


def test_simplex_lattice_respects_the_bounds():
    pts = simplex_lattice(Box((1.0, 2.0), (0.2, 0.0), (0.7, 1.0)), 10)
    assert [round(p[0], 6) for p in pts] == [0.2, 0.3, 0.4, 0.5, 0.6, 0.7]
    assert len(simplex_lattice(Box.full((1.0, 2.0), 3), 4)) == 15
    narrow = Box((1.0, 2.0), (0.2, 0.1), (0.9, 0.8))
    assert simplex_lattice(narrow, 1) == [narrow.centre()] and narrow.contains(1.5, narrow.centre())


@pytest.mark.parametrize("name, inputs", [("pendulum-3mode", "auto"), ("vdp-2mode", "auto"),
                                          ("pendulum-2mode", "paper")])
def test_a_bound_pair_is_exactly_the_batched_pair_at_its_setting(name, inputs):
    """Binding folds the setting into first-layer biases, the quad head and the age table: the ordinary
    pair it returns decides and predicts as the batched conditioned networks do, with gradients or in
    inference mode, where the batch computes each episode's threshold once (mutations: fold the context
    columns into the bias with the wrong sign, or cache the threshold of the first episode only: this
    fails)."""
    s = get_scenario(name)
    box = Box.full((0.5, 50.0), s.noise.n_modes)
    pair = _perturbed(s, box, inputs)
    lam, w = box.sample(3, make_generator(3))
    for i in range(3):
        bound = pair.at(float(lam[i]), w[i].tolist())
        draws = draw(bound.scenario, 8, 60, seed=i)
        batch = pair.batch(lam[i].expand(8), w[i].expand(8, -1))
        with torch.no_grad():
            ref = simulate(bound.scenario, bound.scheduler, bound.estimator, draws)
            got = simulate(bound.scenario, batch.scheduler, batch.estimator, draws)
        assert torch.allclose(ref.prob, got.prob, atol=1e-5) and torch.equal(ref.delta, got.delta)
        assert torch.allclose(ref.xhat, got.xhat, atol=1e-4, rtol=1e-4)
        assert bound.meta["expert"] == pair.experts[int(batch.expert[0])]
    draws = draw(s, 24, 60, seed=5)  # the three settings in one batch, 8 episodes each
    with torch.no_grad():
        slow = pair.batch(lam.repeat_interleave(8), w.repeat_interleave(8, dim=0))
        ref = simulate(s, slow.scheduler, slow.estimator, draws)
    with torch.inference_mode():  # where the batch computes each episode's threshold once
        fast = pair.batch(lam.repeat_interleave(8), w.repeat_interleave(8, dim=0))
        once = simulate(s, fast.scheduler, fast.estimator, draws)
    assert torch.equal(once.prob, ref.prob) and torch.equal(once.xhat, ref.xhat)


def test_the_linear_expert_is_exactly_threshold_plus_linear():
    s = get_scenario("pendulum-2mode")
    pair = _perturbed(s, Box.full((0.5, 50.0), 2))
    ctx, _ = pair.context(torch.tensor([3.0]), torch.tensor([[0.4, 0.6]]))
    table = pair.tables(ctx, torch.tensor([[0.4, 0.6]], dtype=torch.float64))[0]
    assert pair.experts[0].startswith("linear") and table[0].abs().max() == 0
    assert table[1:].abs().max() > 0.01


def test_checkpoint_round_trip_binds_at_the_scenario_and_refuses_outside_the_box(tmp_path):
    s = get_scenario("pendulum-2mode")
    pair = _perturbed(s, Box.full((0.5, 50.0), 2))
    pair.meta = {"note": "kept"}
    path = save_conditioned(pair, tmp_path / "c.safetensors")
    target = s.with_lam(7.0).with_weights([0.65, 0.35])
    loaded = load_pair(path, target)
    direct = pair.at(7.0, [0.65, 0.35])
    e = torch.randn(50, 2) * 3
    aoi = torch.randint(0, 30, (50,))
    with torch.no_grad():
        assert torch.equal(loaded.scheduler.transmit_prob(e), direct.scheduler.transmit_prob(e))
        assert torch.equal(loaded.estimator(e, aoi), direct.estimator(e, aoi))
    assert loaded.scenario.lam == 7.0 and loaded.meta["note"] == "kept" and loaded.meta["kind"] == "conditioned"
    assert load_conditioned(path).box == pair.box
    with pytest.raises(CheckpointError, match="outside the pair's box"):
        load_pair(path, s.with_lam(80.0))
    other = get_scenario("pendulum-3mode")
    with pytest.raises(CheckpointError, match="other mixture modes"):
        load_pair(path, other.with_lam(7.0))
    with pytest.raises(CheckpointError, match="not a conditioned pair"):
        load_conditioned(ROOT / "pretrained" / "pendulum-2mode.safetensors")
    raw = bytearray(path.read_bytes())
    raw[-3] ^= 0xFF  # a weight byte
    (tmp_path / "bad.safetensors").write_bytes(bytes(raw))
    with pytest.raises(CheckpointError, match="checksum"):
        load_pair(tmp_path / "bad.safetensors", target)


def test_a_gate_of_its_own_size_round_trips_and_an_older_checkpoint_loads_with_the_heads_width(tmp_path):
    """The gate's size (``gate_hidden`` x ``gate_layers``) is saved and loaded with the pair; a checkpoint
    from before the gate had its own size (no ``gate_hidden``/``gate_layers``) loads with the heads'
    width and two layers. Fails if the size is not saved (the load then refuses the gate's tensors)."""
    from safetensors.torch import load_file

    from calm_viz.checkpoint_file import read_meta, write_checkpoint
    from calm_viz.policies import forward_linears
    s = get_scenario("pendulum-3mode")
    box = Box.full((0.5, 50.0), 3)
    wide = ConditionedPair(s, box, start_offsets(s)[0], 16, 2, head_hidden=24, gate_hidden=40, gate_layers=3)
    phi = box.features(*box.sample(50, make_generator(9)))
    back = load_conditioned(save_conditioned(wide, tmp_path / "wide.safetensors"))
    assert (back.gate_hidden, back.gate_layers) == (40, 3)
    with torch.no_grad():
        assert torch.equal(forward_linears(back.gate, phi), forward_linears(wide.gate, phi))
    narrow = ConditionedPair(s, box, start_offsets(s)[0], 16, 2, head_hidden=24)
    doc = read_meta(save_conditioned(narrow, tmp_path / "n.safetensors"))
    del doc["networks"]["heads"]["gate_hidden"], doc["networks"]["heads"]["gate_layers"]
    write_checkpoint(load_file(str(tmp_path / "n.safetensors")), doc, tmp_path / "before.safetensors")
    before = load_conditioned(tmp_path / "before.safetensors")
    assert (before.gate_hidden, before.gate_layers) == (24, 2)


SCALAR = ROOT / "examples" / "cases" / "scalar-bimodal.toml"


def test_distilling_the_anchors_learns_the_closed_form_at_them():
    """The first stage alone: at the anchors' settings the bound pair comes near the best offset +
    threshold start found there, far better than the untrained networks (mutation: drop the table
    loss, or make the gate pick the highest predicted cost: this fails)."""
    s = load_scenario_file(SCALAR)
    box = Box.full((2.0, 30.0), 2)
    anchors = make_anchors(s, box, steps=2, lams=3, taus=12)
    torch.manual_seed(0)
    pair = ConditionedPair(s, box, start_offsets(s)[0], 16, 1, 32)
    untrained = copy.deepcopy(pair)
    distill(pair, anchors, steps=400)
    ours, raw = [], []
    for lam, w, best in zip(anchors.lam.tolist(), anchors.weights.tolist(), anchors.log_J.min(1).values.exp().tolist()):
        target = s.with_lam(lam).with_weights(w)
        for out, p in ((ours, pair), (raw, untrained)):
            bound = p.at(lam, w)
            out.append(measure(target, bound.scheduler, bound.estimator, episodes=32, seed=3)[0].summary(lam)["cost_mean"]
                       / best)
    assert sorted(ours)[len(ours) // 2] < 1.03 and max(ours) < 1.1, ours
    assert sum(raw) / len(raw) > sum(ours) / len(ours) + 0.3, (raw, ours)


PLUMBING = ConditionedConfig(anchor_steps=1, anchor_lams=3, anchor_taus=8, distill_steps=20, refine_rounds=1,
                             refine_settings=2, refine_episodes=4, refine_steps=5, val_settings=1, val_setting_episodes=8,
                             head_hidden=8, calibrate_episodes=8, refit_rounds=1, refit_settings=2, refit_episodes=2,
                             gate_rounds=1, gate_settings=2, gate_episodes=2, gate_steps=5, gate_hidden=8, gate_layers=1,
                             table_settings=3, table_episodes=2, table_steps=1, table_fit_steps=5)
PLUMBING_CFG = dict(outer_iters=1, ppo_iters=1, est_iters=1, horizon=20, val_horizon=80, n_envs=16, est_batch=16,
                    hidden=8)


def _plumbing_run(**kw):
    s = load_scenario_file(SCALAR)
    box = Box.full((2.0, 30.0), 2)
    return ConditionedTrainer(s, box, PLUMBING, get_budget("tiny", **PLUMBING_CFG), seed=0).run(**kw)


@pytest.mark.parametrize("gate_rounds", [1, 0])
def test_a_conditioned_run_goes_through_every_stage_and_records_them(gate_rounds):
    """Every stage reports and records itself; the pair a run returns is the calibrated one, with the gate's
    fit after the calibration or without it (mutation: the best pair loaded again after the finishing
    stages, which undid the calibration where no stage validated the calibrated pair)."""
    from dataclasses import replace
    s = load_scenario_file(SCALAR)
    trainer = ConditionedTrainer(s, Box.full((2.0, 30.0), 2), replace(PLUMBING, gate_rounds=gate_rounds),
                                 get_budget("tiny", **PLUMBING_CFG), seed=0)
    seen, tau = [], {}

    def callback(p):
        seen.append(p["phase"])
        if p["phase"] in ("calibration", "gate"):  # the log-tau biases while calibrating and after it
            tau.setdefault(p["phase"], trainer.pair.quad_head.linears[-1].bias[0::2].detach().clone())
    result = trainer.run(callback=callback)
    assert result.status == "finished" and math.isfinite(result.pair.meta["validation_ratio"])
    assert seen[0] == "anchors" and seen[-1] == "done"
    assert {"anchors", "distill", "refine", "scheduler", "estimator", "refit", "calibration", "tables"} <= set(seen)
    step = result.pair.meta["threshold_calibration"]["step"]
    final = result.pair.quad_head.linears[-1].bias[0::2].detach()
    assert step != 0 and torch.allclose(final, tau["calibration"] + step)
    meta = result.pair.meta
    if gate_rounds:
        assert torch.equal(final, tau["gate"])
        gate = meta["gate_refit"]  # the last stage: one round of 2 settings, kept only if it validated better
        assert (gate["rounds"], gate["settings"], gate["episodes"], gate["size"]) == (1, 2, 2, [8, 1])
        assert gate["kept"] == (gate["score_after"] < gate["score_before"])
        assert meta["validation_score"] == (gate["score_after"] if gate["kept"] else gate["score_before"])  # its own
    else:
        assert "gate" not in seen and "gate_refit" not in meta
    tables = meta["table_refit"]  # after the calibration: 3 settings polished, kept only if it validated better
    assert (tables["settings"], tables["episodes"], tables["steps"], tables["fit_steps"]) == (3, 2, 1, 5)
    assert tables["kept"] == (tables["score_after"] < tables["score_before"])
    assert seen.index("calibration") < seen.index("tables") < (seen.index("gate") if gate_rounds else len(seen))
    if not gate_rounds:  # the table refit validated the finished pair last
        assert meta["validation_score"] == (tables["score_after"] if tables["kept"] else tables["score_before"])
    refit = meta["head_refit"]  # after CALM: one round of 2 settings, kept only if it validated better
    assert (refit["rounds"], refit["settings"], refit["episodes"]) == (1, 2, 2)
    assert refit["kept"] == (refit["score_after"] < refit["score_before"])
    cal = meta["threshold_calibration"]  # at the validation settings
    assert cal["settings"] == meta["validation_settings"] and len(cal["shifts"]) == 1 and cal["episodes"] == 8
    assert meta["conditioned_config"]["anchor_steps"] == 1 and meta["seed"] == 0 and meta["warm_start"] is False
    assert len(meta["validation_settings"]["lam"]) == 1 and len(meta["anchors"]["weights"]) == 2
    assert meta["box"] == {"lam": [2.0, 30.0], "weight_lo": [0.0, 0.0], "weight_hi": [1.0, 1.0]}
    assert len(meta["anchors"]["taus"]) == 8 and [h["phase"] for h in meta["history"]] == seen


def test_a_stopped_run_keeps_its_best_pair():
    stop = threading.Event()

    def callback(p):
        if p["phase"] == "refine":
            stop.set()
    result = _plumbing_run(callback=callback, stop=stop)
    assert result.status == "stopped" and result.pair.meta["validation_ratio"] is not None
    assert not any(h["phase"] in ("scheduler", "estimator", "refit", "calibration") for h in result.history)
    assert "threshold_calibration" not in result.pair.meta  # a stopped run is not calibrated


TINY = ConditionedConfig(anchor_steps=4, anchor_lams=5, anchor_taus=28, distill_steps=300, refine_rounds=3,
                         refine_settings=6, refine_episodes=12, refine_steps=60, val_settings=2, val_setting_episodes=24,
                         head_hidden=32, refit_rounds=2, refit_settings=8, gate_rounds=2, gate_settings=16,
                         gate_episodes=4, gate_steps=300, gate_hidden=32, gate_layers=2, table_settings=16,
                         table_episodes=8, table_steps=2, table_fit_steps=100)


@pytest.mark.slow
def test_a_tiny_run_learns_the_closed_form_across_the_box():
    """On held-out settings (their own seed) the trained pair is near offset + threshold fitted at each
    setting and far better than the untrained pair (threshold + linear with random thresholds)."""
    s = load_scenario_file(SCALAR)
    box = Box.full((1.0, 40.0), 2)
    cfg = get_budget("tiny", outer_iters=1, ppo_iters=2, est_iters=3, horizon=40, val_horizon=160)
    result = ConditionedTrainer(s, box, TINY, cfg, seed=0).run()
    assert result.status == "finished"
    torch.manual_seed(0)
    untrained = ConditionedPair(s, box, start_offsets(s)[0], 32, 1, 32)
    lam, w = box.sample(5, make_generator(424242))
    ours, raw = [], []
    for a, b in zip(lam.tolist(), w.tolist()):
        target = s.with_lam(a).with_weights(b)
        ot = offset_threshold(target)
        ref = measure(target, ot.scheduler, ot.estimator, episodes=64, seed=5)[0].summary(a)["cost_mean"]
        for out, pair in ((ours, result.pair), (raw, untrained)):
            p = pair.at(a, b)
            out.append(measure(target, p.scheduler, p.estimator, episodes=64, seed=5)[0].summary(a)["cost_mean"] / ref)
    assert sorted(ours)[2] < 1.03 and max(ours) < 1.15, ours
    assert sum(raw) / len(raw) > sum(ours) / len(ours) + 0.2, (raw, ours)


TINY_FLAGS = ["--anchor-steps", "1", "--anchor-lams", "3", "--anchor-taus", "8", "--distill-steps", "20",
              "--refine-rounds", "1", "--refine-settings", "2", "--refine-episodes", "4", "--refine-steps", "5",
              "--val-settings", "1", "--val-setting-episodes", "8", "--head-hidden", "8", "--calibrate-episodes", "8",
              "--outer-iters", "1",
              "--ppo-iters", "1", "--est-iters", "1", "--horizon", "20", "--val-horizon", "80", "--n-envs", "16",
              "--est-batch", "16", "--hidden", "8", "--refit-rounds", "1", "--refit-settings", "2",
              "--refit-episodes", "2", "--gate-rounds", "1", "--gate-settings", "2", "--gate-episodes", "2",
              "--table-settings", "2", "--table-episodes", "2", "--table-steps", "1", "--table-fit-steps", "5",
              "--gate-steps", "5", "--gate-hidden", "8", "--gate-layers", "1", "--quiet"]


def test_train_conditioned_reads_the_box_from_the_scenario_file_and_checkpoint_specs_bind_it(tmp_path, capsys):
    from calm_viz.cli import main
    doc = SCALAR.read_text() + '\n[conditioned]\nlam = [2.0, 30.0]\nweight_lo = [0.2, 0.1]\nweight_hi = [0.9, 0.8]\n'
    path = tmp_path / "bimodal.toml"
    path.write_text(doc)
    out = tmp_path / "c.safetensors"
    assert main(["train", "--conditioned", "--scenario-file", str(path), "--out", str(out), *TINY_FLAGS]) == 0
    assert "conditioned pair for lambda 2..30, w1 0.2..0.9, w2 0.1..0.8" in capsys.readouterr().out
    cond = load_conditioned(out)
    assert cond.box == Box((2.0, 30.0), (0.2, 0.1), (0.9, 0.8)) and cond.meta["teachers"] == []
    spec = f"checkpoint:{out}"
    assert main(["evaluate", "--scenario-file", str(path), "--weights", "0.6", "0.4", "--lam", "5", "--scheduler", spec,
                 "--estimator", spec, "--episodes", "4"]) == 0
    capsys.readouterr()
    assert main(["evaluate", "--scenario-file", str(path), "--lam", "50", "--scheduler", spec, "--estimator", "linear",
                 "--episodes", "4"]) == 2
    assert "outside the pair's box (lambda 2..30" in capsys.readouterr().err


def test_a_stop_after_the_first_validation_ends_a_conditioned_run_within_a_step(monkeypatch):
    """A stop that comes in a stage with no check of its own (the first refine round's probe, set as it
    starts) ends the run in its first rollout step: no refine round is reported, and the pair is the
    one validated after the distillation (status stopped, its score kept). Fails without
    ``interruptible`` in ``ConditionedTrainer.run`` (the probe runs to its end and its round reports)."""
    import threading

    import calm_viz.train_conditioned as tc
    stop, real = threading.Event(), tc.probe

    def probe(*args, **kw):
        stop.set()
        return real(*args, **kw)

    monkeypatch.setattr(tc, "probe", probe)
    seen = []
    res = _plumbing_run(callback=lambda p: seen.append(p["phase"]), stop=stop)
    assert res.status == "stopped" and "distill" in seen and "refine" not in seen, seen
    assert res.pair.meta["validation_score"] is not None


@pytest.mark.parametrize("stage", ["refit_tables", "refit_gate"])
def test_a_stop_halfway_through_a_finishing_stage_leaves_the_pair_as_the_stage_found_it(monkeypatch, stage):
    """A stop within a step can land halfway through a finishing stage: in the table fit, with its head
    already moved (here by hand: this small run's fit has no gradient to follow), or with the gate's fit
    installed but not yet validated. The run ends stopped and its pair is the one the stage started from
    (every tensor, and the gate module itself). Fails without ``ConditionedTrainer._restoring`` (the
    half-fitted table head, the unvalidated gate kept)."""
    import copy
    import threading

    import calm_viz.train_conditioned as tc
    stop, before = threading.Event(), {}
    real_stage = getattr(ConditionedTrainer, stage)

    def recorded(self, report, stop_=None):
        before.update(state=copy.deepcopy(self.pair.state_dict()), gate=self.pair.gate)
        return real_stage(self, report, stop_)

    monkeypatch.setattr(ConditionedTrainer, stage, recorded)
    if stage == "refit_tables":
        real_check, real_fit, calls = tc.check_interrupt, tc.fit_tables, []

        def check():  # the table fit's third step: two taken, the head moved
            calls.append(1)
            if len(calls) == 3:
                with torch.no_grad():
                    fitting[0].table_head.linears[-1].bias += 1.0
                stop.set()
            real_check()

        fitting = []

        def fit_tables(*args, **kw):
            fitting.append(args[0])
            monkeypatch.setattr(tc, "check_interrupt", check)
            try:
                return real_fit(*args, **kw)
            finally:
                monkeypatch.setattr(tc, "check_interrupt", real_check)

        monkeypatch.setattr(tc, "fit_tables", fit_tables)
    else:
        real_fit = tc.fit_gate

        def fit_gate(*args, **kw):  # the new gate is installed next, then validated: interrupted there
            new = real_fit(*args, **kw)
            stop.set()
            return new

        monkeypatch.setattr(tc, "fit_gate", fit_gate)
    res = _plumbing_run(stop=stop)
    assert res.status == "stopped" and before, res.status
    assert res.pair.gate is before["gate"]
    after = res.pair.state_dict()
    assert after.keys() == before["state"].keys()
    for k, v in before["state"].items():
        assert torch.equal(after[k], v), k


def test_sigterm_during_train_conditioned_saves_the_pair_as_stopped(tmp_path, capsys, monkeypatch):
    """``train --conditioned`` stops on SIGTERM like ``train`` (:class:`calm_viz.signals.StopOnSignals`):
    the signal, sent from the first progress report, ends training at its next check; the pair is saved
    with status stopped and the previous handler comes back."""
    import os
    import signal

    from calm_viz.cli import main
    from calm_viz.signals import StopOnSignals
    real_run = ConditionedTrainer.run

    def run(self, callback=None, stop=None):
        def first_report_signals(p):
            if not sent:
                handler = signal.getsignal(signal.SIGTERM)  # none installed: SIGTERM would end the test run
                assert isinstance(getattr(handler, "__self__", None), StopOnSignals), handler
                sent.append(p["phase"])
                os.kill(os.getpid(), signal.SIGTERM)
            callback(p)
        return real_run(self, callback=first_report_signals, stop=stop)

    sent: list[str] = []
    monkeypatch.setattr(ConditionedTrainer, "run", run)
    previous = signal.getsignal(signal.SIGTERM)
    out = tmp_path / "c.safetensors"
    assert main(["train", "--conditioned", "--scenario", "pendulum-2mode", "--box-lam", "1", "10", "--no-teachers",
                 "--out", str(out), *TINY_FLAGS]) == 0
    assert signal.getsignal(signal.SIGTERM) is previous and sent == ["anchors"]
    captured = capsys.readouterr()
    assert "calm-viz train: SIGTERM: stopping" in captured.err and "(status stopped)" in captured.out
    assert load_conditioned(out).meta["status"] == "stopped"
    # the signal came before the first validation: the closed form ran to it, and its pair was kept
    assert load_conditioned(out).meta["validation_score"] is not None


@pytest.mark.parametrize("argv, message", [
    (["--box-weight-lo", "0.1", "0.1"], "--box-weight-lo/--box-weight-hi need --box-lam"),
    (["--box-lam", "3", "1"], "lo < hi"),
    (["--box-lam", "1", "3", "--box-weight-lo", "0.1"], "one per mode (2)"),
    (["--box-lam", "1", "3", "--box-weight-lo", "0.6", "0.6"], "no point of the simplex"),
    (["--box-lam", "1", "3", "--init", "x.safetensors"], "not supported with --conditioned"),
    (["--anchor-steps", "0"], "--anchor-steps must be an integer in 1..64"),
])
def test_train_conditioned_refuses_bad_boxes_before_training(argv, message, tmp_path, capsys):
    from calm_viz.cli import main
    try:
        rc = main(["train", "--conditioned", "--scenario", "pendulum-2mode", "--out", str(tmp_path / "c.safetensors"),
                   *argv])
    except SystemExit as exc:
        rc = exc.code
    assert rc == 2 and message in capsys.readouterr().err
    assert not (tmp_path / "c.safetensors").exists()


def test_reproduce_a_scenario_file_with_a_conditioned_pair(tmp_path, capsys):
    from calm_viz.cli import main
    s = load_scenario_file(SCALAR)
    pair = _perturbed(s, Box.full((2.0, 30.0), 2))
    path = save_conditioned(pair, tmp_path / "c.safetensors")
    assert main(["reproduce", "--scenario-file", str(SCALAR), "--pair", str(path), "--episodes", "8",
                 "--out", str(tmp_path / "rep")]) == 0
    text = capsys.readouterr().out + "".join(p.read_text() for p in (tmp_path / "rep").glob("*.md"))
    bound = pair.at(s.lam, s.noise.weights.tolist())
    J = measure(s, bound.scheduler, bound.estimator, episodes=8, seed=0)[0].summary(s.lam)["cost_mean"]
    assert f"{J:.1f}" in text


# ----------------------------------------------------------------------------------- the shipped pairs
from calm_viz import pretrained  # noqa: E402
from calm_viz.heldout import (FIFTEENTH_HELDOUT_SEED, FIFTH_HELDOUT_SEED, FOURTEENTH_HELDOUT_SEED,  # noqa: E402
                             FOURTH_HELDOUT_SEED, HELDOUT_SEED, HELDOUT_SETTINGS, SIXTH_HELDOUT_SEED, check,
                             heldout_settings, summary)


def _shipped(preset: str):
    entry = next(e for e in pretrained.load_index() if e["name"] == pretrained.conditioned_name(preset))
    return entry, pretrained.load_conditioned_entry(entry)


@pytest.mark.parametrize("preset", pretrained.CONDITIONED)
def test_each_shipped_conditioned_pair_is_near_the_best_simple_answer_where_it_never_trained(preset):
    """The fast subset of benchmarks/conditioned.py: one held-out setting (within 5% of offset +
    threshold fitted there) and the preset's dedicated pair's setting (within 1% of that pair) per
    system, 200 episodes; the full check, 1000 episodes at every setting, is marked slow (mutation:
    bind at the box's centre instead of the setting: this fails)."""
    entry, cond = _shipped(preset)
    assert cond.box == pretrained.conditioned_box(preset) and entry["box"] == cond.box.to_dict()
    lam, w = heldout_settings(cond.box, 1)[0]
    dedicated = pretrained.dedicated_in(cond.box, pretrained.entry_scenario(entry))
    ded_entry, ref = dedicated[0]
    rows = check(cond, [(lam, w, "held-out", None),
                        (ref.lam, tuple(ref.noise.weights.tolist()), ded_entry["name"], pretrained.load_entry(ded_entry))],
                 episodes=200)
    held, ded = rows
    assert held.ratio < 1.05 and ded.ratio < 1.01, [(r.source, r.ratio) for r in rows]


FIRST_SET_MISS = pytest.mark.xfail(strict=True, reason="issue 16: the plain binding misses the worst-ratio bar at "
                                   "a few first-set settings (pendulum-3mode 1.0511 at lambda 113, tracking 1.0410; "
                                   "README 'Conditioned pairs'); strict, so a pair that meets it says so")


@pytest.mark.slow
@pytest.mark.parametrize("preset", [pytest.param(p, marks=FIRST_SET_MISS) if p in ("pendulum-3mode", "tracking-4mode-lam15")
                                    else p for p in pretrained.CONDITIONED])
def test_the_held_out_check_of_every_shipped_conditioned_pair(preset):
    """Issue 16's bar: at 25 held-out settings and every dedicated pair's setting in the box, J at
    most 1.01 x min(offset + threshold fitted there, the dedicated pair), median ratio at most 1.003."""
    entry, cond = _shipped(preset)
    settings = [(lam, w, "held-out", None) for lam, w in heldout_settings(cond.box, HELDOUT_SETTINGS)]
    settings += [(ref.lam, tuple(ref.noise.weights.tolist()), e["name"], pretrained.load_entry(e))
                 for e, ref in pretrained.dedicated_in(cond.box, pretrained.entry_scenario(entry))]
    sm = summary(check(cond, settings, episodes=1000))
    assert sm["ratio_worst"] <= 1.01 and sm["ratio_median"] <= 1.003, sm


def _refined_cases():
    for preset in pretrained.CONDITIONED:
        for seed in (HELDOUT_SEED, FOURTH_HELDOUT_SEED, FIFTH_HELDOUT_SEED, SIXTH_HELDOUT_SEED, FOURTEENTH_HELDOUT_SEED):
            yield pytest.param(preset, seed)


@pytest.mark.slow
@pytest.mark.timeout(1800)
@pytest.mark.parametrize("preset, seed", list(_refined_cases()))
def test_the_held_out_check_of_every_shipped_conditioned_pair_refined_at_each_setting(preset, seed):
    """Issue 16's bar for the pair refined fully at each
    setting (:func:`calm_viz.refine.refined_at`). At 25 held-out settings (HELDOUT_SEED; and 25 more
    drawn with FOURTH_HELDOUT_SEED, FIFTH_HELDOUT_SEED, SIXTH_HELDOUT_SEED and FOURTEENTH_HELDOUT_SEED,
    each fixed before any of its settings was looked at, with the third and the fourth version of
    refining, with the threshold calibration and before the cold twins were tried) and
    every dedicated pair's setting in the box: J at most 1.01 x min(offset + threshold fitted there,
    the dedicated pair), median ratio at most 1.003 (1000 episodes)."""
    entry, cond = _shipped(preset)
    settings = [(lam, w, "held-out", None) for lam, w in heldout_settings(cond.box, HELDOUT_SETTINGS, seed)]
    if seed == HELDOUT_SEED:
        settings += [(ref.lam, tuple(ref.noise.weights.tolist()), e["name"], pretrained.load_entry(e))
                     for e, ref in pretrained.dedicated_in(cond.box, pretrained.entry_scenario(entry))]
    sm = summary(check(cond, settings, episodes=1000, refine=True), refined=True)
    assert sm["ratio_worst"] <= 1.01 and sm["ratio_median"] <= 1.003, sm


@pytest.mark.slow
@pytest.mark.timeout(1800)
@pytest.mark.parametrize("how", ["quick", "dashboard"])
@pytest.mark.parametrize("preset", pretrained.CONDITIONED)
def test_the_held_out_check_of_every_shipped_conditioned_pair_quick_refined_and_as_the_dashboard_ends(preset, how):
    """Issue 16's bar for the quick refinement (:func:`calm_viz.refine.quick_refined_at`, the answer about
    a second after you stop) and for what the dashboard ends on (:func:`calm_viz.refine.settled_at`), at
    the 25 settings of FIFTEENTH_HELDOUT_SEED (fixed after the quick refinement was designed, before any
    of its settings was looked at): J at most 1.01 x offset + threshold fitted there, median ratio at
    most 1.003 (1000 episodes)."""
    _, cond = _shipped(preset)
    settings = [(lam, w, "held-out", None) for lam, w in heldout_settings(cond.box, HELDOUT_SETTINGS, FIFTEENTH_HELDOUT_SEED)]
    sm = summary(check(cond, settings, episodes=1000, refine=how), refined=True)
    assert sm["ratio_worst"] <= 1.01 and sm["ratio_median"] <= 1.003, sm


@pytest.mark.slow
@pytest.mark.timeout(1800)
@pytest.mark.parametrize("how", ["quick", "dashboard"])
@pytest.mark.parametrize("preset", pretrained.CONDITIONED)
def test_the_quick_refinement_and_the_dashboards_end_meet_the_bar_on_the_set_fixed_after_the_polish_path(preset, how):
    """Issue 16's bar for the quick refinement and for what the dashboard ends on (:func:`calm_viz.refine.settled_at`,
    with the full refinement's polish path and cold restarts), at the 25 settings of NINETEENTH_HELDOUT_SEED (fixed
    once those were designed on the eighteenth set's one miss, before any of its settings was looked at): J at
    most 1.01 x offset + threshold fitted there, median ratio at most 1.003 (1000 episodes; measured worst
    1.0052 both ways, vdp lambda 4.46: ``benchmarks/conditioned.py --rows --set nineteenth --refine quick`` and
    ``--refine dashboard``)."""
    from calm_viz.heldout import NINETEENTH_HELDOUT_SEED
    _, cond = _shipped(preset)
    settings = [(lam, w, "held-out", None) for lam, w in heldout_settings(cond.box, HELDOUT_SETTINGS, NINETEENTH_HELDOUT_SEED)]
    sm = summary(check(cond, settings, episodes=1000, refine=how), refined=True)
    assert sm["ratio_worst"] <= 1.01 and sm["ratio_median"] <= 1.003, sm


def _drawn_or_corners(cond, where: str, seed: int, lams) -> list:
    """``heldout.check``'s settings: the 25 drawn from the pair's box with ``seed``, or (``where`` is
    ``corners``) the corners of its weights at ``lams``; ``where`` is each setting's source."""
    from calm_viz.heldout import vertex_settings
    drawn = vertex_settings(cond.box, lams) if where == "corners" else heldout_settings(cond.box, HELDOUT_SETTINGS, seed)
    return [(lam, w, where, None) for lam, w in drawn]


@pytest.mark.slow
@pytest.mark.timeout(1800)
@pytest.mark.parametrize("where", ["sixteenth", "corners"])
@pytest.mark.parametrize("preset", pretrained.CONDITIONED)
def test_the_quick_refinement_meets_the_bar_on_the_sets_fixed_after_its_winner_probes(preset, where):
    """Issue 16's bar for the quick refinement with its winner's threshold probes, at the 25 settings of
    SIXTEENTH_HELDOUT_SEED or at the corners of the weights at HELDOUT_VERTEX_LAMS (both fixed after the
    probes were designed on the corners at VERTEX_LAMS, before any of their settings was looked at):
    J at most 1.01 x offset + threshold fitted there, median ratio at most 1.003 (1000 episodes)."""
    from calm_viz.heldout import HELDOUT_VERTEX_LAMS, SIXTEENTH_HELDOUT_SEED
    _, cond = _shipped(preset)
    settings = _drawn_or_corners(cond, where, SIXTEENTH_HELDOUT_SEED, HELDOUT_VERTEX_LAMS)
    sm = summary(check(cond, settings, episodes=1000, refine="quick"), refined=True)
    assert sm["ratio_worst"] <= 1.01 and sm["ratio_median"] <= 1.003, sm


@pytest.mark.slow
@pytest.mark.timeout(1800)
@pytest.mark.parametrize("where", ["eighteenth", "corners"])
@pytest.mark.parametrize("preset", pretrained.CONDITIONED)
def test_the_fast_polish_never_does_much_worse_than_the_plain_binding_on_fresh_settings(preset, where):
    """The fast polish (the dashboard's second paint) at the 25 settings of EIGHTEENTH_HELDOUT_SEED or at the
    corners at SEVENTEENTH_VERTEX_LAMS (both fixed before any of their settings was looked at): at no
    setting more than 0.75% worse than the plain binding (the measured worst: 0.58%, tracking lambda 319
    with mode 1 alone), above 1.01 x offset + threshold at no more settings than the plain binding, and on
    the drawn set its median at most 1.003 (1000 episodes; benchmarks/conditioned.py --refine fast)."""
    from calm_viz.heldout import EIGHTEENTH_HELDOUT_SEED, SEVENTEENTH_VERTEX_LAMS
    _, cond = _shipped(preset)
    rows = check(cond, _drawn_or_corners(cond, where, EIGHTEENTH_HELDOUT_SEED, SEVENTEENTH_VERTEX_LAMS), episodes=1000,
                 refine="fast")
    assert all(r.J_refined <= 1.0075 * r.J for r in rows), [(r.lam, r.weights, r.J, r.J_refined) for r in rows]
    assert sum(r.ratio_refined > 1.01 for r in rows) <= sum(r.ratio > 1.01 for r in rows)
    if where == "eighteenth":
        assert summary(rows, refined=True)["ratio_median"] <= 1.003


def test_vertex_settings_are_the_corners_of_each_box_at_three_lambdas():
    """heldout.vertex_settings: inside the box, one per mode and lambda, that mode's weight as large as the
    bounds allow (1 where the box holds the whole simplex, vdp's 0.75 and 0.85 where it does not)."""
    from calm_viz.heldout import VERTEX_LAMS, vertex_settings
    for preset, top in (("pendulum-3mode", (1.0, 1.0, 1.0)), ("vdp-2mode", (0.75, 0.85))):
        box = _shipped(preset)[1].box
        out = vertex_settings(box)
        assert len(out) == len(VERTEX_LAMS) * box.modes and all(box.contains(lam, w) for lam, w in out)
        for i, (lam, w) in enumerate(out):
            k = i % box.modes
            assert w[k] == pytest.approx(top[k]) and sum(w) == pytest.approx(1.0), (preset, lam, w)
        assert sorted({lam for lam, _ in out}) == pytest.approx([box.lam[0] * (box.lam[1] / box.lam[0]) ** f for f in VERTEX_LAMS])


def test_refining_at_a_setting_fixes_a_threshold_the_networks_miss():
    """At a held-out setting where the shipped pendulum-2mode pair's threshold is off with its
    threshold calibration shift taken off (``calibration_shift_off``; lambda 0.517,
    weights (0.707, 0.293): 1.6% above offset + threshold fitted there, benchmarks/conditioned.py),
    refining it there (``refined_at``: rounds of threshold probes and least-squares steps at that
    setting, kept only if better on other episodes) is better on fresh episodes by a margin (its
    determinism: ``test_refining_in_chunks_gives_the_numbers_of_one_rollout``). Fails if the refined threshold or offsets are not used (mutation:
    ``tau_shift=0``, ``table=None`` in refined_at)."""
    from calm_viz.refine import refined_at
    cond = calibration_shift_off(_shipped("pendulum-2mode")[1])  # its threshold calibration fixes this one
    lam, w = 0.517, (0.707, 0.293)
    plain, tuned = cond.at(lam, w), refined_at(cond, lam, w)
    assert tuned.meta["refined"]["kept"] == "refined", tuned.meta["refined"]
    s = plain.scenario
    fresh = draw(s, 200, 500, 0)
    J = [measure(s, p.scheduler, p.estimator, draws=fresh)[0].summary(lam)["cost_mean"] for p in (plain, tuned)]
    assert J[1] < 0.995 * J[0], J


@pytest.mark.long  # about 9 s: a whole refinement; CI runs it after the default suite
def test_refining_reaches_the_closed_form_where_the_heads_start_in_the_wrong_basin():
    """pendulum-3mode at lambda 113, weights (0.555, 0.167, 0.277) (a held-out setting): the plain
    binding is 6% above offset + threshold fitted there. Refining reaches it: within 0.4% on 200 fresh
    episodes (0.998). Fails with one round (``rounds=1``: 3% above) or without the cold candidates (each
    expert's starting offset at every age, the networks off, as the closed form starts: 0.6% above)."""
    from calm_viz.baselines import offset_threshold
    from calm_viz.refine import refined_at
    _, cond = _shipped("pendulum-3mode")
    lam, w = 113.0, (0.5553, 0.1673, 0.2774)
    w = tuple(v / sum(w) for v in w)
    tuned = refined_at(cond, lam, w)
    s = tuned.scenario
    fresh = draw(s, 200, 500, 0)
    J = lambda p: measure(s, p.scheduler, p.estimator, draws=fresh)[0].summary(lam)["cost_mean"]  # noqa: E731
    ref, plain = J(offset_threshold(s)), J(cond.at(lam, w))
    assert plain > 1.03 * ref, (plain, ref)  # the setting is still one the heads miss
    assert J(tuned) < 1.004 * ref, (J(tuned), ref, tuned.meta["refined"])


@pytest.mark.long  # about 7 s: a whole refinement; CI runs it after the default suite
def test_refining_moves_only_the_threshold_where_the_networks_shaped_the_answer():
    """pendulum-2mode at lambda 45, weights (0.9, 0.1), the setting of a shipped dedicated pair that
    CALM trained there and that was distilled into the conditioned pair, with the threshold head moved
    up by 0.4 in log tau: the plain binding is 1% above that pair, and a least-squares step on its
    offsets makes it worse (it undoes what the networks learned through whole rollouts). The threshold
    candidate (the plain binding with only its threshold moved) brings it within 0.6% of the dedicated
    pair on 200 fresh episodes. Fails without that candidate (mutation: ``fit_table=True`` for it, or
    left out of ``alive``)."""
    from calm_viz.refine import refined_at
    cond = _shipped("pendulum-2mode")[1]
    with torch.no_grad():  # the shipped heads are within 0.6% here since the head refit: move them off
        cond.quad_head.linears[-1].bias[0::2] += 0.4
        # and pick mode 1 mean, the expert the networks learned the dedicated pair's answer for (the
        # gate fitted to the plain bindings picks the mixture mean: a tie here, 0.02% apart)
        cond.gate.linears[-1].bias[cond.experts.index("mode 1 mean")] -= 1.0
    lam, w = 45.0, (0.9, 0.1)
    assert cond.at(lam, w).meta["expert"] == "mode 1 mean"
    tuned = refined_at(cond, lam, w)
    s = tuned.scenario
    fresh = draw(s, 200, 500, 0)
    J = lambda p: measure(s, p.scheduler, p.estimator, draws=fresh)[0].summary(lam)["cost_mean"]  # noqa: E731
    dedicated = pretrained.load_entry(next(e for e in pretrained.load_index() if e["name"] == "pendulum-2mode-w0.9"))
    ref, plain = J(dedicated), J(cond.at(lam, w))
    assert plain > 1.007 * ref, (plain, ref)  # the binding the heads give is still 1% off here
    assert tuned.meta["refined"].get("start") == "threshold", tuned.meta["refined"]
    assert J(tuned) < 1.006 * ref, (J(tuned), ref, tuned.meta["refined"])


@pytest.mark.long  # about 11 s: a whole refinement on tracking; CI runs it after the default suite
def test_refining_polishes_the_offsets_where_few_transmissions_leave_them_noisy():
    """tracking-4mode at lambda 624, weights (0.122, 0.160, 0.011, 0.706) (a setting of the first held-out
    set): few transmissions, so the search's 32 episodes per threshold leave the per-age offsets noisy,
    and every candidate there stayed above offset + threshold fitted at the setting (1.0124 with the
    best, 1000 episodes). The polish (three least-squares steps on 512 episodes at each answer's own
    threshold) brings the refined pair below it on 200 fresh episodes. Fails without the polish
    (mutation: ``polish_rounds=0``, or the polished table not the one bound)."""
    from calm_viz.refine import refined_at
    _, cond = _shipped("tracking-4mode")
    lam, w = 624.1164508986443, (0.1223619848704103, 0.16038672572439264, 0.011298597843533913, 0.7059526915616632)
    tuned = refined_at(cond, lam, w)
    assert tuned.meta["refined"]["polish_rounds"] == 3 and tuned.meta["refined"]["kept"] == "refined"
    s = tuned.scenario
    fresh = draw(s, 200, 500, 0)
    J = lambda p: measure(s, p.scheduler, p.estimator, draws=fresh)[0].summary(lam)["cost_mean"]  # noqa: E731
    assert J(tuned) < J(offset_threshold(s)), tuned.meta["refined"]


@pytest.mark.long  # about 12 s: a whole refinement and offset + threshold's fit; CI runs it after the default suite
def test_refining_stops_the_offsets_early_and_restarts_a_cold_answer_where_the_fixed_point_drifts():
    """pendulum-3mode at lambda 188, weights (0.732, 0.016, 0.252) (the eighteenth held-out set's one miss of
    the dashboard's end): the least-squares steps drift away from where J is least. The search's 32-episode
    steps took the cold mode-1 answer 2.3% above offset + threshold fitted there, and the polish's steps
    from there never came back (1.8-2.9%); one step from the cold start on 512 episodes lands at 0.5%,
    and further steps drift up again (0.6% after 4, 1.0% after 4 on other episodes). The polish runs each
    cold answer from its start again (POLISH_RESTARTS) and the selection sees every table it passes through
    (POLISH_PATH): within 1% of offset + threshold on 200 fresh episodes (1000 episodes: 1.0052), after one
    step. Fails without the restarts (1.0165 on 1000 episodes; mutation: POLISH_RESTARTS = False) or
    without the path (the restart's last step kept, 1.0066; mutation: POLISH_PATH = False)."""
    from calm_viz import refine
    _, cond = _shipped("pendulum-3mode")
    lam, w = 188.19287127758756, (0.7318554683117229, 0.015759018972715286, 0.2523855127155619)
    tuned = refine.refined_at(cond, lam, w)
    r = tuned.meta["refined"]
    assert (r["kept"], r["start"], r.get("polish_steps")) == ("refined", "cold restart", 1), r
    s = tuned.scenario
    fresh = draw(s, 200, 500, 0)
    J = lambda p: measure(s, p.scheduler, p.estimator, draws=fresh)[0].summary(lam)["cost_mean"]  # noqa: E731
    assert J(tuned) < 1.01 * J(offset_threshold(s)), r


def test_the_polish_path_offers_every_table_the_steps_pass_through():
    """refine._polish_path on two cold candidates of pendulum-2mode (lambda 20, weights (0.6, 0.4)), one a
    restart: the selection gets the first as it came and both after each of 2 steps (5 candidates), each a
    copy with its own step count and threshold, later steps' tables moved from earlier ones; a candidate
    that keeps its offsets (the threshold one) is offered once. Fails if the path keeps only the last
    step or offers a restart's start."""
    from calm_viz import refine
    _, cond = _shipped("pendulum-2mode")
    w, _, s, lam_t, w_t = refine._setting(cond, 20.0, (0.6, 0.4), None)
    moved, others = refine._candidates(cond, lam_t, w_t, 1)
    cold = next(c for c in others if c.start == "cold" and cond.refitted[c.expert] > 0.5)
    again = refine._Candidate(cold.expert, "cold restart", cold.tables.clone(), nets=False)
    out, at = refine._polish_path(cond, s, lam_t, w_t, [moved, cold, again], [0.1, -0.2, -0.2], 16, 2, 7, lambda: False)
    assert [(c.start, c.steps) for c in out] == [("threshold", 0), ("cold", 0), ("cold", 1), ("cold restart", 1),
                                                 ("cold", 2), ("cold restart", 2)]
    assert at == [0.1, -0.2, -0.2, -0.2, -0.2, -0.2]
    assert not torch.equal(out[1].tables, out[2].tables) and not torch.equal(out[2].tables, out[4].tables)
    assert torch.equal(out[4].tables, cold.tables)  # the last copy is where the candidate itself ended
    assert torch.equal(out[2].tables, out[3].tables)  # the same start and episodes: the same step


def test_the_quick_refinement_mends_a_gate_that_picks_the_wrong_expert():
    """pendulum-2mode at lambda 29.8, weights (0.536, 0.464) (the fourteenth held-out set's worst plain
    binding): the gate picks the mixture mean, 8.7% above offset + threshold fitted there (1000 episodes),
    where mode 1's mean polished from its start is as good as it. The quick refinement (under a second:
    every expert warm and cold, one least-squares step each) comes within 1% of offset + threshold on
    200 fresh episodes, and is the same again in a second run. Fails with the gate's expert alone
    (mutation: ``others`` cut to ``moved.expert``: 1.02-1.04) or without the cold candidates."""
    from calm_viz.baselines import offset_threshold
    from calm_viz.refine import quick_refined_at
    _, cond = _shipped("pendulum-2mode")
    lam, w = 29.805306162913666, (0.5362991286986181, 0.46370087130138193)
    plain, tuned = cond.at(lam, w), quick_refined_at(cond, lam, w)
    record = tuned.meta["refined"]
    assert (record["mode"], record["kept"], plain.meta["expert"]) == ("quick", "refined", "mixture mean"), record
    s = tuned.scenario
    fresh = draw(s, 200, 500, 0)
    J = lambda p: measure(s, p.scheduler, p.estimator, draws=fresh)[0].summary(lam)["cost_mean"]  # noqa: E731
    ref = J(offset_threshold(s))
    assert J(plain) > 1.05 * ref and J(tuned) < 1.01 * ref, (J(plain), J(tuned), ref, record)
    again = quick_refined_at(cond, lam, w)
    assert again.meta["refined"] == record and torch.equal(again.estimator.age_offset, tuned.estimator.age_offset)


def test_the_quick_refinement_moves_the_threshold_where_only_the_threshold_is_off():
    """boeing747-2mode at lambda 439, weights (0.843, 0.157) (the fourteenth held-out set): the plain
    binding (the linear estimator) is 3.5% above offset + threshold, and every expert's offsets polished
    there stay above it; the threshold moved by about -0.17 in log tau brings it to 0.999 (1000
    episodes). The quick refinement's threshold candidate (five probes, the parabola's vertex) finds it:
    within 1% on 200 fresh episodes. Fails without the shift (mutation: ``at = [0.0] + ...``)."""
    from calm_viz.baselines import offset_threshold
    from calm_viz.refine import quick_refined_at
    _, cond = _shipped("boeing747-2mode")
    lam, w = 439.00566517639623, (0.8431398948952274, 0.15686010510477252)
    tuned = quick_refined_at(cond, lam, w)
    record = tuned.meta["refined"]
    assert record["start"] == "threshold" and -0.4 < record["tau_shift"] < 0.0, record
    s = tuned.scenario
    fresh = draw(s, 200, 500, 0)
    J = lambda p: measure(s, p.scheduler, p.estimator, draws=fresh)[0].summary(lam)["cost_mean"]  # noqa: E731
    ref = J(offset_threshold(s))
    assert J(cond.at(lam, w)) > 1.02 * ref and J(tuned) < 1.01 * ref, (J(tuned), ref, record)


def test_the_quick_refinement_moves_its_winners_threshold_at_a_corner_of_the_weights():
    """pendulum-3mode at lambda 227.9 with mode 3 alone (a corner of the weights, where the heads are
    worst): the quick selection's winner is the linear estimator, cold (threshold + linear, the right
    offset with one mode), at the heads' threshold, 2.4% above offset + threshold (1000 episodes); its
    threshold probed (QUICK_WINNER_PROBES) moves by about -0.29 in log tau, to 1.0002. On 200 fresh
    episodes: within 0.5% of offset + threshold, and better than without the probes by more than 1%.
    Fails without the probes (mutation: ``QUICK_WINNER_PROBES = False``) or without keeping the moved
    threshold (mutation: ``_winner_threshold`` returning 0.0)."""
    from unittest import mock

    from calm_viz import refine
    from calm_viz.baselines import offset_threshold
    _, cond = _shipped("pendulum-3mode")
    lam, w = 227.92305785045323, (0.0, 0.0, 1.0)
    tuned = refine.quick_refined_at(cond, lam, w)
    with mock.patch.object(refine, "QUICK_WINNER_PROBES", False):
        before = refine.quick_refined_at(cond, lam, w)
    record = tuned.meta["refined"]
    assert record["start"] == "cold" and -0.4 < record["tau_shift"] < -0.1, record
    assert before.meta["refined"]["tau_shift"] == 0.0
    s = tuned.scenario
    fresh = draw(s, 200, 500, 0)
    J = lambda p: measure(s, p.scheduler, p.estimator, draws=fresh)[0].summary(lam)["cost_mean"]  # noqa: E731
    ref = J(offset_threshold(s))
    assert J(tuned) < 1.005 * ref and J(tuned) < 0.99 * J(before), (J(tuned), J(before), ref, record)


def test_the_fast_polish_mends_the_table_heads_offsets_and_keeps_them_only_where_they_win():
    """``fast_polished_at`` (the dashboard's second paint): at tracking lambda 4.27, weights (0.113, 0.057,
    0.106, 0.723), where the plain binding is 2% above offset + threshold (1000 episodes), two
    least-squares steps on short episodes mend it (more than 1% better on 300 fresh episodes), the same
    for the same seed; at pendulum-3mode lambda 39.5, weights (0.736, 0.088, 0.177), where the steps
    land 1.6% worse, the comparison keeps the plain binding; where the gate's expert keeps its offsets (the
    linear estimator at a corner) and FAST_RUNNER_UP is off, it is the plain binding at once; None once
    ``stale()`` says so. Fails without the steps (mutation: ``steps=0`` in its use of ``_fast_table``) or
    without the comparison (mutation: always keep the polished offsets)."""
    from unittest import mock

    from calm_viz import refine
    from calm_viz.refine import FAST_SEED, fast_polished_at
    _, cond = _shipped("tracking-4mode")
    lam, w = 4.27, (0.113, 0.057, 0.106, 0.723)
    plain, fast = cond.at(lam, w), fast_polished_at(cond, lam, w)
    s = plain.scenario
    fresh = draw(s, 300, 500, 0)
    J = lambda p: measure(s, p.scheduler, p.estimator, draws=fresh)[0].summary(lam)["cost_mean"]  # noqa: E731
    record = fast.meta["refined"]
    assert record["mode"] == "fast" and record["kept"] == "refined" and record["seed"] == FAST_SEED
    assert record["J_refined"] < record["J_plain"] and J(fast) < 0.99 * J(plain), (J(fast), J(plain), record)
    again = fast_polished_at(cond, lam, w)
    table = lambda p: p.estimator.age_table()  # noqa: E731
    assert torch.equal(table(again), table(fast)) and not torch.equal(table(fast), table(plain))
    _, p3 = _shipped("pendulum-3mode")
    lam, w = 39.49, (0.736, 0.088, 0.177)
    kept = fast_polished_at(p3, lam, w)
    assert kept.meta["refined"]["kept"] == "plain" and kept.meta["refined"]["J_refined"] > kept.meta["refined"]["J_plain"]
    assert torch.equal(table(kept), table(p3.at(lam, w)))
    with mock.patch.object(refine, "FAST_RUNNER_UP", False):
        corner = fast_polished_at(cond, 13.74, (1.0, 0.0, 0.0, 0.0))
    assert corner.meta["expert"].startswith("linear") and corner.meta["refined"]["kept"] == "plain"
    assert corner.meta["refined"]["J_plain"] is None
    assert fast_polished_at(cond, 4.27, (0.113, 0.057, 0.106, 0.723), stale=lambda: True) is None


def test_where_the_gate_is_wrong_the_fast_polish_takes_its_runner_up():
    """boeing lambda 302.9, weights (0.651, 0.349) (the seventeenth held-out set's one miss of the fast
    polish as first built: 1.0157 x offset + threshold, 1000 episodes): the gate picks the linear
    estimator, whose offsets stay fixed, where its runner-up, the mixture mean, bound as it is, gives
    0.983. FAST_RUNNER_UP compares the runner-up too and keeps it: more than 2% better than the plain
    binding on 300 fresh episodes, and the quick refinement, which has the same candidates, no worse
    on its own selection. Fails with ``FAST_RUNNER_UP = False`` (mutation checked)."""
    from calm_viz.refine import fast_polished_at, quick_refined_at
    _, cond = _shipped("boeing747-2mode")
    lam, w = 302.89791419980975, (0.6514244867886887, 0.34857551321131136)
    plain, fast = cond.at(lam, w), fast_polished_at(cond, lam, w)
    record = fast.meta["refined"]
    assert plain.meta["expert"].startswith("linear") and record["kept"] == "refined", record
    assert (record["start"], fast.meta["expert"]) == ("runner-up", "mixture mean"), record
    assert [c["start"] for c in record["candidates"]] == ["plain", "runner-up", "fast"]
    s = plain.scenario
    fresh = draw(s, 300, 500, 0)
    J = lambda p: measure(s, p.scheduler, p.estimator, draws=fresh)[0].summary(lam)["cost_mean"]  # noqa: E731
    assert J(fast) < 0.98 * J(plain), (J(fast), J(plain))
    quick = quick_refined_at(cond, lam, w).meta["refined"]
    runner = next(c for c in quick["candidates"] if c["start"] == "runner-up")
    assert quick["J_refined"] <= runner["J_select"] and runner["expert"] == "mixture mean"


def test_better_of_keeps_the_better_refinement_and_records_both():
    """``better_of`` (a quick refinement's answer against a full one's, which the full refinement's
    selection never saw) keeps the better on common episodes, whichever way round, and marks the
    winner as fully refined (the dashboard then does not refine there again)."""
    from calm_viz.refine import better_of
    _, cond = _shipped("pendulum-2mode")
    lam, w = 29.805306162913666, (0.5362991286986181, 0.46370087130138193)
    good, bad = cond.at(lam, w, expert=cond.experts.index("mode 1 mean")), cond.at(lam, w)
    for p, start in ((good, "warm"), (bad, "threshold")):
        p.meta["refined"] = {"mode": "quick", "kept": "refined", "start": start}
    bad.meta["refined"]["mode"] = "full"
    won = better_of(good, bad, lam, episodes=32)
    assert won is good and won.meta["refined"]["mode"] == "full" and won.meta["refined"]["start"] == "warm"
    assert won.meta["refined"]["compared"]["J_quick"] < won.meta["refined"]["compared"]["J_full"]
    bad.meta["refined"]["mode"], good.meta["refined"]["mode"] = "quick", "full"
    assert better_of(bad, good, lam, episodes=32) is good


def test_settled_at_keeps_the_quick_answer_where_the_full_refinement_kept_a_worse_one(monkeypatch):
    """``settled_at`` (what the dashboard ends on) keeps the quick refinement's answer where the full one
    is worse: here the full refinement is made to keep the plain binding (the gate's expert, 8.7% above
    offset + threshold at pendulum-2mode lambda 29.8, weights (0.536, 0.464)), and the quick answer,
    which the full refinement's selection never sees, is kept. Fails without ``better_of`` there."""
    import calm_viz.refine as refine
    _, cond = _shipped("pendulum-2mode")
    lam, w = 29.805306162913666, (0.5362991286986181, 0.46370087130138193)

    def plain_kept(pair, lam, weights, **kw):
        out = pair.at(lam, weights, name=kw.get("name"))
        out.meta["refined"] = {"mode": "full", "kept": "plain"}
        return out
    monkeypatch.setattr(refine, "refined_at", plain_kept)
    won = refine.settled_at(cond, lam, w)
    assert won.meta["refined"]["mode"] == "full" and won.meta["refined"]["kept"] == "refined", won.meta["refined"]
    assert won.meta["refined"]["compared"]["J_quick"] < 0.97 * won.meta["refined"]["compared"]["J_full"]


def test_calibrating_the_threshold_undoes_a_shift_of_the_whole_head():
    """The shipped pendulum-2mode pair with its threshold head moved up by 0.8 in log tau everywhere:
    calibrating at four of its validation settings finds that shift (the median of the settings' best
    shifts, within 0.2), moves every expert's threshold back by it, and the bound pair is better again
    on fresh episodes at a setting it was not calibrated at. Fails if the shift is not applied
    (mutation: the head's bias left alone)."""
    from calm_viz.refine import calibrate_threshold
    _, cond = _shipped("pendulum-2mode")
    with torch.no_grad():
        cond.quad_head.linears[-1].bias[0::2] += 0.8
    off = cond.at(300.0, (0.6, 0.4))
    vs, before = cond.meta["validation_settings"], cond.meta["threshold_calibration"]["shift"]
    record = calibrate_threshold(cond, vs["lam"][:4], vs["weights"][:4], episodes=48)
    assert abs(record["step"] + 0.8) < 0.2 and len(record["shifts"]) == 4, record
    assert cond.meta["threshold_calibration"] == record and record["shift"] == pytest.approx(before + record["step"])
    back = cond.at(300.0, (0.6, 0.4))  # a = SHARPNESS / tau: tau moved by exp(step)
    assert float((back.scheduler.quad[0] / off.scheduler.quad[0]).detach()) == pytest.approx(math.exp(-record["step"]), rel=1e-5)
    s = back.scenario
    fresh = draw(s, 200, 500, 7)
    J = [measure(s, p.scheduler, p.estimator, draws=fresh)[0].summary(300.0)["cost_mean"] for p in (off, back)]
    assert J[1] < 0.99 * J[0], J


def test_refining_in_chunks_gives_the_numbers_of_one_rollout(monkeypatch):
    """Candidates run four to a rollout (refine.CHUNK, for memory); each candidate's episodes are
    computed alike, so the refined pair is the same as with every candidate in one rollout; and the
    same again in a second run (deterministic in its seed)."""
    import calm_viz.refine as refine
    _, cond = _shipped("pendulum-3mode")
    kw = dict(episodes=8, rounds=2, select_episodes=16, polish_episodes=16, polish_rounds=1)
    chunked = refine.refined_at(cond, 20.0, (0.2, 0.5, 0.3), **kw)
    again = refine.refined_at(cond, 20.0, (0.2, 0.5, 0.3), **kw)
    monkeypatch.setattr(refine, "CHUNK", 1000)
    whole = refine.refined_at(cond, 20.0, (0.2, 0.5, 0.3), **kw)
    for other in (whole, again):
        assert chunked.meta["refined"] == other.meta["refined"]
        assert torch.equal(chunked.estimator.age_offset, other.estimator.age_offset)
        assert torch.equal(chunked.scheduler.quad, other.scheduler.quad)


@pytest.mark.long  # about 9 s: a training stage of the shipped pair; CI runs it after the default suite
def test_the_gate_fit_to_the_plain_bindings_moves_off_an_expert_whose_threshold_head_is_off():
    """The shipped pendulum-2mode pair with the threshold head of the expert its gate picks at lambda 10,
    w (0.6, 0.4) moved far too high everywhere (log tau + 3): its plain binding is much worse there,
    while that expert at its best threshold probe (what the head refit's targets rate) is as good as
    before. Two rounds of the gate's fit measure each expert's plain binding, and the fresh gate picks
    another expert there, better by more than 10% on fresh episodes; it is kept on the validation score.
    Fails if the fresh gate is not fitted (mutation: ``fit_gate`` with ``steps=0``) or the costs are not
    each expert's (mutation: ``plain_costs`` without the expert override)."""
    _, cond = _shipped("pendulum-2mode")
    lam, w = 10.0, (0.6, 0.4)
    chosen = cond.at(lam, w).meta["expert"]
    with torch.no_grad():
        cond.quad_head.linears[-1].bias[2 * cond.experts.index(chosen)] += 3.0  # (S, 2) outputs: log tau, b
    broken = cond.at(lam, w)
    assert broken.meta["expert"] == chosen
    cc = ConditionedConfig(val_settings=4, val_setting_episodes=32, refit_rounds=0, calibrate_episodes=0,
                           gate_rounds=2, gate_settings=48, gate_episodes=4, gate_steps=1500, gate_hidden=64)
    trainer = ConditionedTrainer(cond.scenario, cond.box, cc, get_budget("tiny", val_horizon=500), seed=0, init=cond)
    phases = []
    record = trainer.refit_gate(lambda phase, *_: phases.append(phase))
    assert phases == ["gate"] * 2 and record["kept"] and record["score_after"] < record["score_before"], record
    assert record["settings"] == 96 and record["size"] == [64, 3]
    assert record["pick_regret_after"] < record["pick_regret_before"], record
    fixed = trainer.pair.at(lam, w)
    assert fixed.meta["expert"] != chosen and trainer.pair.gate_hidden == 64
    s = fixed.scenario
    fresh = draw(s, 200, 500, 7)
    J = [measure(s, p.scheduler, p.estimator, draws=fresh)[0].summary(lam)["cost_mean"] for p in (broken, fixed)]
    assert J[1] < 0.9 * J[0], J


@pytest.mark.long  # about 7 s: a training stage of the shipped pair; CI runs it after the default suite
def test_the_head_refit_puts_a_gate_that_picks_the_wrong_expert_right_again():
    """The shipped pendulum-2mode pair with its gate made to pick the linear estimator everywhere
    (threshold + linear: at lambda 10 its J is about twice an offset expert's): three rounds of the head
    refit, with the networks on, move the gate back to an offset expert at a setting it never probed,
    the bound pair is far better there on fresh episodes, and the refit is kept on the validation
    score. Fails if the refit's distillation leaves the gate alone (mutation: ``distill`` without the
    gate's loss)."""
    _, cond = _shipped("pendulum-2mode")
    with torch.no_grad():
        cond.gate.linears[-1].bias[0] -= 1.0  # the linear expert's predicted log cost: lowest everywhere
    wrong = cond.at(10.0, (0.6, 0.4))
    assert wrong.meta["expert"] == cond.experts[0]
    cc = ConditionedConfig(val_settings=4, val_setting_episodes=32, refit_rounds=3, refit_settings=24,
                           refit_episodes=4, refine_steps=150, distill_steps=150, calibrate_episodes=0)
    trainer = ConditionedTrainer(cond.scenario, cond.box, cc, get_budget("tiny", val_horizon=500), seed=0, init=cond)
    phases = []
    record = trainer.refit_heads(lambda phase, *_: phases.append(phase))
    assert phases == ["refit"] * 3 and record["kept"] and record["score_after"] < record["score_before"], record
    right = trainer.pair.at(10.0, (0.6, 0.4))
    assert right.meta["expert"] != cond.experts[0]
    s = right.scenario
    fresh = draw(s, 200, 500, 7)
    J = [measure(s, p.scheduler, p.estimator, draws=fresh)[0].summary(10.0)["cost_mean"] for p in (wrong, right)]
    assert J[1] < 0.7 * J[0], J


def test_the_table_refit_mends_offsets_the_table_head_gives_wrong():
    """The shipped pendulum-2mode pair with its table head's output moved by half the error scale for
    every expert (every refitted expert's offsets off at every age): its plain binding at lambda 10,
    w (0.6, 0.4) is far worse. The table refit's two steps (48 settings polished, 3 least-squares steps
    of 32 episodes each; the head fitted to them in 150 steps) bring it back near the pair as shipped,
    on fresh episodes at that setting, which was not polished; the gate and the threshold head do not
    move (the stage's guard is checked by the run's stage test). Fails if the head is not fitted to the
    polished offsets (mutation: ``fit_tables`` with ``steps=0``) or the polish leaves the offsets
    as they were (mutation: ``polished_tables`` without the least-squares step)."""
    from calm_viz.train_conditioned import fit_tables, own_targets, polished_tables
    _, cond = _shipped("pendulum-2mode")
    lam, w = 10.0, (0.6, 0.4)
    shipped = cond.at(lam, w)
    with torch.no_grad():
        cond.table_head.linears[-1].bias += 0.5 * cond.e_scale.repeat(len(cond.experts))
    broken = cond.at(lam, w)
    gate, quad = copy.deepcopy(cond.gate.state_dict()), copy.deepcopy(cond.quad_head.state_dict())
    gen = make_generator(0)
    lams, ws = cond.box.sample(48, gen)
    targets = own_targets(*polished_tables(cond, cond.scenario, lams.double(), ws.double(), 32, 3, gen),
                          len(cond.experts))
    fit_tables(cond, lams.double(), ws.double(), *targets, 150, gen, batch=48)
    mended = cond.at(lam, w)
    assert mended.meta["expert"] == broken.meta["expert"] == shipped.meta["expert"]
    for got, before in ((cond.gate.state_dict(), gate), (cond.quad_head.state_dict(), quad)):
        assert all(torch.equal(got[k], before[k]) for k in before)
    s = mended.scenario
    fresh = draw(s, 200, 500, 7)
    J = [measure(s, p.scheduler, p.estimator, draws=fresh)[0].summary(lam)["cost_mean"] for p in (shipped, broken, mended)]
    assert J[1] > 1.1 * J[0] and J[2] < 1.02 * J[0], J


@pytest.mark.long  # about 5 s: rollouts of a table repair; CI runs it after the default suite
def test_the_cold_repair_targets_mend_offsets_that_no_least_squares_step_from_the_head_mends():
    """The shipped pendulum-2mode pair with its table head's output moved by three error scales for every
    expert: a least-squares step from those offsets is taken on rollouts whose estimate is far off (it
    transmits at once, so few silent steps to fit on), and three of them leave it bad, while from the
    expert's starting offset (the closed form's start) they land near the fixed point.
    ``cold_repair_tables`` (three settings, three steps of 32 episodes) gives every refitted expert a
    target there and none to the linear expert; at each setting the gate's expert bound with its target
    is back near the shipped pair's plain binding, on fresh episodes. On the shipped head, whose offsets
    are right there, few targets pass the margin, and with a margin of one none does. Fails if the
    head's J is not what the cold polish is compared with (mutation: ``wins`` all True, or all False)
    or only the gate's pick can get a target (mutation: the mask one-hot at the gate's pick)."""
    from calm_viz.train_conditioned import cold_repair_tables
    _, cond = _shipped("pendulum-2mode")
    settings = [(10.0, (0.6, 0.4)), (40.0, (0.3, 0.7)), (150.0, (0.8, 0.2))]
    refitted = [k for k in range(len(cond.experts)) if cond.refitted[k] > 0.5]
    shipped = [cond.at(lam, w) for lam, w in settings]
    lams = torch.tensor([lam for lam, _ in settings], dtype=torch.float64)
    ws = torch.tensor([w for _, w in settings], dtype=torch.float64)
    right, _, _ = cold_repair_tables(cond, cond.scenario, lams, ws, 32, 3, make_generator(0), 0.01)
    none, _, _ = cold_repair_tables(cond, cond.scenario, lams, ws, 32, 1, make_generator(0), 1.0)
    assert int(right.sum()) <= len(refitted) and not none.any(), right
    with torch.no_grad():
        cond.table_head.linears[-1].bias += 3.0 * cond.e_scale.repeat(len(cond.experts))
    broken = [cond.at(lam, w) for lam, w in settings]
    mask, tables, share = cold_repair_tables(cond, cond.scenario, lams, ws, 32, 3, make_generator(0), 0.01)
    assert mask[:, refitted].all() and int(mask.sum()) == len(settings) * len(refitted)
    assert torch.allclose(share[mask].sum(-1), torch.ones(int(mask.sum())))
    for i, ((lam, w), a, b) in enumerate(zip(settings, shipped, broken)):
        k = cond.experts.index(b.meta["expert"])
        mended = cond.at(lam, w, expert=k, table=tables[i, k] + cond.mean_offset(ws[i:i + 1])[0])
        s = a.scenario
        fresh = draw(s, 200, 500, 7)
        J = [measure(s, p.scheduler, p.estimator, draws=fresh)[0].summary(lam)["cost_mean"] for p in (a, b, mended)]
        assert J[1] > 1.3 * J[0] and J[2] < 1.05 * J[0], (lam, b.meta["expert"], J)


def test_a_fresh_gate_follows_the_run_seed_not_the_process():
    """The gate's fit initialises its fresh gate from the run's generator, so a refit of the same pair with
    the same seed gives the same gate whatever torch's global generator holds (mutation: ``fit_gate``
    without ``seeded_from``: this fails)."""
    from calm_viz.train_conditioned import fit_gate
    box = Box.full((1.0, 10.0), 2)
    lam, w = box.sample(20, make_generator(0))
    log_J = torch.randn(20, 4, generator=make_generator(1))
    gates = []
    for noise in (1, 2):
        torch.manual_seed(noise)
        gates.append(fit_gate(box, lam, w, log_J, 8, 1, 5, make_generator(3)))
    assert all(torch.equal(a, b) for a, b in zip(gates[0].parameters(), gates[1].parameters()))


def test_a_table_refit_with_its_own_seed_draws_its_settings_whatever_the_run_drew_before(monkeypatch):
    """``table_seed`` (a further table refit of a finished pair, on fresh settings): the settings polished
    come from a generator of that seed, the same after the run's generator has moved on and different
    for another seed; with ``table_seed`` 0 they follow the run's generator, as before. The record
    names the seed. Fails if the stage draws from the run's generator regardless (mutation checked)."""
    from dataclasses import replace

    import calm_viz.train_conditioned as tc
    polished = tc.polished_tables
    seen = []

    def spy(pair, scenario, lam, weights, *args, **kw):
        seen.append(torch.cat((lam[:, None], weights), dim=-1))
        return polished(pair, scenario, lam, weights, *args, **kw)
    monkeypatch.setattr(tc, "polished_tables", spy)
    s = load_scenario_file(SCALAR)
    records = []
    for seed, moved in ((5, False), (5, True), (6, False), (0, False), (0, True)):
        trainer = ConditionedTrainer(s, Box.full((2.0, 30.0), 2), replace(PLUMBING, table_seed=seed),
                                     get_budget("tiny", **PLUMBING_CFG), seed=0)
        if moved:
            torch.rand(7, generator=trainer.gen)
        records.append(trainer.refit_tables(lambda *a: None))
    assert torch.equal(seen[0], seen[1]) and not torch.equal(seen[0], seen[2])
    assert not torch.equal(seen[3], seen[4]) and not torch.equal(seen[0], seen[3])
    assert [r["seed"] for r in records] == [5, 5, 6, 0, 0] and all(r["settings"] == 3 for r in records)


def test_the_guarded_finishing_stages_show_their_change_before_the_guard_keeps_or_undoes_it():
    """``on_candidate`` (the refit script's ``--save-candidates``) sees the table refit's fitted head and
    the gate's fit's fresh gate before the guard decides; after it the pair holds that change where it
    was kept and its old head or gate where not (mutation: the hook called after the guard fails it)."""
    s = load_scenario_file(SCALAR)
    trainer = ConditionedTrainer(s, Box.full((2.0, 30.0), 2), PLUMBING, get_budget("tiny", **PLUMBING_CFG), seed=0)
    seen = []
    trainer.on_candidate = lambda stage, p: seen.append(
        (stage, copy.deepcopy(p.table_head.state_dict()), copy.deepcopy(p.gate.state_dict())))
    for stage, head in (("tables", lambda p: p.table_head), ("gate", lambda p: p.gate)):
        old = copy.deepcopy(head(trainer.pair).state_dict())
        record = (trainer.refit_tables if stage == "tables" else trainer.refit_gate)(lambda *a: None)
        name, tables, gate = seen[-1]
        shown = tables if stage == "tables" else gate
        assert name == stage and any(not torch.equal(shown[k], old[k]) for k in old)
        now, expected = head(trainer.pair).state_dict(), shown if record["kept"] else old
        assert all(torch.equal(now[k], expected[k]) for k in expected)
    assert [n for n, *_ in seen] == ["tables", "gate"]
