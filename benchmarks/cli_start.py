"""Start-up time of the command line, beside a bare ``import torch`` measured in the same run.

    python benchmarks/cli_start.py [--repeats 5]

Each command runs in a fresh interpreter (the installed ``calm-viz`` entry point, output discarded);
the figure is the median wall time of ``--repeats`` runs. Goals: every ``--help`` under 0.5 s, and
``calm-viz scenarios`` within 0.3 s of ``python -c "import torch"``.
"""

from __future__ import annotations

import argparse
import shutil
import statistics
import subprocess
import sys
import time

HELP_GOAL_S = 0.5
SCENARIOS_OVER_TORCH_GOAL_S = 0.3
COMMANDS = ["--help", "scenarios --help", "evaluate --help", "train --help", "reproduce --help", "serve --help",
            "sweep --help", "scenarios", "scenarios --json"]


def median_seconds(argv: list[str], repeats: int) -> float:
    times = []
    for _ in range(repeats):
        t0 = time.perf_counter()
        subprocess.run(argv, stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL, check=True)
        times.append(time.perf_counter() - t0)
    return statistics.median(times)


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--repeats", type=int, default=5)
    args = ap.parse_args()
    entry = shutil.which("calm-viz")
    base = [entry] if entry else [sys.executable, "-m", "calm_viz.cli"]
    torch_s = median_seconds([sys.executable, "-c", "import torch"], args.repeats)
    label = 'python -c "import torch"'
    print(f"{label:<28} {torch_s:6.3f} s  (baseline)")
    ok = True
    for cmd in COMMANDS:
        s = median_seconds(base + cmd.split(), args.repeats)
        goal = ""
        if cmd.endswith("--help"):
            goal = f"goal < {HELP_GOAL_S} s: {'met' if s < HELP_GOAL_S else 'MISSED'}"
            ok &= s < HELP_GOAL_S
        elif cmd == "scenarios":
            met = s - torch_s < SCENARIOS_OVER_TORCH_GOAL_S
            goal = f"goal: torch + {SCENARIOS_OVER_TORCH_GOAL_S} s: {'met' if met else 'MISSED'}"
            ok &= met
        print(f"calm-viz {cmd:<19} {s:6.3f} s  {s / torch_s:5.2f} x torch  {s - torch_s:+.3f} s  {goal}")
    return 0 if ok else 1


if __name__ == "__main__":
    sys.exit(main())
