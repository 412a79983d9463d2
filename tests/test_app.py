"""The dashboard's backend without a browser: the worker (supersede, stop, warm start, errors),
pretrained matching, the session's tasks, and the viser GUI driven by assigning handle values."""

from __future__ import annotations

import math
import threading
import time
from types import SimpleNamespace

import numpy as np
import pytest

from calm_viz.app.worker import (Catalog, Request, Session, Settings, Task, Worker, describe_scenario,
                                 entry_scenario)
from calm_viz.checkpoint import new_pair, save_pair
from calm_viz.scenarios import get_scenario

FAST = dict(quick_episodes=8, full_episodes=16, quick_front_episodes=4, full_front_episodes=4, full_delay=0.0)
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


def run(session: Session, kind: str, settings: Settings, worker=None):
    """Run one request synchronously on the calling thread."""
    w = worker or SimpleNamespace(has_pending=lambda: False)
    session.handle(Task(w, Request(kind, settings)))


# ------------------------------------------------------------------------------------------- worker
def test_worker_latest_request_wins_and_interrupts_the_running_one():
    started, release = threading.Event(), threading.Event()
    seen, cancels = [], []

    def handler(task):
        seen.append(task.request.settings.lam)
        if task.request.settings.lam == 1:
            started.set()
            release.wait(5)
            cancels.append(task.cancel.is_set())

    w = Worker(handler)
    try:
        w.post(Request("evaluate", Settings("pendulum-2mode", lam=1)))
        assert started.wait(5)
        for lam in (2, 3, 4):  # stale ones are replaced while the first still runs
            w.post(Request("evaluate", Settings("pendulum-2mode", lam=lam)))
        assert w.has_pending()
        release.set()
        assert w.wait_idle(5)
        assert seen == [1, 4] and cancels == [True]
        assert w.handled == ["evaluate", "evaluate"]
    finally:
        w.close()


def test_worker_light_requests_neither_interrupt_nor_replace_heavy_ones():
    started, release = threading.Event(), threading.Event()
    seen = []

    def handler(task):
        seen.append((task.request.kind, task.request.settings.seed, task.cancel.is_set()))
        if task.request.kind == "train":
            started.set()
            release.wait(5)
            seen.append(("cancelled?", task.cancel.is_set()))

    w = Worker(handler)
    try:
        w.post(Request("train", Settings("pendulum-2mode", seed=1)))
        assert started.wait(5)
        w.post(Request("episode", Settings("pendulum-2mode", seed=2)))
        assert not w.has_pending()  # a light request does not count as superseding
        w.post(Request("evaluate", Settings("pendulum-2mode", seed=3)))
        w.post(Request("landscape", Settings("pendulum-2mode", seed=4)))  # merged into the pending evaluate
        release.set()
        assert w.wait_idle(5)
        assert seen == [("train", 1, False), ("cancelled?", True), ("evaluate", 4, False)]
    finally:
        w.close()


def test_worker_stop_ends_the_running_task_and_drops_a_pending_train():
    seen = []

    def handler(task):
        seen.append(task.request.kind)
        t0 = time.monotonic()
        while not task.cancel.wait(0.01):
            if time.monotonic() - t0 > 10:
                break

    w = Worker(handler)
    try:
        assert not w.stop()  # nothing runs
        w.post(Request("train", Settings("pendulum-2mode")))
        while w.running is None:
            time.sleep(0.01)
        w._pending = Request("train", Settings("pendulum-2mode"))  # a second Train pressed meanwhile
        t0 = time.monotonic()
        assert w.stop()
        assert w.wait_idle(2)
        assert time.monotonic() - t0 < 1.0
        assert seen == ["train"]
    finally:
        w.close()


def test_worker_survives_a_failing_request():
    errors = []

    def handler(task):
        if task.request.kind == "evaluate":
            raise RuntimeError("boom")

    w = Worker(handler, on_error=lambda req, exc: errors.append((req.kind, str(exc))))
    try:
        w.post(Request("evaluate", Settings("pendulum-2mode")))
        assert w.wait_idle(5)
        w.post(Request("episode", Settings("pendulum-2mode")))
        assert w.wait_idle(5)
        assert errors == [("evaluate", "boom")] and w.handled == ["evaluate", "episode"]
    finally:
        w.close()
    w.post(Request("evaluate", Settings("pendulum-2mode")))  # ignored after close
    assert w.handled == ["evaluate", "episode"]


