"""Cold twins: a second table per refitted expert, polished from the closed form's start, for the gate to
choose from where the table head's offsets sit in a worse basin (docs/conditioned.md, "Cold twins")."""

import json

import pytest
import torch

from calm_viz import pretrained
from calm_viz.baselines import start_offsets
from calm_viz.checkpoint import CheckpointError, load_conditioned
from calm_viz.conditioned import Batch, Box, ConditionedPair, save_conditioned
from calm_viz.config import get_budget
from calm_viz.metrics import measure
from calm_viz.rollout import draw, make_generator, simulate
from calm_viz.scenarios import get_scenario
from calm_viz.train_conditioned import ConditionedConfig, ConditionedTrainer, cold_tables


def _perturbed_twins(seed=1) -> tuple[ConditionedPair, ConditionedPair]:
    """A pendulum-3mode pair with every parameter random, and the same pair with cold twins whose cold
    head is random too (so binding a twin is checked on all of its parameters)."""
    s = get_scenario("pendulum-3mode")
    torch.manual_seed(seed)
    pair = ConditionedPair(s, Box.full((0.5, 50.0), 3), start_offsets(s)[0], hidden=16, layers=2, head_hidden=16)
    with torch.no_grad():
        for p in pair.parameters():
            p.add_(0.3 * torch.randn_like(p))
    twins = pair.with_twins()
    with torch.no_grad():
        for p in twins.cold_head.parameters():
            p.add_(0.3 * torch.randn_like(p))
    return pair, twins


def test_twins_bind_as_before_until_the_gate_is_fitted_and_a_twin_binds_exactly_as_the_batch():
    """With twins the pair has one choice more per refitted expert; the gate never picks them until it is
    fitted again, so every binding is the pair's as before, and without them the pair is the original.
    A twin bound at a setting is an ordinary pair that decides and predicts as the batched networks do
    with that choice: its expert's threshold and networks, its own table (mutations: the twin's networks
    read its own index, or its threshold another expert's: this fails)."""
    pair, twins = _perturbed_twins()
    S = len(pair.experts)
    assert twins.twins == (1, 2, 3, 4) and twins.choices[S:] == tuple(f"{e}, cold" for e in pair.experts[1:])
    lam, w = pair.box.sample(6, make_generator(3))
    for i in range(6):
        a, b, c = pair.at(float(lam[i]), w[i].tolist()), twins.at(float(lam[i]), w[i].tolist()), \
            twins.without_twins().at(float(lam[i]), w[i].tolist())
        assert a.meta["expert"] == b.meta["expert"] == c.meta["expert"]
        assert torch.equal(a.estimator.age_offset, b.estimator.age_offset) and torch.equal(a.scheduler.quad, c.scheduler.quad)
    with torch.no_grad():  # the gate made to rate one twin best by far everywhere: picked, unless the margin is more
        twins.gate.linears[-1].bias[S + 1] -= 10.0
    assert all(twins.at(float(a), b.tolist()).meta["expert"] == twins.choices[S + 1] for a, b in zip(lam, w))
    twins.twin_margin.fill_(20.0)
    assert [twins.at(float(a), b.tolist()).meta["expert"] for a, b in zip(lam, w)] == \
        [pair.at(float(a), b.tolist()).meta["expert"] for a, b in zip(lam, w)]
    lam_i, w_i = lam[0], w[0]
    for k in range(S, len(twins.choices)):
        bound = twins.at(float(lam_i), w_i.tolist(), expert=k)
        expert = pair.at(float(lam_i), w_i.tolist(), expert=twins.twins[k - S])
        assert bound.meta["expert"] == twins.choices[k] and torch.equal(bound.scheduler.quad, expert.scheduler.quad)
        assert not torch.allclose(bound.estimator.age_offset, expert.estimator.age_offset)  # its own table
        draws = draw(bound.scenario, 8, 60, seed=k)
        batch = Batch(twins, lam_i.expand(8), w_i.expand(8, -1), torch.full((8,), k))
        with torch.no_grad():
            ref = simulate(bound.scenario, bound.scheduler, bound.estimator, draws)
            got = simulate(bound.scenario, batch.scheduler, batch.estimator, draws)
        assert torch.allclose(ref.prob, got.prob, atol=1e-5) and torch.equal(ref.delta, got.delta)
        assert torch.allclose(ref.xhat, got.xhat, atol=1e-4, rtol=1e-4)


