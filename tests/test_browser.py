"""Real-browser tests of the dashboard: Playwright driving Debian's Chromium (/usr/bin/chromium, never
`playwright install`).

Without /usr/bin/chromium or playwright these skip, unless CALM_VIZ_REQUIRE_BROWSER=1 (set by
.ci/run), where a missing browser is a failure. Screenshots go to tests/screenshots/.
"""

from __future__ import annotations

import os
import re
import time
from pathlib import Path

import numpy as np
import pytest
from commands import run_printed
from conditions import drain_callbacks, wait_for

pytestmark = pytest.mark.browser

CHROMIUM = "/usr/bin/chromium"
ARGS = ["--headless", "--no-sandbox", "--disable-gpu", "--disable-quic", "--no-first-run",
        "--disable-background-networking", "--disable-component-update", "--disable-sync"]
SHOTS = Path(__file__).parent / "screenshots"
REQUIRE = os.environ.get("CALM_VIZ_REQUIRE_BROWSER") == "1"


def _need_browser():
    problem = None
    if not os.path.exists(CHROMIUM):
        problem = f"{CHROMIUM} is missing (apt-get install chromium)"
    else:
        try:
            import playwright.sync_api  # noqa: F401
        except ImportError:
            problem = "playwright is not installed (pip install playwright; never `playwright install`)"
    if problem:
        if REQUIRE:
            pytest.fail(f"CALM_VIZ_REQUIRE_BROWSER=1 but {problem}")
        pytest.skip(problem)


@pytest.fixture(scope="module")
def browser():
    _need_browser()
    from playwright.sync_api import sync_playwright
    with sync_playwright() as p:
        b = p.chromium.launch(executable_path=CHROMIUM, headless=True, args=ARGS)
        yield b
        b.close()


def start(scenario: str, **kw):
    import viser

    from calm_viz.app.server import Dashboard
    from calm_viz.app.session import set_torch_threads
    set_torch_threads(1)
    server = viser.ViserServer(host="127.0.0.1", port=0, verbose=False)
    # refining off: these tests are about the page and its inputs, and a refinement (about 10 s, 20 s and
    # more under the suite's load) made cases that wait for the job thread to be idle time out (the lambda
    # box fuzz: 20 s a case); refining in the dashboard is tested in tests/test_app.py
    kw["session_kw"] = {"refine": False, **(kw.get("session_kw") or {})}
    dash = Dashboard(server, scenario, **{"autoplay": False, "auto_train": False, **kw})
    assert dash.worker.wait_idle(60)
    return server, dash


@pytest.fixture(scope="module")
def _pendulum_server():
    server, dash = start("pendulum-2mode")
    yield dash
    dash.close()
    server.stop()


@pytest.fixture
def pendulum(_pendulum_server):
    """The shared pendulum-2mode dashboard, back at the preset's settings and idle."""
    dash = _pendulum_server
    dash.worker.stop()
    assert dash.worker.wait_idle(60)
    dash.gui_scenario.value = "pendulum-2mode"
    dash._sync(lambda: (dash._write_lambda(45.0), dash._write_weights([0.3, 0.7])))
    from calm_viz.app.worker import Evaluate
    dash.post(Evaluate)  # posted at once: wait_idle covers it
    assert dash.worker.wait_idle(60)
    return dash


SHRINK_SCENE = "canvas { width: 1px !important; height: 1px !important; }"
"""Software WebGL redraws the 3-D scene continuously, a full core per tab; tests that do not look at
the scene shrink its canvas so the plots get the CPU."""


