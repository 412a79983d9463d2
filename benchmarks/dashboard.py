"""How long the dashboard takes to load and each control to reach the screen, in the default setup.

    python benchmarks/dashboard.py                        # page load, then every control, 10 timed steps each
    python benchmarks/dashboard.py --controls lambda flip --steps 5
    python benchmarks/dashboard.py --no-replay            # the same with the 3-D replay off
    python benchmarks/dashboard.py --no-refine            # conditioned pairs bound only (calm-viz serve --no-refine)
    python benchmarks/dashboard.py --markdown             # also print the table as markdown (the README's)

Goals (issue 20): every control painted within 0.3 s at the median and 0.5 s at the 90th percentile,
the page interactive within 2 s. One process runs the dashboard exactly as ``calm-viz serve`` does
(pendulum-2mode, replay on, conditioned pairs refined, the 3-D scene at full size, auto-train on, the pretrained pairs of
``CALM_VIZ_PRETRAINED`` or the shipped ones) and drives Debian's Chromium through Playwright at
1600 x 1000, so both share one clock.

* ``load``: a new browser context opens the page (nothing cached); connected (the client's
  "Connecting..." gone), controls (the lambda slider rendered), plotted (a figure painted, which needs
  plotly.js), and the bytes that arrived over the websocket until then. Three loads; the first is
  the cold one, the others find plotly.js in the browser's HTTP cache (the page's own tabs share it).

Then, on the Pareto tab (the visible one), per control:

* ``lambda``: one ArrowRight/ArrowLeft press on the lambda slider;
* ``lambda-refining``: the same, pressed while the session refines the conditioned pair at the
  previous lambda (first, untimed, a lambda not seen before typed into the ``lambda =`` box; the
  timed step once ``session.refining``; with ``--no-refine``, 1 s after the typed lambda);
* ``lambda-replaying``: the same, pressed once the 3-D replay has played for 1 s again with the pointer
  on the scene (untimed: the replay's hold after the previous input ends; ``--no-replay``: after as
  long): a keyboard user's step after watching, while the browser draws the scene;
* ``lambda-returning``: the same, but the pointer moves from the scene onto the lambda slider
  RETURN_S before the key: a user coming back to the controls after watching (the pointer on the
  panels holds the replay: :mod:`calm_viz.app.pointer`);
* ``lambda-typed``: a lambda on the pretrained grid typed into the ``lambda =`` box (20 <-> 70);
* ``lambda-jump``: a lambda off that grid and not seen before typed in (30 + 1.7 x the step): the
  conditioned pair, its first paint the plain binding (timed here; the fast polish,
  ``refine.fast_polished_at``, is painted after it), nothing of it prepared or cached;
* ``weight``: one ArrowRight/ArrowLeft on the first weight slider (0.01);
* ``weight-jump``: a weight 0.15 away typed into the first weight's number box;
* ``flip``: the Flip weights button (pendulum-2mode (0.3, 0.7) <-> (0.7, 0.3));
* ``scenario``: the Scenario dropdown, pendulum-2mode <-> vdp-2mode (new system, scene rebuilt);
* ``stop``: Stop during a ``paper``-budget training run, until the Train button is enabled again.

For each step it records server (the request reaching the job thread -> the quick stage's figures
sent; for Stop: the Stop reaching the server -> training returned), browser (sent -> the Pareto title
and the status line show the new settings, two animation frames later, i.e. painted), total (key press
or click -> painted), the bytes that arrived over the websocket in the step and the 1-minute load
average; then median and 90th percentile of the timed steps (the first, a warm-up, is not counted).
Between steps it waits until the job thread is idle (an auto-train run included) and 0.3 s more.
"""

from __future__ import annotations

import argparse
import os
import statistics
import time

CHROMIUM = "/usr/bin/chromium"
ARGS = ["--headless", "--no-sandbox", "--disable-gpu", "--disable-quic", "--no-first-run",
        "--disable-background-networking", "--disable-component-update", "--disable-sync"]
