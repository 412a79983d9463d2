"""Retrain shipped pairs from their recipes and compare them with the files in ``pretrained/``.

    python scripts/check_pretrained.py pendulum-2mode vdp-2mode-ppo-linear   # some entries
    python scripts/check_pretrained.py --all                                  # all 57 (the 52 dedicated about 40 min, the 5 conditioned 20-45 min each)

Each pair is trained into a temporary folder with its recorded seed and config (the same code path
as ``calm-viz train --all``) and compared tensor by tensor (bit for bit) and on its evaluation
metrics. Exit status 1 if any differs. A refactoring that claims "numbers unchanged" runs this.
"""

from __future__ import annotations

import argparse
import sys
import tempfile
import time
from pathlib import Path

from safetensors.torch import load_file

from calm_viz.pretrained import build_one, checkpoint_path, headline, load_index, recipes


def compare(name: str, fresh: Path, shipped: Path) -> list[str]:
    a, b = load_file(str(fresh)), load_file(str(shipped))
    problems = [f"tensor {k} only in one file" for k in sorted(set(a) ^ set(b))]
    problems += [f"tensor {k} differs (max |diff| {(a[k].double() - b[k].double()).abs().max().item():.3g})"
                 for k in sorted(set(a) & set(b)) if not (a[k].shape == b[k].shape and a[k].equal(b[k]))]
    return problems


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("names", nargs="*", metavar="NAME")
    ap.add_argument("--all", action="store_true")
    args = ap.parse_args()
    todo = {s.name: s for s in recipes()}
    names = list(todo) if args.all else args.names
    unknown = [n for n in names if n not in todo]
    if not names or unknown:
        ap.error(f"give entry names (or --all); unknown: {unknown}; valid: {', '.join(todo)}")
    index = {e["name"]: e for e in load_index()}
    failed = 0
    with tempfile.TemporaryDirectory(prefix="calm-viz-check-") as tmp:
        for name in names:
            t0 = time.perf_counter()
            entry = build_one(todo[name], Path(tmp))
            problems = compare(name, Path(tmp) / f"{name}.safetensors", checkpoint_path(index[name]))
            old, new = index[name]["metrics"], entry["metrics"]
            problems += [f"metric {k}: shipped {old[k]!r}, rebuilt {new[k]!r}" for k in sorted(old)
                         if k in new and old[k] != new[k]]
            status = "identical" if not problems else "DIFFERS: " + "; ".join(problems[:6])
            print(f"{name}: {headline(entry)} ({time.perf_counter() - t0:.1f} s) {status}", flush=True)
            failed += bool(problems)
    print(f"{len(names) - failed} of {len(names)} pairs bit-identical to pretrained/")
    return 1 if failed else 0


if __name__ == "__main__":
    sys.exit(main())
