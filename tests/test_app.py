"""The dashboard's backend without a browser: the worker (supersede, stop, warm start, errors),
pretrained matching, the session's tasks, and the viser GUI driven by assigning handle values."""

from __future__ import annotations

import json
import math
import threading
import time
from dataclasses import replace
from types import SimpleNamespace

import numpy as np
import pytest
import torch
from commands import run_printed

from calm_viz import metrics, pretrained
from calm_viz.app.session import Session
from calm_viz.app.settings import THROUGH_LIKELY, Settings
from calm_viz.app.worker import Episode, Evaluate, Jump, Landscape, Load, Select, Task, Train, Worker
from calm_viz.checkpoint import load_pair, new_pair, save_pair
from calm_viz.scenarios import get_scenario
from conditions import wait_for

ROOT = __import__("pathlib").Path(__file__).resolve().parent.parent
FAST = dict(quick_episodes=8, full_episodes=16, full_delay=0.0)
"""Small evaluations: these tests check plumbing, not numbers."""


# ------------------------------------------------------------------------------------------ helpers
class RecordingView:
    """A View that records every report."""

    def __init__(self):
        self.evaluations, self.episodes, self.landscapes = [], [], []
        self.progress, self.statuses, self.messages, self.reverted = [], [], [], []

    def show_evaluation(self, ev):
        self.evaluations.append(ev)

    def show_episode(self, ep):
        self.episodes.append(ep)

    def show_landscape(self, ev):
        self.landscapes.append(ev)

    def show_progress(self, progress, history):
        self.progress.append((progress, history))

    def show_status(self, status):
        self.statuses.append(status)

    def show_message(self, text, level="info"):
        self.messages.append((level, text))

    def show_runs(self, runs):
        self.runs = list(runs)

    def revert_settings(self, settings):
        self.reverted.append(settings)

    def texts(self, level=None):
        return [t for lv, t in self.messages if level is None or lv == level]


def entry_for(name: str, path, scenario=None, kind="calm") -> dict:
    s = scenario or get_scenario(name)
    return {"name": name, "scenario": name, "kind": kind, "lam": s.lam, "weights": s.noise.weights.tolist(),
            "system": s.system_name, "checkpoint": str(path), "scenario_record": s.to_dict()}


class FakeIndex:
    """A pretrained backend over checkpoints written in a temporary directory."""

    def __init__(self, entries):
        self.entries = list(entries)
        self.loads = 0

    def load_index(self):
        return list(self.entries)

    def load_entry(self, entry):
        from calm_viz.checkpoint import load_pair
        self.loads += 1
        pair = load_pair(entry["checkpoint"])
        pair.meta["pretrained_name"] = entry["name"]
        return pair

    def load_conditioned_entry(self, entry):
        from calm_viz.checkpoint import load_conditioned
        self.loads += 1
        return load_conditioned(entry["checkpoint"])


@pytest.fixture
def vdp_index(tmp_path):
    """vdp-2mode and its flipped twin (untrained pairs), and vdp-2mode at another lambda."""
    entries = []
    for name, lam in (("vdp-2mode", None), ("vdp-2mode-flipped", None), ("vdp-2mode", 2.0)):
        s = get_scenario(name, lam=lam)
        label = name if lam is None else f"{name}-lam{lam:g}"
        path = save_pair(new_pair(s, hidden=16, layers=1), tmp_path / f"{label}.safetensors")
        e = entry_for(label, path, s)
        e["scenario"] = name
        entries.append(e)
    return FakeIndex(entries)


def conditioned_entries(tmp_path, name="pendulum-3mode", at_dedicated=200.0, dedicated_J=100.0):
    """A dedicated pair at the preset's setting (recorded J ``dedicated_J``) and an (untrained) conditioned
    pair for lambda 0.5..450 and any weights, whose J at the dedicated setting is ``at_dedicated``."""
    from calm_viz.baselines import start_offsets
    from calm_viz.conditioned import Box, ConditionedPair, save_conditioned
    s = get_scenario(name)
    dedicated = entry_for(name, save_pair(new_pair(s, hidden=16, layers=1), tmp_path / f"{name}.safetensors"), s)
    dedicated["metrics"] = {"cost_mean": dedicated_J}
    box = Box.full((0.5, 450.0), s.noise.n_modes)
    cond = ConditionedPair(s, box, start_offsets(s)[0], hidden=16, layers=1, head_hidden=16)
    path = save_conditioned(cond, tmp_path / f"{name}-conditioned.safetensors")
    entry = entry_for(f"{name}-conditioned", path, s, kind="conditioned")
    entry.update(box=box.to_dict(), metrics={"at_dedicated": {name: at_dedicated}})
    return [dedicated, entry]


def run(session: Session, request, worker=None):
    """Run one request synchronously on the calling thread."""
    w = worker or SimpleNamespace(has_pending=lambda: False)
    session.handle(Task(w, request))


# ------------------------------------------------------------------------------------------- worker
def test_worker_latest_request_wins_and_interrupts_the_running_one():
    started, release = threading.Event(), threading.Event()
    seen, cancels = [], []

    def handler(task):
        seen.append(task.request.settings.lam)
        if task.request.settings.lam == 1:
            started.set()
            release.wait(60)
            cancels.append(task.cancel.is_set())

    w = Worker(handler)
    try:
        w.post(Evaluate(Settings("pendulum-2mode", lam=1)))
        assert started.wait(60)
        for lam in (2, 3, 4):  # stale ones are replaced while the first still runs
            w.post(Evaluate(Settings("pendulum-2mode", lam=lam)))
        assert w.has_pending()
        release.set()
        assert w.wait_idle(60)
        assert seen == [1, 4] and cancels == [True]
        assert list(w.handled) == ["evaluate", "evaluate"]
    finally:
        w.close()


def test_worker_light_requests_neither_interrupt_nor_replace_heavy_ones():
    started, release = threading.Event(), threading.Event()
    seen = []

    def handler(task):
        seen.append((task.request.kind, task.request.settings.seed, task.cancel.is_set()))
        if task.request.kind == "train":
            started.set()
            release.wait(60)
            seen.append(("cancelled?", task.cancel.is_set()))

    w = Worker(handler)
    try:
        w.post(Train(Settings("pendulum-2mode", seed=1)))
        assert started.wait(60)
        w.post(Episode(Settings("pendulum-2mode", seed=2)))
        assert not w.has_pending()  # a light request does not count as superseding
        w.post(Evaluate(Settings("pendulum-2mode", seed=3)))
        w.post(Landscape(Settings("pendulum-2mode", seed=4)))  # merged into the pending evaluate
        release.set()
        assert w.wait_idle(60)
        assert seen == [("train", 1, False), ("cancelled?", True), ("evaluate", 4, False)]
    finally:
        w.close()


def test_worker_stop_ends_the_running_task_and_drops_a_pending_train():
    seen = []

    def handler(task):  # runs until cancelled (a minute at most: then the test fails)
        seen.append(task.request.kind)
        seen.append("cancelled" if task.cancel.wait(60) else "ran out")

    w = Worker(handler)
    try:
        assert not w.stop()  # nothing runs
        w.post(Train(Settings("pendulum-2mode")))
        wait_for(lambda: w.running is not None, what="the task to start")
        w._pending = Train(Settings("pendulum-2mode"))  # a second Train pressed meanwhile
        assert w.stop()
        assert w.wait_idle(60)
        assert seen == ["train", "cancelled"]
    finally:
        w.close()


def test_worker_survives_a_failing_request():
    errors = []

    def handler(task):
        if task.request.kind == "evaluate":
            raise RuntimeError("boom")

    w = Worker(handler, on_error=lambda req, exc: errors.append((req.kind, str(exc))))
    try:
        w.post(Evaluate(Settings("pendulum-2mode")))
        assert w.wait_idle(60)
        w.post(Episode(Settings("pendulum-2mode")))
        assert w.wait_idle(60)
        assert errors == [("evaluate", "boom")] and list(w.handled) == ["evaluate", "episode"]
    finally:
        w.close()
    w.post(Evaluate(Settings("pendulum-2mode")))  # ignored after close
    assert list(w.handled) == ["evaluate", "episode"]


# ---------------------------------------------------------------------------------------- session
def test_session_without_pairs_opens_on_offset_threshold_and_says_so():
    """No pair at all (a scenario file of your own): the closed form offset + threshold, fitted at the
    settings, stands in for the pair (its row is metrics.evaluate's numbers) and the status says so."""
    from calm_viz.baselines import offset_threshold
    from calm_viz.app.views import format_status
    view = RecordingView()
    session = Session(view, pretrained=FakeIndex([]), **FAST)
    run(session, Evaluate(Settings.preset("pendulum-2mode")))
    quick, full = view.evaluations
    assert (quick.stage, full.stage) == ("quick", "full")
    assert quick.status.source == "none" and not quick.status.trained_for_settings
    assert quick.status.episodes == 8 and full.status.episodes == 16
    assert [c["name"] for c in quick.curves] == ["threshold + linear", "periodic + linear"]
    assert "threshold + CALM estimator" not in [c["name"] for c in full.curves]  # no CALM estimator here
    names = [p["name"] for p in quick.points]
    assert names[0] == "offset + threshold (closed form)" and "always + linear" in names and "never + linear" in names
    assert any(n.startswith("best threshold + linear") for n in names)
    fitted = offset_threshold(get_scenario("pendulum-2mode"))
    ref = metrics.evaluate(get_scenario("pendulum-2mode"), fitted.scheduler, fitted.estimator, episodes=16, seed=0)
    assert full.table[0]["J_500"] == pytest.approx(ref["cost_mean"], rel=1e-6)
    assert "offset + threshold" in format_status(full.status) and "closed form" in format_status(full.status)
    assert quick.episode["x"].shape == (500, 2) and quick.landscape["prob"].shape == (81, 81)
    assert math.isfinite(full.status.J) and session.timings[0]["stage"] == "quick"