VIEWPORT = {"width": 1600, "height": 1000}
GOAL_MEDIAN_S, GOAL_P90_S, GOAL_LOAD_S = 0.3, 0.5, 2.0
RETURN_S = 0.5
"""lambda-returning: the pointer reaches the slider this long before the key (a hand moving to a control)."""
SCENE_CENTRE_JS = """() => {
    const c = Array.from(document.querySelectorAll('canvas')).find(e => !e.closest('.js-plotly-plot'));
    const r = c.getBoundingClientRect();
    return [r.x + r.width / 2, r.y + r.height / 2];
}"""
CONTROLS = ("lambda", "lambda-refining", "lambda-replaying", "lambda-returning", "lambda-typed", "lambda-jump", "weight", "weight-jump", "flip", "scenario", "stop")
PAINTED_JS = """async ([title, text]) => {
    const ok = () => Array.from(document.querySelectorAll('.js-plotly-plot .gtitle'))
        .some(e => e.textContent.includes(title)) && document.body.innerText.includes(text);
    while (!ok()) await new Promise(r => requestAnimationFrame(r));
    await new Promise(r => requestAnimationFrame(() => requestAnimationFrame(r)));
    return true; }"""
TRAIN_ENABLED_JS = """async () => {
    const ready = () => { const b = Array.from(document.querySelectorAll('button')).find(b => b.innerText.trim() == 'Train');
                          return b && !b.disabled && document.body.innerText.includes('stopped after'); };
    while (!ready()) await new Promise(r => requestAnimationFrame(r));
    await new Promise(r => requestAnimationFrame(() => requestAnimationFrame(r)));
    return true; }"""


def weights_text(w) -> str:
    return "(" + ", ".join(f"{x:.2f}" for x in w) + ")"


def p90(values) -> float:
    return statistics.quantiles(values, n=10, method="inclusive")[8] if len(values) > 1 else values[0]


class Wire:
    """Bytes the page received over its websocket."""

    def __init__(self, page):
        self.bytes = 0
        page.on("websocket", lambda ws: ws.on("framereceived", self._frame))

    def _frame(self, payload) -> None:
        self.bytes += len(payload) if isinstance(payload, (bytes, str)) else 0


def page_load(browser, url: str, loads: int = 3) -> list[dict]:
    """Open the page ``loads`` times (one browser context: the first load is cold)."""
    context = browser.new_context(viewport=VIEWPORT)
    rows = []
    try:
        for _ in range(loads):
            page = context.new_page()
            wire = Wire(page)
            t0 = time.perf_counter()
            page.goto(url)
            page.wait_for_function("() => !document.body.innerText.includes('Connecting...')", timeout=60000)
            connected = time.perf_counter() - t0
            page.wait_for_function("() => document.querySelector('[role=slider]')", timeout=60000)
            controls = time.perf_counter() - t0
            page.wait_for_function("() => window.Plotly && document.querySelector('.js-plotly-plot .main-svg')",
                                   timeout=60000)
            rows.append({"connected": connected, "controls": controls, "plotted": time.perf_counter() - t0,
                         "ws_bytes": wire.bytes, "load": os.getloadavg()[0]})
            page.close()
    finally:
        context.close()
    return rows


