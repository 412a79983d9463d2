"""Run the finishing stages of a conditioned run again on the shipped conditioned pairs.

    python scripts/refit_conditioned.py                          # every conditioned pair of the index
    python scripts/refit_conditioned.py pendulum-3mode-conditioned
    python scripts/refit_conditioned.py --gate-only              # only the gate's fit to the plain bindings
    python scripts/refit_conditioned.py --tables-only            # only the table refit (polished offsets)
    python scripts/refit_conditioned.py --tables-only --set table_seed=2 tracking-4mode-conditioned
                                                   # a ConditionedConfig field set (here: a further table
                                                   # refit, on fresh settings)
    python scripts/refit_conditioned.py --tables-only --save-candidates DIR ...
                                                   # also each guarded stage's result before its guard
                                                   # decides, kept or not (DIR/NAME-STAGE.safetensors)

The shipped pairs were trained before the head refit and the gate's fit existed. For each pair this
runs the stages that ``calm-viz train --all`` now runs after CALM's alternation
(:meth:`ConditionedTrainer.finish`), from the pair as shipped: a warm trainer with the recipe's
config, the training's seed and its teachers, so its validation settings are the ones the training
recorded (checked); the head refit (``refit_rounds`` rounds, kept only where it lowers the validation
score); the threshold calibration; the table refit (``table_settings`` settings' offsets polished, the
table head fitted to them, kept only where it lowers the validation score); the gate's fit to the
plain bindings (``gate_rounds`` rounds, a fresh gate kept only where it lowers the validation score).
``--gate-only`` and ``--tables-only`` run one of the last two alone (the other heads as shipped). Then its J at every dedicated pair's setting again (the index's
``metrics.at_dedicated``), saved in place with the records in the checkpoint (``head_refit``,
``threshold_calibration``, ``table_refit``, ``gate_refit``; a stage that did not run keeps its old record) and the index
updated. A stage run again keeps its earlier records in its record's ``earlier`` list. Prints each pair's
validation scores and its time.
"""

from __future__ import annotations

import sys
import time
from pathlib import Path


ONLY = {"gate": {"refit_rounds": 0, "calibrate_episodes": 0, "table_settings": 0},
        "tables": {"refit_rounds": 0, "calibrate_episodes": 0, "gate_rounds": 0}}
"""The ConditionedConfig fields each stage-only flag sets: every other finishing stage off."""


def refit_one(entry: dict, only: str | None = None, fields: dict | None = None, candidates=None) -> dict:
    import torch

    from calm_viz import pretrained
    from calm_viz.conditioned import save_conditioned
    from calm_viz.config import CONDITIONED_TRAIN, ConditionedConfig, get_budget
    from calm_viz.train_conditioned import ConditionedTrainer

    t0 = time.perf_counter()
    recipe = next(r for r in pretrained.recipes() if r.name == entry["name"])
    pair = pretrained.load_conditioned_entry(entry)
    teachers = pretrained.teachers_of(pair.box, pair.scenario)
    stages = ONLY[only] if only else {}
    trainer = ConditionedTrainer(pair.scenario, pair.box,
                                 ConditionedConfig(**{**recipe.overrides, **stages, **(fields or {})}),
                                 get_budget(recipe.budget, **CONDITIONED_TRAIN), seed=pair.meta["seed"],
                                 init=pair, teachers=teachers)
    recorded = pair.meta["validation_settings"]
    if not (torch.allclose(trainer.val_lam, torch.tensor(recorded["lam"], dtype=trainer.val_lam.dtype))
            and torch.allclose(trainer.val_w, torch.tensor(recorded["weights"], dtype=trainer.val_w.dtype))):
        raise SystemExit(f"{entry['name']}: the validation settings differ from those its training recorded")
    trainer.validate()
    if candidates is not None:
        candidates.mkdir(parents=True, exist_ok=True)
        trainer.on_candidate = lambda stage, p: save_conditioned(p, candidates / f"{entry['name']}-{stage}.safetensors")

    def report(phase, i, n, extra):
        if phase in ("refit", "gate", "tables") and "score" in extra:
            print(f"  {entry['name']}: {phase} {i}/{n}, validation score {extra['score']:.4f}", flush=True)

    status, message, records = trainer.finish(report)
    if status != "finished":
        raise SystemExit(f"{entry['name']}: {message}")
    out = trainer.pair
    out.meta.update(with_earlier(pair.meta, records))
    score, ratio = trainer.final_score(records)
    out.meta["validation_score"], out.meta["validation_ratio"] = score, ratio
    out.meta["at_dedicated"] = pretrained.at_dedicated(out, teachers)
    save_conditioned(out, pretrained.checkpoint_path(entry))
    entry["metrics"].update({"at_dedicated": out.meta["at_dedicated"], "validation_ratio": ratio,
                             "validation_score": score})
    parts = []
    refit, calibration = records.get("head_refit"), records.get("threshold_calibration")
    if refit is not None:
        parts.append(f"head refit {refit['score_before']:.4f} -> {refit['score_after']:.4f} "
                     f"({'kept' if refit['kept'] else 'not kept'})")
    if calibration is not None:
        parts.append(f"calibration step {calibration['step']:+.3f}")
    for key, what in (("table_refit", "tables"), ("gate_refit", "gate")):
        r = records.get(key)
        if r is not None:
            regret = (f"; pick regret on them {r['pick_regret_before']:.4f} -> {r['pick_regret_after']:.4f}"
                      if key == "gate_refit" else "")
            parts.append(f"{what} {r['score_before']:.4f} -> {r['score_after']:.4f} "
                         f"({'kept' if r['kept'] else 'not kept'}; {r['settings']} settings{regret})")
    print(f"{entry['name']}: {', '.join(parts)}, {time.perf_counter() - t0:.0f} s", flush=True)
    return entry