def test_the_table_and_the_status_equal_metrics_evaluate_at_any_lambda(vdp_index):
    """The pair's row is calm-viz evaluate's numbers (same episodes and seed); a lambda move re-prices
    the cached rollouts without simulating, and the baselines' paired differences are J - J(pair)."""
    from calm_viz.policies import AlwaysScheduler, LinearEstimator
    view = RecordingView()
    session = Session(view, pretrained=vdp_index, **FAST)
    run(session, Evaluate(Settings.preset("vdp-2mode", seed=3)))
    pair = session.current.pair
    misses = session.evaluator.cache.misses
    for lam in (0.7, 0.75, 0.0, 0.3):  # the nearest pair stays vdp-2mode
        run(session, Evaluate(Settings("vdp-2mode", "vdp", lam, (0.3, 0.7), seed=3)))
        full = view.evaluations[-1]
        s = get_scenario("vdp-2mode", lam=lam)
        ref = metrics.evaluate(s, pair.scheduler, pair.estimator, episodes=16, seed=3)
        row = full.table[0]
        assert row["method"].startswith("CALM (vdp-2mode")
        assert row["J_500"] == pytest.approx(ref["cost_mean"], rel=1e-6)
        assert row["J_500_ci95"] == pytest.approx(ref["cost_ci95"], rel=1e-6)
        assert row["transmissions"] == pytest.approx(ref["transmissions_mean"], rel=1e-6)
        assert full.status.J == pytest.approx(ref["cost_mean"], rel=1e-6)
        always = next(r for r in full.table if r["method"] == "always + linear")
        lin = metrics.evaluate(s, AlwaysScheduler(), LinearEstimator(s.system, s.noise), episodes=16, seed=3)
        assert always["J_500"] == pytest.approx(lin["cost_mean"], rel=1e-5)
        assert always["diff_vs_pair"] == pytest.approx(lin["cost_mean"] - ref["cost_mean"], rel=1e-4)
        assert always["transmissions"] == 500
    assert session.evaluator.cache.misses == misses  # only re-priced


def test_a_weight_step_next_to_the_last_one_is_prefetched(vdp_index):
    from calm_viz.app.settings import rebalance
    view = RecordingView()
    session = Session(view, pretrained=vdp_index, prefetch_step=0.01, **FAST)
    run(session, Evaluate(Settings.preset("vdp-2mode")))
    for w0 in (0.31, 0.29):  # the slider's next value either way, as the GUI rebalances it
        misses = session.evaluator.cache.misses
        session.full_delay = -1.0  # quick stage only
        session._stage(Task(SimpleNamespace(has_pending=lambda: False), Evaluate(None)),
                       Settings("vdp-2mode", "vdp", 0.7, tuple(rebalance([0.3, 0.7], 0, w0))).scenario(), "quick",
                       lambda: False)
        assert session.evaluator.cache.misses == misses, w0
    session.full_delay = 0.0
    run(session, Evaluate(Settings("vdp-2mode", "vdp", 0.7, (0.5, 0.5))))  # a jump: simulated
    assert session.evaluator.cache.misses > misses


def test_the_offset_threshold_baseline_joins_the_full_stage_when_asked(vdp_index, monkeypatch):
    import calm_viz.app.session as session_module
    from calm_viz.policies import LinearEstimator, ThresholdScheduler
    fitted = []

    def fake_hook(scenario):
        fitted.append(scenario.lam)
        return ThresholdScheduler(2.0), LinearEstimator(scenario.system, scenario.noise)
    monkeypatch.setattr(session_module, "offset_threshold_hook", fake_hook)
    view = RecordingView()
    session = Session(view, pretrained=vdp_index, **FAST)
    run(session, Evaluate(Settings.preset("vdp-2mode")))
    assert fitted == [] and "offset + threshold" not in [r["method"] for r in view.evaluations[-1].table]
    run(session, Evaluate(Settings.preset("vdp-2mode", offset=True)))
    quick, full = view.evaluations[-2:]
    assert fitted == [0.7] and "offset + threshold" not in [r["method"] for r in quick.table]  # full stage only
    row = next(r for r in full.table if r["method"] == "offset + threshold")
    s = get_scenario("vdp-2mode")
    ref = metrics.evaluate(s, ThresholdScheduler(2.0), LinearEstimator(s.system, s.noise), episodes=16, seed=0)
    assert row["J_500"] == pytest.approx(ref["cost_mean"], rel=1e-6) and row["diff_vs_pair"] is not None


def test_pretrained_matching_is_exact_and_nearest_is_nearest(vdp_index):
    entries = vdp_index.entries
    find = lambda s: (pretrained.find_pretrained(s, entries=entries) or {}).get("name")  # noqa: E731
    near = lambda s: (pretrained.nearest_pretrained(s, entries=entries) or {}).get("name")  # noqa: E731
    assert find(get_scenario("vdp-2mode")) == "vdp-2mode"
    assert find(get_scenario("vdp-2mode", weights=[0.7, 0.3])) == "vdp-2mode-flipped"
    assert find(get_scenario("vdp-2mode", lam=2.0)) == "vdp-2mode-lam2"
    assert find(get_scenario("vdp-2mode", lam=0.71)) is None
    assert find(get_scenario("vdp-2mode", system="vdp-literal")) is None
    assert pretrained.find_pretrained(get_scenario("vdp-2mode"), kind="ppo-linear", entries=entries) is None
    assert near(get_scenario("vdp-2mode", weights=[0.65, 0.35])) == "vdp-2mode-flipped"
    assert near(get_scenario("vdp-2mode", weights=[0.35, 0.65])) == "vdp-2mode"
    assert near(get_scenario("vdp-2mode", lam=1.8)) == "vdp-2mode-lam2"
    assert near(get_scenario("vdp-2mode", lam=0.8)) == "vdp-2mode"
    assert near(get_scenario("pendulum-2mode")) is None and near(get_scenario("vdp-2mode", system="vdp-literal")) is None
    fam = pretrained.lambda_family(get_scenario("vdp-2mode", lam=5.0), entries=entries)
    assert [e["name"] for e in fam] == ["vdp-2mode", "vdp-2mode-lam2"]  # any lambda, same mixture, sorted
    broken = [{"name": "broken", "kind": "calm", "scenario_record": {"name": "x"}}, "not a dict"]
    assert pretrained.find_pretrained(get_scenario("vdp-2mode"), entries=broken + entries)["name"] == "vdp-2mode"


def test_session_loads_the_exact_match_and_labels_the_nearest(vdp_index):
    view = RecordingView()
    session = Session(view, pretrained=vdp_index, **FAST)
    run(session, Evaluate(Settings.preset("vdp-2mode")))
    st = view.evaluations[-1].status
    assert (st.source, st.name, st.trained_for_settings, st.nearest) == ("pretrained", "vdp-2mode", True, False)
    curves = [c["name"] for c in view.evaluations[-1].curves]
    assert "CALM lambda sweep (pretrained)" in curves and "threshold + CALM estimator" in curves
    run(session, Evaluate(Settings("vdp-2mode", "vdp", 0.7, (0.6, 0.4))))  # off the grid: the nearest, labelled
    st = view.evaluations[-1].status
    assert (st.name, st.trained_for_settings, st.nearest) == ("vdp-2mode-flipped", False, True)
    assert view.evaluations[-1].table[0]["method"] == "CALM (vdp-2mode-flipped, nearest)"
    run(session, Evaluate(Settings("vdp-2mode", "vdp", 0.7, (0.7, 0.3))))  # on the grid: exact
    st = view.evaluations[-1].status
    assert (st.name, st.trained_for_settings, st.nearest) == ("vdp-2mode-flipped", True, False)
    assert vdp_index.loads == 3  # each pair loaded once (vdp-2mode, its lambda-2 sibling, the flipped one)
    run(session, Load(Settings("vdp-2mode", "vdp", 1.5, (0.7, 0.3))))
    assert "no pretrained pair" in view.texts("warning")[-1]


def _decisions(pair, n=2, count=256):
    e = torch.randn(count, n, generator=torch.Generator().manual_seed(5)) * 6
    return pair.scheduler.transmit_prob(e).detach()