class Bench:
    def __init__(self, dash, page):
        self.dash, self.page = dash, page
        self.wire = Wire(page)

    def locator(self, handle):
        return self.page.locator(f'[id="{handle._impl.uuid}"]')

    def settle(self) -> None:
        assert self.dash.worker.wait_idle(300)
        time.sleep(0.3)

    def expected(self) -> tuple[str, str]:
        """(Pareto title needle, status needle) of the settings the controls now show."""
        s = self.dash.settings()
        w = weights_text(s.weights)
        return f"lambda = {s.lam:g}, weights {w}", f"settings: {s.system}, lambda {s.lam:g}, weights {w}"

    def timed(self, act, predict) -> dict:
        """Run ``act`` (the user's input); wait until the page shows ``predict()``'s needles painted."""
        n = len(self.dash.session.timings)
        b0, load = self.wire.bytes, os.getloadavg()[0]
        t_press = time.perf_counter()
        act()
        title, text = predict()
        self.page.evaluate(PAINTED_JS, [title, text])
        t_drawn = time.perf_counter()
        quick = next(t for t in list(self.dash.session.timings)[n:] if t["stage"] == "quick")
        return {"server": quick["total_s"], "browser": t_drawn - quick["sent_at"], "total": t_drawn - t_press,
                "kB": (self.wire.bytes - b0) / 1e3, "load": load}

    def typed(self, box, text: str) -> None:
        box.fill(text)
        box.press("Enter")

    def text_box(self, handle):
        return self.page.locator(f'label[for="{handle._impl.uuid}"]').locator("xpath=ancestor::div[2]").locator(
            "input").first

    def number_box(self, handle):
        return self.locator(handle).locator("xpath=..").locator("input:not([type=hidden])").first

    def step(self, control: str, i: int) -> dict:
        from calm_viz.app.settings import rebalance
        d = self.dash
        if control == "lambda":
            slider = self.locator(d.gui_lambda).get_by_role("slider")
            slider.focus()
            key = "ArrowRight" if i % 2 == 0 else "ArrowLeft"
            lam = round(d.gui_lambda.value + (1 if key == "ArrowRight" else -1) * d.gui_lambda.step, 9)
            w = weights_text(d.settings().weights)
            return self.timed(lambda: slider.press(key), lambda: (f"lambda = {lam:g}, weights {w}",
                                                                  f"lambda {lam:g}, weights {w}"))
        if control == "lambda-refining":
            step = d.gui_lambda.step  # untimed: a lambda on the slider's grid not seen before, so its pair is refined now
            lam = round(d.gui_lambda.value + 3 * step, 9) if d.gui_lambda.value + 4 * step <= d.gui_lambda.max else step
            self.typed(self.text_box(d.gui_lambda_text), f"{lam:g}")
            t0 = time.perf_counter()
            while not d.session.refining and time.perf_counter() - t0 < (10.0 if d.session.refine else 1.0):
                time.sleep(0.005)
            if d.session.refine and not d.session.refining:
                raise RuntimeError("no refinement started within 10 s of the lambda step")
            return self.step("lambda", 0)
        if control in ("lambda-replaying", "lambda-returning"):
            from calm_viz.app.scene import FPS
            from calm_viz.app.server import INTERACTION_PAUSE_S
            self.pointer_to(self.page.evaluate(SCENE_CENTRE_JS))  # watching: the pointer on the scene
            t0 = time.perf_counter()
            while d.scene.held and time.perf_counter() - t0 < INTERACTION_PAUSE_S + 5:
                time.sleep(0.02)
            played = d.scene.frames_played
            while d.gui_play.value and d.scene.frames_played < played + FPS and time.perf_counter() - t0 < 30:
                time.sleep(0.02)
            if not d.gui_play.value:
                time.sleep(1.0)
            if control == "lambda-returning":
                box = self.locator(d.gui_lambda).get_by_role("slider").bounding_box()
                self.pointer_to((box["x"] + box["width"] / 2, box["y"] + box["height"] / 2))
                time.sleep(RETURN_S)
            return self.step("lambda", i)
        if control in ("lambda-typed", "lambda-jump"):
            lam = (20.0 if d.gui_lambda.value != 20.0 else 70.0) if control == "lambda-typed" else round(30.0 + 1.7 * i, 2)
            w = weights_text(d.settings().weights)
            box = self.text_box(d.gui_lambda_text)
            return self.timed(lambda: self.typed(box, f"{lam:g}"), lambda: (f"lambda = {lam:g}, weights {w}",
                                                                            f"lambda {lam:g}, weights {w}"))
        if control in ("weight", "weight-jump"):
            step = 0.01 if control == "weight" else 0.15
            up = (i % 2 == 0) == (d.gui_weights[0].value + step <= 1.0)
            w0 = round(d.gui_weights[0].value + (step if up else -step), 6)
            w = weights_text(rebalance([h.value for h in d.gui_weights[:2]], 0, w0))
            if control == "weight":
                slider = self.locator(d.gui_weights[0]).get_by_role("slider")
                slider.focus()
                act = lambda: slider.press("ArrowRight" if up else "ArrowLeft")  # noqa: E731
            else:
                box = self.number_box(d.gui_weights[0])
                act = lambda: self.typed(box, f"{w0:g}")  # noqa: E731
            return self.timed(act, lambda: (f"weights {w}", f"weights {w}"))
        if control == "flip":
            w = weights_text(d.settings().weights[::-1])
            button = self.page.get_by_role("button", name="Flip weights", exact=True)
            return self.timed(button.click, lambda: (f"weights {w}", f"weights {w}"))
        if control == "scenario":
            target = "vdp-2mode" if d.gui_scenario.value == "pendulum-2mode" else "pendulum-2mode"
            self.locator(d.gui_scenario).click()
            option = self.page.get_by_role("option", name=target, exact=True)
            return self.timed(option.click, self.expected)
        raise ValueError(control)

    def pointer_to(self, xy) -> None:
        self.page.mouse.move(*xy, steps=5)

    def stop_step(self) -> dict:
        d = self.dash
        d.gui_budget.value = "paper"
        time.sleep(0.15)
        self.page.get_by_role("button", name="Train", exact=True).click()
        self.page.wait_for_function("() => document.body.innerText.includes('iterations, ETA')", timeout=120000)
        time.sleep(0.5)
        b0, load = self.wire.bytes, os.getloadavg()[0]
        t_press = time.perf_counter()
        self.page.get_by_role("button", name="Stop", exact=True).click()
        self.page.evaluate(TRAIN_ENABLED_JS)
        total = time.perf_counter() - t_press
        server = d.session.stop_latency_s
        d.gui_budget.value = "fast"
        return {"server": server, "browser": total - server, "total": total, "kB": (self.wire.bytes - b0) / 1e3,
                "load": load}


