"""Time to load each pretrained pair (goal: under 0.1 s a pair), against reading the raw file; then the
first load in a fresh process (the dashboard's first paint, a ``calm-viz evaluate checkpoint:...``),
against the imports alone in another fresh process.

    python benchmarks/pretrained_load.py
"""

from __future__ import annotations

import subprocess
import sys
import time

import torch

from calm_viz.pretrained import checkpoint_path, load_entry, load_index


def main():
    torch.set_num_threads(1)
    entries = load_index()
    load_entry(entries[0])  # warm imports
    times, raw = [], []
    for e in entries:
        t0 = time.perf_counter()
        checkpoint_path(e).read_bytes()
        raw.append(time.perf_counter() - t0)
        t0 = time.perf_counter()
        load_entry(e)
        times.append(time.perf_counter() - t0)
    print(f"{len(entries)} pairs: load mean {1e3 * sum(times) / len(times):.1f} ms, max {1e3 * max(times):.1f} ms "
          f"(goal < 100 ms); raw file read mean {1e3 * sum(raw) / len(raw):.2f} ms; "
          f"ratio load/read {sum(times) / sum(raw):.0f}x")
    cold = [entry for entry in entries if entry.get("kind") == "conditioned"][:1] or entries[:1]
    start = ("import time; t = time.perf_counter(); import calm_viz.checkpoint, calm_viz.conditioned; "
             "from calm_viz.pretrained import load_entry, load_index; ")
    imports = _seconds(start + "print(time.perf_counter() - t)")
    first = _seconds(start + f"load_entry([e for e in load_index() if e['name'] == {cold[0]['name']!r}][0]); "
                     "print(time.perf_counter() - t)")
    print(f"fresh process: imports {imports:.2f} s; imports and the first load ({cold[0]['name']}) {first:.2f} s; "
          f"ratio {first / imports:.2f}x")


def _seconds(code: str) -> float:
    """The number a fresh interpreter prints for ``code``, median of three runs."""
    runs = sorted(float(subprocess.run([sys.executable, "-c", code], capture_output=True, text=True,
                                       check=True).stdout) for _ in range(3))
    return runs[1]


if __name__ == "__main__":
    main()
