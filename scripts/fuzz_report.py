"""Run the labelled fuzz cases of ``tests/fuzzing.py`` at full size and print the outcome table.

    python scripts/fuzz_report.py              # 1,000 cases per surface (about a minute on one core)
    python scripts/fuzz_report.py --cases 200

Surfaces: the Gymnasium envs (needs the ``[rl]`` extra), the README's Python API and checkpoint
loading. Columns: cases, ok (valid input worked), clean errors (invalid input refused with one line
naming the argument), silent acceptances, false rejections and tracebacks (the last three: goal 0;
see tests/fuzzing.py). The dashboard's lambda box is fuzzed in the real page by
``tests/test_browser.py::test_lambda_box_fuzz_corpus`` (``-m browser``), which prints its own row.
Exits 1 if any surface has a failure, listing the first few.
"""

from __future__ import annotations

import argparse
import sys
import tempfile
from pathlib import Path

ROOT = Path(__file__).resolve().parent.parent
sys.path[:0] = [str(ROOT), str(ROOT / "tests")]


def main(argv=None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--cases", type=int, default=1000, help="cases per surface (default 1000)")
    args = parser.parse_args(argv)
    import torch

    import fuzzing
    torch.set_num_threads(1)
    tally = fuzzing.Tally()
    with tempfile.TemporaryDirectory() as tmp:
        surfaces = {"Python API": fuzzing.api_cases(Path(tmp)), "checkpoints": fuzzing.checkpoint_cases(Path(tmp))}
        try:
            import gymnasium  # noqa: F401
            import stable_baselines3  # noqa: F401
            surfaces = {"envs": fuzzing.env_cases(), **surfaces}
        except ModuleNotFoundError:
            print("envs: skipped (the [rl] extra is not installed)")
        for surface, cases in surfaces.items():
            fuzzing.run_surface(tally, surface, cases, args.cases)
    print(tally.table())
    failed = [f for surface in tally.counts for f in tally.failures[surface]]
    for failure in failed:
        print(failure)
    return 1 if failed else 0


if __name__ == "__main__":
    sys.exit(main())