def test_a_pair_with_twins_round_trips_and_a_checkpoint_naming_bad_twins_is_refused(tmp_path):
    """The twins are saved with the pair (``networks.twins``, ``networks.twin_margin``) and bound the same
    after loading; a record naming the linear expert, or an expert that does not exist, as a twin, or a
    margin that is not a number in 0..1, is a CheckpointError."""
    _, twins = _perturbed_twins()
    twins.twin_margin.fill_(0.25)
    path = save_conditioned(twins, tmp_path / "t.safetensors")
    loaded = load_conditioned(path)
    assert loaded.choices == twins.choices and float(loaded.twin_margin) == 0.25
    k = len(twins.choices) - 1
    a, b = twins.at(7.0, [0.5, 0.3, 0.2], expert=k), loaded.at(7.0, [0.5, 0.3, 0.2], expert=k)
    e, aoi = torch.randn(40, 2) * 3, torch.randint(0, 30, (40,))
    with torch.no_grad():
        assert torch.equal(a.estimator(e, aoi), b.estimator(e, aoi))
    from safetensors import safe_open

    from calm_viz.checkpoint_file import write_checkpoint
    with safe_open(str(path), "pt") as f:
        doc, tensors = json.loads(f.metadata()["calm_viz"]), {n: f.get_tensor(n) for n in f.keys()}
    doc.pop("checksum")
    for field, bad in (("twins", [0, 1, 2, 3]), ("twins", [1, 2, 3, 9]), ("twins", ["1"]), ("twins", 3),
                       ("twin_margin", -0.1), ("twin_margin", "0.1"), ("twin_margin", True)):
        edited = {**doc, "networks": {**doc["networks"], field: bad}}
        write_checkpoint(tensors, edited, tmp_path / "bad.safetensors")  # signed again: only the record is bad
        with pytest.raises(CheckpointError, match="invalid conditioned record.*twin"):
            load_conditioned(tmp_path / "bad.safetensors")


def test_a_warm_start_drops_the_twins_and_binds_as_the_pair_without_them():
    """Training further from a pair with twins starts from the pair without them (the twins, fitted to the
    networks as they were, are built again by the finishing stage when ``twin_settings`` asks for it)."""
    pair, twins = _perturbed_twins()
    trainer = ConditionedTrainer(pair.scenario, pair.box, ConditionedConfig(val_settings=1, val_setting_episodes=4),
                                 get_budget("tiny", horizon=10, val_horizon=40, hidden=16), seed=0, init=twins)
    assert trainer.pair.twins == () and trainer.pair.choices == pair.experts
    a, b = pair.at(3.0, [0.2, 0.3, 0.5]), trainer.pair.at(3.0, [0.2, 0.3, 0.5])
    assert a.meta["expert"] == b.meta["expert"] and torch.equal(a.estimator.age_offset, b.estimator.age_offset)


def _shipped(preset: str):
    entry = next(e for e in pretrained.load_index() if e["name"] == pretrained.conditioned_name(preset))
    return pretrained.load_conditioned_entry(entry)


def test_cold_twins_mend_a_setting_where_the_table_head_sits_in_the_wrong_basin():
    """The shipped pendulum-2mode pair with its table head's output moved by three error scales for every
    expert: a least-squares step from those offsets is taken on rollouts whose estimate is far off, so no
    warm expert comes back, and the plain binding at lambda 10, w (0.6, 0.4) is far worse than shipped.
    The cold twins (48 settings polished from the experts' starting offsets, 3 steps of 32 episodes; the
    cold head fitted in 300 steps) and two rounds of the gate's fit to the plain bindings give a pair
    that picks a twin there, a setting neither stage saw, and is back near the shipped pair on fresh
    episodes; the warm table head and the networks do not move. Fails if the gate is not fitted to the
    twins' plain bindings (mutation: ``plain_costs`` over the experts only). Here the mode means' starts
    are near their fixed points, so the twins would mend it unpolished too: the polish and the cold
    head's fit are checked by the next two tests."""
    cond = _shipped("pendulum-2mode")
    lam, w = 10.0, (0.6, 0.4)
    shipped = cond.at(lam, w)
    with torch.no_grad():
        cond.table_head.linears[-1].bias += 3.0 * cond.e_scale.repeat(len(cond.experts))
    broken = cond.at(lam, w)
    cc = ConditionedConfig(val_settings=4, val_setting_episodes=32, refit_rounds=0, calibrate_episodes=0,
                           table_settings=0, twin_settings=48, twin_episodes=32, twin_steps=3, twin_fit_steps=300,
                           gate_rounds=2, gate_settings=48, gate_episodes=4, gate_steps=1500, gate_hidden=64)
    trainer = ConditionedTrainer(cond.scenario, cond.box, cc, get_budget("tiny", val_horizon=500), seed=0, init=cond)
    table, nets = (trainer.pair.table_head.state_dict(), trainer.pair.est_net.state_dict())
    table, nets = ({k: v.clone() for k, v in d.items()} for d in (table, nets))
    phases = []
    status, message, records = trainer.finish(lambda phase, *_: phases.append(phase))
    assert status == "finished", message
    twins, gate = records["cold_twins"], records["gate_refit"]
    assert "twins" in phases and gate["kept"] and twins["kept"] and twins["settings"] == 48, (twins, gate)
    out = trainer.pair
    assert out.twins == (1, 2, 3) and len(twins["twins"]) == 3
    for got, before in ((out.table_head.state_dict(), table), (out.est_net.state_dict(), nets)):
        assert all(torch.equal(got[k], before[k]) for k in before)
    mended = out.at(lam, w)
    assert mended.meta["expert"].endswith(", cold"), mended.meta["expert"]
    s = mended.scenario
    fresh = draw(s, 200, 500, 7)
    J = [measure(s, p.scheduler, p.estimator, draws=fresh)[0].summary(lam)["cost_mean"] for p in (shipped, broken, mended)]
    assert J[1] > 1.3 * J[0] and J[2] < 1.05 * J[0], J