def test_inside_its_box_the_conditioned_pair_answers_at_once_unless_the_dedicated_pair_is_better(tmp_path):
    """Inside the box: the conditioned pair bound at the setting (exactly cond.at), labelled with its box,
    no auto-train; at the dedicated pair's own setting the dedicated pair where its recorded J is lower;
    outside the box the nearest pair and auto-train; the conditioned front over the box in the full stage."""
    from calm_viz.app.views import format_status
    from calm_viz.checkpoint import load_conditioned
    index = FakeIndex(conditioned_entries(tmp_path))
    cond = load_conditioned(index.entries[1]["checkpoint"])
    view, fake = RecordingView(), FakeTrain()
    session = Session(view, pretrained=index, train_fn=fake, get_budget=budget, refine=False, **FAST)
    run(session, Evaluate(Settings.preset("pendulum-3mode", auto_train=True)))
    st = view.evaluations[-1].status
    assert (st.source, st.name, st.box, st.trained_for_settings) == ("pretrained", "pendulum-3mode", None, True)
    moved = Settings("pendulum-3mode", "pendulum", 45.0, (0.2, 0.3, 0.5), auto_train=True)
    run(session, Evaluate(moved))
    full = view.evaluations[-1]
    st = full.status
    assert (st.source, st.name, st.nearest) == ("conditioned", "pendulum-3mode-conditioned", False)
    assert st.box == "lambda 0.5..450, any weights" and fake.calls == []  # answered at once: no training
    text = format_status(st)
    assert "conditioned `pendulum-3mode-conditioned`, bound at these settings (box: lambda 0.5..450" in text
    assert full.table[0]["method"] == "CALM conditioned (pendulum-3mode-conditioned)"
    shown = session.current.pair
    assert torch.equal(_decisions(shown), _decisions(cond.at(45.0, [0.2, 0.3, 0.5])))
    assert not torch.equal(_decisions(shown), _decisions(cond.at(45.0, [0.5, 0.3, 0.2])))
    (front,) = [c for c in full.curves if c["name"].startswith("CALM conditioned front")]
    assert len(front["transmissions"]) == 9 and front["labels"][0] == "bound at lambda=0.5"
    here = get_scenario("pendulum-3mode", weights=[0.2, 0.3, 0.5])
    for i, lam in ((0, 0.5), (8, 450.0)):  # each point: the pair bound at its lambda, priced at lambda 45
        bound = cond.at(lam, [0.2, 0.3, 0.5])
        ref = metrics.evaluate(here, bound.scheduler, bound.estimator, episodes=16, seed=0)
        assert front["transmissions"][i] == pytest.approx(ref["transmissions_mean"], rel=1e-3)
        assert front["cost"][i] == pytest.approx(ref["cost_mean"], rel=1e-3)
    run(session, Evaluate(replace(moved, weights=(0.3, 0.3, 0.4))))
    misses = session.evaluator.cache.misses
    run(session, Evaluate(moved))  # back: the same bound pair, its rollouts and its front looked up
    assert session.current.pair is shown and session.evaluator.cache.misses == misses
    run(session, Evaluate(replace(moved, lam=0.2)))  # outside the box: the nearest pair, auto-trained
    assert view.evaluations[-1].status.box is None and len(fake.calls) == 1
    better = FakeIndex(conditioned_entries(tmp_path, at_dedicated=50.0))  # the conditioned pair is better there
    session = Session(RecordingView(), pretrained=better, **FAST)
    run(session, Evaluate(Settings.preset("pendulum-3mode")))
    assert session.current.source == "conditioned" and session.current.pair.meta["kind"] == "conditioned"


TINY_CONDITIONED = dict(anchor_lams=3, anchor_taus=8, distill_steps=20, refine_rounds=1, refine_settings=2,
                        refine_episodes=4, refine_steps=5, val_settings=2, val_setting_episodes=8, head_hidden=8,
                        calibrate_episodes=8, refit_rounds=1, refit_settings=2, refit_episodes=2, gate_rounds=1,
                        gate_settings=2, gate_episodes=2, gate_steps=5, gate_hidden=8, gate_layers=1, table_settings=0)
"""The dashboard's conditioned run shrunk to seconds (the plumbing is tested, not the quality)."""


def test_a_conditioned_run_of_the_session_answers_every_setting_in_its_box(tmp_path, monkeypatch):
    """Train with the ``conditioned`` budget on a scenario file with no pair: a real (tiny) conditioned
    run, kept in the runs, answers every setting of its box (lambda 0.1x..10x, any weights) without
    training; Save writes a conditioned checkpoint that ``checkpoint:PATH`` binds at another setting."""
    import calm_viz.app.training as training
    from calm_viz.checkpoint import load_pair
    from calm_viz.scenarios import load_scenario_file, register_scenario
    monkeypatch.setattr(training, "CONDITIONED_CONFIG", TINY_CONDITIONED)
    monkeypatch.setattr(training, "CONDITIONED_ANCHOR_STEPS", {2: 1})
    monkeypatch.setattr(training, "CONDITIONED_TRAIN", dict(outer_iters=1, ppo_iters=1, est_iters=1, n_envs=16,
                                                           est_batch=16, hidden=8, val_episodes=8))
    user = load_scenario_file(ROOT / "examples/cases/scalar-bimodal.toml")
    register_scenario(user)
    view, fake = RecordingView(), FakeTrain()
    session = Session(view, pretrained=FakeIndex([]), train_fn=fake, get_budget=budget, runs_dir=tmp_path, **FAST)
    one_d = dict(dims=(0, 0), auto_train=True)
    run(session, Evaluate(Settings("scalar-bimodal", lam=10.0, weights=(0.3, 0.7), **one_d)))
    assert view.evaluations[-1].status.source == "none"
    run(session, Train(Settings("scalar-bimodal", lam=10.0, weights=(0.3, 0.7), budget="conditioned", **one_d)))
    (r,) = session.runs.all()
    assert r.conditioned is not None and r.conditioned.box.lam == (1.0, 100.0) and r.status == "finished"
    assert "conditioned on" in r.label and "validation J / offset + threshold" in r.label
    assert view.progress[-1][0].state == "finished" and view.progress[-1][0].done == view.progress[-1][0].total
    for lam, w in ((10.0, (0.3, 0.7)), (3.0, (0.8, 0.2)), (90.0, (0.5, 0.5))):
        run(session, Evaluate(Settings("scalar-bimodal", lam=lam, weights=w, **one_d)))
        st = view.evaluations[-1].status
        assert (st.source, st.name, st.box) == ("trained now", "run #1", "lambda 1..100, any weights"), lam
    assert fake.calls == []  # inside the box nothing is trained
    run(session, Evaluate(Settings("scalar-bimodal", lam=500.0, weights=(0.5, 0.5), **one_d)))
    assert view.evaluations[-1].status.box is None  # outside: the run's pair at its own setting, nearest
    path = session.runs.save(1)
    other = user.with_lam(3.0).with_weights([0.8, 0.2])
    loaded = load_pair(path, other)
    assert torch.equal(_decisions(loaded, n=1), _decisions(r.conditioned.at(3.0, [0.8, 0.2]), n=1))


def test_stop_during_a_conditioned_run_keeps_no_unusable_pair(monkeypatch):
    import calm_viz.app.training as training
    monkeypatch.setattr(training, "CONDITIONED_CONFIG", TINY_CONDITIONED)
    view = RecordingView()
    session = Session(view, pretrained=FakeIndex([]), **FAST)
    worker = Worker(session.handle, on_error=session.on_error)
    try:
        worker.post(Train(Settings.preset("pendulum-2mode", budget="conditioned")))
        while not view.progress:  # the anchors stage reports
            time.sleep(0.01)
        assert worker.stop() and worker.wait_idle(60)
        assert session.runs.all() == [] and "no pair kept" in view.texts("warning")[-1]
        assert view.progress[-1][0].state == "stopped"
    finally:
        worker.close()


def test_stop_ends_a_conditioned_run_within_a_step_wherever_it_is():
    """Stop reaches into every rollout and gradient step of a conditioned run (the dashboard keeps no pair
    from before its first validation, so it need not wait for one): a run busy in a stage with no check
    of its own (here a loop of interruption points, as a distillation's steps are) ends at once, stopped,
    with no pair kept. Fails without the dashboard's ``interruptible`` around the run (30 s, then an error)."""
    from calm_viz.rollout import check_interrupt
    entered = threading.Event()

    def busy(scenario, box, *, seed, callback, stop):
        entered.set()
        deadline = time.monotonic() + 30
        while time.monotonic() < deadline:
            check_interrupt()
            time.sleep(0.001)
        raise AssertionError("the run was not interrupted")

    view = RecordingView()
    session = Session(view, pretrained=FakeIndex([]), conditioned_fn=busy, **FAST)
    worker = Worker(session.handle, on_error=session.on_error)
    try:
        worker.post(Train(Settings.preset("pendulum-2mode", budget="conditioned")))
        assert entered.wait(30)
        assert worker.stop() and worker.wait_idle(60)
        assert session.stop_latency_s < 0.5, session.stop_latency_s
        assert view.progress[-1][0].state == "stopped" and session.runs.all() == [] and not view.texts("error")
    finally:
        worker.close()


def test_a_jump_is_evaluated_fully_without_waiting_for_more_input(vdp_index):
    """A typed lambda, Flip or a new scenario (a Jump) lands on its settings at once: its full stage follows
    the quick one without the wait a slider's Evaluate has (full_delay: no newer input for that long, here
    60 s). Fails if a Jump waits like an Evaluate (mutation: ``task.settle(self.full_delay)`` for every
    request)."""
    view = RecordingView()
    session = Session(view, pretrained=vdp_index, **{**FAST, "full_delay": 60.0})
    worker = Worker(session.handle, on_error=session.on_error)
    try:
        worker.post(Evaluate(Settings.preset("vdp-2mode")))
        deadline = time.monotonic() + 30
        while not view.evaluations and time.monotonic() < deadline:
            time.sleep(0.01)
        time.sleep(0.5)
        assert [e.stage for e in view.evaluations] == ["quick"]  # a slider's input: waiting for more
        worker.post(Jump(Settings("vdp-2mode", "vdp", 2.0, (0.3, 0.7))))
        assert worker.wait_idle(30)
        assert [e.stage for e in view.evaluations] == ["quick", "quick", "full"]
        assert view.evaluations[-1].scenario.lam == 2.0 and worker.handled[-1] == "evaluate"
    finally:
        worker.close()


def test_session_rejects_bad_settings_and_keeps_the_last_good_ones(vdp_index):
    view = RecordingView()
    session = Session(view, pretrained=vdp_index, **FAST)
    good = Settings.preset("vdp-2mode")
    run(session, Evaluate(good))
    pair = session.current.pair
    n_eval = len(view.evaluations)
    for bad, needle in ((Settings("vdp-2mode", "vdp", 0.7, (0.0, 0.0)), "all zero"),
                        (Settings("vdp-2mode", "vdp", float("nan"), (0.3, 0.7)), "lambda must be a finite number"),
                        (Settings("vdp-2mode", "vdp", -1.0, (0.3, 0.7)), "lambda must be a finite number"),
                        (Settings("vdp-2mode", "vdp", 0.7, (float("nan"), 0.7)), "weights[0] must be finite"),
                        (Settings("vdp-2mode", "vdp", 0.7, (0.3, 0.7), seed=-3), "seed must be an integer"),
                        (Settings("vdp-2mode", "vdp", 0.7, (0.3, 0.7), seed=2 ** 64), "seed must be an integer"),
                        (Settings("vdp-2mode", "vdp", 0.7, (0.3, 0.7), dims=(0, 0)), "landscape coordinates")):
        run(session, Evaluate(bad))
        assert needle in view.texts("warning")[-1], bad
        assert "kept vdp, lambda 0.7, weights (0.30, 0.70)" in view.texts("warning")[-1]
        assert view.reverted[-1] == good
    assert len(view.evaluations) == n_eval and session.current.pair is pair and session.settings == good