# ------------------------------------------------------------------------------- lambda re-pricing
def test_repriced_rollouts_equal_a_fresh_evaluation_at_any_lambda():
    from calm_viz import metrics
    from calm_viz.app.worker import simulate_families, simulate_pair
    from calm_viz.policies import LinearEstimator, PeriodicScheduler, ThresholdScheduler
    s = get_scenario("pendulum-2mode")
    pair = new_pair(s, hidden=16, layers=1)
    priced = simulate_pair(s, pair.scheduler, pair.estimator, 12, seed=3)
    linear = LinearEstimator(s.system, s.noise)
    taus = np.array([0.5, 5.0, 50.0], dtype=np.float32)
    thr, per = simulate_families(s, [(ThresholdScheduler, taus), (PeriodicScheduler, (1, 3))], linear, 6, seed=3)
    for lam in (0.0, 45.0, 300.0):
        sl = s.with_lam(lam)
        ref = metrics.evaluate(sl, pair.scheduler, pair.estimator, episodes=12, seed=3)
        got = priced.summary(lam)
        for key in ("cost_mean", "cost_ci95", "transmissions_mean", "transmissions_ci95", "error_per_step",
                    "transmission_rate", "diverged_episodes"):
            assert got[key] == pytest.approx(ref[key], rel=1e-6, abs=1e-9), (lam, key)
        for fam, front in ((metrics.threshold_front(sl, linear, taus=taus, episodes=6, seed=3), thr),
                           (metrics.periodic_front(sl, linear, ks=(1, 3), episodes=6, seed=3), per)):
            mine = front.front(lam)
            for key in ("transmissions", "transmissions_ci95", "cost", "cost_ci95"):
                np.testing.assert_allclose(mine[key], fam[key], rtol=1e-6, err_msg=f"{lam} {key}")
            np.testing.assert_allclose(mine["value"], fam["value"])


# --------------------------------------------------------------------------------------- matching
def test_catalog_matches_exactly_system_lambda_and_weights(vdp_index):
    cat = Catalog(vdp_index)
    assert cat.find(get_scenario("vdp-2mode"))["name"] == "vdp-2mode"
    assert cat.find(get_scenario("vdp-2mode", weights=[0.7, 0.3]))["name"] == "vdp-2mode-flipped"
    assert cat.find(get_scenario("vdp-2mode", lam=2.0))["name"] == "vdp-2mode-lam2"
    assert cat.find(get_scenario("vdp-2mode", lam=0.71)) is None
    assert cat.find(get_scenario("vdp-2mode", weights=[0.31, 0.69])) is None
    assert cat.find(get_scenario("vdp-2mode", system="vdp-literal")) is None
    assert cat.find(get_scenario("pendulum-2mode")) is None
    assert cat.find(get_scenario("vdp-2mode"), kind="ppo-linear") is None
    fam = cat.family(get_scenario("vdp-2mode", lam=5.0))
    assert [e["name"] for e, _ in fam] == ["vdp-2mode", "vdp-2mode-lam2"]  # any lambda, same mixture, sorted
    # pairs are loaded once
    cat.load(fam[0][0]), cat.load(fam[0][0])
    assert vdp_index.loads == 1


def test_catalog_skips_unreadable_entries_and_reads_preset_only_entries(tmp_path):
    s = get_scenario("pendulum-2mode")
    broken = {"name": "broken", "kind": "calm", "scenario_record": {"name": "x"}}
    legacy = {"name": "legacy", "scenario": "pendulum-2mode", "lam": 45.0, "weights": [0.3, 0.7]}
    cat = Catalog(FakeIndex([broken, "not a dict", legacy]))
    assert cat.find(s)["name"] == "legacy"
    assert entry_scenario(legacy).matches(s)
    assert Catalog(FakeIndex([])).find(s) is None