def run(args) -> tuple[list[dict], list[tuple[str, list[dict]]], str]:
    import torch
    import viser
    from playwright.sync_api import sync_playwright

    from calm_viz.app.server import Dashboard
    from calm_viz.app.session import set_torch_threads

    set_torch_threads(1)
    server = viser.ViserServer(host="127.0.0.1", port=0, verbose=False)
    dash = Dashboard(server, "pendulum-2mode", autoplay=not args.no_replay,
                     session_kw={"refine": False} if args.no_refine else None)
    assert dash.worker.wait_idle(120)
    cur = dash.session.current
    setup = (f"pendulum-2mode ({cur.source} {cur.name!r}); replay {'off' if args.no_replay else 'on'}; plotly.js "
             f"{'over HTTP' if dash.plotly_over_http else 'over the websocket'}; refine "
             f"{'on' if dash.session.refine else 'off'}; torch threads "
             f"{torch.get_num_threads()}; cpus {os.cpu_count()}")
    print(setup, flush=True)
    url = f"http://127.0.0.1:{server.get_port()}/"
    results = []
    try:
        with sync_playwright() as p:
            browser = p.chromium.launch(executable_path=CHROMIUM, headless=True, args=ARGS)
            loads = page_load(browser, url) if "load" not in args.skip else []
            for k, row in enumerate(loads):
                print(f"load {k}: connected {row['connected']:.2f} s, controls {row['controls']:.2f} s, plotted "
                      f"{row['plotted']:.2f} s, {row['ws_bytes'] / 1e6:.2f} MB over the websocket, load "
                      f"{row['load']:.1f}", flush=True)
            page = browser.new_page(viewport=VIEWPORT)
            bench = Bench(dash, page)
            page.goto(url)
            page.wait_for_function("() => !document.body.innerText.includes('Connecting...')", timeout=60000)
            page.wait_for_function("() => window.Plotly && document.querySelector('.js-plotly-plot .main-svg')",
                                   timeout=60000)
            page.get_by_role("tab", name="Pareto", exact=True).click()
            for control in args.controls:
                rows = []
                for i in range(args.steps + 1):  # the first step warms up and is not counted
                    bench.settle()
                    row = bench.stop_step() if control == "stop" else bench.step(control, i)
                    if i:
                        rows.append(row)
                        print(f"{control:12s} step {i:2d}: server {row['server']:.3f} s, browser {row['browser']:.3f} s, "
                              f"total {row['total']:.3f} s, {row['kB']:.0f} kB, load {row['load']:.1f}", flush=True)
                results.append((control, rows))
                if control == "scenario" and dash.gui_scenario.value != "pendulum-2mode":
                    bench.settle()
                    bench.step("scenario", 0)
            browser.close()
    finally:
        dash.close()
        server.stop()
    return loads, results, setup