class Page:
    """One browser tab on the dashboard, offline: every request not to the server is aborted."""

    def __init__(self, browser, dash, *, scene: bool = False):
        self.dash = dash
        port = dash.server.get_port()
        self.blocked: list[str] = []
        self.context = browser.new_context(viewport={"width": 1400, "height": 1000})

        def route(r):
            if r.request.url.startswith(f"http://127.0.0.1:{port}"):
                r.continue_()
            else:
                self.blocked.append(r.request.url)
                r.abort()

        self.context.route("**/*", route)
        self.page = self.context.new_page()
        self.page.goto(f"http://127.0.0.1:{port}/")
        self.page.wait_for_function("() => !document.body.innerText.includes('Connecting...')", timeout=30000)
        self.page.wait_for_function("() => window.Plotly && document.querySelector('.js-plotly-plot .main-svg')",
                                    timeout=30000)
        if not scene:
            self.hide_scene()

    def hide_scene(self) -> None:
        self.page.add_style_tag(content=SHRINK_SCENE)

    def tab(self, name: str) -> None:
        self.page.get_by_role("tab", name=name, exact=True).click()
        self.wait_title(name[:-1] if name.endswith("s") else name)

    def wait_title(self, prefix: str, contains: str = "", timeout: float = 30000) -> str:
        """Wait until a rendered plot's title starts with ``prefix`` and contains ``contains``."""
        js = """([p, c]) => Array.from(document.querySelectorAll('.js-plotly-plot .gtitle'))
                  .some(e => e.textContent.startsWith(p) && e.textContent.includes(c))"""
        self.page.wait_for_function(js, arg=[prefix, contains], timeout=timeout)
        return self.title(prefix)

    def title(self, prefix: str) -> str:
        return self.page.evaluate("""p => { const e = Array.from(document.querySelectorAll('.js-plotly-plot .gtitle'))
                                     .find(e => e.textContent.startsWith(p)); return e ? e.textContent : null }""", prefix)

    def plot_data(self, prefix: str) -> list[dict]:
        """The traces the browser holds for the plot titled ``prefix`` (decoded arrays)."""
        return self.page.evaluate("""p => {
            const gd = Array.from(document.querySelectorAll('.js-plotly-plot'))
                .find(g => { const t = g.querySelector('.gtitle'); return t && t.textContent.startsWith(p) });
            const arr = a => a == null ? null : Array.from(a, v => (typeof v === 'object' && v !== null) ? Array.from(v) : v);
            return gd._fullData.map(t => ({type: t.type, name: t.name, x: arr(t.x), y: arr(t.y), z: arr(t.z)}));
        }""", prefix)

    def text(self) -> str:
        return self.page.evaluate("() => document.body.innerText")

    def wait_text(self, needle: str, timeout: float = 30000) -> None:
        self.page.wait_for_function("n => document.body.innerText.includes(n)", arg=needle, timeout=timeout)

    def slider(self, handle):
        return self.page.locator(f'[id="{handle._impl.uuid}"]').get_by_role("slider")

    def number_box(self, handle):
        return self.page.locator(f'[id="{handle._impl.uuid}"]').locator("xpath=..").locator(
            "input:not([type=hidden])").first

    def text_box(self, handle):
        """A text input: its label has for=UUID, the input sits in the same row."""
        return self.page.locator(f'label[for="{handle._impl.uuid}"]').locator("xpath=ancestor::div[2]").locator(
            "input").first

    def slider_value(self, handle) -> float:
        return float(self.page.evaluate("s => document.querySelector(s).value",
                                        f'[id="{handle._impl.uuid}"] input[type=hidden]'))

    def shot(self, name: str) -> None:
        SHOTS.mkdir(exist_ok=True)
        self.page.screenshot(path=str(SHOTS / f"{name}.png"))

    def settled(self) -> None:
        """Everything this page sent has run on the server, and its lambda box shows the server's value
        (a reply still on its way would overwrite what is typed next)."""
        from playwright.sync_api import expect

        drain_callbacks(self.dash.server)
        assert self.dash.worker.wait_idle(60)
        expect(self.text_box(self.dash.gui_lambda_text)).to_have_value(self.dash.gui_lambda_text.value, timeout=30000)

    def close(self):
        self.context.close()


def test_page_loads_offline_and_every_tab_renders(browser, pendulum):
    page = Page(browser, pendulum, scene=True)
    try:
        assert page.page.locator("canvas").count() >= 1  # the 3-D scene
        page.page.get_by_role("tab", name="Landscape", exact=True).click()
        page.wait_title("Landscape")
        pendulum.gui_play.value = True
        close = page.page.locator(".mantine-Notification-closeButton")  # "Software WebGL rendering detected"
        if close.count():
            close.first.click()
        played = pendulum.scene.frames_played
        wait_for(lambda: pendulum.scene.frames_played > played + 10, what="the replay to play")  # for the shot
        page.shot("dashboard")
        pendulum.gui_play.value = False
        page.hide_scene()
        for tab, prefix in (("Trajectories", "Trajectory"), ("Landscape", "Landscape"), ("Pareto", "Pareto"),
                            ("Training", "Training")):
            page.page.get_by_role("tab", name=tab, exact=True).click()
            title = page.wait_title(prefix)
            if tab == "Training":  # the pair on display, pretrained: how it was trained, no curve stored
                assert "CALM (pendulum-2mode) was trained offline (budget fast, seed 0" in title, title
            else:
                assert page.plot_data(prefix), tab
            page.shot(f"tab-{tab.lower()}")
        assert "pretrained" in page.text() or "not trained for these settings" in page.text()
        # a number beside every weight slider, showing its weight; lambda's is the "lambda =" box
        for handle in pendulum.gui_weights[:2]:
            box = page.number_box(handle)
            assert box.is_visible() and float(box.input_value()) == pytest.approx(handle.value)
        assert not page.number_box(pendulum.gui_lambda).is_visible()
        assert page.text_box(pendulum.gui_lambda_text).input_value() == f"{pendulum.gui_lambda.value:g}"
        assert page.blocked == []  # nothing was fetched from outside (and it would have failed)
    finally:
        page.close()


def test_lambda_slider_changes_the_pareto_plot_and_the_status_in_every_tab(browser, pendulum):
    a, b = Page(browser, pendulum), Page(browser, pendulum)
    try:
        a.tab("Pareto")
        b.tab("Pareto")
        before = a.wait_title("Pareto", contains="lambda = 45,")
        status_before = a.text()
        step = pendulum.gui_lambda.step
        slider = a.slider(pendulum.gui_lambda)
        slider.focus()
        slider.press("ArrowRight")
        value = f"{45 + step:g}"
        after = a.wait_title("Pareto", contains=f"lambda = {value},", timeout=30000)
        assert after != before
        a.wait_text(f"lambda {value}, weights", timeout=30000)
        assert "bound at these settings" in a.text() or "not trained for these settings" in a.text()
        assert a.text() != status_before
        curves = {t["name"]: t for t in a.plot_data("Pareto")}
        assert {"threshold + linear", "periodic + linear"} <= set(curves)
        assert any(name.startswith("best threshold + linear") for name in curves)
        assert any(name.startswith("PPO + linear") for name in curves)  # kept off the preset lambda
        assert any(name.startswith("iso-cost J") for name in curves)
        a.shot("lambda-moved")
        # the second tab follows: its slider, its Pareto plot and its status
        b.wait_title("Pareto", contains=f"lambda = {value},", timeout=30000)
        b.page.wait_for_function("([s, v]) => document.querySelector(s).value == v",
                                 arg=[f'[id="{pendulum.gui_lambda._impl.uuid}"] input[type=hidden]', value], timeout=30000)
        b.wait_text(f"lambda {value}, weights", timeout=30000)
        # typed lambda: scientific notation is parsed on the server, a negative one is refused with a message
        a.settled()
        box = a.text_box(pendulum.gui_lambda_text)
        box.fill("1e-3")
        box.press("Enter")
        for page in (a, b):
            page.wait_title("Pareto", contains="lambda = 0.001,", timeout=30000)
        assert pendulum.session.settings.lam == 0.001
        a.settled()
        box.fill("-5")
        box.press("Enter")
        for page in (a, b):
            page.wait_text("lambda must be a finite number in 0..500", timeout=30000)
        assert pendulum.session.settings.lam == 0.001
        # a flip in one tab shows in the other
        a.settled()
        a.page.get_by_role("button", name="Flip weights", exact=True).click()
        b.wait_text("weights (0.70, 0.30)", timeout=30000)
        b.shot("second-tab")
    finally:
        a.close()
        b.close()