def test_catalog_agrees_with_the_shipped_index():
    pretrained = pytest.importorskip("calm_viz.pretrained")
    index = pretrained.load_index()
    if not index:
        pytest.skip("no pretrained/index.json in this checkout")
    cat = Catalog(pretrained)
    for name in ("vdp-2mode", "vdp-2mode-flipped"):
        s = get_scenario(name)
        ours, theirs = cat.find(s), pretrained.find_pretrained(s, entries=index)
        assert (ours and ours["name"]) == (theirs and theirs["name"])
    assert cat.find(get_scenario("vdp-2mode", lam=0.123)) is None


# ---------------------------------------------------------------------------------------- session
def test_session_without_pairs_shows_the_baselines_and_says_not_trained():
    view = RecordingView()
    session = Session(view, pretrained=FakeIndex([]), **FAST)
    run(session, "evaluate", Settings.preset("pendulum-2mode"))
    quick, full = view.evaluations
    assert (quick.stage, full.stage) == ("quick", "full")
    assert quick.status["source"] == "none" and not quick.status["trained_for_settings"]
    assert quick.status["episodes"] == 8 and full.status["episodes"] == 16
    assert [c["name"] for c in quick.curves] == ["threshold + linear", "periodic + linear"]
    assert [p["name"] for p in quick.points] == ["best threshold + linear"]
    assert quick.episode["x"].shape == (500, 2) and quick.landscape["prob"].shape == (81, 81)
    assert math.isfinite(full.status["J"]) and session.timings[0]["stage"] == "quick"


def test_session_loads_the_exact_match_and_marks_other_settings_not_trained(vdp_index):
    view = RecordingView()
    session = Session(view, pretrained=vdp_index, **FAST)
    base = Settings.preset("vdp-2mode")
    run(session, "evaluate", base)
    st = view.evaluations[-1].status
    assert (st["source"], st["name"], st["trained_for_settings"]) == ("pretrained", "vdp-2mode", True)
    assert [p["name"] for p in view.evaluations[-1].points][-1] == "CALM (vdp-2mode)"
    assert "CALM lambda sweep (pretrained)" in [c["name"] for c in view.evaluations[-1].curves]
    assert "threshold + CALM estimator" in [c["name"] for c in view.evaluations[-1].curves]

    misses = session.cache.misses
    run(session, "evaluate", Settings("vdp-2mode", "vdp", 1.5, (0.3, 0.7)))  # no pair for lambda 1.5
    assert session.cache.misses == misses  # a lambda move re-prices, it does not simulate
    st = view.evaluations[-1].status
    assert (st["name"], st["trained_for_settings"]) == ("vdp-2mode", False)
    assert st["trained_for"] == describe_scenario(get_scenario("vdp-2mode"))

    run(session, "evaluate", Settings("vdp-2mode", "vdp", 0.7, (0.7, 0.3)))  # flipped: loaded instead
    st = view.evaluations[-1].status
    assert (st["name"], st["trained_for_settings"]) == ("vdp-2mode-flipped", True)

    run(session, "load", Settings("vdp-2mode", "vdp", 1.5, (0.7, 0.3)))
    assert "no pretrained pair" in view.texts("warning")[-1]


def test_session_rejects_bad_settings_and_keeps_the_last_good_ones(vdp_index):
    view = RecordingView()
    session = Session(view, pretrained=vdp_index, **FAST)
    good = Settings.preset("vdp-2mode")
    run(session, "evaluate", good)
    pair = session.current.pair
    n_eval = len(view.evaluations)
    for bad, needle in ((Settings("vdp-2mode", "vdp", 0.7, (0.0, 0.0)), "all zero"),
                        (Settings("vdp-2mode", "vdp", float("nan"), (0.3, 0.7)), "lambda must be a finite number"),
                        (Settings("vdp-2mode", "vdp", -1.0, (0.3, 0.7)), "lambda must be a finite number"),
                        (Settings("vdp-2mode", "vdp", 0.7, (float("nan"), 0.7)), "weights[0] must be finite"),
                        (Settings("vdp-2mode", "vdp", 0.7, (0.3, 0.7), seed=-3), "seed must be an integer"),
                        (Settings("vdp-2mode", "vdp", 0.7, (0.3, 0.7), dims=(0, 0)), "landscape coordinates")):
        run(session, "evaluate", bad)
        assert needle in view.texts("warning")[-1], bad
        assert "kept vdp, lambda 0.7, weights (0.30, 0.70)" in view.texts("warning")[-1]
        assert view.reverted[-1] == good
    assert len(view.evaluations) == n_eval and session.current.pair is pair and session.settings == good


