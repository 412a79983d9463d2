"""Real-browser tests of the dashboard: Playwright driving Debian's Chromium (see shared/TESTING.md).

Without /usr/bin/chromium or playwright these skip, unless CALM_VIZ_REQUIRE_BROWSER=1 (set by
.ci/run), where a missing browser is a failure. Screenshots go to tests/screenshots/.
"""

from __future__ import annotations

import os
import time
from pathlib import Path

import numpy as np
import pytest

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


def start(scenario: str):
    import viser

    from calm_viz.app.server import Dashboard
    from calm_viz.app.worker import set_torch_threads
    set_torch_threads(1)
    server = viser.ViserServer(host="127.0.0.1", port=0, verbose=False)
    dash = Dashboard(server, scenario, autoplay=False)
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
    dash.gui_lambda.value = 45.0
    dash._sync(lambda: dash._write_weights([0.3, 0.7]))
    dash.post("evaluate")
    time.sleep(0.05)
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

    def shot(self, name: str) -> None:
        SHOTS.mkdir(exist_ok=True)
        self.page.screenshot(path=str(SHOTS / f"{name}.png"))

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
        time.sleep(1.0)
        page.shot("dashboard")
        pendulum.gui_play.value = False
        page.hide_scene()
        for tab, prefix in (("Trajectories", "Trajectory"), ("Landscape", "Landscape"), ("Pareto", "Pareto"),
                            ("Training", "Training")):
            page.page.get_by_role("tab", name=tab, exact=True).click()
            title = page.wait_title(prefix)
            assert page.plot_data(prefix), tab
            page.shot(f"tab-{tab.lower()}")
            assert title
        assert "pretrained" in page.text() or "not trained for these settings" in page.text()
        assert page.blocked == []  # nothing was fetched from outside (and it would have failed)
    finally:
        page.close()


def test_lambda_slider_changes_the_pareto_plot_and_the_status_in_every_tab(browser, pendulum):
    a, b = Page(browser, pendulum), Page(browser, pendulum)
    try:
        a.tab("Pareto")
        b.tab("Pareto")
        before = a.wait_title("Pareto at lambda = 45,")
        status_before = a.text()
        step = pendulum.gui_lambda.step
        slider = a.slider(pendulum.gui_lambda)
        slider.focus()
        slider.press("ArrowRight")
        value = f"{45 + step:g}"
        after = a.wait_title("Pareto", contains=f"lambda = {value},", timeout=10000)
        assert after != before
        a.wait_text("not trained for these settings", timeout=10000)
        a.wait_text(f"lambda {value}, weights", timeout=10000)
        assert a.text() != status_before
        curves = {t["name"]: t for t in a.plot_data("Pareto")}
        assert {"threshold + linear", "periodic + linear", "best threshold + linear"} <= set(curves)
        a.shot("lambda-moved")
        # the second tab follows: its slider, its Pareto plot and its status
        hidden = f'[id="{pendulum.gui_lambda._impl.uuid}"] input[type=hidden]'
        b.wait_title("Pareto", contains=f"lambda = {value},", timeout=10000)
        b.page.wait_for_function("([s, v]) => document.querySelector(s).value == v", arg=[hidden, value],
                                 timeout=10000)
        b.wait_text(f"lambda {value}, weights", timeout=10000)
        # a negative lambda typed into the number box: a message in both tabs, the last good value back
        time.sleep(0.15)
        box = a.number_box(pendulum.gui_lambda)
        box.fill("-5")
        box.press("Enter")
        for page in (a, b):
            page.wait_text("lambda must be a finite number >= 0", timeout=10000)
            page.page.wait_for_function("([s, v]) => document.querySelector(s).value == v", arg=[hidden, value],
                                        timeout=10000)
        # a flip in one tab shows in the other
        time.sleep(0.15)
        a.page.get_by_role("button", name="Flip weights", exact=True).click()
        b.wait_text("weights (0.70, 0.30)", timeout=10000)
        b.shot("second-tab")
    finally:
        a.close()
        b.close()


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


def test_flipping_vdp_weights_loads_the_flipped_pair_and_moves_the_transmit_region(browser):
    from calm_viz.pretrained import find_pretrained
    from calm_viz.scenarios import get_scenario
    if find_pretrained(get_scenario("vdp-2mode")) is None or find_pretrained(get_scenario("vdp-2mode-flipped")) is None:
        pytest.skip("the pretrained index has no vdp-2mode / vdp-2mode-flipped pairs")
    server, dash = start("vdp-2mode")
    page = Page(browser, dash)
    try:
        page.tab("Landscape")
        page.wait_title("Landscape: CALM (vdp-2mode) ")
        before = page.plot_data("Landscape")
        p_before = _transmit_by_mode(before)
        page.shot("vdp-before-flip")
        page.page.get_by_role("button", name="Flip weights", exact=True).click()
        page.wait_title("Landscape: CALM (vdp-2mode-flipped)", timeout=15000)
        page.wait_text("pretrained vdp-2mode-flipped, trained for these settings", timeout=15000)
        after = page.plot_data("Landscape")
        p_after = _transmit_by_mode(after)
        page.shot("vdp-after-flip")
        heat_b = np.array(next(t for t in before if t["type"] == "heatmap")["z"])
        heat_a = np.array(next(t for t in after if t["type"] == "heatmap")["z"])
        assert not np.allclose(heat_b, heat_a)
        # weights (0.3, 0.7): the transmit region covers the unlikely mode 1's errors; flipped, mode 2's
        assert p_before[0] > p_before[1], p_before
        assert p_after[1] > p_after[0], p_after
        # and the server's own decisions say the same
        assert "(w 0.70)" in page.title("Landscape")
    finally:
        page.close()
        dash.close()
        server.stop()


def test_train_shows_progress_and_stop_stops_it(browser, pendulum):
    page = Page(browser, pendulum)
    try:
        page.tab("Training")
        pendulum.gui_budget.value = "paper"  # long enough to join and stop it; Stop keeps the best pair so far
        time.sleep(0.15)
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
            late.wait_text("iterations, ETA", timeout=15000)
            late.tab("Training")
            late.wait_title("Training", contains="iterations, phase", timeout=15000)
            assert late.page.get_by_role("button", name="Stop", exact=True).is_enabled()
            assert not late.page.get_by_role("button", name="Train", exact=True).is_enabled()
        finally:
            late.close()
        assert pendulum.worker.running == "train"
        time.sleep(0.2)
        page.page.get_by_role("button", name="Stop", exact=True).click()
        page.wait_text("training stopped", timeout=15000)
        assert pendulum.session.stop_latency_s < 1.0  # from the Stop reaching the server to training returning
        page.wait_text("trained now", timeout=30000)
        pendulum.gui_budget.value = "fast"
        page.page.wait_for_function(
            "() => { const b = Array.from(document.querySelectorAll('button')).find(b => b.innerText.trim() == 'Train');"
            " return b && !b.disabled }", timeout=30000)
        assert pendulum.session.current.source == "trained now"
    finally:
        page.close()