def test_arrow_keys_on_a_slider_step_it_and_leave_the_3d_camera_alone(browser, pendulum):
    """viser's client turns the 3-D camera on the arrow keys wherever they are pressed, except in form
    fields; a slider is not one, so ArrowRight on lambda's slider also turned the view (and redrew the
    scene: calm_viz.app.keys). Held on the slider, the key steps lambda and the camera the server sees
    stays; pressed on the page itself it still turns the camera. Fails without keep_keys_in_controls
    (mutation: its call left out of Dashboard)."""
    page = Page(browser, pendulum, scene=True)
    try:
        clients = pendulum.server.get_clients()
        client = clients[max(clients)]  # this page's (the newest)
        camera = lambda: np.asarray(client.camera.wxyz, dtype=float).copy()  # noqa: E731
        time.sleep(0.5)
        before = camera()
        slider = page.slider(pendulum.gui_lambda)
        slider.focus()
        page.page.keyboard.down("ArrowRight")
        time.sleep(0.4)
        page.page.keyboard.up("ArrowRight")
        wait_for(lambda: pendulum.gui_lambda.value > 45.0, what="lambda to step")
        page.settled()
        time.sleep(0.5)  # a turning camera would have been sent by now (viser sends it as it moves)
        assert np.allclose(camera(), before), (camera(), before)
        page.page.evaluate("() => document.activeElement.blur()")
        page.page.keyboard.down("ArrowRight")
        time.sleep(0.4)
        page.page.keyboard.up("ArrowRight")
        wait_for(lambda: not np.allclose(camera(), before), what="the camera to turn on a key pressed on the page")
    finally:
        page.close()


@pytest.mark.slow
def test_the_replay_holds_while_the_pointer_is_on_the_panels_and_plays_over_the_scene(browser):
    """The pointer on the controls holds the replay (the tab's word renewed past POINTER_HOLD_S), the
    pointer on the 3-D scene lets it play; fails without hold_replay_on_panels in Dashboard."""
    from calm_viz.app.scene import POINTER_HOLD_S
    server, dash = start("pendulum-2mode", autoplay=True)
    page = Page(browser, dash, scene=True)
    wait = page.page.wait_for_timeout  # not time.sleep: the page's requests pass Page's route handler

    def frames_in(ms: int) -> int:
        f0 = dash.scene.frames_played
        wait(ms)
        return dash.scene.frames_played - f0
    try:
        page.settled()
        scene = page.page.locator("canvas").first.bounding_box()
        page.page.mouse.move(scene["x"] + scene["width"] / 2, scene["y"] + scene["height"] / 2)
        assert frames_in(1500) >= 5  # 6 frames a second
        thumb = page.slider(dash.gui_lambda).bounding_box()
        page.page.mouse.move(thumb["x"] + thumb["width"] / 2, thumb["y"] + thumb["height"] / 2)
        wait(500)
        assert dash.scene.held
        assert frames_in(int(1000 * (POINTER_HOLD_S + 1.5))) == 0  # held past one word's hold: renewed
        page.page.mouse.move(scene["x"] + scene["width"] / 2, scene["y"] + scene["height"] / 2)
        wait(500)
        assert not dash.scene.held and frames_in(1500) >= 5
    finally:
        page.close()
        dash.close()
        server.stop()


@pytest.mark.long  # about 14 s; CI runs it after the default suite
def test_interleaved_presses_leave_every_tab_equal_to_the_server(browser, pendulum):
    """Weight and lambda pressed 5 ms apart, 20 times: every tab ends showing the server's values."""
    a, b = Page(browser, pendulum), Page(browser, pendulum)
    try:
        d = pendulum
        js = """async ([w, l, key]) => {
            const thumb = id => document.querySelector(`[id="${id}"] [role=slider]`);
            const press = el => { el.focus(); el.dispatchEvent(new KeyboardEvent('keydown', {key, bubbles: true})); };
            press(thumb(w));
            await new Promise(r => setTimeout(r, 5));
            press(thumb(l)); }"""
        for i in range(20):
            key = "ArrowRight" if i % 2 == 0 else "ArrowLeft"
            a.page.evaluate(js, [d.gui_weights[0]._impl.uuid, d.gui_lambda._impl.uuid, key])
            time.sleep(0.03 * (i % 4))  # the next pair arrives while this one is in flight, or just after
        a.settled()
        server = [d.gui_lambda.value] + [h.value for h in d.gui_weights[:2]]
        for page in (a, b):
            def shown(page=page):
                return [page.slider_value(h) for h in (d.gui_lambda, d.gui_weights[0], d.gui_weights[1])]
            wait_for(lambda: np.allclose(shown(), server, rtol=1e-6, atol=1e-9), what=f"a tab to show {server}")
        assert abs(sum(server[1:]) - 1) < 1e-9 and d.session.settings.weights == tuple(server[1:])
    finally:
        a.close()
        b.close()