def test_a_failed_evaluation_reverts_the_controls(vdp_index):
    view = RecordingView()
    session = Session(view, pretrained=vdp_index, **FAST)
    good = Settings.preset("vdp-2mode")
    run(session, Evaluate(good))
    session.on_error(Evaluate(Settings.preset("vdp-2mode", seed=5)), RuntimeError("boom"))
    assert "evaluate failed: RuntimeError: boom" in view.texts("error")[-1] and view.reverted[-1] == good


def test_session_reports_a_corrupt_checkpoint_and_keeps_the_last_good_pair(vdp_index, tmp_path):
    view = RecordingView()
    session = Session(view, pretrained=vdp_index, **FAST)
    run(session, Evaluate(Settings.preset("vdp-2mode")))
    good = session.current.pair
    flipped = next(e for e in vdp_index.entries if e["name"] == "vdp-2mode-flipped")
    with open(flipped["checkpoint"], "r+b") as f:  # corrupt the header
        f.write(b"\xff" * 16)
    run(session, Evaluate(Settings("vdp-2mode", "vdp", 0.7, (0.7, 0.3))))
    assert "could not be loaded" in view.texts("error")[-1] and "kept the current pair" in view.texts("error")[-1]
    assert session.current.pair is good
    st = view.evaluations[-1].status
    assert (st.name, st.trained_for_settings) == ("vdp-2mode", False)


def test_session_next_episode_and_landscape_slices(vdp_index):
    view = RecordingView()
    session = Session(view, pretrained=vdp_index, **FAST)
    base = Settings.preset("vdp-2mode")
    run(session, Evaluate(base))
    run(session, Episode(base))
    run(session, Episode(base))
    assert [e["index"] for e in view.episodes] == [1, 2]
    assert not np.allclose(view.episodes[0]["x"], view.episodes[1]["x"])
    boeing = Settings.preset("boeing747-2mode", dims=(1, 3))
    run(session, Evaluate(boeing))
    land = view.evaluations[-1].landscape
    assert land["dims"] == (1, 3) and land["through"] == -1 and land["fixed"] is None
    run(session, Landscape(Settings.preset("boeing747-2mode", dims=(0, 2), through=1)))
    land, visited = view.landscapes[-1].landscape, view.landscapes[-1].visited
    assert land["dims"] == (0, 2) and land["through"] == 1
    np.testing.assert_allclose(land["fixed"], visited["e"][visited["mode"] == 1].mean(0), rtol=1e-5)
    run(session, Landscape(Settings.preset("boeing747-2mode", dims=(0, 2), through=THROUGH_LIKELY)))
    assert view.landscapes[-1].landscape["through"] == 1  # the likely mode at (0.3, 0.7)
    flipped = Settings("boeing747-2mode", weights=(0.7, 0.3), through=THROUGH_LIKELY)
    assert flipped.slice_mode(flipped.scenario()) == 0 and replace(flipped, through=1).slice_mode(None) == 1


def test_the_landscape_keeps_its_axes_across_a_flip(vdp_index):
    """The axes are symmetric about 0 and kept for the system and modes: a Flip (another pair, other
    errors) redraws the landscape on the same grid, so the inversion shows cell for cell."""
    view = RecordingView()
    session = Session(view, pretrained=vdp_index, **FAST)
    grids, names = [], []
    for w in ((0.3, 0.7), (0.7, 0.3), (0.3, 0.7)):
        run(session, Evaluate(Settings("vdp-2mode", "vdp", 0.7, w)))
        land = view.evaluations[-1].landscape
        grids.append((land["e1"].copy(), land["e2"].copy()))
        names.append(view.evaluations[-1].status.name)
        assert land["e1"][0] == pytest.approx(-land["e1"][-1]) and land["e2"][0] == pytest.approx(-land["e2"][-1])
    assert names == ["vdp-2mode", "vdp-2mode-flipped", "vdp-2mode"]
    for a, b in zip(grids[1:], grids[:-1]):
        np.testing.assert_array_equal(a[0], b[0])
        np.testing.assert_array_equal(a[1], b[1])


class FakeTrain:
    """Stands in for calm_viz.train.train: records its arguments, reports progress, honours stop."""

    def __init__(self, status="finished", run_until_stopped=False, iterations=5, pause=0.02):
        self.calls, self.status, self.until_stopped, self.iterations = [], status, run_until_stopped, iterations
        self.pause = pause

    def __call__(self, scenario, config, *, seed=0, init=None, callback=None, stop=None):
        self.calls.append(SimpleNamespace(scenario=scenario, config=config, seed=seed, init=init))
        pair = init if init is not None else new_pair(scenario, hidden=16, layers=1)
        history, status = [], self.status
        i = 0
        while True:
            i += 1
            if stop is not None and stop.is_set():
                status = "stopped"
                break
            p = {"outer": 1, "phase": "scheduler", "iteration": i, "done_iterations": i,
                 "total_iterations": self.iterations, "fraction": min(1.0, i / self.iterations), "eta_s": 1.0,
                 "J": 100.0 / i, "transmission_rate": 0.3}
            history.append(p)
            callback(p)
            if not self.until_stopped and i >= self.iterations:
                break
            time.sleep(self.pause)
        self.ended_at = time.monotonic()
        from calm_viz.checkpoint import Pair
        out = Pair(pair.scheduler, pair.estimator, scenario, {"source": "trained"})
        return SimpleNamespace(pair=out, history=history, status=status,
                               message="NaN in the estimator loss" if status == "failed" else "")


def budget(name):
    return SimpleNamespace(budget=name)


def test_training_warm_starts_from_the_current_pair(vdp_index):
    view = RecordingView()
    fake = FakeTrain()
    session = Session(view, pretrained=vdp_index, train_fn=fake, get_budget=budget, **FAST)
    run(session, Evaluate(Settings.preset("vdp-2mode")))
    pretrained_pair = session.current.pair
    settings = Settings("vdp-2mode", "vdp", 1.5, (0.3, 0.7), seed=7, budget="tiny")
    run(session, Train(settings))
    (call,) = fake.calls
    assert call.init is pretrained_pair and call.seed == 7 and call.config.budget == "tiny"
    assert call.scenario.lam == 1.5
    assert "warm-started from vdp-2mode" in view.texts("info")[0]
    st = view.evaluations[-1].status
    assert (st.source, st.name, st.trained_for_settings) == ("trained now", "run #1", True)
    assert view.statuses[0].state == "training"
    progress, history = view.progress[-1]
    assert (progress.state, progress.done, progress.total) == ("finished", 5, 5) and len(history) == 5
    # the status after training enables Train at once, before the new pair's evaluation gives its J_500
    # (fails if the session waits for the evaluation: issue 20's Stop -> Train enabled took 0.46 s)
    after = view.statuses[[s.state for s in view.statuses].index("training") + 1]
    assert after.state != "training" and after.J is None and (after.source, after.name) == ("trained now", "run #1")
    # a pair on another system is not a warm start
    run(session, Train(Settings.preset("pendulum-2mode", budget="tiny")))
    assert fake.calls[-1].init is None and any("from scratch" in t for t in view.texts("info"))


def test_every_run_is_kept_listed_and_preferred_over_pretrained_after_a_switch(vdp_index, tmp_path):
    from calm_viz.cli import main
    view = RecordingView()
    session = Session(view, pretrained=vdp_index, train_fn=FakeTrain(), get_budget=budget, runs_dir=tmp_path / "runs",
                      **FAST)
    preset = Settings.preset("vdp-2mode", seed=4, budget="tiny")
    run(session, Train(preset))  # for exactly the pretrained pair's settings
    (r1,) = session.runs.all()
    assert (r1.budget, r1.seed, r1.done, r1.total, r1.status) == ("tiny", 4, 5, 5, "finished")
    assert r1.J == pytest.approx(20.0) and "#1 vdp, lambda 0.7" in view.runs[-1].label
    run(session, Evaluate(Settings.preset("pendulum-2mode")))
    run(session, Evaluate(Settings.preset("vdp-2mode")))  # back: the run, not the pretrained pair
    st = view.evaluations[-1].status
    assert (st.source, st.name, st.trained_for_settings) == ("trained now", "run #1", True)
    run(session, Load(Settings.preset("vdp-2mode")))
    assert session.current.name == "vdp-2mode"
    run(session, Select(Settings.preset("vdp-2mode"), run_id=1))  # re-selectable
    assert session.current.pair is r1.pair
    run(session, Select(Settings.preset("vdp-2mode"), run_id=9))
    assert "no run #9" in view.texts("warning")[-1]
    path = session.runs.save(1)
    assert path.parent == tmp_path / "runs" and load_pair(path).meta["iterations_done"] == 5
    assert main(["evaluate", "--scenario", "vdp-2mode", "--scheduler", f"checkpoint:{path}",
                 "--estimator", f"checkpoint:{path}", "--episodes", "4"]) == 0


