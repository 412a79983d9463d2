"""Fit the heads of the shipped conditioned pairs again to their trained networks, then calibrate.

    python scripts/refit_conditioned.py                          # every conditioned pair of the index
    python scripts/refit_conditioned.py pendulum-3mode-conditioned

The shipped pairs were trained before the head refit existed. For each pair this runs the stages that
``calm-viz train --all`` now runs after CALM's alternation (:meth:`ConditionedTrainer.finish`), from
the pair as shipped: a warm trainer with the recipe's config, the training's seed and its teachers,
so its validation settings are the ones the training recorded (checked); the head refit
(``refit_rounds`` rounds, kept only where it lowers the validation score); the threshold
calibration. Then its J at every dedicated pair's setting again (the index's
``metrics.at_dedicated``), saved in place with the records in the checkpoint (``head_refit``,
``threshold_calibration``) and the index updated. Prints each pair's validation score before and
after and its time.
"""

from __future__ import annotations

import sys
import time


def refit_one(entry: dict) -> dict:
    import torch

    from calm_viz import pretrained
    from calm_viz.conditioned import save_conditioned
    from calm_viz.config import CONDITIONED_TRAIN, ConditionedConfig, get_budget
    from calm_viz.train_conditioned import ConditionedTrainer

    t0 = time.perf_counter()
    recipe = next(r for r in pretrained.recipes() if r.name == entry["name"])
    pair = pretrained.load_conditioned_entry(entry)
    teachers = pretrained.teachers_of(pair.box, pair.scenario)
    trainer = ConditionedTrainer(pair.scenario, pair.box, ConditionedConfig(**recipe.overrides),
                                 get_budget(recipe.budget, **CONDITIONED_TRAIN), seed=pair.meta["seed"],
                                 init=pair, teachers=teachers)
    recorded = pair.meta["validation_settings"]
    if not (torch.allclose(trainer.val_lam, torch.tensor(recorded["lam"], dtype=trainer.val_lam.dtype))
            and torch.allclose(trainer.val_w, torch.tensor(recorded["weights"], dtype=trainer.val_w.dtype))):
        raise SystemExit(f"{entry['name']}: the validation settings differ from those its training recorded")
    trainer.validate()

    def report(phase, i, n, extra):
        if phase == "refit" and "score" in extra:
            print(f"  {entry['name']}: refit round {i}/{n}, validation score {extra['score']:.4f}", flush=True)

    status, message, refit, calibration = trainer.finish(report)
    if status != "finished":
        raise SystemExit(f"{entry['name']}: {message}")
    out = trainer.pair
    out.meta["head_refit"] = refit
    out.meta["validation_score"], out.meta["validation_ratio"] = trainer.best_score, trainer._best_ratio
    out.meta["at_dedicated"] = pretrained.at_dedicated(out, teachers)
    save_conditioned(out, pretrained.checkpoint_path(entry))
    entry["metrics"].update({"at_dedicated": out.meta["at_dedicated"], "validation_ratio": trainer._best_ratio,
                             "validation_score": trainer.best_score})
    print(f"{entry['name']}: validation score {refit['score_before']:.4f} -> {trainer.best_score:.4f} "
          f"({'refit kept' if refit['kept'] else 'refit not kept'}), calibration step "
          f"{calibration['step']:+.3f}, {time.perf_counter() - t0:.0f} s", flush=True)
    return entry


def main(names: list[str]) -> int:
    import torch

    from calm_viz import pretrained

    torch.set_num_threads(1)
    todo = [e for e in pretrained.load_index() if e.get("kind") == "conditioned" and (not names or e["name"] in names)]
    missing = set(names) - {e["name"] for e in todo}
    if missing:
        print(f"no conditioned pair named {', '.join(sorted(missing))} in {pretrained.index_path()}", file=sys.stderr)
        return 2
    pretrained.update_index([refit_one(e) for e in todo])
    return 0


if __name__ == "__main__":
    raise SystemExit(main(sys.argv[1:]))