def test_results_table_equals_calm_viz_evaluate(browser, pendulum, capsys):
    import json

    from calm_viz import pretrained
    from calm_viz.cli import main
    from calm_viz.scenarios import get_scenario
    page = Page(browser, pendulum)
    try:
        page.page.get_by_role("tab", name="Results", exact=True).click()
        page.wait_text("full stage: 200 common episodes, seed 0", timeout=30000)
        text = page.text()
        entry = pretrained.find_pretrained(get_scenario("pendulum-2mode"))
        ckpt = pretrained.checkpoint_path(entry)
        for row, sched, est in (("CALM (pendulum-2mode)", f"checkpoint:{ckpt}", f"checkpoint:{ckpt}"),
                                ("always + linear", "always", "linear")):
            assert main(["evaluate", "--scenario", "pendulum-2mode", "--scheduler", sched, "--estimator", est,
                         "--episodes", "200", "--seed", "0", "--json"]) == 0
            ref = json.loads(capsys.readouterr().out)
            line = next(ln for ln in text.splitlines() if ln.startswith(row))
            mean, half = map(float, re.search(r"([\d.]+) ± ([\d.]+)", line).groups())
            decimals = len(re.search(r"± ([\d.]+)", line).group(1).partition(".")[2])
            assert mean == pytest.approx(round(ref["cost_mean"], decimals), abs=1.01 * 10 ** -decimals), row
            assert half == pytest.approx(round(ref["cost_ci95"], decimals), abs=1.01 * 10 ** -decimals), row
        page.shot("results")
    finally:
        page.close()


def _transmit_by_mode(traces: list[dict]) -> list[float]:
    """Mean P(transmit) of the heatmap at each mode's visited errors, from the data the browser holds."""
    from calm_viz.figures import landscape_at
    heat = next(t for t in traces if t["type"] == "heatmap")
    land = {"e1": np.array(heat["x"]), "e2": np.array(heat["y"]), "prob": np.array(heat["z"])}
    out = []
    for t in traces:
        if t["type"] == "scattergl" and t["name"].startswith("mode"):
            out.append(float(landscape_at(land, np.stack([t["x"], t["y"]], axis=1)).mean()))
    return out


def _shares(title: str) -> dict[int, float]:
    """Mode -> percent of its visited errors sent, read from a landscape title."""
    return {int(k): float(p) for p, k in re.findall(r"(\d+)% of mode (\d+)", title)}


@pytest.fixture(scope="module")
def flipped_backend(tmp_path_factory):
    """A pretrained backend with a pendulum-2mode pair trained for the flipped weights (0.7, 0.3): the
    shipped one if the index has it; else, with CALM_VIZ_TRAIN_MISSING=1, one trained now (fast budget)."""
    from types import SimpleNamespace

    from calm_viz import pretrained
    from calm_viz.scenarios import get_scenario
    flipped = get_scenario("pendulum-2mode", weights=[0.7, 0.3])
    if pretrained.find_pretrained(flipped) is not None:
        return None
    if os.environ.get("CALM_VIZ_TRAIN_MISSING") != "1":
        pytest.skip("no pretrained pendulum-2mode pair for weights (0.7, 0.3) yet (set CALM_VIZ_TRAIN_MISSING=1)")
    from calm_viz.train import get_budget, train_and_save
    path = tmp_path_factory.mktemp("flipped") / "pendulum-2mode-w0.7.safetensors"
    train_and_save(flipped, get_budget("fast"), path, seed=0)
    extra = {"name": "pendulum-2mode-w0.7", "kind": "calm", "checkpoint": str(path),
             "scenario_record": flipped.to_dict()}
    return SimpleNamespace(load_index=lambda: pretrained.load_index() + [extra], load_entry=pretrained.load_entry)


def test_flip_on_pendulum_loads_the_flipped_pair_at_once_and_the_shares_swap(browser, flipped_backend, request):
    if flipped_backend is None:  # the shipped index has the flipped pair: the shared server, at the preset
        server, dash = None, request.getfixturevalue("pendulum")
    else:  # a server of its own, on the backend with the pair trained now
        server, dash = start("pendulum-2mode", session_kw={"pretrained": flipped_backend})
    page = Page(browser, dash)
    try:
        page.tab("Landscape")
        shown = page.wait_title("Landscape: CALM (pendulum-2mode)")
        before = _shares(shown)
        assert re.search(r"transmits on \d+% of mode 1 \(w 0\.30\), \d+% of mode 2", shown), shown  # as it reads
        assert before[1] > 90 and before[2] < 10, before  # weights (0.3, 0.7): the unlikely mode 1 is sent
        page.shot("pendulum-before-flip")
        page.settled()
        n = len(dash.session.timings)
        t0 = time.perf_counter()
        page.page.get_by_role("button", name="Flip weights", exact=True).click()
        title = page.wait_title("Landscape: CALM (", contains="mode 1 (w 0.70)", timeout=30000)
        elapsed = time.perf_counter() - t0
        quick = next(t for t in list(dash.session.timings)[n:] if t["stage"] == "quick")
        page.wait_text("trained for these settings", timeout=30000)
        assert "nearest" not in title and dash.session.current.source == "pretrained"
        after = _shares(title)
        page.shot("pendulum-after-flip")
        assert after[1] < 10 and after[2] > 90, after  # the likely mode is now mode 1: its errors stay silent
        # how fast is benchmarks/dashboard.py's to measure (on an idle machine); here it is only printed
        print(f"flip: server {quick['total_s']:.3f} s, click to painted {elapsed:.3f} s")
    finally:
        page.close()
        if server is not None:
            dash.close()
            server.stop()