def test_auto_train_replaces_the_nearest_pair_only_when_better(vdp_index):
    view = RecordingView()
    better = FakeTrain()  # J 100, 50, ... 20: better than where it started
    session = Session(view, pretrained=vdp_index, train_fn=better, get_budget=budget, **FAST)
    off_grid = Settings("vdp-2mode", "vdp", 0.7, (0.6, 0.4), auto_train=True)
    run(session, Evaluate(off_grid))
    (call,) = better.calls
    assert call.config.budget == "tiny" and call.init is not None  # warm-started from the nearest pair
    assert session.runs.all()[0].auto and session.current.name == "run #1"
    assert "beats the nearest pair" in view.texts("info")[-1]
    assert view.evaluations[-1].status.trained_for_settings

    view2 = RecordingView()
    worse = FakeTrain(iterations=1)  # one report: no better than the start
    session2 = Session(view2, pretrained=vdp_index, train_fn=worse, get_budget=budget, **FAST)
    run(session2, Evaluate(off_grid))
    assert session2.current.name == "vdp-2mode-flipped" and session2.current.nearest
    assert "did not beat the nearest pair" in view2.texts("info")[-1] and len(session2.runs.all()) == 1
    run(session2, Evaluate(replace(off_grid, auto_train=False)))  # the losing run is listed, never chosen
    assert session2.current.name == "vdp-2mode-flipped" and not session2.runs.all()[0].adopted
    run(session2, Evaluate(Settings("vdp-2mode", "vdp", 0.7, (0.7, 0.3), auto_train=True)))  # exact: no training
    assert len(worse.calls) == 1


def test_training_failure_keeps_the_last_good_pair_and_says_why(vdp_index):
    view = RecordingView()
    session = Session(view, pretrained=vdp_index, train_fn=FakeTrain(status="failed"), get_budget=budget, **FAST)
    run(session, Evaluate(Settings.preset("vdp-2mode")))
    run(session, Train(Settings.preset("vdp-2mode")))
    assert "NaN in the estimator loss" in view.texts("error")[-1]
    assert session.current.name == "vdp-2mode" and session.runs.all()[0].status == "failed"
    assert view.progress[-1][0].state == "failed"
    session._get_budget = __import__("calm_viz.train", fromlist=["get_budget"]).get_budget
    run(session, Train(Settings.preset("vdp-2mode", budget="huge")))
    assert "unknown budget 'huge'" in view.texts("warning")[-1]


def test_stop_and_system_switch_end_training_within_a_second_and_keep_the_run(vdp_index):
    from calm_viz.app.views import format_progress
    view = RecordingView()
    fake = FakeTrain(run_until_stopped=True)
    session = Session(view, pretrained=vdp_index, train_fn=fake, get_budget=budget, **FAST)
    worker = Worker(session.handle, on_error=session.on_error)
    try:
        worker.post(Train(Settings.preset("vdp-2mode")))
        wait_for(lambda: view.progress, what="training to report")
        worker.stop()  # the fake trains until stopped: it ends only if the stop reaches it
        assert worker.wait_idle(60)
        assert session.stop_latency_s is not None  # measured from the stop reaching the session
        assert "training stopped" in view.texts("warning")[-1]
        assert view.evaluations[-1].status.trained_for_settings
        progress = view.progress[-1][0]
        assert progress.state == "stopped" and "**stopped** after" in format_progress(progress)
        assert "ETA" not in format_progress(progress)
        n = len(view.progress)
        worker.post(Train(Settings.preset("vdp-2mode")))
        wait_for(lambda: len(view.progress) > n, what="the second run to report")
        worker.post(Evaluate(Settings.preset("pendulum-2mode")))  # a system switch mid-training
        assert worker.wait_idle(30)
        assert any("training settings changed" in t for t in view.texts("warning"))
        assert view.evaluations[-1].scenario.system_name == "pendulum"
        assert [r.status for r in session.runs.all()] == ["stopped", "stopped"]  # nothing lost
    finally:
        worker.close()


def test_training_progress_reaches_the_view_at_a_bounded_rate(vdp_index):
    from calm_viz.app.training import PROGRESS_HZ
    view = RecordingView()
    fake = FakeTrain(iterations=400, pause=0.002)
    session = Session(view, pretrained=vdp_index, train_fn=fake, get_budget=budget, **FAST)
    t0 = time.monotonic()
    run(session, Train(Settings.preset("vdp-2mode")))
    elapsed = time.monotonic() - t0
    assert len(session.history) == 400  # every iteration is kept for the Training plot ...
    assert len(view.progress) <= elapsed * PROGRESS_HZ + 3  # ... but the GUI hears of them a few times a second
    assert view.progress[-1][0].state == "finished" and len(view.progress[-1][1]) == 400


@pytest.mark.slow
def test_real_tiny_training_warm_start_through_the_session():
    view = RecordingView()
    session = Session(view, pretrained=FakeIndex([]), **FAST)
    settings = Settings.preset("pendulum-2mode", budget="tiny")
    run(session, Train(settings))
    first = session.current.pair
    assert first is not None and view.evaluations[-1].status.source == "trained now"
    assert view.progress and view.progress[-1][1][-1]["phase"] == "done"
    run(session, Train(settings))
    assert session.current.pair.meta["warm_start"] is True and len(session.runs.all()) == 2


def test_parsing_typed_numbers_never_changes_them_silently():
    from calm_viz.app.views import parse_lambda, parse_seed
    assert parse_lambda("1e-3") == 0.001 and parse_lambda(" 2.5E2 ") == 250.0 and parse_lambda("1e9") == 1e9
    for bad in ("-1", "nan", "inf", "1e400", "abc", "", "1e13"):
        with pytest.raises(ValueError, match=r"lambda must be a finite number in 0\.\.1e\+12"):
            parse_lambda(bad)
    assert parse_lambda("500", 500.0) == 500.0
    with pytest.raises(ValueError, match=r"^lambda must be a finite number in 0\.\.500, got 500\.5$"):
        parse_lambda("500.5", 500.0)  # the slider's range: refused, not clamped
    assert parse_seed("42") == 42 and parse_seed("1e6") == 1_000_000 and parse_seed(str(2 ** 32 - 1)) == 2 ** 32 - 1
    for bad in ("1.5", "-1", "1e20", str(2 ** 64), "2**64", "x"):
        with pytest.raises(ValueError, match="seed must be an integer"):
            parse_seed(bad)


# ------------------------------------------------------------------------------------ the viser GUI
@pytest.fixture
def dashboard(vdp_index):
    import viser
    from calm_viz.app.server import Dashboard
    server = viser.ViserServer(host="127.0.0.1", port=0, verbose=False)
    dash = Dashboard(server, "vdp-2mode", autoplay=False, auto_train=False,
                     session_kw=dict(pretrained=vdp_index, **FAST))  # the default prefetch step
    assert dash.worker.wait_idle(60)
    yield dash
    dash.close()
    server.stop()


def settle(dash):
    """The requests that assignments from Python posted (their callbacks run synchronously) are done."""
    assert dash.worker.wait_idle(60)


def test_dashboard_opens_on_the_pretrained_pair(dashboard):
    d = dashboard
    assert "pretrained `vdp-2mode`, trained for these settings" in d.gui_status.content
    assert "vdp-2mode" in d.plot_landscape.figure.layout.title.text
    assert "lambda = 0.7," in d.plot_pareto.figure.layout.title.text
    assert d.gui_flip.visible and [h.visible for h in d.gui_weights] == [True, True, False, False]
    assert d.scene.system == "vdp" and d.scene.frames == 500


def test_typed_lambda_flip_and_scenario_post_jumps_and_sliders_evaluates(dashboard, monkeypatch):
    """Which request each control posts: a slider (which may still be moving) an Evaluate, which waits for
    more input before its refinement and full stage; a typed lambda, Flip and the scenario dropdown a Jump,
    which does not (test_a_jump_is_evaluated_fully_without_waiting_for_more_input)."""
    d = dashboard
    posted = []
    monkeypatch.setattr(d.worker, "post", lambda request: posted.append(type(request)))
    d.gui_lambda.value = 1.5
    d.gui_weights[0].value = 0.6
    d.gui_lambda_text.value = "2.5"
    d._control(d._on_flip)
    d.gui_scenario.value = "pendulum-2mode"
    assert posted == [Evaluate, Evaluate, Jump, Jump, Jump], posted


def test_dashboard_lambda_weights_and_flip(dashboard):
    d = dashboard
    d.gui_lambda.value = 1.5
    settle(d)
    assert "lambda = 1.5," in d.plot_pareto.figure.layout.title.text and d.gui_lambda_text.value == "1.5"
    assert "not trained for these settings" in d.gui_status.content
    d.gui_lambda.value = 0.7
    d.gui_weights[0].value = 0.6  # the other weight follows; off the grid: the nearest pair, labelled
    settle(d)
    assert [round(h.value, 6) for h in d.gui_weights[:2]] == [0.6, 0.4]
    assert "**nearest pair**: pretrained `vdp-2mode-flipped`" in d.gui_status.content
    d._control(d._on_flip)
    settle(d)
    assert [round(h.value, 6) for h in d.gui_weights[:2]] == [0.4, 0.6]
    d.gui_weights[0].value = 0.7
    settle(d)
    assert "pretrained `vdp-2mode-flipped`, trained for these settings" in d.gui_status.content
    d._control(d._on_flip)
    settle(d)
    assert "pretrained `vdp-2mode`, trained for these settings" in d.gui_status.content
    assert "| CALM (vdp-2mode) |" in d.gui_table.content and "| always + linear |" in d.gui_table.content


def test_dashboard_weights_reach_the_simplex_corners(dashboard):
    """Weights (1, 0) and (0, 1) are evaluated, and the weight step back from each corner is
    prefetched. Fails with the old prefetch (``w[1] * (1 - w0) / w[1]``: ZeroDivisionError at (1, 0),
    reported as "evaluate failed ... kept the last good settings")."""
    d = dashboard
    for k, corner, back in ((0, [1.0, 0.0], (0.99, 0.01)), (1, [0.0, 1.0], (0.01, 0.99))):
        d.gui_weights[k].value = 1.0
        settle(d)
        assert [h.value for h in d.gui_weights[:2]] == corner
        assert d.session.last_evaluation.scenario.noise.weights.tolist() == corner
        assert not [t for level, t in d.messages if level == "error"], d.messages
        misses = d.session.evaluator.cache.misses
        d.session.full_delay = -1.0  # quick stage only
        d.session._stage(Task(SimpleNamespace(has_pending=lambda: False), Evaluate(None)),
                         Settings("vdp-2mode", "vdp", 0.7, back).scenario(), "quick", lambda: False)
        d.session.full_delay = 0.0
        assert d.session.evaluator.cache.misses == misses, back  # prefetched