def summary(rows: list[dict]) -> dict:
    totals = [r["total"] for r in rows]
    return {"server": statistics.median(r["server"] for r in rows), "browser": statistics.median(r["browser"] for r in rows),
            "median": statistics.median(totals), "p90": p90(totals), "kB": statistics.median(r["kB"] for r in rows),
            "load": (min(r["load"] for r in rows), max(r["load"] for r in rows))}


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--steps", type=int, default=10, help="timed steps per control (default 10)")
    ap.add_argument("--controls", nargs="+", choices=CONTROLS, default=list(CONTROLS))
    ap.add_argument("--skip", nargs="*", choices=("load",), default=[], help="skip the page-load measurement")
    ap.add_argument("--no-replay", action="store_true", help="turn the 3-D replay off (not the default)")
    ap.add_argument("--no-refine", action="store_true",
                    help="show conditioned pairs as bound only (calm-viz serve --no-refine; not the default)")
    ap.add_argument("--markdown", action="store_true", help="also print the table as markdown")
    args = ap.parse_args()
    loads, results, setup = run(args)
    ok = True
    print(f"\n{setup}; {VIEWPORT['width']}x{VIEWPORT['height']}; median and 90th percentile of {args.steps} steps")
    table = ["| | server (median) | browser (median) | total median | total p90 | kB sent | load average |",
             "|---|---|---|---|---|---|---|"]
    for control, rows in results:
        m = summary(rows)
        good = m["median"] < GOAL_MEDIAN_S and m["p90"] < GOAL_P90_S
        ok &= good
        print(f"  {control:12s} server {m['server']:.3f} s  browser {m['browser']:.3f} s  median {m['median']:.3f} s  "
              f"p90 {m['p90']:.3f} s  {m['kB']:.0f} kB  load {m['load'][0]:.1f}-{m['load'][1]:.1f}  "
              f"{'ok' if good else 'OVER a goal'}")
        table.append(f"| {control} | {m['server']:.3f} s | {m['browser']:.3f} s | **{m['median']:.2f} s** | "
                     f"{m['p90']:.2f} s | {m['kB']:.0f} | {m['load'][0]:.1f}-{m['load'][1]:.1f} |")
    for k, row in enumerate(loads):
        what = "page load, cold" if k == 0 else "page load, plotly.js cached"
        good = row["controls"] < GOAL_LOAD_S
        ok &= good or k > 0
        print(f"  {what}: connected {row['connected']:.2f} s, controls {row['controls']:.2f} s, plotted "
              f"{row['plotted']:.2f} s, {row['ws_bytes'] / 1e6:.2f} MB websocket  load {row['load']:.1f}")
        table.append(f"| {what} (controls / plotted) | | | **{row['controls']:.2f} s** | {row['plotted']:.2f} s | "
                     f"{row['ws_bytes'] / 1e3:.0f} | {row['load']:.1f} |")
    if args.markdown:
        print("\n" + "\n".join(table))
    return 0 if ok else 1


if __name__ == "__main__":
    raise SystemExit(main())