@pytest.mark.slow
def test_train_shows_progress_and_stop_stops_it(browser, pendulum):
    page = Page(browser, pendulum)
    try:
        page.tab("Training")
        pendulum.gui_budget.value = "paper"  # long enough to join and stop it; Stop keeps the best pair so far
        page.settled()
        page.page.get_by_role("button", name="Train", exact=True).click()
        page.wait_text("iterations, ETA", timeout=30000)
        page.page.wait_for_function(
            "() => Array.from(document.querySelectorAll('[role=progressbar]')).some(e => +e.getAttribute('aria-valuenow') > 0)",
            timeout=30000)
        page.wait_title("Training", contains="iterations, phase", timeout=30000)
        assert page.page.get_by_role("button", name="Stop", exact=True).is_enabled()
        page.shot("training")
        # a tab that joins mid-training sees the current state
        late = Page(browser, pendulum)
        try:
            late.wait_text("iterations, ETA", timeout=30000)
            late.tab("Training")
            late.wait_title("Training", contains="iterations, phase", timeout=30000)
            assert late.page.get_by_role("button", name="Stop", exact=True).is_enabled()
            assert not late.page.get_by_role("button", name="Train", exact=True).is_enabled()
        finally:
            late.close()
        assert pendulum.worker.running == "train"
        page.page.get_by_role("button", name="Stop", exact=True).click()
        page.wait_text("training stopped", timeout=30000)
        assert pendulum.session.stop_latency_s < 1.0  # from the Stop reaching the server to training returning
        page.wait_text("trained now", timeout=30000)
        pendulum.gui_budget.value = "fast"
        page.page.wait_for_function(
            "() => { const b = Array.from(document.querySelectorAll('button')).find(b => b.innerText.trim() == 'Train');"
            " return b && !b.disabled }", timeout=30000)
        assert pendulum.session.current.source == "trained now"
        # the run is kept: listed, preferred after a switch away and back, re-selectable, savable
        page.wait_text("stopped after", timeout=30000)
        (run,) = pendulum.session.runs.all()
        assert run.status == "stopped" and 0 < run.done < run.total
        pendulum.gui_scenario.value = "vdp-2mode"
        page.wait_text("settings: vdp, lambda 0.7", timeout=30000)
        pendulum.gui_scenario.value = "pendulum-2mode"
        page.wait_text(f"trained now (run #{run.id}), trained for these settings", timeout=30000)
        page.page.get_by_role("button", name="Load pretrained", exact=True).click()
        page.wait_text("pretrained pendulum-2mode, trained for these settings", timeout=30000)
        page.settled()
        page.page.get_by_text("Runs of this session").click()
        page.page.get_by_role("button", name="Use run", exact=True).click()
        page.wait_text(f"trained now (run #{run.id})", timeout=30000)
        import tempfile
        pendulum.session.runs.runs_dir = Path(tempfile.mkdtemp(prefix="calm-viz-runs-"))
        page.page.get_by_role("button", name="Save run", exact=True).click()
        page.wait_text("saved #1", timeout=30000)
        assert run.saved_to is not None and run.saved_to.exists()
        from calm_viz.cli import main
        assert main(["evaluate", "--scenario", "pendulum-2mode", "--scheduler", f"checkpoint:{run.saved_to}",
                     "--estimator", f"checkpoint:{run.saved_to}", "--episodes", "8"]) == 0
        run.saved_to.unlink()
    finally:
        page.close()


LAMBDA_CORPUS = [
    # within the slider's range (pendulum-2mode: 0..500)
    "0", "45", "1e-3", "4.5E2", "500", " 12.5 ", "0.0", "1e-320", "+7", "0045", "45e0", "3.", ".5", "1_0",
    "499.999", "5E+2", "-0",
    # beyond it: refused, the slider's range stays
    "1e9", "1e12", "1e13", "500.0001", "501", "1e308", "1e400", "9" * 400, "1_000", "inf", "-inf", "Infinity",
    "-1", "-0.001", "-1e-9",
    # not numbers
    "nan", "NaN", "", " ", "abc", "1e", "e5", "1e-", ".", "-", "+", "0x10", "1/2", "2**10", "45,5", "45.5.5", "∞",
    "<script>alert(1)</script>", "None", "True", "[45]", '"45"', "45 45", "\u202e45", "٤٥٠٠", "4️⃣5", "１２",
    "'; DROP TABLE runs; --", "%s%n", "${7*7}", "1" * 999 + "x",
    # too long for a text box (the guard: at most 1000 characters)
    "7" * 1001,
]
"""Text typed into the lambda box (``٤٥٠٠``: Arabic digits, 4500; ``１２``: full-width 12, which Python
reads as a number: in range)."""


def _lambda_expected(text: str, top: float) -> float | None:
    """The lambda ``text`` must give (Python's float syntax, finite, in 0..top), or None: refused."""
    if len(text) > 1000:
        return None
    try:
        value = float(text)
    except ValueError:
        return None
    return value if np.isfinite(value) and 0.0 <= value <= top else None