def test_the_cold_polish_lowers_the_cost_of_the_closed_forms_start():
    """``cold_tables``' steps: at two settings the mixture-mean expert's polished offsets cost far less than
    its starting offset at every age (the closed form before its fit: 0.52 and 0.65 times on these
    episodes; a mode's mean starts near its own fixed point) on common fresh episodes, and each share of
    silent predictions sums to one (mutation: no least-squares step: this fails)."""
    cond = _shipped("pendulum-2mode")
    lam = torch.tensor([10.0, 60.0], dtype=torch.float64)
    w = torch.tensor([[0.6, 0.4], [0.25, 0.75]], dtype=torch.float64)
    ks, tables, share = cold_tables(cond, cond.scenario, lam, w, 64, 3, make_generator(0))
    assert ks == [1, 2, 3] and tables.shape[:2] == (2, 3) and torch.allclose(share.sum(-1), torch.ones(2, 3))
    assert cond.experts[1] == "mixture mean"
    start = (cond.start_offsets(w) - cond.mean_offset(w)[..., None, :])
    for i in range(2):
        s = cond.scenario_at(float(lam[i]), w[i].tolist())
        fresh = draw(s, 200, 500, 11)
        mo = cond.mean_offset(w[i:i + 1])[0]
        J = [measure(s, b.scheduler, b.estimator, draws=fresh)[0].summary(float(lam[i]))["cost_mean"]
             for b in (cond.at(float(lam[i]), w[i].tolist(), expert=1, table=(start[i, 1] + mo).expand_as(tables[i, 0])),
                       cond.at(float(lam[i]), w[i].tolist(), expert=1, table=tables[i, 0] + mo))]
        assert J[1] < 0.9 * J[0], (float(lam[i]), J)


def test_the_cold_head_learns_the_polished_offsets_of_the_stage(monkeypatch):
    """After the twins' stage the cold head gives, at the stage's own settings, offsets far nearer the
    polished ones it was fitted to than the experts' starting offsets are (share-weighted, scaled squared
    error under 0.3 times the start's). Fails if the head is not fitted (mutation: ``twin_fit_steps``
    ignored) or its targets are not polished (mutation: ``cold_tables`` without the least-squares step:
    the targets are then the starts)."""
    from calm_viz import train_conditioned
    seen = {}
    real = train_conditioned.cold_tables

    def spy(pair, scenario, lam, w, *args, **kw):
        seen.update(lam=lam, w=w, out=real(pair, scenario, lam, w, *args, **kw))
        return seen["out"]
    monkeypatch.setattr(train_conditioned, "cold_tables", spy)
    cond = _shipped("pendulum-2mode")
    cc = ConditionedConfig(val_settings=2, val_setting_episodes=8, twin_settings=32, twin_episodes=32, twin_steps=2,
                           twin_fit_steps=600)
    trainer = ConditionedTrainer(cond.scenario, cond.box, cc, get_budget("tiny", val_horizon=500), seed=0, init=cond)
    record = trainer.add_twins(lambda *_: None)
    assert record["settings"] == 32
    pair, (ks, targets, share) = trainer.pair, seen["out"]
    S, lam, w = len(pair.experts), seen["lam"], seen["w"]
    with torch.no_grad():
        ctx, _ = pair.context(lam, w)
        got = pair.tables(ctx, w)[:, S:]                                                   # (B, K, A, n)
        start = (pair.start_offsets(w) - pair.mean_offset(w)[..., None, :])[:, ks, None, :].expand_as(got)

    def err(t):
        return float(((((t - targets) / pair.e_scale) ** 2).mean(-1) * share).sum(-1).mean())
    assert err(got) < 0.3 * err(start), (err(got), err(start))


def test_the_fresh_heads_of_the_finishing_stages_follow_the_run_seed_not_the_process():
    """A fresh gate (the gate's fit) and the cold head's first layers are initialised from the run's
    generator, so a refit of the same pair with the same seed gives the same pair whatever torch's global
    generator holds (mutation: ``fit_gate`` without ``seeded_from``: this fails)."""
    from calm_viz.train_conditioned import fit_gate
    box = Box.full((1.0, 10.0), 2)
    lam, w = box.sample(20, make_generator(0))
    log_J = torch.randn(20, 4, generator=make_generator(1))
    gates = []
    for noise in (1, 2):
        torch.manual_seed(noise)
        gates.append(fit_gate(box, lam, w, log_J, 8, 1, 5, make_generator(3)))
    assert all(torch.equal(a, b) for a, b in zip(gates[0].parameters(), gates[1].parameters()))
