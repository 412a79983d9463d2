"""Time to load each pretrained pair (goal: under 0.1 s a pair), against reading the raw file.

    python benchmarks/pretrained_load.py
"""

from __future__ import annotations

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


if __name__ == "__main__":
    main()
