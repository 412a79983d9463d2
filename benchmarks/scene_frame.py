"""What one frame of the dashboard's 3-D scene costs the browser without a GPU, against viser's grid.

    python benchmarks/scene_frame.py                 # pendulum-2mode, 3 runs of each scene
    python benchmarks/scene_frame.py --runs 5 --seconds 8

In Chromium without a GPU, WebGL runs in software and the page is composited in software, so every
frame of the scene is read back on the page's main thread (``GLES2::ReadPixels``), which the plots'
redraws then wait for. For each scene, one dashboard process (replay off, as ``calm-viz serve`` lays
it out, 1600 x 1000) and a Chromium tab on the Pareto tab; once idle, a Chromium trace of ``--seconds``
seconds, in which viser's client draws its heartbeat frame once a second. Printed: the frames and the
median ReadPixels per frame of

* ``dashboard``: the scene as shipped (its ground drawn as line segments, ``scene.ground_lines``);
* ``viser grid``: the same with viser's ``add_grid`` for the ground (the grid before), the baseline;

and their ratio. The runs alternate, so load drifts hit both alike.
"""

from __future__ import annotations

import argparse
import json
import statistics
import sys
import time
from pathlib import Path

sys.path.insert(0, str(Path(__file__).parent))
from dashboard import ARGS, CHROMIUM, VIEWPORT  # noqa: E402


def frame_ms(variant: str, seconds: float) -> list[float]:
    import viser
    from playwright.sync_api import sync_playwright

    from calm_viz.app import scene as scene_mod
    from calm_viz.app.server import Dashboard
    from calm_viz.app.session import set_torch_threads

    set_torch_threads(1)
    original = viser.SceneApi.add_line_segments
    if variant == "viser grid":
        def ground(self, name, *args, **kw):
            if name != "/ground":
                return original(self, name, *args, **kw)
            size = scene_mod.GROUND_SIZE
            return self.add_grid(name, width=size, height=size, cell_size=scene_mod.GROUND_CELL, position=(0, 0, -0.01))
        viser.SceneApi.add_line_segments = ground
    server = viser.ViserServer(host="127.0.0.1", port=0, verbose=False)
    try:
        dash = Dashboard(server, "pendulum-2mode", autoplay=False, auto_train=False)
        assert dash.worker.wait_idle(120)
        with sync_playwright() as p:
            browser = p.chromium.launch(executable_path=CHROMIUM, headless=True, args=ARGS)
            page = browser.new_page(viewport=VIEWPORT)
            page.goto(f"http://127.0.0.1:{server.get_port()}/")
            page.wait_for_function("() => window.Plotly && document.querySelector('.js-plotly-plot .main-svg')",
                                   timeout=60000)
            page.get_by_role("tab", name="Pareto", exact=True).click()
            assert dash.worker.wait_idle(300)
            time.sleep(3)
            browser.start_tracing(page=page, categories=["devtools.timeline", "toplevel", "gpu"])
            time.sleep(seconds)
            trace = json.loads(browser.stop_tracing())
            browser.close()
        dash.close()
    finally:
        viser.SceneApi.add_line_segments = original
        server.stop()
    events = trace["traceEvents"] if isinstance(trace, dict) else trace
    return [e["dur"] / 1e3 for e in events if e.get("ph") == "X" and e.get("name") == "GLES2::ReadPixels"]


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--runs", type=int, default=3)
    ap.add_argument("--seconds", type=float, default=6.0)
    args = ap.parse_args()
    frames = {"dashboard": [], "viser grid": []}
    for run in range(args.runs):
        for variant in frames:
            got = frame_ms(variant, args.seconds)
            frames[variant] += got
            print(f"run {run + 1}, {variant}: {len(got)} frames, median {statistics.median(got) if got else 0:.1f} ms",
                  flush=True)
    med = {k: statistics.median(v) for k, v in frames.items() if v}
    for k, v in frames.items():
        print(f"{k:>10}: {len(v)} frames, main thread blocked per frame: median {med.get(k, float('nan')):.1f} ms")
    if len(med) == 2:
        print(f"ratio dashboard / viser grid: {med['dashboard'] / med['viser grid']:.2f}")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