def test_session_reports_a_corrupt_checkpoint_and_keeps_the_last_good_pair(vdp_index, tmp_path):
    view = RecordingView()
    session = Session(view, pretrained=vdp_index, **FAST)
    run(session, "evaluate", Settings.preset("vdp-2mode"))
    good = session.current.pair
    flipped = next(e for e in vdp_index.entries if e["name"] == "vdp-2mode-flipped")
    with open(flipped["checkpoint"], "r+b") as f:  # corrupt the header
        f.write(b"\xff" * 16)
    run(session, "evaluate", Settings("vdp-2mode", "vdp", 0.7, (0.7, 0.3)))
    assert "could not be loaded" in view.texts("error")[-1] and "kept the current pair" in view.texts("error")[-1]
    assert session.current.pair is good
    st = view.evaluations[-1].status
    assert (st["name"], st["trained_for_settings"]) == ("vdp-2mode", False)


def test_session_keeps_a_pair_per_system_across_a_switch(vdp_index):
    view = RecordingView()
    session = Session(view, pretrained=vdp_index, **FAST)
    run(session, "evaluate", Settings.preset("vdp-2mode"))
    vdp_pair = session.current.pair
    run(session, "evaluate", Settings.preset("pendulum-2mode"))
    assert session.current.pair is None and view.evaluations[-1].status["source"] == "none"
    run(session, "evaluate", Settings("vdp-2mode", "vdp", 1.5, (0.3, 0.7)))
    assert session.current.pair is vdp_pair


def test_session_next_episode_and_landscape_redraw(vdp_index):
    view = RecordingView()
    session = Session(view, pretrained=vdp_index, **FAST)
    base = Settings.preset("vdp-2mode")
    run(session, "evaluate", base)
    run(session, "episode", base)
    run(session, "episode", base)
    assert [e["index"] for e in view.episodes] == [1, 2]
    assert not np.allclose(view.episodes[0]["x"], view.episodes[1]["x"])
    boeing = Settings.preset("boeing747-2mode", dims=(1, 3))
    run(session, "evaluate", boeing)
    assert view.evaluations[-1].landscape["dims"] == (1, 3)
    run(session, "landscape", Settings.preset("boeing747-2mode", dims=(0, 2)))
    assert view.landscapes[-1].landscape["dims"] == (0, 2)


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


def test_training_warm_starts_from_the_current_pair(vdp_index):
    view = RecordingView()
    fake = FakeTrain()
    session = Session(view, pretrained=vdp_index, train_fn=fake, get_budget=lambda name: SimpleNamespace(budget=name),
                      **FAST)
    run(session, "evaluate", Settings.preset("vdp-2mode"))
    pretrained_pair = session.current.pair
    settings = Settings("vdp-2mode", "vdp", 1.5, (0.3, 0.7), seed=7, budget="tiny")
    run(session, "train", settings)
    (call,) = fake.calls
    assert call.init is pretrained_pair and call.seed == 7 and call.config.budget == "tiny"
    assert call.scenario.lam == 1.5
    assert "warm-started from vdp-2mode" in view.texts("info")[0]
    st = view.evaluations[-1].status
    assert (st["source"], st["trained_for_settings"]) == ("trained now", True)
    assert view.statuses[0]["state"] == "training"
    assert view.progress[-1][0]["phase"] == "done" and len(view.progress[-1][1]) == 5
    # a pair on another system is not a warm start
    run(session, "train", Settings.preset("pendulum-2mode", budget="tiny"))
    assert fake.calls[-1].init is None and "from scratch" in view.texts("info")[-2]


