"""How long each dashboard control takes to reach the screen, in the default configuration (goal < 0.5 s).

    python benchmarks/dashboard.py                        # every control, 10 timed steps each
    python benchmarks/dashboard.py --controls lambda flip --steps 5
    python benchmarks/dashboard.py --no-replay            # the same with the 3-D replay off

One process runs the dashboard exactly as ``calm-viz serve`` does (pendulum-2mode, replay on, the 3-D
scene at full size, auto-train on, the shipped pretrained pairs) and drives Debian's Chromium through
Playwright at 1600 x 1000, so both share one clock. The Pareto tab is the visible one. Per control:

* ``lambda``: one ArrowRight/ArrowLeft press on the lambda slider (re-prices cached rollouts);
* ``weight``: one ArrowRight on the first weight (a new mixture: the nearest pair, simulated anew);
* ``flip``: the Flip weights button (pendulum-2mode (0.3, 0.7) <-> (0.7, 0.3));
* ``scenario``: the Scenario dropdown, pendulum-2mode <-> vdp-2mode (new system, scene rebuilt);
* ``stop``: Stop during a ``paper``-budget training run, until the progress line says stopped.

For each step it prints server (the request reaching the job thread -> the quick stage's figures
sent; for Stop: the Stop reaching the server -> training returned), browser (sent -> the Pareto title
and the status line show the new settings, two animation frames later, i.e. painted) and total (key
press or click -> painted); then the median of the timed steps (the first, a warm-up, is not counted).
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
GOAL_S = 0.5
CONTROLS = ("lambda", "weight", "flip", "scenario", "stop")
PAINTED_JS = """async ([title, text]) => {
    const ok = () => Array.from(document.querySelectorAll('.js-plotly-plot .gtitle'))
        .some(e => e.textContent.includes(title)) && document.body.innerText.includes(text);
    while (!ok()) await new Promise(r => requestAnimationFrame(r));
    await new Promise(r => requestAnimationFrame(() => requestAnimationFrame(r)));
    return true; }"""


def weights_text(w) -> str:
    return "(" + ", ".join(f"{x:.2f}" for x in w) + ")"


class Bench:
    def __init__(self, dash, page):
        self.dash, self.page = dash, page

    def locator(self, handle):
        return self.page.locator(f'[id="{handle._impl.uuid}"]')

    def settle(self) -> None:
        assert self.dash.worker.wait_idle(300)
        time.sleep(0.3)

    def expected(self) -> tuple[str, str]:
        """(Pareto title needle, status needle) of the settings the controls now show."""
        s = self.dash.settings()
        w = weights_text(s.weights)
        system = s.system
        return f"lambda = {s.lam:g}, weights {w}", f"settings: {system}, lambda {s.lam:g}, weights {w}"

    def timed(self, act, predict) -> dict:
        """Run ``act`` (the user's input); wait until the page shows ``predict()``'s needles painted."""
        n = len(self.dash.session.timings)
        t_press = time.perf_counter()
        act()
        title, text = predict()
        self.page.evaluate(PAINTED_JS, [title, text])
        t_drawn = time.perf_counter()
        quick = next(t for t in list(self.dash.session.timings)[n:] if t["stage"] == "quick")
        return {"server": quick["total_s"], "browser": t_drawn - quick["sent_at"], "total": t_drawn - t_press}

    def step(self, control: str, i: int) -> dict:
        d = self.dash
        if control == "lambda":
            slider = self.locator(d.gui_lambda).get_by_role("slider")
            slider.focus()
            key = "ArrowRight" if i % 2 == 0 else "ArrowLeft"
            lam = round(d.gui_lambda.value + (1 if key == "ArrowRight" else -1) * d.gui_lambda.step, 9)
            w = weights_text(d.settings().weights)
            return self.timed(lambda: slider.press(key), lambda: (f"lambda = {lam:g}, weights {w}",
                                                                  f"lambda {lam:g}, weights {w}"))
        if control == "weight":
            slider = self.locator(d.gui_weights[0]).get_by_role("slider")
            slider.focus()
            w0 = round(d.gui_weights[0].value + 0.01, 6)
            w = weights_text((w0, 1 - w0))
            return self.timed(lambda: slider.press("ArrowRight"), lambda: (f"weights {w}", f"weights {w}"))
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

    def stop_step(self) -> dict:
        d = self.dash
        d.gui_budget.value = "paper"
        time.sleep(0.15)
        self.page.get_by_role("button", name="Train", exact=True).click()
        self.page.wait_for_function("() => document.body.innerText.includes('iterations, ETA')", timeout=120000)
        time.sleep(0.5)
        t_press = time.perf_counter()
        self.page.get_by_role("button", name="Stop", exact=True).click()
        self.page.evaluate("""async () => { while (!document.body.innerText.includes('stopped after'))
            await new Promise(r => requestAnimationFrame(r));
            await new Promise(r => requestAnimationFrame(() => requestAnimationFrame(r))); return true; }""")
        total = time.perf_counter() - t_press
        server = d.session.stop_latency_s
        d.gui_budget.value = "fast"
        return {"server": server, "browser": total - server, "total": total}


def run(args) -> list[tuple[str, dict]]:
    import torch
    import viser
    from playwright.sync_api import sync_playwright

    from calm_viz.app.server import Dashboard
    from calm_viz.app.session import set_torch_threads

    set_torch_threads(1)
    server = viser.ViserServer(host="127.0.0.1", port=0, verbose=False)
    dash = Dashboard(server, "pendulum-2mode", autoplay=not args.no_replay)
    assert dash.worker.wait_idle(120)
    print(f"dashboard on pendulum-2mode ({dash.session.current.source} {dash.session.current.name!r}); replay "
          f"{'off' if args.no_replay else 'on'}; torch threads {torch.get_num_threads()}; cpus {os.cpu_count()}; "
          f"load {os.getloadavg()[0]:.2f}", flush=True)
    medians = []
    try:
        with sync_playwright() as p:
            browser = p.chromium.launch(executable_path=CHROMIUM, headless=True, args=ARGS)
            page = browser.new_page(viewport=VIEWPORT)
            page.goto(f"http://127.0.0.1:{server.get_port()}/")
            page.wait_for_function("() => !document.body.innerText.includes('Connecting...')", timeout=60000)
            page.wait_for_function("() => window.Plotly && document.querySelector('.js-plotly-plot .main-svg')",
                                   timeout=60000)
            page.get_by_role("tab", name="Pareto", exact=True).click()
            bench = Bench(dash, page)
            for control in args.controls:
                rows = []
                for i in range(args.steps + 1):  # the first step warms up and is not counted
                    bench.settle()
                    row = bench.stop_step() if control == "stop" else bench.step(control, i)
                    if i:
                        rows.append(row)
                        print(f"{control:8s} step {i:2d}: server {row['server']:.3f} s, browser {row['browser']:.3f} s, "
                              f"total {row['total']:.3f} s", flush=True)
                med = {k: statistics.median(r[k] for r in rows) for k in ("server", "browser", "total")}
                medians.append((control, med))
                if control == "scenario" and dash.gui_scenario.value != "pendulum-2mode":
                    bench.settle()
                    bench.step("scenario", 0)
            browser.close()
    finally:
        dash.close()
        server.stop()
    return medians


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--steps", type=int, default=10, help="timed steps per control (default 10)")
    ap.add_argument("--controls", nargs="+", choices=CONTROLS, default=list(CONTROLS))
    ap.add_argument("--no-replay", action="store_true", help="turn the 3-D replay off (not the default)")
    args = ap.parse_args()
    medians = run(args)
    print(f"\nmedian of {args.steps} steps (replay {'off' if args.no_replay else 'on'}, {VIEWPORT['width']}x"
          f"{VIEWPORT['height']}, load {os.getloadavg()[0]:.2f}):")
    for control, m in medians:
        print(f"  {control:8s} server {m['server']:.3f} s  browser {m['browser']:.3f} s  total {m['total']:.3f} s  "
              f"{'ok' if m['total'] < GOAL_S else 'OVER the goal'}")
    return 0 if all(m["total"] < GOAL_S for _, m in medians) else 1


if __name__ == "__main__":
    raise SystemExit(main())