def test_dashboard_typed_lambda_and_seed_are_parsed_or_refused(dashboard):
    d = dashboard
    d.gui_lambda_text.value = "1e-3"
    settle(d)
    assert d.gui_lambda.value == 0.001 and d.session.settings.lam == 0.001
    slider = (d.gui_lambda.min, d.gui_lambda.max, d.gui_lambda.step)
    assert slider == (0.0, 10.0, 0.01)  # vdp-2mode: lambda 0.7, the slider 0..10
    n = len(d.session.timings)
    for text in ("2.5E3", "10.0001", "1e9", "1e12"):  # beyond the slider: refused; its range stays the scenario's
        d.gui_lambda_text.value = text
        settle(d)
        assert "lambda must be a finite number in 0..10, got " in d.gui_message.content, text
        assert "kept lambda 0.001" in d.gui_message.content and d.session.settings.lam == 0.001
        assert (d.gui_lambda.min, d.gui_lambda.max, d.gui_lambda.step) == slider and len(d.session.timings) == n
    d.gui_lambda_text.value = "1E1"  # the slider's top, typed
    settle(d)
    assert d.session.settings.lam == 10.0 and d.gui_lambda.value == 10.0
    n = len(d.session.timings)
    d.gui_lambda_text.value = "-1"
    settle(d)
    assert "lambda must be a finite number in 0..10" in d.gui_message.content and "kept lambda 10" in d.gui_message.content
    assert d.gui_lambda.value == 10.0 and len(d.session.timings) == n  # nothing evaluated
    d.gui_seed.value = "1e20"
    settle(d)
    assert "seed must be an integer in 0..4294967295" in d.gui_message.content and "kept seed 0" in d.gui_message.content
    d.gui_lambda.value = 30.0  # other controls still work while the seed box holds text being typed
    settle(d)
    assert d.session.settings.seed == 0 and d.session.settings.lam == 30.0 and d.gui_lambda_text.value == "30"
    d.gui_seed.value = "1.5"
    settle(d)
    assert "kept seed 0" in d.gui_message.content and d.session.settings.seed == 0
    d.gui_seed.value = "12"
    settle(d)
    assert d.session.settings.seed == 12 and "seed 12" in d.plot_pareto.figure.layout.title.text


def test_exports_are_named_safely(dashboard):
    """Issue 21: CSV/HTML exports were offered under the raw system name (with ``/``, ``<``, ``>``).
    Fails if the name reaches the file name (mutant: ``safe_file_name`` not applied in ``export``)."""
    from dataclasses import replace
    d = dashboard
    settle(d)
    ev = d.last_evaluation
    d.last_evaluation = replace(ev, scenario=replace(ev.scenario, system_name="../a/<b>"))
    try:
        for what, suffix in (("csv", ".csv"), ("html", ".html")):
            name, data = d.export(what)
            assert name == f"calm-viz-.._a__b_-lam{ev.scenario.lam:g}-seed{ev.settings.seed}{suffix}" and data
    finally:
        d.last_evaluation = ev


def test_dashboard_robustness_messages_and_messages_fade(dashboard, monkeypatch):
    import calm_viz.app.server as srv
    d = dashboard
    d.gui_weights[0].value = 1.0  # -> (1, 0)
    settle(d)
    d.gui_weights[0].value = 0.0  # issue 21: refused ("cannot all be zero"); the other mode takes it all
    settle(d)
    assert [h.value for h in d.gui_weights[:2]] == [0.0, 1.0] and d.session.settings.weights == (0.0, 1.0)
    from calm_viz.app.settings import rebalance
    assert rebalance([1.0, 0.0, 0.0], 0, 0.0) == [0.0, 0.5, 0.5] and rebalance([1.0], 0, 0.0) is None
    d.gui_lambda.value = float("nan")
    settle(d)
    assert "lambda must be a finite number" in d.gui_message.content
    assert d.gui_lambda.value == 0.7  # reverted to the last good value
    monkeypatch.setattr(srv, "MESSAGE_TTL_S", 0.05)
    d.show_message("short-lived")
    shown = d.gui_message.content
    assert "short-lived" in shown
    wait_for(lambda: d.gui_message.content != shown, what="the message to fade")
    assert d.gui_message.content == srv.FADED.format(shown)  # the same text (and height), dimmed



def test_dashboard_runs_are_listed_selectable_and_savable(dashboard, tmp_path):
    d = dashboard
    d.session._train_fn, d.session._get_budget = FakeTrain(), budget
    d.session.runs.runs_dir = tmp_path
    d.gui_train.value = True  # a button press from Python
    settle(d)
    assert "#1 vdp, lambda 0.7" in d.gui_runs.content and d.gui_run.value.startswith("#1 ")
    assert not d.gui_save_run.disabled
    run_dir = tmp_path / "a dir with spaces"
    d.session.runs.runs_dir = run_dir
    path = d.save_run()
    assert path is not None and path.exists() and "saved #1" in d.gui_message.content
    assert load_pair(path).meta["status"] == "finished"
    assert d.last_save_command in d.gui_message.content
    out = run_printed(d.last_save_command, tmp_path)  # elsewhere, as printed: the pair's own setting
    assert "(vdp, lambda 0.7, weights (0.30, 0.70)); the checkpoint" in out and "J_500" in out
    assert "validation J" in d.gui_runs.content and "not the status line's J_500" in d.gui_runs.content
    name, data = d.export("csv")
    assert name.endswith(".csv") and data.decode().splitlines()[0].startswith("method,J_500")
    name, data = d.export("html")
    assert name.endswith(".html") and b"Plotly" in data and len(data) > 1_000_000  # plotly.js inlined: offline


def test_auto_train_runs_are_capped_in_the_list_and_the_menu():
    from calm_viz.app.runs import RunLibrary
    from calm_viz.app.views import AUTO_RUNS_LISTED, format_runs, listed_runs
    runs = RunLibrary()
    s = get_scenario("vdp-2mode")
    for i in range(12):
        runs.add(None, s, budget="tiny", seed=0, done=1, total=1, status="finished", J=1.0, auto=i != 5)
    shown, hidden = listed_runs(runs.all(), current_name="run #2")
    ids = [r.id for r in shown]
    assert ids == [12, 11, 10, 6, 2] and hidden == 12 - 5  # the newest autos, the Train run, the one on display
    assert len([r for r in shown if r.auto and r.id > 2]) == AUTO_RUNS_LISTED
    text = format_runs(runs.all(), "run #2")
    assert "and 7 older auto-train runs" in text and text.count("\n- #") == 4


def test_dashboard_scenario_switch_resets_the_controls(dashboard):
    d = dashboard
    d.gui_scenario.value = "tracking-4mode-lam30"
    settle(d)
    assert d.gui_lambda.value == 30.0 and d.gui_lambda.max >= 300
    assert [h.visible for h in d.gui_weights] == [True] * 4 and d.gui_flip.visible
    assert [round(h.value, 6) for h in d.gui_weights] == [0.4, 0.3, 0.2, 0.1]
    d._control(d._on_flip)  # any number of modes: the weights reversed
    settle(d)
    assert [round(h.value, 6) for h in d.gui_weights] == [0.1, 0.2, 0.3, 0.4]
    assert d.session.settings.weights == (0.1, 0.2, 0.3, 0.4)
    assert "no CALM pair" not in d.gui_status.content and "pair**: none" in d.gui_status.content
    d.gui_scenario.value = "boeing747-2mode"
    settle(d)
    assert d.gui_dim_x.visible and d.gui_dim_x.options == ("u", "w", "q", "theta")
    d.gui_dim_y.value = "theta"
    settle(d)
    assert "slice (u, theta)" in d.plot_landscape.figure.layout.title.text
    assert "slice through mode 2's mean visited error" in d.plot_landscape.figure.layout.title.text


def test_dashboard_system_variant(dashboard):
    d = dashboard
    assert d.gui_system.options == ("vdp", "vdp-literal")
    d.gui_system.value = "vdp-literal"
    settle(d)
    assert "settings: vdp-literal, lambda 0.7" in d.gui_status.content
    assert "none yet — showing **offset + threshold**" in d.gui_status.content  # no pair on that system


class ReplayWatch:
    """Counts the replay loop's turns (its ``_should_advance`` checks) on a clock the test moves."""

    def __init__(self, scene, monkeypatch):
        import calm_viz.app.scene as scene_mod
        self.now = 1000.0
        monkeypatch.setattr(scene_mod, "time", SimpleNamespace(monotonic=lambda: self.now))
        self.turns = 0
        self.changed = threading.Condition()
        check = scene._should_advance

        def counted():
            advance = check()
            with self.changed:
                self.turns += 1
                self.changed.notify_all()
            return advance

        scene._should_advance = counted

    def idle_turns(self, scene, n: int = 3) -> None:
        """The frame holds over ``n`` turns of the loop, counted once every turn that could have started
        before the caller's change has finished (two more turns: the loop runs one at a time)."""
        with self.changed:
            first = self.turns
            assert self.changed.wait_for(lambda: self.turns >= first + 2, 30), "the replay loop stopped turning"
            frames, start = scene.frames_played, self.turns
            assert self.changed.wait_for(lambda: self.turns >= start + n, 30), "the replay loop stopped turning"
        assert scene.frames_played == frames


