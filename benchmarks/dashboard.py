"""How long a slider step on pendulum-2mode takes to reach the screen (goal: < 0.5 s in total).

    python benchmarks/dashboard.py                   # 8 lambda steps, the 3-D scene's canvas shrunk
    python benchmarks/dashboard.py --slider weight   # 8 steps of the first mixture weight
    python benchmarks/dashboard.py --steps 20 --with-scene

One process runs the dashboard (opened on the pretrained pendulum-2mode pair) and drives Debian's
Chromium through Playwright, so both share one clock. For each ArrowRight/ArrowLeft press on the
slider (lambda, or the first weight) it prints:

* server: from the request reaching the worker to the figures being sent (the quick stage:
  re-evaluating the current pair on 64 episodes and the baseline fronts on 32, building the
  figures, assigning them), split into queued / compute / send. A lambda step re-prices cached
  rollouts (J_500 is affine in lambda for fixed policies); a weight step simulates anew;
* browser: from the figures being sent until the Pareto plot and the status line show the new
  lambda, two animation frames later (so the new plot is painted);
* total: from the key press to painted.

The Pareto tab is the visible one (hidden tabs redraw when shown). Without ``--with-scene`` the 3-D
scene's canvas is shrunk to one pixel: headless Chromium renders WebGL in software, which keeps one
core busy per open tab and would be measured instead of the dashboard (a browser with a GPU does
not pay this). The machine, its load and the torch thread count are printed with the numbers.
"""

from __future__ import annotations

import argparse
import os
import statistics
import time

CHROMIUM = "/usr/bin/chromium"
ARGS = ["--headless", "--no-sandbox", "--disable-gpu", "--disable-quic", "--no-first-run",
        "--disable-background-networking", "--disable-component-update", "--disable-sync"]
GOAL_S = 0.5


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--steps", type=int, default=8, help="slider steps to time (default 8)")
    ap.add_argument("--with-scene", action="store_true", help="leave the 3-D scene's canvas at full size")
    ap.add_argument("--slider", choices=("lambda", "weight"), default="lambda", help="which slider to step")
    args = ap.parse_args()

    import torch
    import viser
    from playwright.sync_api import sync_playwright

    from calm_viz.app.server import Dashboard
    from calm_viz.app.worker import set_torch_threads

    set_torch_threads(1)
    server = viser.ViserServer(host="127.0.0.1", port=0, verbose=False)
    dash = Dashboard(server, "pendulum-2mode", autoplay=args.with_scene)
    assert dash.worker.wait_idle(120)
    print(f"dashboard on pendulum-2mode, pair: {dash.session.current.source} {dash.session.current.name!r}; "
          f"torch threads {torch.get_num_threads()}; cpus {os.cpu_count()}; load {os.getloadavg()[0]:.2f}")
    rows = []
    try:
        with sync_playwright() as p:
            browser = p.chromium.launch(executable_path=CHROMIUM, headless=True, args=ARGS)
            page = browser.new_page(viewport={"width": 1400, "height": 1000})
            page.goto(f"http://127.0.0.1:{server.get_port()}/")
            page.wait_for_function("() => !document.body.innerText.includes('Connecting...')", timeout=60000)
            page.wait_for_function("() => window.Plotly && document.querySelector('.js-plotly-plot .main-svg')",
                                   timeout=60000)
            if not args.with_scene:
                page.add_style_tag(content="canvas { width: 1px !important; height: 1px !important; }")
            page.get_by_role("tab", name="Pareto", exact=True).click()
            handle = dash.gui_lambda if args.slider == "lambda" else dash.gui_weights[0]
            slider = page.locator(f'[id="{handle._impl.uuid}"]').get_by_role("slider")
            step = handle.step
            drawn_js = """async ([needle]) => {
                const ok = () => Array.from(document.querySelectorAll('.js-plotly-plot .gtitle'))
                    .some(e => e.textContent.startsWith('Pareto at ' + needle + ' '))
                    && document.body.innerText.includes(needle.replace(' = ', ' '));
                while (!ok()) await new Promise(r => requestAnimationFrame(r));
                await new Promise(r => requestAnimationFrame(() => requestAnimationFrame(r)));
                return true; }"""
            page.wait_for_function("() => document.body.innerText.includes('lambda 45, weights')", timeout=60000)
            time.sleep(1.0)
            value = handle.value
            for i in range(args.steps + 1):  # the first step warms up and is not counted
                assert dash.worker.wait_idle(120)
                time.sleep(0.3)
                # lambda goes back and forth (re-pricing never simulates); the weight always moves on, so
                # every step is a mixture never simulated before
                key = "ArrowRight" if i % 2 == 0 or args.slider == "weight" else "ArrowLeft"
                value = round(value + (step if key == "ArrowRight" else -step), 6)
                needle = (f"lambda = {value:g}, weights (0.30, 0.70)" if args.slider == "lambda" else
                          f"lambda = 45, weights ({value:.2f}, {1 - value:.2f})")
                n = len(dash.session.timings)
                slider.focus()
                t_press = time.perf_counter()
                slider.press(key)
                page.evaluate(drawn_js, [needle])
                t_drawn = time.perf_counter()
                quick = next(t for t in dash.session.timings[n:] if t["stage"] == "quick")
                row = {"value": value, "input": quick["posted_at"] - t_press, "queued": quick["queued_s"], "compute": quick["compute_s"], "send": quick["send_s"],
                       "server": quick["total_s"], "browser": t_drawn - quick["sent_at"], "total": t_drawn - t_press}
                if i:
                    rows.append(row)
                    print(f"{args.slider} {value:7g}: input {row['input']:.3f} s; server {row['server']:.3f} s (queued {row['queued']:.3f}, compute "
                          f"{row['compute']:.3f}, send {row['send']:.3f}); browser {row['browser']:.3f} s; "
                          f"total {row['total']:.3f} s")
            browser.close()
    finally:
        dash.close()
        server.stop()
    med = {k: statistics.median(r[k] for r in rows) for k in ("server", "compute", "send", "browser", "total")}
    worst = max(r["total"] for r in rows)
    print(f"median of {len(rows)}: server {med['server']:.3f} s (compute {med['compute']:.3f}, send {med['send']:.3f}), "
          f"browser {med['browser']:.3f} s, total {med['total']:.3f} s (worst {worst:.3f} s); goal < {GOAL_S} s: "
          f"{'met' if med['total'] < GOAL_S else 'NOT met'}; {args.slider} slider; scene {'on' if args.with_scene else 'shrunk'}")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