def test_training_failure_keeps_the_last_good_pair_and_says_why(vdp_index):
    view = RecordingView()
    session = Session(view, pretrained=vdp_index, train_fn=FakeTrain(status="failed"),
                      get_budget=lambda name: SimpleNamespace(budget=name), **FAST)
    run(session, "train", Settings.preset("vdp-2mode"))
    assert "NaN in the estimator loss" in view.texts("error")[-1]
    assert session.current.source == "trained now"
    run(session, "train", Settings.preset("vdp-2mode", budget="huge"))
    session._get_budget = __import__("calm_viz.train", fromlist=["get_budget"]).get_budget
    run(session, "train", Settings.preset("vdp-2mode", budget="huge"))
    assert "unknown budget 'huge'" in view.texts("warning")[-1]


def test_stop_and_system_switch_end_training_within_a_second(vdp_index):
    view = RecordingView()
    fake = FakeTrain(run_until_stopped=True)
    session = Session(view, pretrained=vdp_index, train_fn=fake, get_budget=lambda name: SimpleNamespace(budget=name),
                      **FAST)
    worker = Worker(session.handle, on_error=session.on_error)
    try:
        worker.post(Request("train", Settings.preset("vdp-2mode")))
        while not view.progress:
            time.sleep(0.01)
        t0 = time.monotonic()
        worker.stop()
        assert worker.wait_idle(30)
        assert fake.ended_at - t0 < 1.0 and session.stop_latency_s < 1.0
        assert "training stopped" in view.texts("warning")[-1]
        assert session.current.source == "trained now" and view.evaluations[-1].status["trained_for_settings"]
        n = len(view.progress)
        worker.post(Request("train", Settings.preset("vdp-2mode")))
        while len(view.progress) == n:
            time.sleep(0.01)
        worker.post(Request("evaluate", Settings.preset("pendulum-2mode")))  # a system switch mid-training
        assert worker.wait_idle(30)
        assert any("training settings changed" in t for t in view.texts("warning"))
        assert view.evaluations[-1].scenario.system_name == "pendulum"
        assert session.by_system["vdp"].source == "trained now"
    finally:
        worker.close()


def test_training_progress_reaches_the_view_at_a_bounded_rate(vdp_index):
    from calm_viz.app.worker import PROGRESS_HZ
    view = RecordingView()
    fake = FakeTrain(iterations=400, pause=0.002)
    session = Session(view, pretrained=vdp_index, train_fn=fake, get_budget=lambda name: SimpleNamespace(budget=name),
                      **FAST)
    t0 = time.monotonic()
    run(session, "train", Settings.preset("vdp-2mode"))
    elapsed = time.monotonic() - t0
    assert len(session.history) == 400  # every iteration is kept for the Training plot ...
    assert len(view.progress) <= elapsed * PROGRESS_HZ + 3  # ... but the GUI hears of them a few times a second
    assert view.progress[-1][0]["phase"] == "done" and len(view.progress[-1][1]) == 400


def test_real_tiny_training_warm_start_through_the_session():
    view = RecordingView()
    session = Session(view, pretrained=FakeIndex([]), **FAST)
    settings = Settings.preset("pendulum-2mode", budget="tiny")
    run(session, "train", settings)
    first = session.current.pair
    assert first is not None and view.evaluations[-1].status["source"] == "trained now"
    assert view.progress and view.progress[-1][1][-1]["phase"] == "done"
    run(session, "train", settings)
    assert session.current.pair.meta["warm_start"] is True


# ------------------------------------------------------------------------------------ the viser GUI
@pytest.fixture
def dashboard(vdp_index):
    viser = pytest.importorskip("viser")
    from calm_viz.app.server import Dashboard
    server = viser.ViserServer(host="127.0.0.1", port=0, verbose=False)
    dash = Dashboard(server, "vdp-2mode", autoplay=False, session_kw=dict(pretrained=vdp_index, **FAST))
    assert dash.worker.wait_idle(60)
    yield dash
    dash.close()
    server.stop()


def settle(dash):
    time.sleep(0.02)
    assert dash.worker.wait_idle(60)