def test_scene_draws_every_system_and_replays(monkeypatch):
    import viser
    from calm_viz.app.scene import MAX_SWING, REPLAY_PASSES, SystemScene, poses
    server = viser.ViserServer(host="127.0.0.1", port=0, verbose=False)
    scene = SystemScene(server, autoplay=False)
    try:
        rng = np.random.default_rng(0)
        for system, n in (("pendulum", 2), ("tracking", 2), ("boeing747", 4), ("vdp", 2), ("vdp-literal", 2)):
            x = rng.normal(size=(30, n)) * 10
            delta = np.zeros(30)
            delta[5] = 1
            scene.set_episode({"x": x, "xhat": x + 1, "delta": delta, "system": system})
            assert scene.system == system and scene.frames == 30
            scene.show_frame(5)
            assert scene._flash.visible and scene._link.visible
            scene.show_frame(6)
            assert not scene._flash.visible
        pos, wxyz = poses("pendulum", np.array([[10.0, 0.0], [-10.0, 0.0]]), np.array([10.0, 1.0]))
        angles = 2 * np.arccos(np.clip(wxyz[:, 0], -1, 1))
        np.testing.assert_allclose(angles, [MAX_SWING, MAX_SWING], rtol=1e-6)
        watch = ReplayWatch(scene, monkeypatch)
        scene.play(True)
        watch.idle_turns(scene)  # no browser connected: the replay waits
        scene.server.get_clients = lambda: {1: object()}
        played = scene.frames_played
        wait_for(lambda: scene.frames_played > played + 2, what="the replay to advance")
        scene.hold(0.6)
        watch.idle_turns(scene)  # paused while the user interacts ...
        watch.now += 0.7
        played = scene.frames_played
        wait_for(lambda: scene.frames_played > played, what="the replay to resume")  # ... and only for 0.6 s
        # a new episode offered during a hold waits for the hold to end, then replays REPLAY_PASSES times
        x = rng.normal(size=(12, 2))
        scene.hold(0.5)
        watch.idle_turns(scene)
        shown = []
        scene.offer({"x": x, "xhat": x, "delta": np.zeros(12), "system": "pendulum"}, lambda: shown.append(1))
        watch.idle_turns(scene)
        assert scene.frames == 30 and not shown  # still the old episode
        played = scene.frames_played
        watch.now += 0.6
        wait_for(lambda: shown and scene.frames == 12, what="the offered episode")
        wait_for(lambda: scene.frames_played - played >= REPLAY_PASSES * 12, what="the capped passes")
        watch.idle_turns(scene)
        assert scene.frames_played - played == REPLAY_PASSES * 12  # then it stops: capped
        scene.play(True)  # the Replay box starts it again
        wait_for(lambda: scene.frames_played - played > REPLAY_PASSES * 12, what="the replay to start again")
    finally:
        scene.close()
        server.stop()


# ---------------------------------------------------------------------------------------------- CLI
def test_serve_cli_help_and_errors(capsys):
    from calm_viz.cli import main
    with pytest.raises(SystemExit) as exc:
        main(["serve", "--help"])
    out = capsys.readouterr().out
    assert exc.value.code == 0 and "--host" in out and "127.0.0.1" in out and "--scenario" in out
    assert main(["serve", "--scenario", "nope"]) == 2
    assert "unknown scenario 'nope'" in capsys.readouterr().err
    with pytest.raises(SystemExit) as exc:
        main(["serve", "--port", "99999"])
    assert exc.value.code == 2 and "--port must be an integer" in capsys.readouterr().err


def test_serve_refines_conditioned_pairs_unless_told_not_to(monkeypatch):
    """The dashboard refines by default (Dashboard's session: refine=True); ``--no-refine`` reaches the
    session as refine=False; a Session made in Python binds only unless asked."""
    import calm_viz.app.server as server_mod
    from calm_viz.cli import main
    seen = []
    monkeypatch.setattr(server_mod, "serve", lambda *a, **kw: seen.append(kw.get("session_kw")))
    assert main(["serve", "--port", "0"]) == 0 and main(["serve", "--port", "0", "--no-refine"]) == 0
    assert seen == [None, {"refine": False}]
    assert Session(RecordingView()).refine is False
    import viser
    server = viser.ViserServer(host="127.0.0.1", port=0, verbose=False)
    try:
        for kw, expected in ((None, True), ({"refine": False}, False)):
            dash = server_mod.Dashboard(server, "pendulum-2mode", session_kw=kw)
            try:
                assert dash.session.refine is expected
            finally:
                dash.close()
    finally:
        server.stop()


def test_serve_binds_localhost_and_serves_plotly_js_once_over_cacheable_http(capsys):
    """``serve``: 127.0.0.1 and the URL printed; the page gets plotly.js over HTTP (gzipped, cacheable,
    revalidated by ETag) instead of a 4.8 MB websocket message per tab, behind the Host policy."""
    import gzip
    import http.client
    from calm_viz.app.assets import PLOTLY_JS, ROUTE
    from calm_viz.app.server import serve
    server, dash = serve(port=0, scenario="pendulum-2mode", block=False, autoplay=False,
                         session_kw=dict(pretrained=FakeIndex([]), **FAST))
    try:
        port = server.get_port()
        assert server.get_host() == "127.0.0.1"
        assert f"http://127.0.0.1:{port}/" in capsys.readouterr().out
        assert dash.plotly_over_http and server.gui._setup_plotly_js

        def get(path, headers):
            conn = http.client.HTTPConnection("127.0.0.1", port, timeout=30)
            conn.request("GET", path, headers=headers)
            res = conn.getresponse()
            return res, res.read()
        host = {"Host": f"127.0.0.1:{port}"}
        res, body = get(ROUTE, {**host, "Accept-Encoding": "gzip"})
        assert res.status == 200 and res.getheader("Content-Encoding") == "gzip"
        assert "immutable" in res.getheader("Cache-Control")
        assert res.getheader("Content-Type").startswith("application/javascript")
        assert gzip.decompress(body) == PLOTLY_JS.read_bytes() and len(body) < len(PLOTLY_JS.read_bytes()) / 2
        res, body = get(ROUTE, {**host, "If-None-Match": res.getheader("ETag")})
        assert res.status == 304 and body == b""
        assert get(ROUTE, {"Host": "evil.example"})[0].status == 403  # the dashboard's Host policy runs first
        # the pointer's word (calm_viz.app.pointer) on the same port: it holds the replay, or ends the hold
        from calm_viz.app.pointer import ROUTE as POINTER
        res, _ = get(POINTER + "?on=1", host)
        assert res.status == 204 and res.getheader("Connection") == "close" and dash.scene.held
        assert get(POINTER + "?on=0", host)[0].status == 204 and not dash.scene.held
        assert get(POINTER + "?on=yes", host)[0].status == 400 and not dash.scene.held
        assert get(POINTER + "?on=1", {**host, "Origin": "http://evil.example"})[0].status == 403
        assert not dash.scene.held
        assert get("/", host)[0].status == 200  # viser's own page is still served
        assert dash.worker.wait_idle(60)
    finally:
        dash.close()
        server.stop()


def test_a_sweep_directory_adds_its_own_calm_front(tmp_path, vdp_index):
    """`serve --sweep DIR`: the finished runs of a sweep on the current mixture form an extra CALM front
    in the full stage (each pair evaluated at the current lambda); other mixtures and failed runs are left out."""
    sweep_dir = tmp_path / "study"
    (sweep_dir / "checkpoints").mkdir(parents=True)
    rows = []
    for i, (lam, weights, status) in enumerate(((0.5, None, "finished"), (2.0, None, "finished"),
                                                (1.0, (0.5, 0.5), "finished"), (3.0, None, "failed"))):
        s = get_scenario("vdp-2mode", lam=lam, weights=weights)
        rel = f"checkpoints/run{i}.safetensors"
        save_pair(new_pair(s, hidden=8, layers=1), sweep_dir / rel)
        rows.append({"name": f"run{i}", "status": status, "checkpoint": rel, "scenario": s.to_dict(), "seed": 0})
    (sweep_dir / "results.jsonl").write_text("".join(json.dumps(r) + "\n" for r in rows))
    view = RecordingView()
    session = Session(view, pretrained=vdp_index, sweep_dir=sweep_dir, **FAST)
    run(session, Evaluate(Settings.preset("vdp-2mode")))
    full = view.evaluations[-1]
    study = [c for c in full.curves if c["name"] == "CALM runs of the sweep directory"]
    assert len(study) == 1 and len(study[0]["transmissions"]) == 2
    assert [str(v) for v in study[0]["labels"]] == ["trained at lambda=0.5", "trained at lambda=2"]
    quick = view.evaluations[-2]
    assert not [c for c in quick.curves if c["name"] == "CALM runs of the sweep directory"]


def test_the_landscape_title_reads_with_its_separators_when_its_lines_are_joined():
    """Plotly puts each line of a title in its own tspan, so its text is the lines joined without the
    breaks: every break must follow a separator ("transmits on 50% ...", "(w 0.30), 20% ...")."""
    import re
    from calm_viz.app.views import landscape_title
    s = get_scenario("tracking-4mode-lam30")
    visited = {"mode": np.array([0, 0, 1, 2, 3, 3]), "delta": np.array([1.0, 0.0, 1.0, 0.0, 1.0, 1.0])}
    title = landscape_title("CALM (tracking)", s, visited, note="slice through mode 1's mean visited error")
    text = re.sub(r"<[^>]+>", "", title)
    assert text == ("Landscape: CALM (tracking) · transmits on 50% of mode 1 (w 0.40), 100% of mode 2 (w 0.30), "
                    "0% of mode 3 (w 0.20), 100% of mode 4 (w 0.10) slice through mode 1's mean visited error")
    assert title.count("<br>") == 3  # the head, two modes a line, the note