def _lambda_generated(n: int, seed: int = 19) -> list[str]:
    """``n`` more strings from the pieces numbers are made of (signs, digits, points, exponents, spaces)."""
    import random
    rng = random.Random(seed)
    pieces = ["0", "1", "4", "5", "9", ".", "e", "E", "-", "+", " ", "_", "00", "e-3", "e12", "x", "٣"]
    return ["".join(rng.choice(pieces) for _ in range(rng.randint(1, 8))) for _ in range(n)]


def _type_lambda(page, dash, text: str, keystrokes: bool):
    """Type ``text`` into the lambda box (the first characters one keystroke each when ``keystrokes``,
    so intermediate text arrives as it does while typing), then the whole text; return the lambda the
    server holds once it has handled the text, or raise ValueError with its refusal."""
    box = page.text_box(dash.gui_lambda_text)

    def send(typed: str, type_it=box.fill) -> int:
        """Type; once the server has the text and its callbacks have run: the messages seen before."""
        seen = dash.message_count
        type_it(typed)
        if len(typed) > 1000:  # the guard refuses it before the dashboard sees it
            wait_for(lambda: dash.message_count > seen, what="the guard's message")
        else:
            wait_for(lambda: dash.gui_lambda_text.value == typed, what=f"the server to get {typed[:40]!r}")
        page.settled()  # callbacks run, and the box shows the server's text (the guard snaps a refused one back)
        return seen
    if dash.gui_lambda_text.value in (text, text[:-1], ""):  # each text sent must change the box, to be seen
        send("#")
    if keystrokes and 1 < len(text) < 30:
        box.fill("")
        send(text[:-1], box.press_sequentially)
    seen = send(text)
    refusals = [t for _, t in dash.messages_since(seen) if "lambda" in t and ("must be" in t or "characters" in t)]
    if refusals:
        raise ValueError(refusals[-1])
    return dash.gui_lambda.value


def _lambda_fuzz(browser, dash, corpus: list[str], capfd) -> None:
    import fuzzing
    page = Page(browser, dash)
    slider = (dash.gui_lambda.min, dash.gui_lambda.max, dash.gui_lambda.step)
    assert slider == (0.0, 500.0, 0.5)
    tally = fuzzing.Tally()

    def check(expected):
        def verify(lam):
            assert lam == expected, (lam, expected)
            assert dash.session.settings.lam == expected
        return verify
    try:
        for i, text in enumerate(corpus):
            expected = _lambda_expected(text, slider[1])
            case = fuzzing.Case(f"lambda box {text[:60]!r}", lambda: _type_lambda(page, dash, text, keystrokes=i % 2 == 0),
                                None if expected is not None else "lambda", ("lambda must be", "1000 characters"),
                                accept=(ValueError,), check=check(expected))
            tally.run("lambda box", case)
            assert (dash.gui_lambda.min, dash.gui_lambda.max, dash.gui_lambda.step) == slider, text
            assert 0.0 <= dash.gui_lambda.value <= slider[1]
        # the slider in the page kept its range, and one step moves it by one step
        handle = page.slider(dash.gui_lambda)
        assert float(handle.get_attribute("aria-valuemax")) == 500.0
        assert _type_lambda(page, dash, "45", keystrokes=False) == 45.0
        handle.focus()
        handle.press("ArrowRight")
        wait_for(lambda: dash.gui_lambda.value != 45.0, what="one slider step")
        assert dash.gui_lambda.value == 45.5 and dash.gui_lambda_text.value == "45.5"
    finally:
        page.close()
    out, err = capfd.readouterr()
    with capfd.disabled():
        print("\n" + tally.table())
    assert "Traceback" not in out + err, (out + err)[-3000:]
    tally.assert_clean("lambda box", at_least=len(corpus))


LAMBDA_QUICK = ["4.5E2", "１２", "501", "<script>alert(1)</script>", "7" * 1001]
"""One string of each kind (in the slider's range, written oddly; beyond it; not a number; too long) for the
default suite; the whole :data:`LAMBDA_CORPUS` runs under ``long`` (CI), 1,000 strings under ``slow``."""


def test_lambda_box_fuzz_corpus(browser, pendulum, capfd):
    """The corpus typed into the real page: what is in the slider's range is applied, everything else
    is refused with a message, the slider's range never changes, and nothing prints a traceback."""
    assert set(LAMBDA_QUICK) <= set(LAMBDA_CORPUS)
    _lambda_fuzz(browser, pendulum, LAMBDA_QUICK, capfd)


@pytest.mark.long  # about 80 s: 64 strings; CI runs it after the default suite
def test_lambda_box_fuzz_whole_corpus(browser, pendulum, capfd):
    _lambda_fuzz(browser, pendulum, LAMBDA_CORPUS, capfd)


@pytest.mark.slow
@pytest.mark.timeout(3600)  # 1,000 strings typed, about 0.6 s each
def test_lambda_box_fuzz_generated(browser, pendulum, capfd):
    _lambda_fuzz(browser, pendulum, LAMBDA_CORPUS + _lambda_generated(1000 - len(LAMBDA_CORPUS)), capfd)
def _heat(traces: list[dict]) -> dict:
    heat = next(t for t in traces if t["type"] == "heatmap")
    return {"e1": np.array(heat["x"]), "e2": np.array(heat["y"]), "prob": np.array(heat["z"], dtype=float)}


def _at_mode(traces: list[dict], land: dict, mode: int) -> float:
    """Mean P(transmit) of the heatmap at the (projected) visited errors of ``mode`` (1-based)."""
    from calm_viz.figures import landscape_at
    pts = [np.stack([t["x"], t["y"]], axis=1) for t in traces
           if t["type"] == "scattergl" and t["name"].startswith(f"mode {mode} ") and len(t["x"])]
    return float(landscape_at(land, np.concatenate(pts)).mean())


