"""Calibrate the threshold of the shipped conditioned pairs at their own validation settings.

    python scripts/calibrate_conditioned.py                         # every conditioned pair of the index
    python scripts/calibrate_conditioned.py pendulum-2mode-conditioned

For each pair: :func:`calm_viz.refine.calibrate_threshold` at the validation settings its training
recorded (``meta['validation_settings']``, drawn with the training's own seed: no held-out setting),
then its J at every dedicated pair's setting again (the index's ``metrics.at_dedicated``, 200 episodes,
seed 0: the dashboard uses the dedicated pair where it is better), saved in place with the record in
the checkpoint (``threshold_calibration``) and the index updated. ``calm-viz train --all`` does the
same calibration as the last step of each conditioned run (``ConditionedConfig.calibrate_episodes``).
A pair calibrated already gets one more step (its record says both).
"""

from __future__ import annotations

import sys
import time


def main(names: list[str]) -> int:
    import torch

    from calm_viz import pretrained
    from calm_viz.conditioned import save_conditioned
    from calm_viz.refine import calibrate_threshold

    torch.set_num_threads(1)
    entries = pretrained.load_index()
    todo = [e for e in entries if e.get("kind") == "conditioned" and (not names or e["name"] in names)]
    missing = set(names) - {e["name"] for e in todo}
    if missing:
        print(f"no conditioned pair named {', '.join(sorted(missing))} in {pretrained.index_path()}", file=sys.stderr)
        return 2
    for entry in todo:
        t0 = time.perf_counter()
        pair = pretrained.load_conditioned_entry(entry)
        settings = pair.meta["validation_settings"]
        record = calibrate_threshold(pair, settings["lam"], settings["weights"])
        at_dedicated = pretrained.at_dedicated(pair, pretrained.teachers_of(pair.box, pair.scenario))
        pair.meta["at_dedicated"] = at_dedicated
        save_conditioned(pair, pretrained.checkpoint_path(entry))
        entry["metrics"]["at_dedicated"] = at_dedicated
        print(f"{entry['name']}: log tau {record['step']:+.3f} (median of {len(record['shifts'])} validation "
              f"settings, {sum(v < 0 for v in record['shifts'])} of them lower), {time.perf_counter() - t0:.1f} s")
    pretrained.update_index(todo)
    return 0


if __name__ == "__main__":
    raise SystemExit(main(sys.argv[1:]))
