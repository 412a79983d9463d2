"""Render the README's figures to PNG with Debian's Chromium (no kaleido, nothing downloaded).

    python scripts/export_images.py [--out docs]

Exports the landscape figures of pendulum-2mode, vdp-2mode and vdp-2mode-flipped, and the
pendulum-2mode Pareto figure, from the shipped pretrained pairs (episodes seed 0).
"""

from __future__ import annotations

import argparse
import tempfile
from pathlib import Path

from playwright.sync_api import sync_playwright

from calm_viz.reproduce import export_figures, reproduce_scenario

CHROMIUM = "/usr/bin/chromium"
ARGS = ["--headless", "--no-sandbox", "--disable-gpu", "--no-first-run", "--disable-background-networking"]
WANT = {"pendulum-2mode": ("landscape", "pareto"), "vdp-2mode": ("landscape",), "vdp-2mode-flipped": ("landscape",)}


def main():
    ap = argparse.ArgumentParser()
    ap.add_argument("--out", type=Path, default=Path("docs"))
    ap.add_argument("--episodes", type=int, default=100)
    args = ap.parse_args()
    args.out.mkdir(parents=True, exist_ok=True)
    with tempfile.TemporaryDirectory() as tmp, sync_playwright() as pw:
        results = [reproduce_scenario(name, episodes=args.episodes) for name in WANT]
        export_figures(results, Path(tmp))
        browser = pw.chromium.launch(executable_path=CHROMIUM, headless=True, args=ARGS)
        page = browser.new_page(viewport={"width": 760, "height": 560})
        for name, kinds in WANT.items():
            for kind in kinds:
                page.goto(f"file://{tmp}/{name}-{kind}.html")
                page.wait_for_function("() => document.querySelector('.js-plotly-plot .main-svg')")
                page.wait_for_timeout(300)
                target = args.out / f"{name}-{kind}.png"
                page.screenshot(path=str(target))
                print("wrote", target)
        browser.close()


if __name__ == "__main__":
    main()