def with_earlier(meta: dict, records: dict) -> dict:
    """``records`` (a stage's record by checkpoint key, None where it did not run) with, for each stage
    that ``meta`` already records, its earlier runs in the record's ``earlier`` list (oldest first)."""
    out = {}
    for key, record in records.items():
        old = meta.get(key)
        if record is not None and isinstance(old, dict):
            record = {**record, "earlier": old.get("earlier", []) + [{k: v for k, v in old.items() if k != "earlier"}]}
        out[key] = record
    return out


def config_field(text: str) -> tuple[str, object]:
    """``FIELD=VALUE`` as a ConditionedConfig field and its value, parsed by the field's bound (its kind
    and range); argparse.ArgumentTypeError names a bad one."""
    import argparse

    from calm_viz.config import ConditionedConfig

    bounds = {name: bound for name, bound, _ in ConditionedConfig.knobs()}
    name, eq, value = text.partition("=")
    if not eq or name not in bounds:
        raise argparse.ArgumentTypeError(f"--set wants FIELD=VALUE with FIELD a ConditionedConfig field "
                                         f"({', '.join(sorted(bounds))}); got {text!r}")
    try:
        return name, bounds[name].parse(f"ConditionedConfig.{name}", value)
    except ValueError as e:
        raise argparse.ArgumentTypeError(str(e)) from None


def build_parser():
    import argparse

    ap = argparse.ArgumentParser(prog="refit_conditioned.py", description=__doc__.split("\n\n")[0],
                                 formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("names", nargs="*", metavar="PAIR", help="conditioned pairs of the index (default: every one)")
    only = ap.add_mutually_exclusive_group()
    only.add_argument("--gate-only", dest="only", action="store_const", const="gate",
                      help="only the gate's fit to the plain bindings")
    only.add_argument("--tables-only", dest="only", action="store_const", const="tables",
                      help="only the table refit (polished offsets)")
    ap.add_argument("--set", dest="fields", action="append", type=config_field, default=[], metavar="FIELD=VALUE",
                    help="a ConditionedConfig field, e.g. --set table_seed=2 (repeatable)")
    ap.add_argument("--save-candidates", type=Path, metavar="DIR",
                    help="also save each guarded stage's result before its guard decides (DIR/NAME-STAGE.safetensors)")
    return ap


def main(args: list[str]) -> int:
    """Parse ``args`` (a bad one exits with argparse's status 2 and usage), then refit the named pairs."""
    import torch

    from calm_viz import pretrained

    ap = build_parser()
    opts = ap.parse_args(args)
    torch.set_num_threads(1)
    todo = [e for e in pretrained.load_index() if e.get("kind") == "conditioned" and (not opts.names or e["name"] in opts.names)]
    missing = set(opts.names) - {e["name"] for e in todo}
    if missing:
        ap.error(f"no conditioned pair named {', '.join(sorted(missing))} in {pretrained.index_path()}")
    fields = dict(opts.fields)
    pretrained.update_index([refit_one(e, opts.only, fields, opts.save_candidates) for e in todo])
    return 0


if __name__ == "__main__":
    raise SystemExit(main(sys.argv[1:]))