@pytest.mark.long  # about 15 s: quick and full refinements; CI runs it after the default suite
def test_a_conditioned_pair_is_refined_at_the_settings_once_their_full_stage_is_shown():
    """Once the settings hold still, the session quick-refines the shipped conditioned pair there
    (quick_refined_at, under a second) and shows it before the full stage, then refines it fully
    (refined_at) and shows both stages again where that changed the pair; each refined pair's landscape
    and episode are its own (a quick stage again), labelled "refined at these settings"; the first
    quick stage showed the plain binding at once, and the second the binding polished there right
    after it, without waiting for more input (fast_polished_at, labelled "polished at these settings";
    lambda 0.517, weights (0.707, 0.293): the plain binding of the pair with its threshold calibration
    shift taken off is 1.6% above offset + threshold there; the refined one is better than the plain one
    on the same episodes, and at least as good as the polished one). Coming back finds it refined at
    once. Fails without Session._refine (mutation: ``refine=False``), without the quick stage after a
    refinement (mutation in Session._evaluate and Session._settle_in), or without the polish after the
    first quick stage (mutation in Session._evaluate)."""
    from types import SimpleNamespace

    from conditions import calibration_shift_off

    from calm_viz import pretrained
    from calm_viz.app.views import format_status
    from calm_viz.refine import fast_polished_at
    view = RecordingView()
    as_trained = SimpleNamespace(load_index=pretrained.load_index, load_entry=pretrained.load_entry,
                                 load_conditioned_entry=lambda e: calibration_shift_off(pretrained.load_conditioned_entry(e)))
    session = Session(view, quick_episodes=16, full_episodes=64, full_delay=0.0, refine=True, pretrained=as_trained)
    here = Settings("pendulum-2mode", "pendulum", 0.517, (0.707, 0.293))
    run(session, Evaluate(here))
    shown = [(e.stage, e.status.refined) for e in view.evaluations]
    first_full = shown.index(("full", True))
    # the plain binding at once, then polished; the quick refinement's own landscape before the first full stage
    assert shown[:2] == [("quick", False), ("quick", True)] and view.evaluations[1].status.fast, shown
    assert "polished at these settings" in format_status(view.evaluations[1].status)
    assert shown[first_full - 1] == ("quick", True) and not view.evaluations[first_full - 1].status.fast, shown
    quick, redrawn, full = view.evaluations[0], view.evaluations[-2], view.evaluations[-1]
    assert (redrawn.stage, full.stage, full.status.refined) == ("quick", "full", True), shown
    assert full.landscape is redrawn.landscape and full.episode is redrawn.episode
    assert not np.array_equal(quick.landscape["prob"], full.landscape["prob"])
    assert not np.array_equal(quick.episode["xhat"], full.episode["xhat"])
    assert session.current.pair.meta["refined"]["mode"] == "full"
    assert "refined at these settings (box: lambda 0.5..450" in format_status(full.status)
    s = get_scenario("pendulum-2mode", lam=0.517, weights=[0.707, 0.293])
    plain = calibration_shift_off(pretrained.load_conditioned_entry(pretrained.entry_named("pendulum-2mode-conditioned")))
    J = [metrics.evaluate(s, p.scheduler, p.estimator, episodes=64, seed=0)["cost_mean"]
         for p in (plain.at_scenario(s), fast_polished_at(plain, 0.517, (0.707, 0.293)), session.current.pair)]
    assert J[2] < 0.995 * J[0] and J[2] <= J[1], J
    pair = session.current.pair
    assert pair.meta["refined"]["kept"] == "refined" and pair.scenario.matches(get_scenario("pendulum-2mode", lam=0.517, weights=[0.707, 0.293]))
    run(session, Evaluate(replace(here, lam=2.0)))
    misses = session.evaluator.cache.misses
    run(session, Evaluate(here))  # back: the refined pair at once, nothing refined again
    assert session.current.pair is pair and view.evaluations[-1].status.refined
    # and nothing simulated: the refined pair's quick stage was prefetched once it replaced the plain one
    # (mutation: no current setting in Session._prefetch)
    assert view.evaluations[-2].stage == "quick" and session.evaluator.cache.misses == misses


@pytest.mark.long  # about 12 s: a full refinement and the quick refinements of the next steps
def test_the_next_slider_step_is_quick_refined_before_it_is_taken():
    """Once the settings hold still, the session prepares the next slider steps (one lambda step either
    side, one weight step either side) and a Flip (the weights reversed): each is quick-refined there (quick_refined_at) and its quick
    stage simulated. So the next arrow-key step paints a refined pair in its first quick stage, with
    nothing refined or simulated for it then (pendulum-2mode at lambda 29.8, weights (0.536, 0.464):
    the gate's expert there is 8.7% above offset + threshold, and one lambda step on). Fails if the
    neighbours are not refined in Session._prefetch (mutation: no ``_refine`` there, or no Flip)."""
    from calm_viz.app.views import format_status
    from calm_viz.refine import quick_refined_at
    view = RecordingView()
    session = Session(view, quick_episodes=16, full_episodes=64, full_delay=0.0, refine=True, prefetch_step=0.01)
    here = Settings("pendulum-2mode", "pendulum", 29.8, (0.536, 0.464), lam_step=0.45)
    run(session, Evaluate(here))
    assert session.current.pair.meta["refined"]["mode"] == "full"
    misses, calls = session.evaluator.cache.misses, []
    import calm_viz.refine as refine_module
    with pytest.MonkeyPatch.context() as mp:  # nothing is refined for the step itself before its quick stage
        mp.setattr(refine_module, "quick_refined_at", lambda *a, **k: calls.append(a) or quick_refined_at(*a, **k))
        mp.setattr(refine_module, "refined_at", lambda *a, **k: calls.append(a))
        shown = len(view.evaluations)
        worker = SimpleNamespace(has_pending=lambda: len(view.evaluations) > shown)  # stop after its quick stage
        run(session, Evaluate(replace(here, lam=30.25)), worker)
        step = view.evaluations[shown]
        assert (step.stage, step.status.refined, step.scenario.lam) == ("quick", True, 30.25)
        assert "quick-refined at these settings (box: lambda 0.5..450" in format_status(step.status)
        assert session.current.pair.meta["refined"]["mode"] == "quick" and not calls
        assert session.evaluator.cache.misses == misses  # its rollouts were simulated beforehand
        shown = len(view.evaluations)  # and a Flip from the first settings (the weights reversed) likewise
        run(session, Evaluate(replace(here, weights=(0.464, 0.536))), worker)
        assert view.evaluations[shown].stage == "quick" and not calls
        assert session.current.pair.meta["refined"]["mode"] == "quick" and session.evaluator.cache.misses == misses


def test_a_quick_answer_kept_over_the_full_one_is_labelled_refined(monkeypatch):
    """Where the full refinement is worse than the quick answer (here made to keep the plain binding, at
    pendulum-2mode lambda 29.8, weights (0.536, 0.464), where the gate's expert is 8.7% above offset +
    threshold), the session keeps the quick answer (refine.better_of), does not draw it again, and the
    status line goes from "quick-refined" to "refined at these settings". Fails without the status
    sent in Session._settle_in."""
    import calm_viz.refine as refine_module
    from calm_viz.app.views import format_status

    def plain_kept(pair, lam, weights, **kw):
        out = pair.at(lam, weights, name=kw.get("name"))
        out.meta["refined"] = {"mode": "full", "kept": "plain"}
        return out
    monkeypatch.setattr(refine_module, "refined_at", plain_kept)
    view = RecordingView()
    session = Session(view, quick_episodes=16, full_episodes=32, full_delay=0.0, refine=True)
    run(session, Evaluate(Settings("pendulum-2mode", "pendulum", 29.8, (0.536, 0.464))))
    assert [(e.stage, e.status.refined, e.status.quick, e.status.fast) for e in view.evaluations] == [
        ("quick", False, False, False), ("quick", True, False, True), ("quick", True, True, False),
        ("full", True, True, False)]  # plain, polished, quick-refined, then the full stage
    meta = session.current.pair.meta["refined"]
    assert (meta["mode"], meta["kept"], meta["compared"]["J_quick"] < meta["compared"]["J_full"]) == ("full", "refined", True)
    assert "quick-refined" in format_status(view.evaluations[-1].status)
    last = view.statuses[-1]
    assert (last.refined, last.quick) == (True, False) and "quick-refined" not in format_status(last)
    assert "refined at these settings" in format_status(last) and last.J == view.evaluations[-1].status.J


def test_refining_gives_up_when_a_newer_request_comes():
    from calm_viz.refine import refined_at
    from calm_viz import pretrained
    entry = next(e for e in pretrained.load_index() if e["name"] == "pendulum-2mode-conditioned")
    cond = pretrained.load_conditioned_entry(entry)
    asked = []
    assert refined_at(cond, 0.517, (0.707, 0.293), stale=lambda: asked.append(1) or len(asked) > 100) is None
    assert len(asked) == 101  # asked at every step of the first rollout (500 steps): given up at once


def test_the_save_command_asks_for_the_scenario_file_only_of_an_untrusted_step(tmp_path):
    """A saved run of a scenario file whose step is not a trusted one (steps.check_trusted) loads only
    with that file: the printed command says so; a linear system or a shipped step needs nothing more.
    Fails if the trust check is skipped (mutation: spec_is_trusted always True)."""
    from calm_viz.app.views import save_command
    from calm_viz.steps import STEP_FUNCTIONS
    path = tmp_path / "run1.safetensors"
    shipped = sorted(STEP_FUNCTIONS)[0]
    assert save_command(path, {"kind": "nonlinear", "function": "mine:step"}).endswith("--scenario-file YOUR_SCENARIO_FILE")
    for spec in ({"kind": "nonlinear", "function": shipped}, {"kind": "linear", "A": [[0.5]]}, None):
        assert "--scenario-file" not in save_command(path, spec)