@pytest.mark.long  # about 12 s; CI runs it after the default suite
def test_boeing_slice_follows_the_likely_mode_across_a_flip_on_fixed_axes(browser):
    """boeing747-2mode: the 4-D landscape is cut through the likely mode's mean visited error and says
    so; after Flip it cuts through the other mode, now the likely one (its errors sit on the silent side
    of the slice), on the same axes."""
    server, dash = start("boeing747-2mode")
    page = Page(browser, dash)
    try:
        page.tab("Landscape")
        title = page.wait_title("Landscape", contains="slice through mode 2's")
        assert "(w 0.70, the likely mode)" in title
        before = page.plot_data("Landscape")
        land = _heat(before)
        assert _at_mode(before, land, 2) < 0.5 < _at_mode(before, land, 1)  # the likely mode: silent
        page.shot("boeing-before-flip")
        page.settled()
        page.page.get_by_role("button", name="Flip weights", exact=True).click()
        title = page.wait_title("Landscape", contains="slice through mode 1's", timeout=30000)
        assert "(w 0.70, the likely mode)" in title
        after = page.plot_data("Landscape")
        flipped = _heat(after)
        assert _at_mode(after, flipped, 1) < 0.5 < _at_mode(after, flipped, 2)  # the inversion, readable
        assert (flipped["prob"] > 0.5).mean() < 0.9  # the slice is not all transmit
        np.testing.assert_array_equal(flipped["e1"], land["e1"])  # the same axes before and after
        np.testing.assert_array_equal(flipped["e2"], land["e2"])
        page.shot("boeing-after-flip")
    finally:
        page.close()
        dash.close()
        server.stop()


@pytest.mark.long  # about 9 s: a dashboard of its own; CI runs it after the default suite
def test_a_1d_scenario_draws_p_transmit_against_e_with_each_modes_errors(browser):
    """examples/cases/scalar-bimodal.toml (no pair: offset + threshold stands in): the landscape is
    P(transmit) against e, no second axis, with each mode's errors below it; the unlikely mode's errors
    are where it transmits."""
    from calm_viz.scenarios import load_scenario_file, register_scenario
    register_scenario(load_scenario_file(Path(__file__).resolve().parent.parent / "examples/cases/scalar-bimodal.toml"))
    server, dash = start("scalar-bimodal")
    page = Page(browser, dash)
    try:
        page.tab("Landscape")
        page.wait_title("Landscape: offset + threshold (closed form)")
        traces = page.plot_data("Landscape")
        assert not [t for t in traces if t["type"] == "heatmap"]
        (line,) = [t for t in traces if t["name"] == "P(transmit)"]
        e, prob = np.array(line["x"]), np.array(line["y"])
        assert prob.min() < 0.5 < prob.max()
        layout = page.page.evaluate("""() => { const gd = Array.from(document.querySelectorAll('.js-plotly-plot'))
            .find(g => g.querySelector('.gtitle').textContent.startsWith('Landscape'));
            return {x: gd._fullLayout.xaxis.title.text, y: gd._fullLayout.yaxis.title.text,
                    ticks: gd._fullLayout.yaxis.ticktext}; }""")
        assert layout["x"] == "e[x1]" and layout["y"].startswith("P(transmit)") and "mode 1" in layout["ticks"]
        for mode, side in ((1, "sent"), (2, "silent")):  # mode 1 (w 0.30) is the unlikely one
            rows = [t for t in traces if t["name"].startswith(f"mode {mode} ") and t["x"]]
            assert rows, mode
            xs = np.concatenate([t["x"] for t in rows])
            p_at = np.interp(xs, e, prob)
            assert (p_at.mean() > 0.5) == (side == "sent"), (mode, p_at.mean())
        assert "offset + threshold" in page.text() and "closed form" in page.text()
        page.shot("scalar-bimodal-landscape")
    finally:
        page.close()
        dash.close()
        server.stop()


@pytest.mark.long  # about 14 s: the printed command runs in a new process; CI runs it after the default suite
def test_save_downloads_at_once_and_prints_a_command_that_runs_as_printed(browser, tmp_path):
    """Save run: the checkpoint arrives as a download (no link to click), and the message's command, run
    as printed from another folder, evaluates the run at its own settings; the HTML export downloads too."""
    from types import SimpleNamespace

    from playwright.sync_api import expect

    from calm_viz.checkpoint import new_pair
    from calm_viz.policies import Pair

    def quick_train(scenario, config, *, seed=0, init=None, callback=None, stop=None):
        report = {"phase": "scheduler", "done_iterations": 1, "total_iterations": 1, "fraction": 1.0, "J": 1.0}
        callback(report)
        pair = new_pair(scenario, hidden=8, layers=1)
        return SimpleNamespace(pair=Pair(pair.scheduler, pair.estimator, scenario, {}), history=[report],
                               status="finished", message="")
    server, dash = start("pendulum-2mode", session_kw={"train_fn": quick_train, "runs_dir": tmp_path / "runs"})
    page = Page(browser, dash)
    try:
        dash._sync(lambda: dash._write_lambda(33.0))
        page.settled()
        page.page.get_by_role("button", name="Train", exact=True).click()
        wait_for(lambda: len(dash.session.runs.all()) == 1, what="the run")
        page.settled()
        save = page.page.get_by_role("button", name="Save run", exact=True)
        if not save.is_visible():
            page.page.get_by_text("Runs of this session").click()
        expect(save).to_be_enabled(timeout=30000)  # the browser has the run: the click saves it
        wait_for(lambda: str(dash.gui_run.value).startswith("#"), what="the run in the Runs dropdown")
        try:
            with page.page.expect_download(timeout=30000) as download:
                save.click()
            assert download.value.suggested_filename.endswith(".safetensors")
        except Exception as exc:  # say what the dashboard answered instead, and what its guard refused
            from calm_viz.app.guard import guard_for_port
            guard = guard_for_port(dash.server.get_port())
            refused = None if guard is None else (dict(guard.counts), list(guard.rejections)[-3:])
            raise AssertionError(f"no download: {exc}; the dashboard said {list(dash.messages)[-5:]}; Save run "
                                 f"disabled on the server: {dash.gui_save_run.disabled}; guard: {refused}") from exc
        wait_for(lambda: dash.last_save_command is not None, what="the save")
        command = dash.last_save_command
        page.wait_text(f"evaluate it with: {command}", timeout=30000)  # the message shows it as it runs
        out = run_printed(command, tmp_path)
        assert "(pendulum, lambda 33, weights (0.30, 0.70)); the checkpoint" in out
        with page.page.expect_download(timeout=60000) as download:
            page.page.get_by_role("button", name="Download figures (HTML)", exact=True).click()
        assert download.value.suggested_filename.endswith(".html")
        assert not page.page.locator(".mantine-Notification-root a[download]").count()  # no toast link
    finally:
        page.close()
        dash.close()
        server.stop()


