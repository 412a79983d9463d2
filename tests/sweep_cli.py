"""A sweep whose runs are :func:`sweep_tasks.gated_run` (no training), with two more gates: ``build``
while ``calm-viz sweep`` builds the runs, ``start`` while a worker starts (spawn runs this file again
in it). tests/test_sweep.py runs it with $SWEEP_TEST_GATES, as

    python tests/sweep_cli.py SWEEP-ARGS...         # calm-viz sweep SWEEP-ARGS...
    python tests/sweep_cli.py --runs RUNS.json DIR   # sweep.run_sweep(those runs, DIR): no torch to load
"""

import json
import sys
from pathlib import Path

import sweep_tasks

if __name__ == "__mp_main__":  # a worker, starting
    sweep_tasks.pass_gate("start")

if __name__ == "__main__":
    from calm_viz import sweep

    build = sweep.runs_from_doc

    def runs_from_doc(*args, **kw):
        sweep_tasks.pass_gate("build")
        return build(*args, **kw)

    sweep.runs_from_doc = runs_from_doc
    sweep.execute_run = sweep_tasks.gated_run
    if sys.argv[1] == "--runs":
        sys.exit(sweep.run_sweep(json.loads(Path(sys.argv[2]).read_text()), sys.argv[3], jobs=1, quiet=True).exit_code)
    from calm_viz.cli import main

    sys.exit(main(["sweep", *sys.argv[1:]]))