def test_dashboard_opens_on_the_pretrained_pair(dashboard):
    d = dashboard
    assert "pretrained `vdp-2mode`, trained for these settings" in d.gui_status.content
    assert "vdp-2mode" in d.plot_landscape.figure.layout.title.text
    assert d.plot_pareto.figure.layout.title.text.startswith("Pareto at lambda = 0.7")
    assert d.gui_flip.visible and [h.visible for h in d.gui_weights] == [True, True, False, False]
    assert d.scene.system == "vdp" and d.scene.frames == 500


def test_dashboard_lambda_weights_and_flip(dashboard):
    d = dashboard
    d.gui_lambda.value = 1.5
    settle(d)
    assert d.plot_pareto.figure.layout.title.text.startswith("Pareto at lambda = 1.5")
    assert "not trained for these settings" in d.gui_status.content
    d.gui_lambda.value = 0.7
    d.gui_weights[0].value = 0.6  # the other weight follows
    settle(d)
    assert [round(h.value, 6) for h in d.gui_weights[:2]] == [0.6, 0.4]
    d._on_flip()
    settle(d)
    assert [round(h.value, 6) for h in d.gui_weights[:2]] == [0.4, 0.6]
    d.gui_weights[0].value = 0.7
    settle(d)
    assert "pretrained `vdp-2mode-flipped`, trained for these settings" in d.gui_status.content
    d._on_flip()
    settle(d)
    assert "pretrained `vdp-2mode`, trained for these settings" in d.gui_status.content


def test_dashboard_robustness_messages(dashboard):
    d = dashboard
    d.gui_weights[0].value = 1.0  # -> (1, 0)
    settle(d)
    d.gui_weights[0].value = 0.0  # all zero: refused
    settle(d)
    assert "cannot all be zero" in d.gui_message.content
    assert [h.value for h in d.gui_weights[:2]] == [1.0, 0.0]
    d.gui_lambda.value = float("nan")
    settle(d)
    assert "lambda must be a finite number" in d.gui_message.content
    assert d.gui_lambda.value == 0.7  # reverted to the last good value
    d.gui_seed.value = -5
    settle(d)
    assert "seed must be an integer" in d.gui_message.content and d.gui_seed.value == 0


def test_dashboard_scenario_switch_resets_the_controls(dashboard):
    d = dashboard
    d.gui_scenario.value = "tracking-4mode-lam30"
    settle(d)
    assert d.gui_lambda.value == 30.0 and d.gui_lambda.max >= 300
    assert [h.visible for h in d.gui_weights] == [True] * 4 and not d.gui_flip.visible
    assert [round(h.value, 6) for h in d.gui_weights] == [0.4, 0.3, 0.2, 0.1]
    assert "no CALM pair" not in d.gui_status.content and "pair**: none" in d.gui_status.content
    d.gui_scenario.value = "boeing747-2mode"
    settle(d)
    assert d.gui_dim_x.visible and d.gui_dim_x.options == ("u", "w", "q", "theta")
    d.gui_dim_y.value = "theta"
    settle(d)
    assert "slice (u, theta)" in d.plot_landscape.figure.layout.title.text


def test_dashboard_system_variant(dashboard):
    d = dashboard
    assert d.gui_system.options == ("vdp", "vdp-literal")
    d.gui_system.value = "vdp-literal"
    settle(d)
    assert "settings: vdp-literal, lambda 0.7" in d.gui_status.content
    assert "not trained for these settings" in d.gui_status.content


def test_scene_draws_every_system_and_replays():
    viser = pytest.importorskip("viser")
    from calm_viz.app.scene import MAX_SWING, SystemScene, poses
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
        scene.play(True)
        frame = scene.frame
        time.sleep(0.3)
        assert scene.frame != frame  # the replay advances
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


def test_serve_binds_localhost_and_prints_the_url(capsys):
    from calm_viz.app.server import serve
    server, dash = serve(port=0, scenario="pendulum-2mode", block=False, autoplay=False,
                         session_kw=dict(pretrained=FakeIndex([]), **FAST))
    try:
        assert server.get_host() == "127.0.0.1"
        assert f"http://127.0.0.1:{server.get_port()}/" in capsys.readouterr().out
        assert dash.worker.wait_idle(60)
    finally:
        dash.close()
        server.stop()