@pytest.mark.long  # about 9 s: a message's timer run out; CI runs it after the default suite
def test_an_old_message_fades_in_place_and_the_runs_buttons_below_it_stay_put(browser, pendulum, monkeypatch):
    """A message line that emptied itself 10 s after a message moved the Runs folder's buttons 75 px up,
    under a pointer about to click (a Save click in CI landed on nothing). It fades instead."""
    import calm_viz.app.server as srv
    page = Page(browser, pendulum)
    try:
        page.settled()
        page.page.get_by_text("Runs of this session").click()
        save = page.page.get_by_role("button", name="Save run", exact=True)
        save.wait_for(state="visible")
        monkeypatch.setattr(srv, "MESSAGE_TTL_S", 1.0)
        pendulum.show_message("training finished: pair ready, run #1 (pair trained for pendulum, lambda 33, "
                              "weights (0.30, 0.70)); evaluate it with: `calm-viz evaluate --scenario x`")
        shown = pendulum.gui_message.content
        page.wait_text("training finished: pair ready, run #1")
        time.sleep(0.3)  # the folder's opening and the message's layout are done
        before = save.bounding_box()
        wait_for(lambda: pendulum.gui_message.content != shown, what="the message's timer")
        time.sleep(1.0)  # the page has the new line
        assert save.bounding_box() == before
        assert "training finished: pair ready, run #1" in page.text()  # still there to read, dimmed
    finally:
        page.close()


@pytest.fixture(scope="module")
def conditioned_backend(tmp_path_factory):
    """The pretrained index with a pendulum-3mode conditioned pair: the shipped one if it has one; else
    an untrained one made here (it answers every setting in its box all the same)."""
    from types import SimpleNamespace

    from calm_viz import pretrained
    from calm_viz.baselines import start_offsets
    from calm_viz.conditioned import ConditionedPair, save_conditioned
    from calm_viz.scenarios import get_scenario
    s = get_scenario("pendulum-3mode")
    if pretrained.find_conditioned(s.with_weights([0.45, 0.35, 0.2])) is not None:
        return pretrained
    box = pretrained.conditioned_box("pendulum-3mode")
    pair = ConditionedPair(s, box, start_offsets(s)[0], hidden=16, layers=1, head_hidden=16)
    path = save_conditioned(pair, tmp_path_factory.mktemp("conditioned") / "pendulum-3mode-conditioned.safetensors")
    extra = {"name": "pendulum-3mode-conditioned", "kind": "conditioned", "checkpoint": str(path),
             "box": box.to_dict(), "metrics": {"at_dedicated": {}}, "scenario_record": s.to_dict()}
    return SimpleNamespace(load_index=lambda: pretrained.load_index() + [extra], load_entry=pretrained.load_entry,
                           load_conditioned_entry=pretrained.load_conditioned_entry)


def test_a_weight_change_no_dedicated_pair_matches_is_answered_by_the_conditioned_pair_without_training(
        browser, conditioned_backend):
    """pendulum-3mode with auto-train on: a weight no dedicated pair was trained for repaints the landscape
    from the conditioned pair bound there, at once; the status says so and nothing trains."""
    server, dash = start("pendulum-3mode", auto_train=True, session_kw={"pretrained": conditioned_backend})
    page = Page(browser, dash)
    try:
        page.tab("Landscape")
        page.wait_title("Landscape: CALM")
        page.settled()
        box = page.number_box(dash.gui_weights[0])
        box.fill("0.45")
        box.press("Enter")
        title = page.wait_title("Landscape: CALM conditioned (pendulum-3mode-conditioned)", contains="(w 0.45)",
                                timeout=30000)
        page.wait_text("conditioned pendulum-3mode-conditioned, bound at these settings (box: lambda 0.5..450",
                       timeout=30000)
        page.settled()
        assert "train" not in dash.worker.handled and "iterations, ETA" not in page.text()
        assert dash.session.current.source == "conditioned" and "mode 1 (w 0.45)" in title
        w = dash.session.settings.weights
        bound = dash.session.current.pair
        assert bound.meta["kind"] == "conditioned" and bound.meta["setting"]["weights"] == pytest.approx(list(w))
        page.shot("pendulum-3mode-conditioned")
    finally:
        page.close()
        dash.close()
        server.stop()
